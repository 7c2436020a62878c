#!/usr/bin/python3
"""Grouped bar chart of a task-selection experiment, like the paper's figure.

  plot_selection.py RESULTS.csv OUT.png

RESULTS.csv is written by `ivpost select-experiment` (subset, dimension,
method, mean_reward, standard_error, ...). One group of bars per parameter
subset (x axis, ordered by dimension), one bar per method, error bars = one
standard error.
"""
import csv
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main(argv):
    if len(argv) != 3:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    with open(argv[1]) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        print(f"{argv[1]}: no rows", file=sys.stderr)
        return 1
    subsets = []
    for r in rows:
        key = (int(r["dimension"]), r["subset"])
        if key not in subsets:
            subsets.append(key)
    subsets.sort()
    methods = []
    for r in rows:
        # belief_rollouts_half is a convergence check of belief_rollouts, not a method.
        if r["method"] not in methods and r["method"] != "belief_rollouts_half":
            methods.append(r["method"])
    value = {(r["subset"], r["method"]): (float(r["mean_reward"]), float(r["standard_error"])) for r in rows}
    width = 0.8 / len(methods)
    fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(subsets) + 2), 4))
    for j, m in enumerate(methods):
        xs = [i + (j - (len(methods) - 1) / 2) * width for i in range(len(subsets))]
        ys = [value.get((s, m), (0, 0))[0] for _, s in subsets]
        es = [value.get((s, m), (0, 0))[1] for _, s in subsets]
        # The references (they see the object, or roll out on the belief)
        # are hatched, so the eye separates them from what is deployable.
        hatch = "//" if m in ("oracle", "belief_rollouts") else None
        ax.bar(xs, ys, width, yerr=es, capsize=2, label=m, hatch=hatch)
    ax.set_xticks(range(len(subsets)))
    ax.set_xticklabels([f"{s}\n(D = {d})" for d, s in subsets])
    ax.set_ylabel("mean reward")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8, ncol=3)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(argv[2], dpi=110)
    print(argv[2])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
