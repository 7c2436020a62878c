// The paper's task-selection experiment (experiments/task_selection.yaml,
// docs/selection.md): for each parameter subset, one certificate per policy
// (a FetchBox-style experiment whose parameters are replaced by the subset,
// run once and reused when its certificate exists), then the belief protocol
// of selection/trials.h; a CSV, a markdown table and a grouped bar chart.
#pragma once

#include <string>
#include <vector>

#include "ivpost/selection/trials.h"

namespace ivpost::experiment {

struct SelectionPolicySpec {
  std::string name;                    ///< e.g. push
  std::string spec;                    ///< an experiment spec, resolved path
  std::vector<std::string> overrides;  ///< --set style, applied to it (e.g. fewer rounds)
};

struct SelectionSubsetSpec {
  std::string name;                     ///< e.g. s0_mass
  std::vector<std::string> parameters;  ///< theta column names
};

struct TaskSelectionSpec {
  std::string name;
  uint64_t seed = 1;
  int64_t trials = 1000;
  selection::BeliefProtocol belief;
  std::vector<SelectionPolicySpec> policies;
  std::vector<SelectionSubsetSpec> subsets;
  std::string output_dir = "results/task_selection";
  /// Where the certificates are run and reused: <dir>/<subset>/<policy>. Empty
  /// means <output_dir>/certificates; a belief sweep points several output
  /// dirs at one set of certificates.
  std::string certificates_dir;
  std::string source_path;
};

/// Parsed like experiment specs; throws SpecError "<file>:<line>: <key>: <problem>".
TaskSelectionSpec LoadTaskSelectionSpec(const std::string& path,
                                        const std::vector<std::string>& overrides = {});

struct TaskSelectionOutcome {
  std::string csv_path, table_path, plot_path;  ///< plot_path empty if the plot could not be drawn
  std::string comparisons_path;  ///< paired selector - baseline differences, gap closed
  std::string table;             ///< the markdown table
};

/// Runs (or reuses) the certificates and the trials of every subset. The
/// parameter ranges of a subset come from the policy spec's own parameter list
/// when it names the parameter, otherwise from the FetchBox paper ranges.
/// Under `mpirun -np K` (K > 1) this is rank 0's part (docs/selection.md, "Over
/// MPI ranks"): the certificates to run go round-robin to the ranks, whole
/// certificates per rank (or, where Amdahl's law says that is slower, as for
/// a lone certificate, all on rank 0 with their rollouts split over the
/// ranks), then the trials' rollouts are split over the ranks; the files are
/// those of one process.
TaskSelectionOutcome RunTaskSelection(const TaskSelectionSpec& spec);

/// Ranks 1..K-1 of `mpirun -np K ivpost select-experiment`: run this rank's
/// share of the certificates, then simulate the trials' rollouts for rank 0
/// until it releases the ranks. A failure here is reported by rank 0.
/// Returns ServeExperimentRanks' exit code.
int ServeTaskSelectionRanks(const TaskSelectionSpec& spec);

}  // namespace ivpost::experiment
