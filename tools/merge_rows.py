#!/usr/bin/env python3
"""Merges the rows of CSV tables with one header into the first, keyed by the first K columns.

    /usr/bin/python3 tools/merge_rows.py OUT.csv IN.csv [IN.csv ...] [--key-columns K]

`ivpost bench estimators` appends each finished cell to its --out table and
skips the cells already there, so two grids on two cores run with two tables
(docs/estimators.md, "Measured"); this writes their union into OUT.csv: OUT's
own rows first, in order, then each input's rows whose key (task, budget,
flow, seed: the first 4 columns) OUT does not have yet. The text of each row
is kept as written.
"""
import argparse
import csv
import os
import sys


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out")
    ap.add_argument("inputs", nargs="+")
    ap.add_argument("--key-columns", type=int, default=4)
    args = ap.parse_args()
    header, rows, seen = None, [], set()
    for path in [args.out] + args.inputs:
        with open(path, newline="") as f:
            lines = f.read().splitlines()
        if not lines:
            sys.exit(f"merge_rows: {path}: empty, expected a header line")
        if header is None:
            header = lines[0]
        elif lines[0] != header:
            sys.exit(f"merge_rows: {path}: header differs from {args.out}'s")
        for line in lines[1:]:
            key = tuple(next(csv.reader([line]))[:args.key_columns])
            if key not in seen:
                seen.add(key)
                rows.append(line)
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        f.write("\n".join([header] + rows) + "\n")
    os.replace(tmp, args.out)
    print(f"merge_rows: {args.out}: {len(rows)} rows")


if __name__ == "__main__":
    main()
