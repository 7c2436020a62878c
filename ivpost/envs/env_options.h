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

struct SimulatorSpec {
  std::string type;                ///< a name in the env registry: "command", "linear_gaussian", ...
  int64_t workers = 1;
  std::string policy;              ///< TorchScript policy file, for envs that take one
  CommandSimulatorSpec command;
  LinearGaussianSpec linear_gaussian;
  Kitchen2dSpec kitchen2d;
};

}  // namespace ivpost::envs
