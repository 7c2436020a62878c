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

struct SimulatorSpec {
  std::string type;                ///< a name in the env registry: "command", "linear_gaussian", ...
  int64_t workers = 1;
  std::string policy;              ///< TorchScript policy file, for envs that take one
  CommandSimulatorSpec command;
  LinearGaussianSpec linear_gaussian;
};

}  // namespace ivpost::envs
