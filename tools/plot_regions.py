#!/usr/bin/python3
"""Bars of `ivpost explain`: per parameter, the posterior/prior mass ratio of each bin.

  plot_regions.py REGIONS.csv OUT.png

A ratio above 1 marks where the policy succeeds more often than on average
under the prior, below 1 where it fails (the right axis gives P(success | bin)
when the certificate is calibrated).
"""
import csv
import math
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
    names = []
    for r in rows:
        if r["parameter"] not in names:
            names.append(r["parameter"])
    cols = min(4, len(names))
    nrows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(3.6 * cols, 2.8 * nrows), squeeze=False)
    for i, name in enumerate(names):
        ax = axes[i // cols][i % cols]
        rs = [r for r in rows if r["parameter"] == name]
        lows = [float(r["low"]) for r in rs]
        widths = [float(r["high"]) - float(r["low"]) for r in rs]
        ratios = [float(r["ratio"]) for r in rs]
        colours = ["tab:green" if v >= 1 else "tab:red" for v in ratios]
        ax.bar(lows, ratios, widths, align="edge", color=colours, alpha=0.7)
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.set_xlim(lows[0], lows[-1] + widths[-1])
        ax.set_xlabel(name)
        if i % cols == 0:
            ax.set_ylabel("posterior / prior")
    for j in range(len(names), nrows * cols):
        axes[j // cols][j % cols].axis("off")
    fig.suptitle("where the policy works (ratio > 1) and fails (< 1) under r*")
    fig.tight_layout()
    fig.savefig(argv[2], dpi=110)
    print(argv[2])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
