#!/usr/bin/python3
"""The paper's readings of a Kitchen2D pouring certificate (docs/kitchen2d.md,
"The paper run"), from posterior samples and the run's own pours.

    build/bin/ivpost sample RUN/certificate.pt -n 1000 --out samples.csv
    /usr/bin/python3 tools/kitchen2d_readings.py RUN --samples samples.csv

Prints, from the samples: the share with rel_x < 0 (which side of the target
the source cup stands), corr(grasp_ratio, |rel_x|) (the paper's "multimodal
correlation" between the containers' relative position and the grasp), the
share with |rel_x| < 1.5, and a Kolmogorov-Smirnov test of dangle against the
uniform prior (the paper's "irrelevant final angle"; scipy's kstest when
python3-scipy is installed, else the asymptotic Kolmogorov p-value). From the
run's round_*/simulations.csv: how many pours had |rel_x| < 1.5 and how many of
them reached r* (the run's r_star_reward in metrics.csv)."""
import argparse
import csv
import glob
import math
import os
import sys

import numpy as np


def read(path):
    """(header, float rows) of a CSV file; one line and exit 1 if it cannot be read."""
    try:
        with open(path) as f:
            rows = list(csv.reader(f))
        return rows[0], np.array([[float(x) for x in r] for r in rows[1:]])
    except (OSError, IndexError, ValueError) as e:
        sys.exit(f"{path}: cannot read CSV: {getattr(e, 'strerror', None) or e}")


def ks_uniform(u):
    """KS statistic and p-value of u against U(0, 1)."""
    try:
        from scipy import stats
        r = stats.kstest(u, "uniform")
        return r.statistic, r.pvalue
    except ImportError:
        u = np.sort(u)
        n = len(u)
        i = np.arange(1, n + 1)
        d = max((i / n - u).max(), (u - (i - 1) / n).max())
        t = (math.sqrt(n) + 0.12 + 0.11 / math.sqrt(n)) * d
        p = 2 * sum((-1) ** (k - 1) * math.exp(-2 * k * k * t * t) for k in range(1, 101))
        return d, min(max(p, 0.0), 1.0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="a kitchen2d_pour run directory")
    ap.add_argument("--samples", required=True, help="CSV of `ivpost sample` (grasp_ratio, rel_x, rel_y, dangle)")
    a = ap.parse_args()
    header, s = read(a.samples)
    need = ["grasp_ratio", "rel_x", "dangle"]
    if any(n not in header for n in need):
        sys.exit(f"{a.samples}: expected columns {', '.join(need)}, got {', '.join(header)}")
    g, rx, da = (s[:, header.index(n)] for n in need)
    d, p = ks_uniform((da - math.pi / 2) / (math.pi / 2))
    print(f"{len(s)} samples: rel_x < 0 {np.mean(rx < 0):.2f}; corr(grasp_ratio, |rel_x|) "
          f"{np.corrcoef(g, np.abs(rx))[0, 1]:.2f}; |rel_x| < 1.5 {np.mean(np.abs(rx) < 1.5):.3f}; "
          f"dangle against uniform: KS D {d:.3f}, p {p:.2g}")
    mh, m = read(os.path.join(a.run, "metrics.csv"))
    r_star = m[-1, mh.index("r_star_reward")]
    dead = ok = 0
    for f in sorted(glob.glob(os.path.join(a.run, "round_*", "simulations.csv"))):
        h, x = read(f)
        inside = np.abs(x[:, h.index("rel_x")]) < 1.5
        dead += int(inside.sum())
        ok += int((inside & (x[:, h.index("reward")] >= r_star)).sum())
    print(f"pours with |rel_x| < 1.5: {dead}, of which {ok} reached r* = {r_star:.4g}")


if __name__ == "__main__":
    main()
