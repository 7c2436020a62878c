// `ivpost simulate`: run a simulator on given parameters outside an
// experiment. The target is a spec file (its simulator, parameters and seed)
// or an env type from the registry with its default options.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <string>

#include "ivpost/envs/env_options.h"
#include "ivpost/io/csv.h"

namespace ivpost::experiment {

/// One simulate call: what to build and what to feed it.
struct SimulateJob {
  envs::SimulatorSpec simulator;
  std::string spec_dir = ".";  ///< resolves the simulator's relative paths
  at::Tensor theta;            ///< float64 [N, D]
  uint64_t seed = 1;           ///< BatchInfo::seed
};

/// Resolves `target` against the parameter table read from `theta_path`:
///  - an existing file is an experiment spec: its simulator and seed, the
///    table's columns named by the spec's parameters (in spec order), relative
///    paths against the spec's folder;
///  - anything else is a simulator type with default options, or a family
///    prefix that names exactly one registered type ("kitchen2d" ->
///    "kitchen2d_pour"); every column of the table, the header as the
///    parameter names (fetchbox maps columns by name), seed 1.
/// Throws what LoadSpec and io::SelectColumns throw.
SimulateJob ResolveSimulateTarget(const std::string& target, const io::CsvTable& table,
                                  const std::string& theta_path);

/// Builds the job's simulator and runs every row in one batch: x float32 [N, C].
/// Throws what envs::MakeSimulator and the simulator throw.
at::Tensor RunSimulateJob(const SimulateJob& job);

}  // namespace ivpost::experiment
