#!/usr/bin/python3
"""ivpost c2st against sbibm's c2st on scikit-learn (docs/estimators.md, "C2ST").

  check_c2st_sklearn.py [--ivpost build/bin/ivpost]

Draws pairs of Gaussian sample sets (1000 rows each; equal, shifted by 0.3 in
2-d, shifted by 0.15 in 5-d), three pairs each, and prints the accuracy of
sbibm's sbibm/metrics/c2st.py (written out here: z-scoring by the first set,
MLPClassifier(relu, (10 D, 10 D), max_iter 10000, adam), KFold(5, shuffle))
beside `ivpost c2st` on the same files, with the same seed. The two use
different random streams, so they agree to sampling noise, not digit for digit.
Needs Debian's python3-sklearn (not a dependency of ivpost).
"""
import argparse
import os
import subprocess
import tempfile

import numpy as np
from sklearn.model_selection import KFold, cross_val_score
from sklearn.neural_network import MLPClassifier


def sbibm_c2st(x, y, seed):
    mean, sd = x.mean(0), x.std(0, ddof=1)
    x, y = (x - mean) / sd, (y - mean) / sd
    d = x.shape[1]
    clf = MLPClassifier(activation="relu", hidden_layer_sizes=(10 * d, 10 * d), max_iter=10000,
                        solver="adam", random_state=seed)
    data = np.concatenate((x, y))
    target = np.concatenate((np.zeros(len(x)), np.ones(len(y))))
    folds = KFold(n_splits=5, shuffle=True, random_state=seed)
    return np.mean(cross_val_score(clf, data, target, cv=folds, scoring="accuracy"))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ivpost", default="build/bin/ivpost")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        a_path, b_path = os.path.join(tmp, "a.csv"), os.path.join(tmp, "b.csv")
        for shift, d in [(0.0, 2), (0.3, 2), (0.15, 5)]:
            ours, theirs = [], []
            for rep in range(3):
                a = rng.normal(size=(1000, d))
                b = rng.normal(size=(1000, d)) + shift
                header = ",".join(f"c{j}" for j in range(d))
                np.savetxt(a_path, a, delimiter=",", header=header, comments="")
                np.savetxt(b_path, b, delimiter=",", header=header, comments="")
                theirs.append(sbibm_c2st(a, b, rep + 1))
                ours.append(float(subprocess.check_output(
                    [args.ivpost, "c2st", a_path, b_path, "--seed", str(rep + 1)])))
            print(f"shift {shift} in {d}-d: sklearn {np.round(theirs, 3)}  ivpost {np.round(ours, 3)}")


if __name__ == "__main__":
    main()
