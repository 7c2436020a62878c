#!/usr/bin/python3
"""The estimator ablation's figure and table from `ivpost bench estimators` (docs/estimators.md).

  plot_estimators.py results/estimators/ablation.csv [--out DIR] [--table F.md]

Writes DIR/estimators_c2st.png (default: the CSV's folder): one panel per task,
budgets along x, one bar per flow type at the mean C2ST over seeds, the error
bar one standard deviation over seeds (none for a single seed), the seeds as
dots, and a dashed line at 0.5 (indistinguishable from the reference). Prints
as markdown the summary table (mean, std and n of C2ST; mean seconds per run,
the rounds' simulation + training time), the gap table (per task and budget,
each flow's mean C2ST minus the best flow's; the issue's default rule), and
with --per-seed one table per task and budget of each seed's C2ST and seconds;
writes them to --table when given. --compare OLD.csv also prints, per cell
both tables have, how the seeds they share moved from OLD to this one.
Debian's /usr/bin/python3 with python3-matplotlib and python3-numpy.
"""
import argparse
import csv
import os
import sys
from collections import OrderedDict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

TASK_ORDER = ["two_moons", "gaussian_linear_uniform", "slcp"]
FLOW_ORDER = ["maf", "nsf", "mdn"]


def budget_key(budget):
    rounds, sims = budget.split("x")
    return (int(rounds) * int(sims), int(rounds))


def ordered(values, order):
    known = [v for v in order if v in values]
    return known + sorted(v for v in values if v not in order)


def read(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        sys.exit(f"{path}: no rows")
    cells = OrderedDict()
    for r in rows:
        key = (r["task"], r["budget"], r["flow"])
        cells.setdefault(key, []).append((float(r["c2st"]), float(r["seconds"]), int(r["seed"])))
    return cells


def task_budgets(cells):
    """(task, budget, the flows measured there), in the tables' order."""
    for task in ordered({k[0] for k in cells}, TASK_ORDER):
        for budget in sorted({k[1] for k in cells if k[0] == task}, key=budget_key):
            yield task, budget, ordered({k[2] for k in cells if k[:2] == (task, budget)},
                                        FLOW_ORDER)


def summary(cells):
    lines = ["| task | budget | flow | seeds | C2ST mean | C2ST std | seconds per run |",
             "|---|---|---|---|---|---|---|"]
    for task, budget, flows in task_budgets(cells):
        for flow in flows:
            v = np.array(cells[(task, budget, flow)])
            std = f"{v[:, 0].std(ddof=1):.3f}" if len(v) > 1 else "-"
            lines.append(f"| {task} | {budget} | {flow} | {len(v)} | {v[:, 0].mean():.3f} | "
                         f"{std} | {v[:, 1].mean():.1f} |")
    return "\n".join(lines) + "\n"


def gaps(cells):
    """How far each flow's mean C2ST is above the best flow's, per task and budget."""
    flows = ordered({k[2] for k in cells}, FLOW_ORDER)
    lines = ["| task | budget | seeds (" + ", ".join(flows) + ") | best (mean C2ST) | " +
             " | ".join(flows) + " |", "|---|---|---|---|" + "---|" * len(flows)]
    for task, budget, present in task_budgets(cells):
        means = {f: np.mean([v[0] for v in cells[(task, budget, f)]]) for f in present}
        best = min(means, key=means.get)
        seeds = ", ".join(str(len(cells.get((task, budget, f), []))) for f in flows)
        cols = []
        for f in flows:
            if f not in means:
                cols.append("-")
            elif f == best:
                cols.append("0")
            else:
                cols.append(f"+{means[f] - means[best]:.3f}")
        lines.append(f"| {task} | {budget} | {seeds} | {best} ({means[best]:.3f}) | " +
                     " | ".join(cols) + " |")
    return "\n".join(lines) + "\n"


def per_seed(cells):
    """One table per task and budget: each seed's C2ST and seconds per flow."""
    out = []
    for task, budget, flows in task_budgets(cells):
        by_seed = {}
        for f in flows:
            for c2st, seconds, seed in cells[(task, budget, f)]:
                by_seed.setdefault(seed, {})[f] = (c2st, seconds)
        out.append(f"{task}, {budget}:\n")
        out.append("| seed | " + " | ".join(f"{f} C2ST" for f in flows) + " | " +
                   " | ".join(f"{f} s" for f in flows) + " |")
        out.append("|---|" + "---|" * (2 * len(flows)))
        for seed in sorted(by_seed):
            row = by_seed[seed]
            c = [f"{row[f][0]:.3f}" if f in row else "-" for f in flows]
            t = [f"{row[f][1]:.1f}" if f in row else "-" for f in flows]
            out.append(f"| {seed} | " + " | ".join(c) + " | " + " | ".join(t) + " |")
        out.append("")
    return "\n".join(out)


def compare(cells, old):
    """Per task, budget and flow in both tables: the shared seeds, how many gave
    the same C2ST, the largest change of one seed, and both means over them."""
    lines = ["| task | budget | flow | shared seeds | same C2ST | largest change | "
             "mean before | mean now |", "|---|---|---|---|---|---|---|---|"]
    for task, budget, flows in task_budgets(cells):
        for flow in flows:
            before = {seed: c for c, _, seed in old.get((task, budget, flow), [])}
            now = {seed: c for c, _, seed in cells[(task, budget, flow)] if seed in before}
            if not now:
                continue
            same = sum(1 for seed, c in now.items() if c == before[seed])
            largest = max(abs(c - before[seed]) for seed, c in now.items())
            lines.append(f"| {task} | {budget} | {flow} | {len(now)} | {same} | {largest:.4f} | "
                         f"{np.mean([before[seed] for seed in now]):.3f} | "
                         f"{np.mean(list(now.values())):.3f} |")
    return "\n".join(lines) + "\n"


def plot(cells, out_png):
    tasks = ordered({k[0] for k in cells}, TASK_ORDER)
    flows = ordered({k[2] for k in cells}, FLOW_ORDER)
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.6), squeeze=False)
    width = 0.8 / len(flows)
    for ax, task in zip(axes[0], tasks):
        budgets = sorted({k[1] for k in cells if k[0] == task}, key=budget_key)
        for i, flow in enumerate(flows):
            for b, budget in enumerate(budgets):
                v = cells.get((task, budget, flow))
                if not v:
                    continue
                c = np.array([x[0] for x in v])
                x = b + (i - (len(flows) - 1) / 2) * width
                ax.bar(x, c.mean(), width * 0.9, color=f"C{i}",
                       yerr=c.std(ddof=1) if len(c) > 1 else None, capsize=3,
                       label=flow if b == 0 else None)
                ax.plot(np.full(len(c), x), c, "k.", markersize=3)
        ax.axhline(0.5, color="grey", linestyle="--", linewidth=0.8)
        ax.set_xticks(range(len(budgets)))
        ax.set_xticklabels([f"{b}\nsimulations" for b in budgets])
        ax.set_ylim(0.45, 1.0)
        ax.set_title(task)
        ax.set_ylabel("C2ST (0.5 = reference)")
    # One legend for all panels, beside them: inside a panel it covers bars.
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="center right", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1 - 0.9 / (4.2 * len(tasks)), 1))
    fig.savefig(out_png, dpi=120)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("csv")
    ap.add_argument("--out", help="folder for estimators_c2st.png (default: the CSV's)")
    ap.add_argument("--table", help="also write the markdown tables here")
    ap.add_argument("--per-seed", action="store_true",
                    help="also print each seed's C2ST and seconds, per task and budget")
    ap.add_argument("--compare", metavar="OLD.csv",
                    help="also print how the seeds this table shares with OLD.csv moved")
    args = ap.parse_args()
    cells = read(args.csv)
    out = args.out or os.path.dirname(os.path.abspath(args.csv))
    os.makedirs(out, exist_ok=True)
    png = os.path.join(out, "estimators_c2st.png")
    plot(cells, png)
    table = summary(cells) + "\n" + gaps(cells)
    if args.per_seed:
        table += "\n" + per_seed(cells)
    sys.stdout.write(table)
    if args.table:
        with open(args.table, "w") as f:
            f.write(f"# The estimator ablation, from {os.path.basename(args.csv)}\n\n"
                    "Written by `tools/plot_estimators.py` (docs/estimators.md, \"Measured\"): "
                    "C2ST over seeds per task, budget and flow; the gap to the best flow; "
                    "seconds are the rounds' time of one run.\n\n" + table)
    if args.compare:
        sys.stdout.write(f"\nAgainst {args.compare}:\n\n" + compare(cells, read(args.compare)))
    print(f"wrote {png}", file=sys.stderr)


if __name__ == "__main__":
    main()
