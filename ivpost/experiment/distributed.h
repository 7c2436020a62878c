// Experiments over MPI ranks (docs/distributed.md): the simulators a run or a
// select-experiment uses, spread over the ranks, and the loop of the ranks
// that only simulate.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "ivpost/experiment/spec.h"
#include "ivpost/inference/distributed_simulator.h"

namespace ivpost::experiment {

/// The chunking and the lost-rank timeout of every distributed simulator this
/// process makes (the CLI's --chunk-rows and --rank-timeout).
void SetDistributedOptions(const inference::DistributedOptions& options);
const inference::DistributedOptions& GetDistributedOptions();

/// `spec`'s simulator for `dim` parameters (`parameter_names`: the names the
/// simulator maps, when not the spec's own, as for a task-selection subset;
/// `spec_dir`: where relative paths resolve). In a job of one rank, the
/// simulator itself; on rank 0 of K > 1, a DistributedSimulator around it whose
/// recipe lets the other ranks build the same one.
std::unique_ptr<inference::Simulator> MakeRankedSimulator(
    const ExperimentSpec& spec, int64_t dim, const std::string& spec_dir,
    const std::vector<std::string>& parameter_names = {});

/// Ranks 1..K-1 of `ivpost run`, `run --resume` and `select-experiment`: serve
/// rank 0's simulations until it releases them (inference::ServeSimulations).
int ServeExperimentRanks();

}  // namespace ivpost::experiment
