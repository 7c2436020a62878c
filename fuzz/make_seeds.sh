#!/usr/bin/env bash
# Regenerates the committed seed corpora fuzz/corpus/<target>/ (fuzz/README.md,
# "Seeds") from a release `ivpost` and the repository's own files. Run it from
# any folder after building ivpost (tools/build.sh):
#   fuzz/make_seeds.sh [BUILD]      (default build: BUILD/bin/ivpost and
#                                    BUILD/fuzz/fuzz_certificate_replay)
# It replaces the generated seeds only; hand-written seeds (names starting
# with "hand_") stay. Certificates and checkpoints hold a creation time and
# random weights, so their bytes differ from run to run; that is fine for seeds.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
BUILD="$(cd "${1:-$ROOT/build}" && pwd)"
IVPOST="$BUILD/bin/ivpost"
C="$ROOT/fuzz/corpus"
WORK="$(mktemp -d "${TMPDIR:-/tmp}/ivpost_seeds.XXXXXX")"
trap 'rm -rf "$WORK"' EXIT
for t in spec csv certificate checkpoint command_protocol tfevents; do
  mkdir -p "$C/$t"
  find "$C/$t" -type f ! -name 'hand_*' -delete
done

# Two tiny runs of fuzz/tiny_spec.yaml (a few seconds each): one unbounded
# flow with its two rounds, one box-support flow stopped after round 1.
cd "$ROOT"
"$IVPOST" run fuzz/tiny_spec.yaml --out "$WORK/run" >/dev/null 2>&1
"$IVPOST" run fuzz/tiny_spec.yaml --set inference.flow.support=box --set inference.rounds=1 \
  --out "$WORK/box" >/dev/null 2>&1

# certificate: the final and the round-0 certificate, and the box one.
cp "$WORK/run/certificate.pt" "$C/certificate/tiny_unbounded.pt"
cp "$WORK/run/round_0/certificate.pt" "$C/certificate/tiny_round0.pt"
cp "$WORK/box/certificate.pt" "$C/certificate/tiny_box.pt"
# The structured form of each (fuzz_certificate.cc): version, flags, metadata.
for f in tiny_unbounded tiny_box; do
  IVPOST_FUZZ_STRUCTURED_SEED="$C/certificate/structured_$f" \
    "$BUILD/fuzz/fuzz_certificate_replay" "$C/certificate/$f.pt" >/dev/null 2>&1
done
# checkpoint: after round 2 and after round 1 (the box run: the same
# dimensions and seed; its flow has support box, which loads into the
# unbounded flow of fuzz_checkpoint's spec or is refused, both fine).
cp "$WORK/run/checkpoint/state.pt" "$C/checkpoint/tiny_round2.pt"
cp "$WORK/box/checkpoint/state.pt" "$C/checkpoint/tiny_box_round1.pt"

# The structured form (fuzz_checkpoint.cc): a valid state after round 2 of 6
# rows, the same with the seed taken from the input (42) and with r* float32.
python3 - "$C/checkpoint" <<'EOF'
import os, struct, sys
def seed(flags, next_round, seed, rounds, condition):
    rows = len(rounds)
    b = bytes([0, flags]) + struct.pack("<qqBB", next_round, seed, rows, len(condition))
    b += b"".join(struct.pack("<d", v) for v in condition)
    b += b"".join(struct.pack("<f", 0.1 * i - 0.3) for i in range(rows * 2))  # theta
    b += b"".join(struct.pack("<f", 0.05 * i) for i in range(rows * 2))  # x
    b += b"".join(struct.pack("<q", r) for r in rounds)
    return b
out = sys.argv[1]
open(os.path.join(out, "structured_round2"), "wb").write(seed(0, 2, 0, [0, 0, 0, 1, 1, 1], [0.1, -0.2]))
open(os.path.join(out, "structured_seed42"), "wb").write(seed(2, 2, 42, [0, 0, 0, 1, 1, 1], [0.1, -0.2]))
open(os.path.join(out, "structured_float_condition"), "wb").write(seed(8, 1, 0, [0, 0], [0.5, 0.5]))
EOF

# csv: what ivpost writes (metrics, simulations, training, samples cut to 20 rows).
cp "$WORK/run/metrics.csv" "$C/csv/metrics.csv"
cp "$WORK/run/round_0/simulations.csv" "$C/csv/simulations.csv"
cp "$WORK/run/round_0/training.csv" "$C/csv/training.csv"
head -n 21 "$WORK/run/round_0/posterior_samples.csv" >"$C/csv/posterior_samples.csv"

# tfevents: the run's event file split into one file per record (each a
# valid event file), keeping the first record of every kind of value and the
# file-version record, and dropping records over 4 KB (the PNG images); and
# all of those in one file.
python3 - "$WORK/run" "$C/tfevents" <<'EOF'
import glob, os, struct, sys
src, out = sys.argv[1], sys.argv[2]
data = open(glob.glob(os.path.join(src, "events.out.tfevents.*"))[0], "rb").read()
pos, seen, n, kept = 0, set(), 0, []
while pos < len(data):
    (length,) = struct.unpack("<Q", data[pos:pos + 8])
    record = data[pos:pos + 12 + length + 4]
    pos += len(record)
    body = record[12:-4]
    # The kind: the first summary value's field after its tag (or the version).
    kind = b"version" if b"brain.Event" in body else body[body.find(b"\x2a") + 1:][:1] + \
        bytes([len(body) > 200])
    if kind in seen or len(record) > 4096:
        continue
    seen.add(kind)
    open(os.path.join(out, "record_%02d.tfevents" % n), "wb").write(record)
    kept.append(record)
    n += 1
open(os.path.join(out, "records_all.tfevents"), "wb").write(b"".join(kept))
EOF

# spec: the repository's specs (relative base:, spec: and policy paths point
# nowhere from the harness's scratch folder, so rewrite the policy paths to the
# repository root, the fuzzers' working folder), the tiny spec, and the tiny
# spec with --set overrides after the harness's "#--set" marker.
for f in "$ROOT"/experiments/*.yaml; do
  sed -e 's#\.\./policies/#policies/#' -e 's#spec: \(fetchbox_[a-z_]*\.yaml\)#spec: experiments/\1#' "$f" \
    >"$C/spec/$(basename "$f")"
done
cp "$ROOT/fuzz/tiny_spec.yaml" "$C/spec/tiny_spec.yaml"
{ cat "$ROOT/fuzz/tiny_spec.yaml"
  printf '%s\n' '#--set' inference.rounds=3 'parameters[1].high=2' \
    'inference.condition={rule: quantile, quantile: 0.5}' 'simulator.linear_gaussian.matrix=[[1, 0], [0.5, 1]]'
} >"$C/spec/tiny_spec_set.yaml"
{ cat "$ROOT/fuzz/tiny_spec.yaml"
  printf '%s\n' '#--set' 'parameters[2]={name: c, low: 0, high: 1}' 'inference.flow.hidden=' 'seed=-1'
} >"$C/spec/tiny_spec_set_bad.yaml"

# command_protocol: first byte = outputs per line, then answer lines.
{ printf '\x01'; printf '%b\n' 0.5 -1 nan inf 1e-45 3.4028235e38 '+2.5'; } >"$C/command_protocol/one_output"
{ printf '\x03'; printf '%b\n' '1 2 3' '0.25\t-0.5 7' '1 2' 'a b c' '1 2 3 4' '  1  2  3\r'; } \
  >"$C/command_protocol/three_outputs"
{ printf '\x02'; printf '%b\n' '1e39 -1e39' '1e-50 -0' 'NaN Infinity' '+-1 2' '0x10 1'; } \
  >"$C/command_protocol/edge_numbers"

echo "seeds written under $C:"
for t in spec csv certificate checkpoint command_protocol tfevents; do
  printf '  %-17s %3d files, %s\n' "$t" "$(find "$C/$t" -type f | wc -l)" "$(du -sh "$C/$t" | cut -f1)"
done
