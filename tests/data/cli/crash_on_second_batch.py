#!/usr/bin/python3
"""A command simulator that dies on the second batch it receives (exit 7).
A restarted process (as after `ivpost run --resume`) starts counting again,
so a resumed run gets past the round that failed. Reward: -(a^2 + b^2)."""
import sys

batches = 0
while True:
    header = sys.stdin.readline()
    if not header:
        sys.exit(0)
    _, n, d = header.split()
    rows = [sys.stdin.readline() for _ in range(int(n))]
    batches += 1
    if batches == 2:
        print("crash_on_second_batch: giving up", file=sys.stderr, flush=True)
        sys.exit(7)
    for line in rows:
        a, b = (float(v) for v in line.split())
        sys.stdout.write(f"{-(a * a + b * b)!r}\n")
    sys.stdout.flush()
