// Plain option structs of the simulators, owned by envs/ so that the spec
// parser (experiment/) can fill them without envs/ depending on experiment/.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace ivpost::envs {

/// `simulator.command`: an external program speaking the batch line protocol
/// (docs/command_simulator.md).
struct CommandSimulatorSpec {
  std::vector<std::string> argv;   ///< program and arguments; relative paths resolve against the spec's folder
  double timeout_s = 60.0;         ///< per batch; the child is killed past it
  int64_t outputs = 1;             ///< C, the numbers per answer line
};

/// `simulator.linear_gaussian`: x = A theta + b + N(0, noise_std^2 I), an analytic test task.
struct LinearGaussianSpec {
  std::vector<std::vector<double>> matrix;  ///< A [C, D]; empty = identity (C = D)
  std::vector<double> offset;               ///< b [C]; empty = zeros
  double noise_std = 0.1;
};

/// `simulator.kitchen2d`: Kitchen2D pouring (docs/kitchen2d.md). theta =
/// (grasp_ratio, rel_x, rel_y, dangle); x = [reward]. The cup sizes (metres) are
/// a fixed context; the defaults are Kitchen2D's stored gp_lse run.
struct Kitchen2dSpec {
  double target_width = 4.174;   ///< cw1, the cup poured into
  double target_height = 4.060;  ///< ch1
  double source_width = 3.614;   ///< cw2, the grasped cup (> 3: Kitchen2D's liquid fit check)
  double source_height = 4.511;  ///< ch2
  bool literal = false;          ///< the literal port instead of the fast path (same x, ~1.7x the cost)
  std::string snapshot_png;      ///< if set, a PNG of one pour's final state is written here
  int64_t snapshot_row = 0;      ///< the global row index whose final state is drawn
};

/// `simulator.fetchbox.puck`: the puck's values for every parameter that theta
/// does not name. Defaults: the puck the HER policies were trained on
/// (docs/her.md `puck.*`; gym's object0, research/fetch_her.md §1.1).
struct FetchBoxPuckSpec {
  double mass = 2.0;                  ///< kg
  double radius = 0.025;              ///< m (the paper's w)
  double half_height = 0.025;         ///< m (the paper's h)
  double sliding_friction = 1.0;      ///< MuJoCo geom_friction[0]
  double torsional_friction = 0.005;  ///< geom_friction[1]
  double rolling_friction = 0.0001;   ///< geom_friction[2]
};

/// `simulator.fetchbox`: the paper's FetchBox (docs/fetchbox.md). theta columns
/// are matched by name (SimulatorSpec::parameter_names) against x, y,
/// mass, radius, half_height, sliding_friction, torsional_friction,
/// rolling_friction; x = [reward] in {0, 1}, NaN for a failed rollout.
struct FetchBoxSpec {
  std::string model;                   ///< MJCF; empty = assets/fetchbox/fetchbox.xml (resolved by the parser)
  std::string task;                    ///< push | pickplace; empty = the policy's metadata task
  std::vector<double> start = {1.345, 0.64};  ///< puck (x, y) when theta has no x / y: the start region's centre
  FetchBoxPuckSpec puck;
  int64_t settle_steps = 20;           ///< at most this many env steps (0.04 s each) after the 50 policy steps: 0.8 s
  int64_t settle_rest_steps = 3;       ///< stop settling after this many steps at rest (0: always settle_steps)
  double pickplace_goal_height = 0.18; ///< pick-and-place goal z above the table top (0.4): 0.58
  int64_t envs_per_worker = 32;        ///< lockstep envs per worker (memory ~2.5 MB each; results do not depend on it)
};

struct SimulatorSpec {
  std::string type;                ///< a name in the env registry: "command", "linear_gaussian", ...
  int64_t workers = 1;
  std::string policy;              ///< TorchScript policy file, for envs that take one
  /// The theta column names, in order (filled by the spec parser from
  /// `parameters[i].name`), for simulators that map columns by name (fetchbox).
  std::vector<std::string> parameter_names;
  CommandSimulatorSpec command;
  LinearGaussianSpec linear_gaussian;
  Kitchen2dSpec kitchen2d;
  FetchBoxSpec fetchbox;
};

}  // namespace ivpost::envs
