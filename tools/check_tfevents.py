#!/usr/bin/python3
"""Independent check of an ivpost TensorBoard event file.

Reads the TFRecord framing itself (both masked CRC32C per record, computed here
in Python from the Castagnoli polynomial), compiles third_party/tensorboard/
event.proto with protoc into a temporary folder, and decodes every record with
Debian's python3-protobuf. Prints one line per value; exits 1 on any problem.

  check_tfevents.py FILE [--expect-records N] [--expect-scalar TAG=STEP:VALUE]...
                         [--expect-text TAG=TEXT]...
"""
import argparse
import importlib
import os
import struct
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PROTO_DIR = os.path.join(ROOT, "third_party", "tensorboard")


def crc32c(data):
    crc = 0xFFFFFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0x82F63B78 if crc & 1 else crc >> 1
    return crc ^ 0xFFFFFFFF


def masked(crc):
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def records(path):
    with open(path, "rb") as f:
        data = f.read()
    pos, index = 0, 0
    while pos < len(data):
        if pos + 12 > len(data):
            raise ValueError(f"record {index} at byte {pos}: truncated header")
        (n,) = struct.unpack_from("<Q", data, pos)
        (len_crc,) = struct.unpack_from("<I", data, pos + 8)
        if masked(crc32c(data[pos:pos + 8])) != len_crc:
            raise ValueError(f"record {index} at byte {pos}: bad length CRC")
        body = data[pos + 12:pos + 12 + n]
        if len(body) != n or pos + 16 + n > len(data):
            raise ValueError(f"record {index} at byte {pos}: truncated data")
        (data_crc,) = struct.unpack_from("<I", data, pos + 12 + n)
        if masked(crc32c(body)) != data_crc:
            raise ValueError(f"record {index} at byte {pos}: bad data CRC")
        yield body
        pos += 16 + n
        index += 1


def load_schema():
    out = tempfile.mkdtemp(prefix="ivpost_tb_")
    subprocess.run(["protoc", f"--proto_path={PROTO_DIR}", f"--python_out={out}",
                    os.path.join(PROTO_DIR, "event.proto")], check=True)
    sys.path.insert(0, out)
    return importlib.import_module("event_pb2")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("file")
    ap.add_argument("--expect-records", type=int)
    ap.add_argument("--expect-scalar", action="append", default=[])
    ap.add_argument("--expect-text", action="append", default=[])
    args = ap.parse_args()
    pb = load_schema()
    scalars, texts, count = {}, {}, 0
    try:
        for i, body in enumerate(records(args.file)):
            ev = pb.Event()
            ev.ParseFromString(body)
            count += 1
            if i == 0 and ev.file_version != "brain.Event:2":
                raise ValueError("first record is not file_version brain.Event:2")
            for v in ev.summary.value:
                kind = v.WhichOneof("value")
                if kind == "simple_value":
                    scalars[(v.tag, ev.step)] = v.simple_value
                elif kind == "tensor":
                    texts[v.tag] = b"".join(v.tensor.string_val).decode()
                elif kind == "histo" and len(v.histo.bucket) != len(v.histo.bucket_limit):
                    raise ValueError(f"histogram {v.tag}: bucket and limit lengths differ")
                print(f"step {ev.step} {v.tag} {kind}")
    except ValueError as e:
        print(f"{args.file}: {e}", file=sys.stderr)
        return 1
    ok = True
    if args.expect_records is not None and count != args.expect_records:
        print(f"expected {args.expect_records} records, found {count}", file=sys.stderr)
        ok = False
    for spec in args.expect_scalar:
        tag, rest = spec.split("=", 1)
        step, value = rest.split(":")
        got = scalars.get((tag, int(step)))
        if got is None or abs(got - float(value)) > 1e-6 * max(1.0, abs(float(value))):
            print(f"scalar {tag} at step {step}: expected {value}, got {got}", file=sys.stderr)
            ok = False
    for spec in args.expect_text:
        tag, text = spec.split("=", 1)
        if texts.get(tag) != text:
            print(f"text {tag}: expected {text!r}, got {texts.get(tag)!r}", file=sys.stderr)
            ok = False
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
