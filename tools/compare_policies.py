#!/usr/bin/env python3
"""Two policies on the same objects: the prior rounds of two runs of one spec.

    /usr/bin/python3 tools/compare_policies.py RUN_A RUN_B [--round 0] [--bins 4]

Two runs of the same spec and seed that differ only in their policy
(`--set simulator.policy=...`) draw the same theta in their first round, the
prior's (every simulator keys its draws by seed and row, and so does the
prior). This tool checks that the two `round_<k>/simulations.csv` hold the
same theta row for row, then compares the policies object by object:

- the paired table (both succeed, A only, B only, neither) and McNemar's test
  z = (b - c) / sqrt(b + c) for the difference in success rates on the same
  objects (McNemar 1947, "Note on the sampling error of the difference
  between correlated proportions", Psychometrika 12(2));
- per parameter, the success rate of each policy in equal-width bins over the
  prior box (the run's spec.yaml), and the bin counts.

Success is reward >= r* when the spec fixes r* (inference.condition), else
reward > 0. Needs PyYAML (python3-yaml, in tools/install_deps.sh).
"""

import argparse
import csv
import math
import os
import sys

import yaml


def fail(message):
    sys.stderr.write("compare_policies.py: " + message + "\n")
    sys.exit(1)


def read_simulations(run, round_index):
    path = os.path.join(run, "round_%d" % round_index, "simulations.csv")
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        fail("%s: %s" % (path, e.strerror))
    if len(rows) < 2:
        fail("%s: no simulations" % path)
    header = rows[0]
    if not header or header[-1] != "reward":
        fail("%s: expected the last column to be 'reward', got %r" % (path, header[-1:]))
    values = []
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            fail("%s:%d: %d fields, the header has %d" % (path, i, len(row), len(header)))
        try:
            values.append([float(v) for v in row])
        except ValueError:
            fail("%s:%d: not a number in %r" % (path, i, row))
    return path, header, values


def read_spec(run):
    path = os.path.join(run, "spec.yaml")
    try:
        with open(path) as f:
            spec = yaml.safe_load(f)
    except OSError as e:
        fail("%s: %s" % (path, e.strerror))
    except yaml.YAMLError as e:
        fail("%s: not YAML (%s)" % (path, e))
    if not isinstance(spec, dict):
        fail("%s: not a spec (expected a map)" % path)
    return path, spec


def prior_box(run, names):
    """{name: (low, high)} from the run's spec.yaml `parameters`."""
    path, spec = read_spec(run)
    box = {}
    for p in spec.get("parameters") or []:
        if isinstance(p, dict) and {"name", "low", "high"} <= p.keys():
            box[str(p["name"])] = (float(p["low"]), float(p["high"]))
    missing = [n for n in names if n not in box]
    if missing:
        fail("%s: no prior range for %s" % (path, ", ".join(missing)))
    return box


def threshold(run):
    """r* when the spec gives one (inference.condition.value), else None."""
    _, spec = read_spec(run)
    condition = (spec.get("inference") or {}).get("condition") or {}
    value = condition.get("value") if isinstance(condition, dict) else None
    if isinstance(value, list) and value:
        value = value[0]
    return float(value) if isinstance(value, (int, float)) else None


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_a")
    ap.add_argument("run_b")
    ap.add_argument("--round", type=int, default=0, help="round_<k> to compare (0: the prior's)")
    ap.add_argument("--bins", type=int, default=4, help="equal-width bins per parameter")
    args = ap.parse_args()
    if args.bins < 1:
        ap.error("--bins: expected a number >= 1")
    path_a, header_a, a = read_simulations(args.run_a, args.round)
    path_b, header_b, b = read_simulations(args.run_b, args.round)
    if header_a != header_b:
        fail("%s and %s: different columns (%s | %s)" % (path_a, path_b, header_a, header_b))
    if len(a) != len(b):
        fail("%s has %d rows, %s %d: not the same round" % (path_a, len(a), path_b, len(b)))
    names = header_a[:-1]
    for i, (ra, rb) in enumerate(zip(a, b)):
        for j, name in enumerate(names):
            if ra[j] != rb[j]:
                fail("row %d: %s is %r in %s and %r in %s: not the same objects (same spec and "
                     "seed?)" % (i, name, ra[j], path_a, rb[j], path_b))
    r_star = threshold(args.run_a)

    def won(reward):
        return reward >= r_star if r_star is not None else reward > 0

    sa = [won(r[-1]) for r in a]
    sb = [won(r[-1]) for r in b]
    n = len(a)
    both = sum(x and y for x, y in zip(sa, sb))
    only_a = sum(x and not y for x, y in zip(sa, sb))
    only_b = sum(y and not x for x, y in zip(sa, sb))
    neither = n - both - only_a - only_b
    print("%d objects (%s, round %d), success %s:" % (
        n, path_a, args.round, "reward >= %g" % r_star if r_star is not None else "reward > 0"))
    print("  A = %s: %.3f    B = %s: %.3f" % (args.run_a, sum(sa) / n, args.run_b, sum(sb) / n))
    print("  both %d, A only %d, B only %d, neither %d" % (both, only_a, only_b, neither))
    if only_a + only_b > 0:
        z = (only_a - only_b) / math.sqrt(only_a + only_b)
        print("  McNemar z = (A only - B only) / sqrt(A only + B only) = %.2f" % z)
    box = prior_box(args.run_a, names)
    print("\n| parameter | bins | A | B | objects |")
    print("|---|---|---|---|---|")
    for j, name in enumerate(names):
        low, high = box[name]
        width = (high - low) / args.bins
        edges, rate_a, rate_b, counts = [], [], [], []
        for k in range(args.bins):
            lo = low + k * width
            hi = high if k == args.bins - 1 else lo + width
            idx = [i for i, r in enumerate(a) if lo <= r[j] < hi or (k == args.bins - 1 and r[j] == hi)]
            edges.append("[%.4g, %.4g]" % (lo, hi))
            counts.append(str(len(idx)))
            rate_a.append("%.2f" % (sum(sa[i] for i in idx) / len(idx)) if idx else "-")
            rate_b.append("%.2f" % (sum(sb[i] for i in idx) / len(idx)) if idx else "-")
        print("| %s | %s | %s | %s | %s |" % (name, ", ".join(edges), ", ".join(rate_a),
                                              ", ".join(rate_b), ", ".join(counts)))


if __name__ == "__main__":
    main()
