#!/usr/bin/python3
"""Test program for tests/test_command_simulator.cc (the `command` protocol).

Default: answers each row with the sum of its numbers (one output column).
--echo:  answers each row with the row itself, verbatim (C = D), so that the
         test can check that numbers survive the text round trip exactly.

Answers are written while the input is still being read (stdout is block
buffered, so they go out in 8 KiB chunks): a framework that wrote a whole large
batch before reading would deadlock against this program.
"""
import sys

echo = "--echo" in sys.argv[1:]
while True:
    header = sys.stdin.readline()
    if not header:
        break
    _, n, _d = header.split()
    for _ in range(int(n)):
        line = sys.stdin.readline()
        if echo:
            sys.stdout.write(line)
        else:
            total = 0.0
            for v in line.split():
                total += float(v)
            sys.stdout.write(repr(total) + "\n")
    sys.stdout.flush()
