#!/usr/bin/python3
"""Plots of an ivpost run directory, with Debian's matplotlib (no network, no pip).

  plot_run.py RUN_DIR

Reads spec.yaml (parameter names and prior ranges), metrics.csv and
round_<k>/{posterior_samples,training}.csv; writes RUN_DIR/plots/*.png and
plots/index.txt (one file name per line, for `ivpost report`).
"""
import csv
import glob
import math
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402


def read_csv(path):
    with open(path) as f:
        rows = [r for r in csv.reader(f) if r and not r[0].startswith("#")]
    header, body = rows[0], rows[1:]
    data = np.array([[float(v) for v in r] for r in body]) if body else np.zeros((0, len(header)))
    return header, data


def rounds(run_dir):
    found = []
    for d in glob.glob(os.path.join(run_dir, "round_*")):
        try:
            found.append(int(os.path.basename(d).split("_")[1]))
        except ValueError:
            pass
    return sorted(found)


def marginals(run_dir, params, ks, out):
    d = len(params)
    cols = min(d, 4)
    rows_n = math.ceil(d / cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(3.2 * cols, 2.6 * rows_n), squeeze=False)
    cmap = plt.get_cmap("viridis")
    for k in ks:
        _, s = read_csv(os.path.join(run_dir, f"round_{k}", "posterior_samples.csv"))
        for j, p in enumerate(params):
            ax = axes[j // cols][j % cols]
            ax.hist(s[:, j], bins=40, range=(p["low"], p["high"]), density=True, histtype="step",
                    color=cmap(k / max(1, ks[-1])), label=f"round {k + 1}")
    for j, p in enumerate(params):
        ax = axes[j // cols][j % cols]
        ax.set_xlim(p["low"], p["high"])
        ax.set_xlabel(p["name"])
        ax.set_yticks([])
    for j in range(d, rows_n * cols):
        axes[j // cols][j % cols].axis("off")
    axes[0][0].legend(fontsize=6)
    fig.suptitle("posterior marginals q(theta | r*) per round (x axes: the prior box)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def pairs(run_dir, params, k, out):
    _, s = read_csv(os.path.join(run_dir, f"round_{k}", "posterior_samples.csv"))
    d = len(params)
    fig, axes = plt.subplots(d, d, figsize=(2.2 * d + 0.5, 2.2 * d + 0.5), squeeze=False)
    for i in range(d):
        for j in range(d):
            ax = axes[i][j]
            pi, pj = params[i], params[j]
            if i == j:
                ax.hist(s[:, i], bins=40, range=(pi["low"], pi["high"]), color="tab:blue")
                ax.set_yticks([])
            elif i > j:
                ax.scatter(s[:, j], s[:, i], s=2, alpha=0.3, color="tab:blue", linewidths=0)
                ax.set_ylim(pi["low"], pi["high"])
            else:
                ax.axis("off")
                continue
            ax.set_xlim(pj["low"], pj["high"])
            if i == d - 1:
                ax.set_xlabel(pj["name"])
            if j == 0 and i != j:
                ax.set_ylabel(pi["name"])
    fig.suptitle(f"final posterior after round {k + 1}: {len(s)} samples")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def training(run_dir, ks, out):
    fig, ax = plt.subplots(figsize=(7, 3.5))
    offset = 0
    for k in ks:
        path = os.path.join(run_dir, f"round_{k}", "training.csv")
        if not os.path.exists(path):
            continue
        _, t = read_csv(path)
        if len(t) == 0:
            continue
        e = t[:, 0] + offset
        ax.plot(e, t[:, 1], color="tab:blue", lw=1, label="train" if k == ks[0] else None)
        ax.plot(e, t[:, 2], color="tab:orange", lw=1, label="validation" if k == ks[0] else None)
        ax.axvline(offset, color="0.85", lw=0.8)
        offset = e[-1]
    ax.set_xlabel("epoch (all rounds; round 1 NLL, later rounds atomic APT)")
    ax.set_ylabel("loss")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def rewards(run_dir, out):
    header, m = read_csv(os.path.join(run_dir, "metrics.csv"))
    col = {h: i for i, h in enumerate(header)}
    r = m[:, col["round"]] + 1
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2))
    a.errorbar(r, m[:, col["reward_mean"]], yerr=m[:, col["reward_std"]], fmt="o-", ms=3,
               label="mean +- std")
    a.plot(r, m[:, col["reward_max"]], "^--", ms=3, label="max")
    a.set_xlabel("round")
    a.set_ylabel("reward of the round's simulations")
    a.legend(fontsize=7)
    b.plot(r, m[:, col["success_rate"]], "o-", ms=3, label="success rate (reward >= r*)")
    b.plot(r, m[:, col["acceptance"]], "s--", ms=3, label="proposal acceptance in the prior")
    b.set_ylim(0, 1.05)
    b.set_xlabel("round")
    b.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main():
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    run_dir = sys.argv[1]
    with open(os.path.join(run_dir, "spec.yaml")) as f:
        spec = yaml.safe_load(f)
    params = spec["parameters"]
    ks = rounds(run_dir)
    if not ks:
        print(f"{run_dir}: no round_<k> folders", file=sys.stderr)
        return 1
    plots = os.path.join(run_dir, "plots")
    os.makedirs(plots, exist_ok=True)
    made = []
    for name, fn in [("marginals.png", lambda o: marginals(run_dir, params, ks, o)),
                     ("pairs.png", lambda o: pairs(run_dir, params, ks[-1], o)),
                     ("training.png", lambda o: training(run_dir, ks, o)),
                     ("rewards.png", lambda o: rewards(run_dir, o))]:
        fn(os.path.join(plots, name))
        made.append(name)
    with open(os.path.join(plots, "index.txt"), "w") as f:
        f.write("\n".join(made) + "\n")
    print(f"wrote {len(made)} plots to {plots}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
