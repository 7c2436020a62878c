#!/usr/bin/python3
"""A small `command` simulator: throwing a ball at a target.

theta = (angle_rad, speed): the launch angle above the ground and the launch
speed in m/s. The ball flies without drag from the ground; wind adds a little
random drift to the landing point. The reward is how close it lands to the
target at --target metres (default 10), in (0, 1]:

    reward = exp(-0.5 * ((landing - target) / scale)^2)

A throw that cannot happen (speed <= 0, or angle outside (0, pi/2)) is a failed
rollout and answers `nan`. With --outputs 2 each answer line also carries the
landing distance.

Protocol (docs/command_simulator.md): read `batch <n> <d>`, then n lines of d
numbers; answer n lines; flush. Rows arrive in global order starting at
IVPOST_FIRST_ROW, and the noise of row r is drawn from a generator seeded with
(IVPOST_SEED, r), so the answers do not depend on how the framework batches
rows. Standard library only.

Run it by hand:  printf 'batch 1 2\\n0.785398 9.9\\n' | IVPOST_SEED=1 python3 command_example.py
"""

import argparse
import math
import os
import random
import sys

G = 9.81


def reward_and_distance(angle, speed, rng, target, scale, wind_std):
    if not (0.0 < angle < math.pi / 2) or not (speed > 0.0) or not math.isfinite(speed):
        return float("nan"), float("nan")
    landing = speed * speed * math.sin(2.0 * angle) / G + rng.gauss(0.0, wind_std)
    return math.exp(-0.5 * ((landing - target) / scale) ** 2), landing


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--target", type=float, default=10.0, help="target distance, m")
    parser.add_argument("--scale", type=float, default=1.0, help="reward width, m")
    parser.add_argument("--wind", type=float, default=0.1, help="landing noise std, m")
    parser.add_argument("--outputs", type=int, choices=(1, 2), default=1,
                        help="1: reward; 2: reward and landing distance")
    parser.add_argument("--seed", type=int, default=None,
                        help="overrides IVPOST_SEED (for running by hand)")
    args = parser.parse_args()

    seed = args.seed if args.seed is not None else int(os.environ.get("IVPOST_SEED", "0"))
    row = int(os.environ.get("IVPOST_FIRST_ROW", "0"))
    print(f"command_example: seed {seed}, first row {row}, target {args.target} m",
          file=sys.stderr, flush=True)

    stdin, stdout = sys.stdin, sys.stdout
    while True:
        header = stdin.readline()
        if not header:
            return 0  # stdin closed: the framework is done with us
        parts = header.split()
        if len(parts) != 3 or parts[0] != "batch":
            print(f"command_example: bad header {header!r}", file=sys.stderr, flush=True)
            return 2
        n, d = int(parts[1]), int(parts[2])
        if d != 2:
            print(f"command_example: expected 2 parameters (angle, speed), got {d}",
                  file=sys.stderr, flush=True)
            return 2
        out = []
        for _ in range(n):
            angle, speed = (float(v) for v in stdin.readline().split())
            # A string seed is hashed with SHA-512 by `random`: stable across
            # Python runs and versions, independent of PYTHONHASHSEED.
            rng = random.Random(f"{seed}:{row}")
            reward, landing = reward_and_distance(angle, speed, rng, args.target, args.scale,
                                                  args.wind)
            out.append(f"{reward!r} {landing!r}" if args.outputs == 2 else repr(reward))
            row += 1
        stdout.write("\n".join(out) + "\n")
        stdout.flush()


if __name__ == "__main__":
    sys.exit(main())
