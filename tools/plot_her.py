#!/usr/bin/python3
"""Training curves of an `ivpost her train` run, with Debian's matplotlib.

  plot_her.py TRAINING_DIR [OUT.png] [--mark EPOCH:LABEL ...]

Reads TRAINING_DIR/metrics.csv (one row per epoch, written by the trainer) and
draws the evaluation and exploration success rates, the critic loss and mean
Q against environment steps. OUT defaults to TRAINING_DIR/training_curves.png.
--mark draws a vertical line where epoch EPOCH begins (e.g. 26:"grasped
starts", where a spec switched her.grasped_start on).
"""
import csv
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main(argv):
    marks = []
    rest = []
    i = 1
    while i < len(argv):
        if argv[i] == "--mark" and i + 1 < len(argv):
            epoch, _, label = argv[i + 1].partition(":")
            try:
                marks.append((int(epoch), label))
            except ValueError:
                print(f"--mark {argv[i + 1]}: expected EPOCH:LABEL with an integer epoch", file=sys.stderr)
                return 2
            i += 2
        else:
            rest.append(argv[i])
            i += 1
    argv = [argv[0]] + rest
    if len(argv) not in (2, 3):
        print(__doc__.strip(), file=sys.stderr)
        return 2
    training_dir = argv[1]
    out = argv[2] if len(argv) == 3 else os.path.join(training_dir, "training_curves.png")
    path = os.path.join(training_dir, "metrics.csv")
    try:
        with open(path) as f:
            rows = [r for r in csv.DictReader(f)]
    except OSError as e:
        print(f"{path}: cannot read metrics: {e.strerror}", file=sys.stderr)
        return 1
    if not rows:
        print(f"{path}: no epochs yet", file=sys.stderr)
        return 1
    col = lambda k: [float(r[k]) for r in rows]  # noqa: E731
    steps = [s / 1e6 for s in col("env_steps")]
    name = os.path.basename(os.path.normpath(training_dir))
    hours = col("wall_s")[-1] / 3600.0

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    ax = axes[0]
    ax.plot(steps, col("success_rate"), marker="o", ms=3, label="evaluation (deterministic)")
    ax.plot(steps, col("train_success"), ls="--", label="exploration episodes")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("env steps (millions)")
    ax.set_ylabel("success rate")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title(f"{name}: {int(col('epoch')[-1])} epochs, {hours:.2f} h")
    epochs = col("epoch")
    for epoch, label in marks:
        # an epoch begins where the previous one ended
        before = [s for e, s in zip(epochs, steps) if e == epoch - 1]
        at = before[0] if before else 0.0
        for a in axes:
            a.axvline(at, color="grey", ls=":", lw=1)
        ax.annotate(label, (at, 0.98), rotation=90, fontsize=8, color="grey", ha="right", va="top")
    axes[1].plot(steps, col("critic_loss"))
    axes[1].set_yscale("log")
    axes[1].set_xlabel("env steps (millions)")
    axes[1].set_ylabel("critic loss (epoch mean)")
    axes[1].grid(alpha=0.3)
    axes[2].plot(steps, col("q_mean"), label="mean Q(s, a)")
    axes[2].plot(steps, [-v for v in col("actor_loss")], ls="--", label="-actor loss")
    axes[2].set_xlabel("env steps (millions)")
    axes[2].legend(fontsize=8)
    axes[2].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
