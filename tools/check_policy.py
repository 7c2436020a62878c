#!/usr/bin/python3
"""Run an ivpost TorchScript policy from Python and print (or compare) its actions.

    /usr/bin/python3 tools/check_policy.py policies/push.pt --seed 1 --batch 5
    /usr/bin/python3 tools/check_policy.py policies/push.pt --inputs in.csv --out actions.csv
    /usr/bin/python3 tools/check_policy.py policies/push.pt --inputs in.csv --expect actions_cpp.csv

Input CSV: one row per batch element, obs_dim observation values then goal_dim
goal values (a first line that is not numeric is taken as a header). Output:
one row of action_dim values per input row, printed with 9 significant digits
(exact for float32). With --expect it compares against a CSV of actions and
exits 1 when the largest absolute difference exceeds --tol. A one-line summary
of the module goes to stderr. Uses Debian's /usr/bin/python3 (torch 1.13).
"""
import argparse
import sys

import torch


def read_csv(path):
    rows = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            try:
                rows.append([float(v) for v in line.split(",")])
            except ValueError:
                if rows or n > 1:
                    sys.exit("%s:%d: not a row of numbers: %r" % (path, n, line[:60]))
    if not rows:
        sys.exit("%s: no rows" % path)
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        sys.exit("%s: rows have different lengths %s" % (path, sorted(widths)))
    return torch.tensor(rows, dtype=torch.float64)


def module_int(module, name, fallback):
    return int(getattr(module, name)) if hasattr(module, name) else fallback


def seeded_inputs(module, seed, batch, obs_dim, goal_dim):
    """Around the normaliser statistics (when the module has them), wide enough to
    reach the z clip, plus one row beyond +-clip_obs."""
    gen = torch.Generator().manual_seed(seed)
    obs = 4 * torch.randn(batch, obs_dim, generator=gen, dtype=torch.float64)
    goal = 4 * torch.randn(batch, goal_dim, generator=gen, dtype=torch.float64)
    if hasattr(module, "o_mean"):
        obs = module.o_mean.double() + module.o_std.double() * obs
        goal = module.g_mean.double() + module.g_std.double() * goal
    if batch > 1 and hasattr(module, "clip_obs"):
        obs[0] = 3 * float(module.clip_obs)
    return obs, goal


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("policy", help="TorchScript policy (.pt)")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--inputs", help="CSV of obs+goal rows")
    src.add_argument("--seed", type=int, help="generate --batch rows from this seed")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--obs-dim", type=int, help="when the module lacks an obs_dim attribute")
    ap.add_argument("--goal-dim", type=int, help="when the module lacks a goal_dim attribute")
    ap.add_argument("--out", help="write actions here instead of stdout")
    ap.add_argument("--expect", help="CSV of expected actions to compare against")
    ap.add_argument("--tol", type=float, default=1e-5)
    args = ap.parse_args(argv)

    try:
        module = torch.jit.load(args.policy, map_location="cpu").eval()
    except Exception as e:
        sys.exit("%s: cannot load: %s" % (args.policy, str(e).strip().splitlines()[0]))
    obs_dim = args.obs_dim or module_int(module, "obs_dim", 0)
    goal_dim = args.goal_dim or module_int(module, "goal_dim", 0)
    if not obs_dim or not goal_dim:
        sys.exit("%s: no obs_dim/goal_dim attributes; pass --obs-dim and --goal-dim" % args.policy)

    if args.inputs:
        rows = read_csv(args.inputs)
        if rows.shape[1] != obs_dim + goal_dim:
            sys.exit("%s: rows have %d values, expected obs_dim + goal_dim = %d + %d"
                     % (args.inputs, rows.shape[1], obs_dim, goal_dim))
        obs, goal = rows[:, :obs_dim], rows[:, obs_dim:]
    else:
        obs, goal = seeded_inputs(module, args.seed, args.batch, obs_dim, goal_dim)

    with torch.no_grad():
        try:
            actions = module(obs.float(), goal.float())
        except Exception as e:
            sys.exit("%s: forward failed: %s" % (args.policy, str(e).strip().splitlines()[-1]))
    print("%s: %s obs %d goal %d action %d hidden %s batch %d" % (
        args.policy, module.original_name, obs_dim, goal_dim, actions.shape[1],
        module_int(module, "num_hidden", -1), actions.shape[0]), file=sys.stderr)

    text = "".join(",".join("%.9g" % v for v in row) + "\n" for row in actions.tolist())
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    elif not args.expect:
        sys.stdout.write(text)

    if args.expect:
        want = read_csv(args.expect)
        if want.shape != actions.shape:
            sys.exit("%s: shape %s, but the policy gives %s" % (args.expect, list(want.shape),
                                                                list(actions.shape)))
        diff = (actions.double() - want).abs().max().item()
        print("max |action - expected| = %.3g (tol %g)" % (diff, args.tol))
        if not diff <= args.tol:
            sys.exit(1)


if __name__ == "__main__":
    main()
