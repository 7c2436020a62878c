#!/usr/bin/python3
"""The paper's FetchBox figure from two ivpost run directories (docs/fetchbox.md).

  plot_fetchbox.py --push RUN_DIR --pickplace RUN_DIR [--rounds 1,7,15] [--samples 5000]
                   [--ivpost build/bin/ivpost] [--out DIR]

Writes DIR/fetchbox_marginals.png: the posterior marginals q(theta | r* = 1) at
rounds 1, 7 and 15 (1-based, the paper's iterations), push and pick-and-place
side by side, one row per parameter, x axes = the prior box; and
DIR/fetchbox_pairs_<push|pickplace>.png: pair plots at the last of those rounds.

Samples per round: when RUN_DIR/round_<k-1>/certificate.pt exists (a per-round
certificate), `ivpost sample` draws --samples from it (the paper used 5000);
otherwise the 1000 draws that every run saves in round_<k-1>/posterior_samples.csv
are used and the figure says so. Rounds a run does not have are replaced by
(first, middle, last) of the rounds it has. Debian's /usr/bin/python3 with
python3-matplotlib, python3-numpy and python3-yaml; no network.
"""
import argparse
import os
import subprocess
import sys
import tempfile

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402


# The run-directory readers are plot_run.py's (same folder).
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from plot_run import read_csv, rounds as run_rounds  # noqa: E402


def parameters(run_dir):
    with open(os.path.join(run_dir, "spec.yaml")) as f:
        spec = yaml.safe_load(f)
    return [{"name": p["name"], "low": float(p["low"]), "high": float(p["high"])} for p in spec["parameters"]]


def choose_rounds(run_dir, wanted):
    """1-based rounds to show: the wanted ones if the run has them, else first/middle/last."""
    have = [k + 1 for k in run_rounds(run_dir)]
    if not have:
        sys.exit(f"plot_fetchbox.py: {run_dir} has no round_<k> directories")
    if all(k in have for k in wanted):
        return wanted, False
    picks = sorted({have[0], have[len(have) // 2], have[-1]})
    return picks, True


def samples(run_dir, k, n, ivpost):
    """(header, samples, source) for 1-based round k."""
    rd = os.path.join(run_dir, f"round_{k - 1}")
    cert = os.path.join(rd, "certificate.pt")
    if n > 0 and os.path.exists(cert) and ivpost and os.access(ivpost, os.X_OK):
        with tempfile.TemporaryDirectory() as tmp:
            out = os.path.join(tmp, "s.csv")
            cmd = [ivpost, "sample", cert, "--context", "1", "-n", str(n), "--seed", str(k), "--out", out]
            r = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            if r.returncode == 0:
                h, s = read_csv(out)
                return h, s, f"{len(s)} draws from round_{k - 1}/certificate.pt"
            print(f"plot_fetchbox.py: {' '.join(cmd)} failed: {r.stderr.strip()}", file=sys.stderr)
    h, s = read_csv(os.path.join(rd, "posterior_samples.csv"))
    return h, s, f"{len(s)} saved draws (round_{k - 1}/posterior_samples.csv)"


def marginals(runs, rounds_by_run, n, ivpost, out):
    names, box = [], {}
    for _, run_dir in runs:
        for p in parameters(run_dir):
            if p["name"] not in box:
                names.append(p["name"])
                box[p["name"]] = (p["low"], p["high"])
    fig, axes = plt.subplots(len(names), len(runs), figsize=(4.2 * len(runs), 1.9 * len(names) + 0.8),
                             squeeze=False)
    cmap = plt.get_cmap("viridis")
    notes = []
    for c, (label, run_dir) in enumerate(runs):
        ks = rounds_by_run[label]
        for i, k in enumerate(ks):
            header, s, source = samples(run_dir, k, n, ivpost)
            notes.append(f"{label} round {k}: {source}")
            color = cmap(i / max(1, len(ks) - 1))
            for r, name in enumerate(names):
                ax = axes[r][c]
                if name not in header:
                    continue
                lo, hi = box[name]
                ax.hist(s[:, header.index(name)], bins=40, range=(lo, hi), density=True, histtype="step",
                        color=color, linewidth=1.4, label=f"round {k}")
        for r, name in enumerate(names):
            ax = axes[r][c]
            ax.set_xlim(*box[name])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(name, fontsize=9)
            if r == 0:
                ax.set_title(label)
        axes[0][c].legend(fontsize=7, loc="upper right")
    fig.suptitle("FetchBox: marginals of q(theta | r* = 1) (x axes: the prior box)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return notes


def pairs(label, run_dir, k, n, ivpost, out):
    params = parameters(run_dir)
    header, s, source = samples(run_dir, k, n, ivpost)
    d = len(params)
    fig, axes = plt.subplots(d, d, figsize=(2.0 * d + 0.6, 2.0 * d + 0.6), squeeze=False)
    for i in range(d):
        for j in range(d):
            ax = axes[i][j]
            pi, pj = params[i], params[j]
            si, sj = s[:, header.index(pi["name"])], s[:, header.index(pj["name"])]
            if i == j:
                ax.hist(si, bins=40, range=(pi["low"], pi["high"]), color="tab:blue")
                ax.set_yticks([])
            elif i > j:
                ax.scatter(sj, si, s=2, alpha=0.25, color="tab:blue", linewidths=0)
                ax.set_ylim(pi["low"], pi["high"])
            else:
                ax.axis("off")
                continue
            ax.set_xlim(pj["low"], pj["high"])
            if i == d - 1:
                ax.set_xlabel(pj["name"], fontsize=8)
            if j == 0 and i > 0:
                ax.set_ylabel(pi["name"], fontsize=8)
            ax.tick_params(labelsize=6)
    fig.suptitle(f"FetchBox {label}: q(theta | r* = 1) after round {k} ({source})", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--push", help="run directory of the push experiment")
    ap.add_argument("--pickplace", help="run directory of the pick-and-place experiment")
    ap.add_argument("--rounds", default="1,7,15", help="1-based rounds to overlay (default 1,7,15)")
    ap.add_argument("--samples", type=int, default=5000, help="draws per round from per-round certificates")
    ap.add_argument("--ivpost", default=None, help="the ivpost binary (default: build/bin/ivpost next to tools/)")
    ap.add_argument("--out", default=".", help="output folder")
    a = ap.parse_args()
    runs = [(label, d) for label, d in (("push", a.push), ("pick-and-place", a.pickplace)) if d]
    if not runs:
        ap.error("give --push and/or --pickplace")
    ivpost = a.ivpost or os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "build", "bin", "ivpost")
    wanted = [int(k) for k in a.rounds.split(",")]
    os.makedirs(a.out, exist_ok=True)
    rounds_by_run = {}
    for label, d in runs:
        ks, replaced = choose_rounds(d, wanted)
        if replaced:
            print(f"plot_fetchbox.py: {d} lacks some of rounds {wanted}; showing rounds {ks}", file=sys.stderr)
        rounds_by_run[label] = ks
    out = os.path.join(a.out, "fetchbox_marginals.png")
    for note in marginals(runs, rounds_by_run, a.samples, ivpost, out):
        print(note)
    print(out)
    for label, d in runs:
        tag = "push" if label == "push" else "pickplace"
        p = os.path.join(a.out, f"fetchbox_pairs_{tag}.png")
        pairs(label, d, rounds_by_run[label][-1], a.samples, ivpost, p)
        print(p)


if __name__ == "__main__":
    main()
