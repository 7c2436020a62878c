// `ivpost bench estimators`: the estimator ablation of docs/estimators.md.
// For every cell (task, budget, flow, seed) it runs the real `ivpost run`
// pipeline (experiment::LoadSpec + RunExperiment on a spec it writes), draws
// the certificate's posterior at x_o, and scores it against the task's
// reference posterior by C2ST, as the simulation-based inference benchmark
// does (Lueckmann et al. 2021, AISTATS, Sec. 3). One CSV row per cell is
// appended as soon as the cell is done, and cells already in the file are
// skipped, so a killed grid resumes where it stopped.
#include <CLI/CLI.hpp>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <memory>
#include <set>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

#include "ivpost/cli/commands.h"
#include "ivpost/envs/benchmark/reference.h"
#include "ivpost/envs/registry.h"
#include "ivpost/experiment/run.h"
#include "ivpost/experiment/spec.h"
#include "ivpost/inference/c2st.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/io/csv.h"
#include "ivpost/util/random.h"
#include "ivpost/util/timer.h"

namespace ivpost::cli {
namespace {

namespace fs = std::filesystem;

/// A benchmark task: the simulator type and sbibm's prior box.
struct BenchTask {
  std::string name;
  int64_t dim;
  double low, high;
};

const std::vector<BenchTask>& BenchTasks() {
  static const std::vector<BenchTask> tasks = {
      {"two_moons", 2, -1.0, 1.0},
      {"gaussian_linear_uniform", 10, -1.0, 1.0},
      {"slcp", 5, -3.0, 3.0},
  };
  return tasks;
}

const BenchTask& FindTask(const std::string& name) {
  std::string known;
  for (const auto& t : BenchTasks()) {
    if (t.name == name) return t;
    known += (known.empty() ? "" : ", ") + t.name;
  }
  throw UsageError("--tasks: unknown task '" + name + "' (known: " + known + ")");
}

struct Budget {
  std::string text;  ///< "2x1000"
  int64_t rounds = 0, simulations = 0;
};

Budget ParseBudget(const std::string& text) {
  const size_t x = text.find('x');
  Budget b{text};
  try {
    size_t used = 0;
    if (x == std::string::npos) throw std::invalid_argument("no x");
    b.rounds = std::stoll(text.substr(0, x), &used);
    if (used != x) throw std::invalid_argument("rounds");
    const std::string rest = text.substr(x + 1);
    b.simulations = std::stoll(rest, &used);
    if (used != rest.size()) throw std::invalid_argument("simulations");
  } catch (const std::exception&) {
    throw UsageError("--budgets: expected ROUNDSxSIMULATIONS such as 2x1000, got '" + text + "'");
  }
  if (b.rounds < 1 || b.simulations < 2) {
    throw UsageError("--budgets: need rounds >= 1 and simulations >= 2, got '" + text + "'");
  }
  return b;
}

/// "1-5" or "1,3,7-9".
std::vector<int64_t> ParseSeeds(const std::string& text) {
  std::vector<int64_t> out;
  std::stringstream in(text);
  std::string item;
  while (std::getline(in, item, ',')) {
    try {
      size_t used = 0;
      const size_t dash = item.find('-', 1);
      if (dash == std::string::npos) {
        out.push_back(std::stoll(item, &used));
        if (used != item.size()) throw std::invalid_argument(item);
      } else {
        const int64_t first = std::stoll(item.substr(0, dash), &used);
        if (used != dash) throw std::invalid_argument(item);
        const std::string rest = item.substr(dash + 1);
        const int64_t last = std::stoll(rest, &used);
        if (used != rest.size() || last < first) throw std::invalid_argument(item);
        for (int64_t s = first; s <= last; ++s) out.push_back(s);
      }
    } catch (const std::exception&) {
      throw UsageError("--seeds: expected N, N-M or a comma list of them, got '" + text + "'");
    }
  }
  if (out.empty()) throw UsageError("--seeds: no seed given");
  return out;
}

const char kHeader[] =
    "task,budget,flow,seed,c2st,seconds,train_seconds,wall_seconds,rounds,simulations_per_round,"
    "reference_seconds,c2st_seconds";

/// The cells already in `path` ("task,budget,flow,seed"); empty if there is no file.
std::set<std::string> DoneCells(const std::string& path) {
  std::set<std::string> done;
  std::ifstream in(path);
  if (!in) return done;
  std::string line;
  if (!std::getline(in, line)) return done;
  if (line != kHeader) {
    throw std::runtime_error(path + ": not a bench estimators table (its header is not \"" +
                             std::string(kHeader) + "\")");
  }
  while (std::getline(in, line)) {
    size_t at = 0;
    for (int i = 0; i < 4 && at != std::string::npos; ++i) at = line.find(',', at + 1);
    if (at != std::string::npos) done.insert(line.substr(0, at));
  }
  return done;
}

struct Config {
  std::vector<std::string> tasks{"two_moons", "gaussian_linear_uniform", "slcp"};
  std::vector<std::string> flows{"maf", "nsf"};
  std::vector<std::string> budgets{"2x1000", "10x1000"};
  std::string seeds = "1-5";
  std::string out, work;
  std::vector<std::string> overrides;
  int64_t posterior_samples = 2000, reference_samples = 2000, c2st_max_epochs = 10000;
  bool keep_runs = false;
};

/// What one cell measured.
struct CellResult {
  double c2st = 0;
  double seconds = 0;        ///< the rounds' round_seconds (simulation + training + sampling)
  double train_seconds = 0;  ///< the rounds' train_seconds
  double wall_seconds = 0;   ///< RunExperiment as a whole (also the summary and its plots)
  double reference_seconds = 0, c2st_seconds = 0;
};

/// theta* ~ U(box) with the cell's seed (its own stream), and x_o = the
/// simulator at theta* (another stream): the same for every flow and budget.
at::Tensor ObservationOf(const BenchTask& task, int64_t seed) {
  const auto s = static_cast<uint64_t>(seed);
  at::Tensor theta = at::empty({1, task.dim}, at::kDouble);
  for (int64_t j = 0; j < task.dim; ++j) {
    theta[0][j] =
        task.low + (task.high - task.low) * util::CounterUniform(util::Mix64(s ^ 0x7468657461),
                                                                 static_cast<uint64_t>(j));
  }
  envs::SimulatorSpec sim;
  sim.type = task.name;
  const auto simulator = envs::MakeSimulator(sim, task.dim, ".");
  inference::BatchInfo batch;
  batch.seed = util::Mix64(s ^ 0x785f6f);
  return simulator->simulate(theta.to(at::kFloat), batch);  // float [1, C]
}

std::string SpecText(const BenchTask& task, const Budget& budget, const std::string& flow,
                     int64_t seed, const at::Tensor& x_o, const std::string& work) {
  std::ostringstream y;
  y << "# Written by ivpost bench estimators (one cell of the ablation).\n"
    << "name: bench_" << task.name << "\n"
    << "seed: " << seed << "\n"
    << "parameters:\n";
  for (int64_t j = 0; j < task.dim; ++j) {
    y << "  - {name: theta" << j + 1 << ", low: " << io::FormatNumber(task.low)
      << ", high: " << io::FormatNumber(task.high) << "}\n";
  }
  y << "simulator: {type: " << task.name << "}\n"
    << "inference:\n"
    << "  rounds: " << budget.rounds << "\n"
    << "  simulations_per_round: " << budget.simulations << "\n"
    << "  flow: {type: " << flow << "}\n"
    << "  condition: {value: [";
  const at::Tensor x = x_o.to(at::kDouble).reshape({-1});
  for (int64_t j = 0; j < x.size(0); ++j) {
    // float32 values: the shortest double text reads back to the same float.
    y << (j ? ", " : "") << io::FormatNumber(x[j].item<double>());
  }
  y << "]}\n"
    << "diagnostics: {enabled: false}\n"
    << "output: {dir: " << work << "}\n";
  return y.str();
}

CellResult RunCell(const Config& cfg, const BenchTask& task, const Budget& budget,
                   const std::string& flow, int64_t seed, const std::string& cell_name) {
  const at::Tensor x_o = ObservationOf(task, seed);
  fs::create_directories(cfg.work);
  const std::string spec_path = (fs::path(cfg.work) / (cell_name + ".yaml")).string();
  {
    std::ofstream f(spec_path);
    f << SpecText(task, budget, flow, seed, x_o, cfg.work);
    if (!f) throw std::runtime_error(spec_path + ": cannot write the cell's spec");
  }
  struct RemoveUnlessKept {  // the cell's spec, also when the cell fails
    const std::string& path;
    bool keep;
    ~RemoveUnlessKept() {
      std::error_code ignored;
      if (!keep) fs::remove(path, ignored);
    }
  } remove_spec{spec_path, cfg.keep_runs};
  const experiment::ExperimentSpec spec = experiment::LoadSpec(spec_path, cfg.overrides);
  const std::string run_dir = (fs::path(cfg.work) / cell_name).string();
  fs::remove_all(run_dir);  // a cell cut off earlier starts again from scratch

  CellResult r;
  auto start = util::Clock::now();
  const experiment::RunOutcome outcome = experiment::RunExperiment(spec, run_dir);
  r.wall_seconds = util::SecondsSince(start);
  for (const auto& round : outcome.rounds) {
    r.seconds += round.round_seconds;
    r.train_seconds += round.train_seconds;
  }

  const inference::Certificate cert = inference::LoadCertificate(outcome.certificate_path);
  const at::Tensor samples = cert.MakePosterior().Sample(
      cfg.posterior_samples, cert.condition_tensor(),
      inference::MakeGenerator(static_cast<uint64_t>(seed), 0, inference::Stream::kSampling));

  envs::Box box;
  box.low.assign(static_cast<size_t>(task.dim), task.low);
  box.high.assign(static_cast<size_t>(task.dim), task.high);
  start = util::Clock::now();
  const at::Tensor reference =
      envs::ReferencePosterior(task.name, x_o, box, cfg.reference_samples,
                               util::Mix64(static_cast<uint64_t>(seed) ^ 0x726566));
  r.reference_seconds = util::SecondsSince(start);

  // sbibm: c2st(reference samples, algorithm samples), z-scored by the reference.
  inference::C2stOptions c;
  c.seed = static_cast<uint64_t>(seed);
  c.max_epochs = cfg.c2st_max_epochs;
  start = util::Clock::now();
  r.c2st = inference::C2st(reference, samples, c);
  r.c2st_seconds = util::SecondsSince(start);

  if (!cfg.keep_runs) fs::remove_all(run_dir);
  return r;
}

int RunGrid(const Config& cfg_in) {
  Config cfg = cfg_in;
  if (cfg.work.empty()) cfg.work = cfg.out + ".runs";
  std::vector<const BenchTask*> tasks;
  for (const auto& t : cfg.tasks) tasks.push_back(&FindTask(t));
  std::vector<Budget> budgets;
  for (const auto& b : cfg.budgets) budgets.push_back(ParseBudget(b));
  const std::vector<int64_t> seeds = ParseSeeds(cfg.seeds);

  const std::set<std::string> done = DoneCells(cfg.out);
  if (!fs::exists(cfg.out) || fs::file_size(cfg.out) == 0) {
    if (fs::path(cfg.out).has_parent_path())
      fs::create_directories(fs::path(cfg.out).parent_path());
    std::ofstream f(cfg.out);
    f << kHeader << "\n";
    if (!f) throw std::runtime_error(cfg.out + ": cannot write");
  }
  int failed = 0, ran = 0, skipped = 0;
  for (const BenchTask* task : tasks) {
    for (const Budget& budget : budgets) {
      // Seeds outside flows: a grid cut short still compares the flows on
      // the same observations.
      for (const int64_t seed : seeds) {
        for (const std::string& flow : cfg.flows) {
          const std::string key =
              task->name + "," + budget.text + "," + flow + "," + std::to_string(seed);
          if (done.count(key)) {
            ++skipped;
            continue;
          }
          const std::string cell_name =
              task->name + "_" + budget.text + "_" + flow + "_" + std::to_string(seed);
          std::cerr << "bench estimators: " << key << " ...\n";
          CellResult r;
          try {
            r = RunCell(cfg, *task, budget, flow, seed, cell_name);
          } catch (const std::exception& e) {
            // One failed cell (a flow type this binary does not know, a run
            // that diverged) is reported and left out of the table, so that
            // a later call tries it again; the grid goes on.
            std::cerr << "bench estimators: " << key << " failed: " << e.what() << "\n";
            ++failed;
            continue;
          }
          const std::string row =
              key + "," + io::FormatNumber(r.c2st) + "," + io::FormatNumber(r.seconds) + "," +
              io::FormatNumber(r.train_seconds) + "," + io::FormatNumber(r.wall_seconds) + "," +
              std::to_string(budget.rounds) + "," + std::to_string(budget.simulations) + "," +
              io::FormatNumber(r.reference_seconds) + "," + io::FormatNumber(r.c2st_seconds);
          std::ofstream f(cfg.out, std::ios::app);
          f << row << "\n";
          f.flush();
          if (!f) throw std::runtime_error(cfg.out + ": cannot append a row");
          std::cout << row << std::endl;
          ++ran;
        }
      }
    }
  }
  std::cerr << "bench estimators: " << ran << " cells run, " << skipped << " already in " << cfg.out
            << ", " << failed << " failed\n";
  return failed == 0 ? 0 : 1;
}

}  // namespace

void AddBenchEstimators(CLI::App* bench, Action* action) {
  auto o = std::make_shared<Config>();
  CLI::App* cmd = bench->add_subcommand(
      "estimators",
      "C2ST of each flow type against reference posteriors of benchmark tasks (resumable)");
  cmd->add_option("--tasks", o->tasks, "two_moons, gaussian_linear_uniform, slcp")
      ->delimiter(',')
      ->allow_extra_args(false)
      ->capture_default_str();
  cmd->add_option("--flows", o->flows, "inference.flow.type values")
      ->delimiter(',')
      ->allow_extra_args(false)
      ->capture_default_str();
  cmd->add_option("--budgets", o->budgets, "ROUNDSxSIMULATIONS_PER_ROUND")
      ->delimiter(',')
      ->allow_extra_args(false)
      ->capture_default_str();
  cmd->add_option("--seeds", o->seeds, "N, N-M or a comma list (theta*, x_o, run and C2ST seed)")
      ->capture_default_str();
  cmd->add_option("--out", o->out, "the CSV table; rows are appended, cells in it skipped")
      ->required()
      ->type_name("F.csv");
  cmd->add_option("--work", o->work, "folder for the cells' specs and runs (default: OUT.runs)")
      ->type_name("DIR");
  cmd->add_option("--set", o->overrides, "override one value of every cell's spec (repeatable)")
      ->type_name("KEY.PATH=VALUE")
      ->allow_extra_args(false);
  cmd->add_option("--posterior-samples", o->posterior_samples, "certificate samples per cell")
      ->check(AtLeast(10))
      ->capture_default_str();
  cmd->add_option("--reference-samples", o->reference_samples, "reference samples per cell")
      ->check(AtLeast(10))
      ->capture_default_str();
  cmd->add_option("--c2st-max-epochs", o->c2st_max_epochs, "C2ST classifier epochs at most")
      ->check(AtLeast(1))
      ->capture_default_str();
  cmd->add_flag("--keep-runs", o->keep_runs, "keep each cell's run directory and spec");
  cmd->callback([o, action] { *action = [o] { return RunGrid(*o); }; });
}

}  // namespace ivpost::cli
