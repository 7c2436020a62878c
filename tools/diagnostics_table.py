#!/usr/bin/python3
"""One Markdown row per `ivpost diagnose` result (diagnostics.json), for
comparing certificates diagnosed with the same protocol (docs/diagnostics.md):
the smallest parameter KS p-value of SBC and its parameter, the KS p-value of
the log q ranks, SBC pass/fail, the pooled ECE with the ECE a calibrated
certificate would show (95% quantile), the Brier score, the claims clipped at
1, and the held-out log-likelihood of successful parameters with its standard
error.

Usage: diagnostics_table.py LABEL=DIR_OR_JSON [LABEL=DIR_OR_JSON ...]
(DIR: a folder holding diagnostics.json, e.g. `ivpost diagnose ... --out DIR`).
"""

import json
import pathlib
import sys


def row(label, path):
    p = pathlib.Path(path)
    if p.is_dir():
        p = p / "diagnostics.json"
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise SystemExit(f"{p}: not a readable diagnostics.json ({e})")
    sbc, cal, held = d["sbc"], d["calibration"], d.get("heldout_log_likelihood", {})
    cells = [label, str(d.get("seed", ""))]
    if sbc.get("ran"):
        worst = min(sbc["dimensions"], key=lambda x: x["ks_p_value"])
        cells += [f"{worst['ks_p_value']:.2g} ({worst['name']})",
                  f"{sbc['expected_coverage']['ks_p_value']:.2g}",
                  "pass" if sbc["pass"] else "fail"]
    else:
        cells += ["-", "-", "not run"]
    if cal.get("ran"):
        a = cal["all"]
        cells += [f"{a['ece']:.3f} ({a['ece_noise_q95']:.3f})", f"{a['brier']:.3f}",
                  str(cal["clipped"])]
    else:
        cells += ["-", "-", "-"]
    if held.get("ran"):
        cells.append(f"{held['mean']:.3f} ({held['standard_error']:.3f})")
    else:
        cells.append("-")
    return "| " + " | ".join(cells) + " |"


def main(argv):
    if len(argv) < 2 or any("=" not in a for a in argv[1:]):
        raise SystemExit(__doc__.strip().splitlines()[-2])
    print("| certificate | seed | smallest KS p, parameters | KS p, log q | SBC "
          "| ECE (calibrated, 95%) | Brier | claims clipped | held-out log-lik (s.e.) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for arg in argv[1:]:
        label, path = arg.split("=", 1)
        print(row(label, path))


if __name__ == "__main__":
    main(sys.argv)
