// `simulator.command`'s options (docs/specs.md; protocol in docs/command_simulator.md).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace ivpost::envs {

/// `simulator.command`: an external program speaking the batch line protocol
/// (docs/command_simulator.md).
struct CommandSimulatorSpec {
  std::vector<std::string>
      argv;  ///< program and arguments; relative paths resolve against the spec's folder
  double timeout_s = 60.0;  ///< per batch; the child is killed past it
  int64_t outputs = 1;      ///< C, the numbers per answer line
};

struct EnvType;
/// The registry entry of type `command` (keys, reader, checks, factory).
EnvType CommandEnvType();

}  // namespace ivpost::envs
