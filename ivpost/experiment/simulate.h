// `ivpost simulate`: run a simulator on given parameters outside an
// experiment. The target is a spec file (its simulator, parameters and seed)
// or an env type from the registry with its default options.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <string>
#include <vector>

#include "ivpost/envs/env_options.h"
#include "ivpost/experiment/spec.h"
#include "ivpost/io/csv.h"

namespace ivpost::experiment {

/// One simulate call: what to build and what to feed it.
struct SimulateJob {
  envs::SimulatorSpec simulator;
  std::string spec_dir = ".";        ///< resolves the simulator's relative paths
  at::Tensor theta;                  ///< float64 [N, D]
  uint64_t seed = 1;                 ///< BatchInfo::seed
  std::vector<ParameterSpec> prior;  ///< the spec's box, one per theta column; empty for a type
  std::string prior_source;          ///< the spec file, for messages
};

/// The rows of job.theta outside job.prior (a coordinate below low, above high or
/// NaN, compared in float32 as the simulator sees them and as ParameterSpace::Contains
/// does), with the first one. No rows for a job without a prior.
struct OutsidePrior {
  int64_t rows = 0;
  int64_t first_row = -1;     ///< 0-based data row
  int64_t first_column = -1;  ///< 0-based index into job.prior
  double first_value = 0;
};
OutsidePrior FindOutsidePrior(const SimulateJob& job);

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
/// Rows outside the spec's prior box are simulated too (the simulator may be
/// asked anything), with one warning per call naming how many and the first.
/// Throws what envs::MakeSimulator and the simulator throw.
at::Tensor RunSimulateJob(const SimulateJob& job);

}  // namespace ivpost::experiment
