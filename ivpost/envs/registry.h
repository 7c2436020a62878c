// The explicit env registry (style habit 1): every simulator type the spec's
// `simulator.type` may name, in one list in registry.cc. Each entry (an
// EnvType, env_type.h) brings its spec section's keys, reader and checks.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "ivpost/envs/env_options.h"
#include "ivpost/envs/env_type.h"
#include "ivpost/inference/simulator.h"

namespace ivpost::envs {

/// The names `simulator.type` accepts, in registry order.
std::vector<std::string> SimulatorTypes();

/// C, the output columns the simulator described by `spec` will return, given
/// the parameter dimension D. Throws std::invalid_argument for an unknown type.
int64_t SimulatorOutputDim(const SimulatorSpec& spec, int64_t parameter_dim);

/// Builds the simulator. `spec_dir` resolves relative paths (command argv, policy).
/// Throws std::invalid_argument for an unknown type, SimulatorError if it cannot start.
std::unique_ptr<inference::Simulator> MakeSimulator(const SimulatorSpec& spec,
                                                    int64_t parameter_dim,
                                                    const std::string& spec_dir);

}  // namespace ivpost::envs
