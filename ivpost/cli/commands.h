// The ivpost subcommands. Each Add* function declares one command's options on
// a CLI11 app (so `ivpost CMD --help` describes it) and, when that command is
// the one given, sets the action that runs it. Actions call the library and
// return the process exit code; bad input data throws what the library throws
// (exit 1), bad usage the parser catches or UsageError reports (exit 2).
#pragma once

#include <cstdint>
#include <functional>
#include <limits>
#include <stdexcept>
#include <string>
#include <vector>

#include "ivpost/flows/flow_options.h"
#include "ivpost/util/worker_pool.h"  // util::kMaxThreads

namespace CLI {
class App;
class Validator;
}  // namespace CLI

namespace ivpost::cli {

/// Bad command-line usage (exit 2), as opposed to bad input data (exit 1).
struct UsageError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

/// What runs once the command line is parsed.
using Action = std::function<int()>;

/// An integer option's check: a whole integer (no trailing text) >= `min`.
/// Applies to each item of a comma-separated list option.
CLI::Validator AtLeast(int64_t min);

/// An integer option's check: a whole integer in [min, max]; the message names
/// the bound that failed.
CLI::Validator Between(int64_t min, int64_t max);

/// A thread or worker count: Between(1, util::kMaxThreads).
CLI::Validator ThreadCount();

/// A comma-separated list of integers in [1, max] (thread, worker or batch
/// counts): `--threads 1,2`; `values` holds the defaults and gets the parsed list.
void AddIntList(CLI::App* cmd, const std::string& name, std::vector<int64_t>* values,
                const std::string& description, int64_t max = std::numeric_limits<int64_t>::max());

/// Declares `bench apt|pour|her|rollout|mpi` under `bench`.
void AddBenchApt(CLI::App* bench, Action* action);
void AddBenchPour(CLI::App* bench, Action* action);
void AddBenchHer(CLI::App* bench, Action* action);
void AddBenchRollout(CLI::App* bench, Action* action);
void AddBenchMpi(CLI::App* bench, Action* action);
/// `bench estimators` (cli/bench_estimators.cc): the estimator ablation (docs/estimators.md).
void AddBenchEstimators(CLI::App* bench, Action* action);

/// Declares `c2st A.csv B.csv` (cli/c2st.cc): the classifier two-sample test.
void AddC2st(CLI::App* app, Action* action);

/// Declares `upgrade FILE...` (cli/upgrade.cc): adds the integrity record to old files.
void AddUpgrade(CLI::App* app, Action* action);

/// Declares `compare CERT_OR_RUN... --out F.png` (cli/compare.cc): certificates side by side.
void AddCompare(CLI::App* app, Action* action);

/// Declares `runs [DIR] [--json]` (cli/runs.cc): the experiment runs under a folder.
void AddRuns(CLI::App* app, Action* action);

/// Declares `diagnose RUN_DIR|CERT` (cli/diagnose.cc): SBC and success calibration.
void AddDiagnose(CLI::App* app, Action* action);

/// Part of `ivpost bench apt`: RSS after each round of a sequential run (theta
/// dim 4, context dim 1) and the peak, for `flow`'s default options; prints, returns 0.
int BenchAptMemory(int64_t rounds = 10, int64_t simulations = 300, int64_t max_epochs = 30,
                   flows::FlowType flow = flows::FlowType::kMaf);

}  // namespace ivpost::cli
