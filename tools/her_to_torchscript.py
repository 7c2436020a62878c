#!/usr/bin/python3
"""Convert a TianhongDai HER checkpoint into an ivpost TorchScript policy.

TianhongDai's trainer saves saved_models/<env>/model.pt as
    torch.save([o_mean, o_std, g_mean, g_std, actor.state_dict()])
with numpy float32 statistics and state_dict keys fc1.weight, fc1.bias, fc2.*,
fc3.*, action_out.* (TD rl_modules/ddpg_agent.py, torch.save of model.pt). LibTorch cannot read that
pickle, so this script writes the format that ivpost::policies::SavePolicy
writes (docs/policies.md): one TorchScript module holding the normalisers and
the actor, forward(obs [B, obs_dim], goal [B, goal_dim]) -> actions [B, 4],
plus the `<out>.yaml` metadata.

    /usr/bin/python3 tools/her_to_torchscript.py saved_models/FetchPush-v1/model.pt \
        policies/push_td.pt --task push

Run with Debian's /usr/bin/python3 (it has torch 1.13).
"""
import argparse
import json
import math
import os
import sys

import numpy as np
import torch
import torch.nn as nn

FORMAT_VERSION = 1  # ivpost/policies/torchscript_policy.h kPolicyFormatVersion
FETCH_OBS_LAYOUT = ("grip_pos3,object_pos3,object_rel_pos3,gripper_state2,object_rot3,"
                    "object_velp3,object_velr3,grip_velp3,gripper_vel2")


class ConversionError(Exception):
    pass


def layer_name(i, num_layers):
    """Hidden layer i (0-based) is fc<i+1>, the last one action_out."""
    return "action_out" if i + 1 == num_layers else "fc%d" % (i + 1)


def forward_source(num_layers):
    """The TorchScript text of forward; identical to ForwardSource() in
    ivpost/policies/torchscript_policy.cc."""
    lines = [
        "def forward(self, obs: Tensor, goal: Tensor) -> Tensor:",
        "    assert obs.dim() == 2 and obs.size(1) == self.obs_dim, "
        "\"obs: expected [B, {}], got {}\".format(self.obs_dim, obs.shape)",
        "    assert goal.dim() == 2 and goal.size(1) == self.goal_dim and goal.size(0) == obs.size(0), "
        "\"goal: expected [{}, {}], got {}\".format(obs.size(0), self.goal_dim, goal.shape)",
        "    o = torch.clamp(obs, -self.clip_obs, self.clip_obs)",
        "    o = torch.clamp((o - self.o_mean) / self.o_std, -self.clip_range, self.clip_range)",
        "    g = torch.clamp(goal, -self.clip_obs, self.clip_obs)",
        "    g = torch.clamp((g - self.g_mean) / self.g_std, -self.clip_range, self.clip_range)",
        "    x = torch.cat([o, g], 1)",
    ]
    for i in range(num_layers - 1):
        n = layer_name(i, num_layers)
        lines.append("    x = torch.relu(torch.addmm(self.%s_bias, x, self.%s_weight.t()))" % (n, n))
    lines.append("    return self.max_action * torch.tanh(torch.addmm(self.action_out_bias, x, "
                 "self.action_out_weight.t()))")
    return "\n".join(lines) + "\n"


class IvpostHerActor(nn.Module):
    """Holds the tensors and attributes; forward is added after scripting
    (build_module), from the same source the C++ side compiles."""

    def __init__(self, stats, weights, biases, clip_obs, clip_range, max_action):
        super().__init__()
        for name in ("o_mean", "o_std", "g_mean", "g_std"):
            self.register_buffer(name, stats[name])
        for i, (w, b) in enumerate(zip(weights, biases)):
            n = layer_name(i, len(weights))
            setattr(self, n + "_weight", nn.Parameter(w, requires_grad=False))
            setattr(self, n + "_bias", nn.Parameter(b, requires_grad=False))
        self.clip_obs = float(clip_obs)
        self.clip_range = float(clip_range)
        self.max_action = float(max_action)
        self.obs_dim = int(stats["o_mean"].shape[0])
        self.goal_dim = int(stats["g_mean"].shape[0])
        self.action_dim = int(weights[-1].shape[0])
        self.num_hidden = len(weights) - 1
        self.format_version = FORMAT_VERSION


def build_module(stats, weights, biases, clip_obs=200.0, clip_range=5.0, max_action=1.0):
    """stats: dict of 1-d float32 tensors; weights[i] [out, in] like torch Linear."""
    module = torch.jit.script(IvpostHerActor(stats, weights, biases, clip_obs, clip_range, max_action))
    module.define(forward_source(len(weights)))
    return module.eval()


def as_float_tensor(value, name, dim):
    if isinstance(value, np.ndarray):
        t = torch.from_numpy(np.array(value, dtype=np.float32))
    elif isinstance(value, torch.Tensor):
        t = value.detach().to(torch.float32).cpu().clone()
    else:
        raise ConversionError("%s: expected a numpy array or tensor, got %s" % (name, type(value).__name__))
    if t.dim() != dim:
        raise ConversionError("%s: expected a %d-d array, got shape %s" % (name, dim, list(t.shape)))
    if not torch.isfinite(t).all():
        raise ConversionError("%s has non-finite values" % name)
    return t.contiguous()


def read_td_checkpoint(path):
    """Returns (stats, weights, biases) from a TianhongDai model.pt."""
    try:
        data = torch.load(path, map_location="cpu")
    except Exception as e:  # pickle, zip and torch errors all land here
        raise ConversionError("cannot read a torch.save checkpoint: %s" % str(e).splitlines()[0])
    if not isinstance(data, (list, tuple)) or len(data) != 5:
        got = "%s of length %d" % (type(data).__name__, len(data)) if isinstance(data, (list, tuple)) \
            else type(data).__name__
        raise ConversionError("expected [o_mean, o_std, g_mean, g_std, actor_state_dict] "
                              "(TianhongDai saved_models/<env>/model.pt), got %s" % got)
    stats = {}
    for name, value in zip(("o_mean", "o_std", "g_mean", "g_std"), data[:4]):
        stats[name] = as_float_tensor(value, name, 1)
    for m, s in (("o_mean", "o_std"), ("g_mean", "g_std")):
        if stats[m].shape != stats[s].shape:
            raise ConversionError("%s has shape %s but %s has %s" % (s, list(stats[s].shape), m,
                                                                    list(stats[m].shape)))
        if stats[m].numel() == 0:
            raise ConversionError("%s is empty" % m)
        if not (stats[s] > 0).all():
            raise ConversionError("%s must be > 0 (TianhongDai clamps it to >= 0.01)" % s)

    sd = data[4]
    if not isinstance(sd, dict):
        raise ConversionError("item 5: expected the actor state_dict, got %s" % type(sd).__name__)
    keys = set(sd.keys())
    prefixes = []
    i = 1
    while "fc%d.weight" % i in keys:
        prefixes.append("fc%d" % i)
        i += 1
    prefixes.append("action_out")
    expected = {p + s for p in prefixes for s in (".weight", ".bias")}
    missing = sorted(expected - keys)
    extra = sorted(keys - expected)
    if missing or extra:
        hint = " (is this the critic? its output layer is q_out)" if "q_out.weight" in keys else ""
        raise ConversionError("state_dict keys: missing %s, unexpected %s; expected fc1..fcK.{weight,bias} "
                              "and action_out.{weight,bias}%s" % (missing, extra, hint))
    weights, biases = [], []
    fan_in = stats["o_mean"].shape[0] + stats["g_mean"].shape[0]
    for p in prefixes:
        w = as_float_tensor(sd[p + ".weight"], p + ".weight", 2)
        b = as_float_tensor(sd[p + ".bias"], p + ".bias", 1)
        if w.shape[1] != fan_in:
            raise ConversionError("%s.weight: expected [*, %d], got %s" % (p, fan_in, list(w.shape)))
        if b.shape[0] != w.shape[0]:
            raise ConversionError("%s.bias: expected [%d], got %s" % (p, w.shape[0], list(b.shape)))
        weights.append(w)
        biases.append(b)
        fan_in = w.shape[0]
    return stats, weights, biases


def reference_actions(stats, weights, biases, obs, goal, clip_obs, clip_range, max_action):
    """TianhongDai demo.py's computation in eager torch, for the self-check."""
    o = ((obs.clamp(-clip_obs, clip_obs) - stats["o_mean"]) / stats["o_std"]).clamp(-clip_range, clip_range)
    g = ((goal.clamp(-clip_obs, clip_obs) - stats["g_mean"]) / stats["g_std"]).clamp(-clip_range, clip_range)
    x = torch.cat([o, g], 1)
    for w, b in zip(weights[:-1], biases[:-1]):
        x = torch.relu(torch.nn.functional.linear(x, w, b))
    return max_action * torch.tanh(torch.nn.functional.linear(x, weights[-1], biases[-1]))


def yaml_scalar(v):
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid double-quoted YAML scalar
    if isinstance(v, float):
        return repr(v)
    return str(int(v))


def write_atomic(path, write):
    tmp = "%s.tmp.%d" % (path, os.getpid())
    try:
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_metadata(policy_path, meta):
    """`<policy>.yaml` with the keys (and order) of SaveMetadata in C++."""
    keys = ["task", "obs_layout", "obs_dim", "goal_dim", "action_dim", "training_env_steps",
            "training_epochs", "seed", "measured_success", "eval_episodes", "train_wall_seconds", "source"]
    text = "".join("%s: %s\n" % (k, yaml_scalar(meta[k])) for k in keys)

    def write(tmp):
        with open(tmp, "w") as f:
            f.write(text)
    write_atomic(policy_path + ".yaml", write)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="TianhongDai model.pt")
    ap.add_argument("out", help="output TorchScript policy (.pt); metadata goes to OUT.yaml")
    ap.add_argument("--task", required=True, help="reach | push | pickplace (stored in the metadata)")
    ap.add_argument("--clip-obs", type=float, default=200.0, help="TD arguments.py clip_obs (200)")
    ap.add_argument("--clip-range", type=float, default=5.0, help="TD arguments.py clip_range (5)")
    ap.add_argument("--max-action", type=float, default=1.0, help="action_space.high[0] (1)")
    ap.add_argument("--obs-layout", default=None,
                    help="comma-separated observation fields (default: the 25-d Fetch layout)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--training-epochs", type=int, default=0)
    ap.add_argument("--measured-success", type=float, default=-1.0)
    ap.add_argument("--eval-episodes", type=int, default=0)
    args = ap.parse_args(argv)

    for name in ("clip_obs", "clip_range", "max_action"):
        v = getattr(args, name)
        if not math.isfinite(v) or v <= 0:
            ap.error("--%s must be finite and > 0, got %r" % (name.replace("_", "-"), v))
    if not os.path.isfile(args.checkpoint):
        sys.exit("%s: no such file" % args.checkpoint)
    try:
        stats, weights, biases = read_td_checkpoint(args.checkpoint)
    except ConversionError as e:
        sys.exit("%s: %s" % (args.checkpoint, e))

    module = build_module(stats, weights, biases, args.clip_obs, args.clip_range, args.max_action)
    out_dir = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(out_dir):
        sys.exit("%s: the folder %s does not exist" % (args.out, out_dir))
    write_atomic(args.out, lambda tmp: torch.jit.save(module, tmp))

    obs_dim, goal_dim = module.obs_dim, module.goal_dim
    layout = args.obs_layout if args.obs_layout is not None else (FETCH_OBS_LAYOUT if obs_dim == 25 else "")
    write_metadata(args.out, {
        "task": args.task, "obs_layout": layout, "obs_dim": obs_dim, "goal_dim": goal_dim,
        "action_dim": module.action_dim, "training_env_steps": 0, "training_epochs": args.training_epochs,
        "seed": args.seed, "measured_success": float(args.measured_success),
        "eval_episodes": args.eval_episodes, "train_wall_seconds": 0.0, "source": args.checkpoint,
    })

    # Self-check: the reloaded file against the eager computation, with inputs
    # that reach both clips (|obs| > clip_obs, |z| > clip_range).
    gen = torch.Generator().manual_seed(0)
    obs = stats["o_mean"] + stats["o_std"] * 4 * torch.randn(64, obs_dim, generator=gen)
    goal = stats["g_mean"] + stats["g_std"] * 4 * torch.randn(64, goal_dim, generator=gen)
    obs[:4] = 3 * args.clip_obs * torch.sign(torch.randn(4, obs_dim, generator=gen))
    with torch.no_grad():
        got = torch.jit.load(args.out)(obs, goal)
        want = reference_actions(stats, weights, biases, obs, goal, args.clip_obs, args.clip_range,
                                 args.max_action)
    diff = (got - want).abs().max().item()
    if not diff <= 1e-5:
        sys.exit("%s: self-check failed, max |action difference| %g" % (args.out, diff))
    hidden = [w.shape[0] for w in weights[:-1]]
    print("%s: obs %d + goal %d -> hidden %s -> action %d; self-check max |diff| %.1e; wrote %s.yaml"
          % (args.out, obs_dim, goal_dim, hidden, module.action_dim, diff, args.out))


if __name__ == "__main__":
    main()
