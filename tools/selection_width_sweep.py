#!/usr/bin/python3
"""How much the belief's width decides task selection: one task-selection run
per belief width, all on the same certificates, then a table and a plot.

  selection_width_sweep.py SPEC --widths 0.02,0.05,0.1,0.2 --out DIR
      [--rollouts K] [--ivpost build/bin/ivpost] [--set key.path=value ...]

For each width W it runs

  ivpost select-experiment SPEC --set belief.width=W --set belief.rollouts=K
      --set output.dir=DIR/width_W --set output.certificates=CERTS [--set ...]

where CERTS is the spec's own <output.dir>/certificates, so no certificate is
trained twice (a missing one is trained there, as the spec would). A width
whose DIR/width_W/comparisons.csv exists is reused (so a run made
elsewhere with the same spec can be copied in). Then it writes
DIR/sweep.csv (width, subset, method, mean reward, SE), DIR/sweep.md (the gap
closed per width and subset) and DIR/sweep.png (mean reward against width,
one panel per subset). Needs Debian's python3-yaml and python3-matplotlib.
"""
import argparse
import csv
import math
import os
import subprocess
import sys

import yaml


def spec_output_dir(spec_path):
    with open(spec_path) as f:
        spec = yaml.safe_load(f) or {}
    out = (spec.get("output") or {}).get("dir", "results/task_selection")
    return out


def width_label(w):
    return ("%g" % w).replace("-", "m")


def read_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def main(argv):
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("spec")
    ap.add_argument("--widths", required=True, help="comma-separated belief widths (unit space)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--rollouts", type=int, default=0, help="belief.rollouts for every width (0 = no reference)")
    ap.add_argument("--ivpost", default="build/bin/ivpost")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    args = ap.parse_args(argv[1:])
    try:
        widths = [float(w) for w in args.widths.split(",") if w.strip()]
    except ValueError:
        print(f"--widths: expected comma-separated numbers, got {args.widths!r}", file=sys.stderr)
        return 2
    if not widths or any(w <= 0 for w in widths):
        print(f"--widths: expected numbers > 0, got {args.widths!r}", file=sys.stderr)
        return 2
    certs = os.path.join(spec_output_dir(args.spec), "certificates")
    os.makedirs(args.out, exist_ok=True)

    results = {}  # width -> (results rows, comparison rows)
    for w in widths:
        run_dir = os.path.join(args.out, "width_" + width_label(w))
        if not os.path.exists(os.path.join(run_dir, "comparisons.csv")):
            cmd = [args.ivpost, "select-experiment", args.spec,
                   "--set", f"belief.width={w!r}", "--set", f"belief.rollouts={args.rollouts}",
                   "--set", f"output.dir={run_dir}", "--set", f"output.certificates={certs}"]
            for o in args.overrides:
                cmd += ["--set", o]
            print("+", " ".join(cmd), flush=True)
            rc = subprocess.call(cmd)
            if rc != 0:
                print(f"width {w}: ivpost select-experiment failed (exit {rc}); the widths before it are kept",
                      file=sys.stderr)
                return rc
        results[w] = (read_rows(os.path.join(run_dir, "results.csv")),
                      read_rows(os.path.join(run_dir, "comparisons.csv")))

    subsets, methods = [], []
    for rows, _ in results.values():
        for r in rows:
            if (int(r["dimension"]), r["subset"]) not in subsets:
                subsets.append((int(r["dimension"]), r["subset"]))
            if r["method"] not in methods:
                methods.append(r["method"])
    with open(os.path.join(args.out, "sweep.csv"), "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["width", "subset", "dimension", "method", "mean_reward", "standard_error"])
        for w in widths:
            for r in results[w][0]:
                wr.writerow([w, r["subset"], r["dimension"], r["method"], r["mean_reward"], r["standard_error"]])

    # Gap closed per (width, subset, selector): one value per selector, taken
    # from its first comparison row.
    gap = {}
    for w in widths:
        for r in results[w][1]:
            key = (w, r["subset"], r["method"])
            if key not in gap:
                gap[key] = (float(r["gap_closed"]),
                            float(r["attainable_gap_closed"]) if r.get("attainable_gap_closed") else math.nan)
    selectors = list(dict.fromkeys(k[2] for k in gap))  # in the order comparisons.csv lists them
    lines = ["| selector | width | " + " | ".join(s for _, s in subsets) + " |",
             "|---|---|" + "---|" * len(subsets)]
    for sel in selectors:
        for w in widths:
            cells = []
            for _, s in subsets:
                g, a = gap.get((w, s, sel), (math.nan, math.nan))
                cells.append(f"{g:.2f}" + ("" if math.isnan(a) else f" ({a:.2f})"))
            lines.append(f"| {sel} | {w:g} | " + " | ".join(cells) + " |")
    note = ("Gap closed = (selector - best always_*) / (oracle - best always_*) over the trials at each belief "
            "width (unit space)")
    if any(not math.isnan(a) for _, a in gap.values()):
        note += "; in brackets, for the runs that had belief_rollouts, the share of the attainable gap"
    lines += ["", note + "."]
    with open(os.path.join(args.out, "sweep.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    subsets.sort()
    value = {}
    for w in widths:
        for r in results[w][0]:
            value[(w, r["subset"], r["method"])] = (float(r["mean_reward"]), float(r["standard_error"]))
    cols = min(3, len(subsets))
    nrows = (len(subsets) + cols - 1) // cols
    fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 3.2 * nrows), squeeze=False)
    for ax, (d, s) in zip(axes.flat, subsets):
        for m in methods:
            if m == "belief_rollouts_half":  # a convergence check, not a method
                continue
            pts = [(w,) + value[(w, s, m)] for w in widths if (w, s, m) in value]
            if not pts:
                continue
            style = "--" if m in ("oracle", "belief_rollouts") else "-"
            ax.errorbar([p[0] for p in pts], [p[1] for p in pts], yerr=[p[2] for p in pts], fmt=style + "o",
                        ms=3, capsize=2, label=m)
        ax.set_xscale("log")
        ax.set_title(f"{s} (D = {d})", fontsize=9)
        ax.set_xlabel("belief width (unit space)")
        ax.set_ylabel("mean reward")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(subsets):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    png = os.path.join(args.out, "sweep.png")
    fig.savefig(png, dpi=110)
    print(png)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
