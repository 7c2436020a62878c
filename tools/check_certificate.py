#!/usr/bin/python3
"""Evaluate an exported ivpost certificate (ivpost export-cert) from Python.

    /usr/bin/python3 tools/check_certificate.py push.pt --seed 1 --rows 5
    /usr/bin/python3 tools/check_certificate.py push.pt --theta theta.csv --context 0.9 --out lp.csv
    /usr/bin/python3 tools/check_certificate.py push.pt --theta theta.csv --expect lp_cpp.csv --tol 1e-5
    /usr/bin/python3 tools/check_certificate.py push.pt --sample 1000 --sample-seed 3 --out samples.csv

Loads the file with torch.jit.load only (no ivpost), then prints log q(theta | r)
for each theta row: one header line "log_prob", then one value per row with 9
significant digits (exact for float32; -inf outside the prior box). r is the
certificate's r* unless --context gives one. --theta takes a CSV like ivpost's
(a header row; columns named after the certificate's parameters are picked by
name, otherwise the file must have exactly D columns); --seed draws --rows rows
uniformly over the box widened by 10% per side, so some fall outside. --expect
compares against a CSV of log_prob values (with a header line) and exits 1 when
the largest difference exceeds --tol (-inf must match -inf). --sample N prints N
posterior samples (columns named after the parameters) instead. A one-line
summary of the module goes to stderr. Uses Debian's /usr/bin/python3 (torch 1.13).
"""
import argparse
import math
import sys

import torch


def read_csv(path):
    """(header or None, rows as a float64 tensor); '#' lines and blank lines skipped."""
    header, rows = None, []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            line = line.strip().lstrip("\ufeff")
            if not line or line.startswith("#"):
                continue
            cells = [c.strip() for c in line.split(",")]
            try:
                rows.append([float(c) for c in cells])
            except ValueError:
                if header is None and not rows:
                    header = cells
                    continue
                sys.exit("%s:%d: not a row of numbers: %r" % (path, n, line[:60]))
    if not rows:
        sys.exit("%s: no rows" % path)
    widths = {len(r) for r in rows}
    if len(widths) != 1 or (header is not None and widths != {len(header)}):
        sys.exit("%s: rows have different lengths" % path)
    return header, torch.tensor(rows, dtype=torch.float64)


def theta_from_csv(path, names):
    header, values = read_csv(path)
    if header is not None and all(n in header for n in names):
        return values[:, [header.index(n) for n in names]]
    if values.shape[1] != len(names):
        sys.exit("%s: %d columns, expected the parameters %s" % (path, values.shape[1], ", ".join(names)))
    return values


def seeded_theta(module, seed, rows):
    low, high = (t.double() for t in module.bounds())
    gen = torch.Generator().manual_seed(seed)
    u = torch.rand(rows, low.numel(), generator=gen, dtype=torch.float64)
    width = high - low
    return low - 0.1 * width + 1.2 * width * u


def fmt(v):
    return "%.9g" % v if math.isfinite(v) else ("-inf" if v < 0 else ("inf" if v > 0 else "nan"))


def write(out, header, rows):
    text = ",".join(header) + "\n" + "".join(",".join(fmt(v) for v in row) + "\n" for row in rows)
    if out:
        with open(out, "w") as f:
            f.write(text)
    else:
        sys.stdout.write(text)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("module", help="exported certificate (.pt), from ivpost export-cert")
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--theta", help="CSV of theta rows")
    src.add_argument("--seed", type=int, help="draw --rows theta rows from this seed")
    src.add_argument("--sample", type=int, metavar="N", help="print N posterior samples instead")
    ap.add_argument("--rows", type=int, default=8)
    ap.add_argument("--sample-seed", type=int, default=0, help="seed for --sample (< 0: torch's global RNG)")
    ap.add_argument("--context", help="r as comma-separated values (default: the certificate's r*)")
    ap.add_argument("--out", help="write the CSV here instead of stdout")
    ap.add_argument("--expect", help="CSV of expected log_prob values to compare against")
    ap.add_argument("--tol", type=float, default=1e-5)
    args = ap.parse_args(argv)

    try:
        module = torch.jit.load(args.module, map_location="cpu").eval()
    except Exception as e:
        sys.exit("%s: cannot load: %s" % (args.module, str(e).strip().splitlines()[0]))
    for attr in ("log_prob", "sample", "parameter_names", "condition", "format_version"):
        if not hasattr(module, attr):
            sys.exit("%s: not an exported ivpost certificate (no %s)" % (args.module, attr))
    names = list(module.parameter_names())
    if args.context:
        try:
            r = torch.tensor([float(v) for v in args.context.split(",")])
        except ValueError:
            sys.exit("--context: expected comma-separated numbers, got %r" % args.context)
    else:
        r = module.condition()
    # Modules exported before box support existed have no "support": unbounded.
    support = getattr(module, "support", "unbounded")
    print("%s: %s format %d, parameters %s, r = %s, support %s, provenance %r" % (
        args.module, module.original_name, module.format_version, ",".join(names),
        ",".join(fmt(v) for v in r.tolist()), support, module.provenance_name), file=sys.stderr)

    def fail(what, e):
        sys.exit("%s: %s failed: %s" % (args.module, what, str(e).strip().splitlines()[-1]))

    if args.sample is not None:
        try:
            samples = module.sample(args.sample, r, seed=args.sample_seed)
        except Exception as e:
            fail("sample", e)
        write(args.out, names, samples.tolist())
        return

    theta = theta_from_csv(args.theta, names) if args.theta else seeded_theta(module, args.seed or 0, args.rows)
    with torch.no_grad():
        try:
            lp = module.log_prob(theta.float(), r)
        except Exception as e:
            fail("log_prob", e)
    if args.out or not args.expect:
        write(args.out, ["log_prob"], [[v] for v in lp.tolist()])

    if args.expect:
        _, want = read_csv(args.expect)
        want = want.reshape(-1)
        if want.numel() != lp.numel():
            sys.exit("%s: %d values, but log_prob gives %d" % (args.expect, want.numel(), lp.numel()))
        got = lp.double()
        same_inf = (torch.isinf(got) == torch.isinf(want)) & ((got == want) | ~torch.isinf(got))
        finite = torch.isfinite(got) & torch.isfinite(want)
        diff = (got[finite] - want[finite]).abs().max().item() if finite.any() else 0.0
        print("max |log_prob - expected| = %.3g over %d finite values (tol %g); infinities %s" % (
            diff, int(finite.sum()), args.tol, "match" if bool(same_inf.all()) else "DIFFER"))
        if not (diff <= args.tol and bool(same_inf.all())):
            sys.exit(1)


if __name__ == "__main__":
    main()
