#!/usr/bin/python3
"""How well a certificate's P(success | theta) matches its own run's simulations.

    /usr/bin/python3 tools/certificate_calibration.py RUN_DIR [RUN_DIR ...] [--near 0.05]
        [--ivpost build/bin/ivpost] [--out calibration.csv]

A certificate q(theta | r*) with the prior success rate P0 claims
P(success | theta) = P0 q(theta | r*) / p(theta) (docs/selection.md). Every
simulation of the run that made it, in every round, is a labelled example of
that conditional (a proposal changes where theta falls, not what happens
there), so the claim can be checked on them without a single new rollout:
per RUN_DIR (a finished `ivpost run` directory: certificate.pt, spec.yaml and
round_<k>/simulations.csv), this prints the mean of min(1, P(success | theta))
against the fraction of successes, over all the simulations and grouped by
how many coordinates of theta lie within --near of a face of the prior box
(in unit space), where an unbounded flow underestimates its density, once per
such coordinate. It also prints the law of total probability on
the prior round: the mean of P(success | theta) over round 0's draws should
come back to P0 (capped at 1 it can only be lower).

log q comes from `ivpost log-prob --normalize` (leakage-normalised, as the
selection uses it). A simulation succeeds when every reward column reaches
r* (inference.condition.value, which must be the fixed rule). Uses Debian's
/usr/bin/python3 with python3-yaml.
"""
import argparse
import csv
import math
import os
import subprocess
import sys
import tempfile

import yaml

GROUPS = ["0", "1", "2", "3+"]  # coordinates within --near of a face


def read_csv(path):
    with open(path) as f:
        rows = list(csv.reader(f))
    if not rows:
        sys.exit("%s: empty" % path)
    try:
        return rows[0], [[float(v) for v in r] for r in rows[1:] if r]
    except ValueError as e:
        sys.exit("%s: not a table of numbers (%s)" % (path, e))


def calibrate(run_dir, ivpost, near):
    spec_path = os.path.join(run_dir, "spec.yaml")
    cert = os.path.join(run_dir, "certificate.pt")
    for p in (spec_path, cert):
        if not os.path.exists(p):
            sys.exit("%s: missing (expected a finished ivpost run directory)" % p)
    with open(spec_path) as f:
        spec = yaml.safe_load(f)
    params = spec.get("parameters") or []
    names = [p["name"] for p in params]
    low = [float(p["low"]) for p in params]
    high = [float(p["high"]) for p in params]
    cond = ((spec.get("inference") or {}).get("condition") or {})
    if cond.get("rule", "fixed") != "fixed" or "value" not in cond:
        sys.exit("%s: inference.condition must be the fixed rule with a value (r*)" % spec_path)
    r_star = [float(v) for v in cond["value"]]
    d = len(names)
    thetas, success, rounds = [], [], []
    k = 0
    while os.path.exists(os.path.join(run_dir, "round_%d" % k, "simulations.csv")):
        path = os.path.join(run_dir, "round_%d" % k, "simulations.csv")
        header, rows = read_csv(path)
        if header[:d] != names or len(header) != d + len(r_star):
            sys.exit("%s: columns %s, expected %s and %d reward column(s)" % (path, header, names, len(r_star)))
        for r in rows:
            reward = r[d:]
            if any(math.isnan(v) for v in reward):
                continue  # invalid simulations never count as successes or failures
            thetas.append(r[:d])
            success.append(1.0 if all(v >= s for v, s in zip(reward, r_star)) else 0.0)
            rounds.append(k)
        k += 1
    if 0 not in rounds:
        sys.exit("%s: no valid round_0 simulations" % run_dir)
    prior = [i for i, r in enumerate(rounds) if r == 0]
    p0 = sum(success[i] for i in prior) / len(prior)
    with tempfile.TemporaryDirectory() as tmp:
        theta_csv, lp_csv = os.path.join(tmp, "theta.csv"), os.path.join(tmp, "lp.csv")
        with open(theta_csv, "w") as f:
            f.write(",".join(names) + "\n")
            for t in thetas:
                f.write(",".join(repr(v) for v in t) + "\n")
        cmd = [ivpost, "log-prob", cert, "--theta", theta_csv, "--normalize", "--out", lp_csv]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            sys.exit("%s: ivpost log-prob failed: %s" % (cert, (done.stderr or done.stdout).strip()))
        _, lp = read_csv(lp_csv)
    log_volume = sum(math.log(h - l) for l, h in zip(low, high))
    claim = [p0 * math.exp(min(700.0, v[0] + log_volume)) for v in lp]
    at_face = [sum(min(t[j] - low[j], high[j] - t[j]) / (high[j] - low[j]) < near for j in range(d)) for t in thetas]
    def band(idx):
        if not idx:
            return (float("nan"), float("nan"), 0)
        return (sum(min(1.0, claim[i]) for i in idx) / len(idx), sum(success[i] for i in idx) / len(idx), len(idx))

    out = {
        "run": run_dir, "dimension": d, "prior_success_rate": p0,
        "prior_mean_claim": sum(claim[i] for i in prior) / len(prior),
        "prior_mean_claim_capped": sum(min(1.0, claim[i]) for i in prior) / len(prior),
        "prior_share_above_1": sum(claim[i] > 1 for i in prior) / len(prior),
        "all": band(list(range(len(thetas)))),
        "groups": [band([i for i in range(len(thetas)) if min(at_face[i], 3) == g]) for g in range(4)],
    }
    return out


def cell(b):
    return "%.3f / %.3f (%d)" % b if b[2] else "-"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", help="finished ivpost run directories")
    ap.add_argument("--near", type=float, default=0.05, help="unit-space distance that counts as at a face")
    ap.add_argument("--ivpost", default=os.path.join(os.path.dirname(__file__), "..", "build", "bin", "ivpost"))
    ap.add_argument("--out", help="also write the figures as CSV")
    args = ap.parse_args()
    if not 0 < args.near < 0.5:
        sys.exit("--near: expected a unit-space distance in (0, 0.5), got %g" % args.near)
    results = [calibrate(r, args.ivpost, args.near) for r in args.runs]
    band_names = ["%s at a face" % g for g in GROUPS]
    print("| run | D | P0 | mean P over round 0 (capped) | all simulations | " + " | ".join(band_names) + " |")
    print("|---|---|---|---|---|" + "---|" * len(GROUPS))
    for r in results:
        print("| %s | %d | %.3f | %.3f (%.3f) | %s | %s |" % (
            r["run"], r["dimension"], r["prior_success_rate"], r["prior_mean_claim"], r["prior_mean_claim_capped"],
            cell(r["all"]), " | ".join(cell(b) for b in r["groups"])))
    print("\nCells: mean min(1, P(success | theta)) / fraction of successes (simulations), over every round's "
          "simulations; k at a face: k coordinates of theta within %g of a face of the box in unit space." % args.near)
    if args.out:
        with open(args.out, "w", newline="") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(["run", "dimension", "prior_success_rate", "prior_mean_claim", "prior_mean_claim_capped",
                        "prior_share_above_1", "band", "mean_claim", "success_rate", "simulations"])
            for r in results:
                head = [r["run"], r["dimension"], r["prior_success_rate"], r["prior_mean_claim"],
                        r["prior_mean_claim_capped"], r["prior_share_above_1"]]
                w.writerow(head + ["all"] + list(r["all"]))
                for name, b in zip(band_names, r["groups"]):
                    w.writerow(head + [name] + list(b))


if __name__ == "__main__":
    main()
