#!/usr/bin/python3
"""Compare a selection run with the belief_rollouts reference of another run.

    /usr/bin/python3 tools/selection_reference_join.py RUN_DIR --reference REF_DIR [--out FILE.md]

The reference (`belief.rollouts: K`, docs/selection.md) rolls every policy out
on K draws of each trial's belief: it costs trials x K x policies rollouts
(~10 min a subset on FetchBox) and does not depend on the certificates. Two
runs of one selection spec with the same seed, trials and belief settings
draw the same true objects and the same belief draws, so a run made without
the reference (say, after the certificates changed) can be judged against the
reference of an earlier run. This joins RUN_DIR/trials_<subset>.csv with
REF_DIR/trials_<subset>.csv, after checking that the two have the same true
objects and the same rewards of every policy on them, trial by trial (it
refuses otherwise, naming the subset and the first trial that differs), and
prints, per subset: belief_rollouts' mean reward, each selector of RUN_DIR
against it (paired difference, its standard error, z), the attainable gap
closed, (selector - best always_*) / (belief_rollouts - best always_*), and
each certificate's mean P(success | belief) against the reference's rollout
estimate of the same number, with the mean per-trial absolute error.
Uses Debian's /usr/bin/python3 (standard library only).
"""
import argparse
import csv
import glob
import math
import os
import sys

SELECTORS = ("logprob", "success")


def read(path):
    with open(path) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        sys.exit("%s: no trials" % path)
    return rows


def paired(diffs):
    n = len(diffs)
    mean = sum(diffs) / n
    var = sum((d - mean) ** 2 for d in diffs) / (n - 1) if n > 1 else 0.0
    se = math.sqrt(var / n)
    return mean, se, (mean / se if se > 0 else float("nan"))


def join(run_path, ref_path):
    run, ref = read(run_path), read(ref_path)
    if len(run) != len(ref):
        sys.exit("%s: %d trials, %s has %d" % (run_path, len(run), ref_path, len(ref)))
    header = list(run[0].keys())
    policies = [c[len("reward_"):] for c in header if c.startswith("reward_")]
    truth = header[1:header.index("reward_" + policies[0])]  # trial, the true object's columns, rewards ...
    shared = truth + ["reward_" + p for p in policies]
    missing = [c for c in shared + ["chosen_rollouts"] + ["rollout_estimate_" + p for p in policies]
               if c not in ref[0]]
    if missing:
        sys.exit("%s: lacks %s (was it run with belief.rollouts > 0, on the same policies?)" %
                 (ref_path, ", ".join(missing)))
    for i, (a, b) in enumerate(zip(run, ref)):
        for c in shared:
            if a[c] != b[c]:
                sys.exit("%s and %s differ at trial %s, column %s (%s against %s): not the same trials "
                         "(seed, trials, belief settings and policies must match)" %
                         (run_path, ref_path, a["trial"], c, a[c], b[c]))
    reward = lambda row, p: float(row["reward_" + p])
    out = {"policies": policies, "trials": len(run)}
    fixed = {p: sum(reward(r, p) for r in run) / len(run) for p in policies}
    best = max(fixed.values())
    ref_reward = [reward(b, b["chosen_rollouts"]) for b in ref]
    out["belief_rollouts"] = sum(ref_reward) / len(ref)
    out["belief_rollouts_se"] = paired(ref_reward)[1]
    for m in SELECTORS:
        col = "chosen_" + m
        if col not in run[0] or not run[0][col]:
            continue
        chosen = [reward(a, a[col]) for a in run]
        out[m] = paired([c - r for c, r in zip(chosen, ref_reward)])
        gap = out["belief_rollouts"] - best
        out[m + "_attainable"] = (sum(chosen) / len(chosen) - best) / gap if gap != 0 else float("nan")
    out["calibration"] = {}
    for p in policies:
        col = "predicted_success_" + p
        if col not in run[0] or not run[0][col]:
            continue
        pred = [float(a[col]) for a in run]
        est = [float(b["rollout_estimate_" + p]) for b in ref]
        out["calibration"][p] = (sum(pred) / len(pred), sum(est) / len(est),
                                 sum(abs(x - y) for x, y in zip(pred, est)) / len(pred))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", help="a select-experiment output dir")
    ap.add_argument("--reference", required=True, help="a select-experiment output dir run with belief.rollouts > 0")
    ap.add_argument("--out", help="write the tables here too")
    args = ap.parse_args()
    subsets = sorted(os.path.basename(p)[len("trials_"):-len(".csv")]
                     for p in glob.glob(os.path.join(args.run, "trials_*.csv")))
    if not subsets:
        sys.exit("%s: no trials_<subset>.csv" % args.run)
    order = []
    results_csv = os.path.join(args.run, "results.csv")
    if os.path.exists(results_csv):  # the spec's subset order
        for r in read(results_csv):
            if r["subset"] in subsets and r["subset"] not in order:
                order.append(r["subset"])
    subsets = order + [s for s in subsets if s not in order]
    joined = {}
    for s in subsets:
        ref = os.path.join(args.reference, "trials_%s.csv" % s)
        if not os.path.exists(ref):
            sys.exit("%s: missing (the reference run has no subset %s)" % (ref, s))
        joined[s] = join(os.path.join(args.run, "trials_%s.csv" % s), ref)
    lines = ["| | " + " | ".join(subsets) + " |", "|---|" + "---|" * len(subsets)]
    lines.append("| belief_rollouts (from the reference) | " +
                 " | ".join("%.3f ± %.3f" % (joined[s]["belief_rollouts"], joined[s]["belief_rollouts_se"])
                            for s in subsets) + " |")
    for m in SELECTORS:
        if all(m in joined[s] for s in subsets):
            lines.append("| %s - belief_rollouts | " % m + " | ".join(
                "%+.3f ± %.3f (z %.1f)" % joined[s][m] for s in subsets) + " |")
            lines.append("| %s attainable gap closed | " % m + " | ".join(
                "%.2f" % joined[s][m + "_attainable"] for s in subsets) + " |")
    policies = joined[subsets[0]]["policies"]
    for p in policies:
        if all(p in joined[s]["calibration"] for s in subsets):
            lines.append("| %s: certificate P(success \\| belief) / rollouts' estimate (mean abs error) | " % p +
                         " | ".join("%.3f / %.3f (%.3f)" % joined[s]["calibration"][p] for s in subsets) + " |")
    lines.append("")
    lines.append("%s judged against the belief_rollouts reference of %s (the same %d trials per subset, checked "
                 "trial by trial): paired differences of mean reward ± their standard error; attainable gap "
                 "closed = (selector - best always_*) / (belief_rollouts - best always_*)." %
                 (args.run, args.reference, joined[subsets[0]]["trials"]))
    text = "\n".join(lines) + "\n"
    sys.stdout.write(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
