// The ivpost command: the command line (CLI11) and dispatch to the library. No
// logic a test would want to reach lives here.
#include <malloc.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <cctype>
#include <cfloat>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <iostream>
#include <map>
#include <memory>
#include <set>
#include <string>
#include <vector>

#include "ivpost/cli/commands.h"
#include "ivpost/cli/version.h"
#include "ivpost/dist/comm.h"
#include "ivpost/envs/kitchen2d/kitchen2d_simulator.h"
#include "ivpost/experiment/distributed.h"
#include "ivpost/experiment/her_spec.h"
#include "ivpost/experiment/report.h"
#include "ivpost/experiment/run.h"
#include "ivpost/experiment/simulate.h"
#include "ivpost/experiment/spec.h"
#include "ivpost/experiment/task_selection.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/inference/certificate_export.h"
#include "ivpost/inference/distributed_simulator.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/io/csv.h"
#include "ivpost/io/json.h"
#include "ivpost/io/log.h"
#include "ivpost/rl/evaluate.h"
#include "ivpost/rl/her_trainer.h"
#include "ivpost/selection/explain.h"
#include "ivpost/selection/selection.h"
#include "ivpost/util/atomic_file.h"
#include "ivpost/util/paths.h"
#include "ivpost/util/python_tool.h"
#include "ivpost/util/signals.h"
#include "ivpost/util/stats.h"
#include "ivpost/util/subprocess.h"

namespace ivpost::cli {

CLI::Validator Between(int64_t min, int64_t max) {
  const bool bounded = max != std::numeric_limits<int64_t>::max();
  return CLI::Validator(
      [min, max, bounded](std::string& text) -> std::string {
        try {
          size_t used = 0;
          const long long v = std::stoll(text, &used);
          if (used != text.size()) return "expected an integer, got '" + text + "'";
          if (v < min) return "must be >= " + std::to_string(min) + ", got " + text;
          if (bounded && v > max) return "must be <= " + std::to_string(max) + ", got " + text;
          return "";
        } catch (const std::exception&) {
          return "expected an integer, got '" + text + "'";
        }
      },
      bounded ? "INT in [" + std::to_string(min) + ", " + std::to_string(max) + "]"
              : "INT>=" + std::to_string(min));
}

CLI::Validator AtLeast(int64_t min) { return Between(min, std::numeric_limits<int64_t>::max()); }

CLI::Validator ThreadCount() { return Between(1, util::kMaxThreads); }

void AddIntList(CLI::App* cmd, const std::string& name, std::vector<int64_t>* values,
                const std::string& description, int64_t max) {
  cmd->add_option(name, *values, description)
      ->type_name("N[,N...]")
      ->delimiter(',')
      ->allow_extra_args(false)  // one list per occurrence: `--threads 1 SPEC` leaves SPEC alone
      ->check(Between(1, max))
      ->capture_default_str();
}

namespace {

void Emit(const std::string& out_path, const std::vector<std::string>& header,
          const at::Tensor& t) {
  if (out_path.empty() || out_path == "-") {
    std::cout << io::FormatCsv(header, t);
  } else {
    io::WriteCsv(out_path, header, t);
    std::cerr << "wrote " << t.size(0) << " rows to " << out_path << "\n";
  }
}

/// Rows per chunk for the commands that stream (log-prob, sample), so that memory
/// is flat in the row count. The flow's activations dominate (about 3.4 KB a row
/// for the fetchbox_push certificate): 16384 rows add about 50 MB to the process,
/// 65536 rows about 220 MB (peak RSS, /usr/bin/time -v).
constexpr int64_t kChunkRows = 16384;

/// Emit for rows that come a chunk at a time: the text is FormatCsv of all the
/// rows at once, on stdout or in --out (written atomically: a failure part-way
/// leaves the file as it was). On stdout the chunks before a failure are out.
class ChunkedEmit {
 public:
  ChunkedEmit(std::string out_path, std::vector<std::string> header)
      : path_(std::move(out_path)), header_(std::move(header)) {}

  void Append(const at::Tensor& t) {
    if (path_.empty() || path_ == "-") {
      std::cout << (appended_ ? io::FormatCsvRows(t) : io::FormatCsv(header_, t));
    } else {
      if (!writer_) writer_ = std::make_unique<io::CsvWriter>(path_, header_);
      writer_->Append(t);
    }
    appended_ = true;
  }

  /// After the last Append (there must be one, if of no rows).
  void Finish() {
    if (!writer_) return;
    writer_->Commit();
    std::cerr << "wrote " << writer_->rows() << " rows to " << path_ << "\n";
  }

 private:
  std::string path_;
  std::vector<std::string> header_;
  std::unique_ptr<io::CsvWriter> writer_;
  bool appended_ = false;
};

/// --context V[,V...] (empty: the certificate's own r*).
at::Tensor ContextFor(const inference::Certificate& cert, const std::vector<double>& context) {
  if (context.empty()) return cert.condition_tensor();
  const int64_t takes = cert.estimator_options().context_features();
  if (static_cast<int64_t>(context.size()) != takes) {
    throw UsageError("--context: the certificate takes " + std::to_string(takes) + " values, got " +
                     std::to_string(context.size()));
  }
  return at::tensor(context, at::kDouble).to(at::kFloat);
}

/// A repeatable --set key.path=value: one value per occurrence, so that a
/// positional after it is not taken as a second value.
void AddOverrides(CLI::App* cmd, std::vector<std::string>* overrides) {
  cmd->add_option("--set", *overrides, "override one spec value (repeatable)")
      ->type_name("KEY.PATH=VALUE")
      ->allow_extra_args(false);
}

/// --context V[,V...]: the observation r* to condition on.
void AddContext(CLI::App* cmd, std::vector<double>* context) {
  cmd->add_option("--context", *context,
                  "condition on these values instead of the certificate's r*")
      ->type_name("V[,V...]")
      ->delimiter(',')
      ->allow_extra_args(false)
      // The flow conditions in float32: nan, inf or a value beyond float's range
      // would give nan samples and log-probs. Text that is no number at all is
      // left to CLI11's conversion, which reports it.
      ->check(CLI::Validator(
          [](std::string& text) -> std::string {
            for (size_t begin = 0; begin <= text.size();) {
              const size_t end = std::min(text.find(',', begin), text.size());
              const std::string value = text.substr(begin, end - begin);
              if (!(std::fabs(std::strtod(value.c_str(), nullptr)) <= FLT_MAX))
                return "expected finite float32 numbers, got " + value;
              begin = end + 1;
            }
            return "";
          },
          "FINITE"));
}

// Each command's options live in one struct, shared by the parser and the action.

/// --chunk-rows and --rank-timeout: how rank 0 hands out rows under mpirun
/// (docs/distributed.md); set for the process before the command runs.
void AddRankOptions(CLI::App* cmd) {
  auto o = std::make_shared<inference::DistributedOptions>();
  cmd->add_option("--chunk-rows", o->chunk_rows,
                  "under mpirun: rows per chunk handed to a rank (default: chunks that shrink "
                  "as the round runs out, from B / 2K rows to 1)")
      ->check(Between(1, 1 << 20));
  cmd->add_option("--rank-timeout", o->rank_timeout_s,
                  "under mpirun: seconds a rank holding rows may stay silent before it is "
                  "declared lost")
      ->check(CLI::Range(1.0, 86400.0))
      ->default_val(30);
  cmd->parse_complete_callback([o] { experiment::SetDistributedOptions(*o); });
}

void AddRun(CLI::App* app, Action* action) {
  struct Options {
    std::string spec, out, resume;
    std::vector<std::string> overrides;
  };
  auto o = std::make_shared<Options>();
  CLI::App* cmd =
      app->add_subcommand("run", "run an experiment, or continue a stopped one with --resume");
  cmd->add_option("SPEC", o->spec, "experiment spec (YAML)");
  AddOverrides(cmd, &o->overrides);
  cmd->add_option("--out", o->out, "run directory (default: <output.dir>/<name>/<time>)")
      ->type_name("RUN_DIR");
  cmd->add_option("--resume", o->resume, "continue the run in RUN_DIR (no SPEC, no --set)")
      ->type_name("RUN_DIR");
  AddRankOptions(cmd);
  cmd->callback([o, action] {
    *action = [o] {
      if (!o->resume.empty()) {
        if (!o->spec.empty() || !o->overrides.empty())
          throw UsageError("--resume takes only RUN_DIR");
        const auto out = experiment::ResumeExperiment(o->resume);
        std::cout << out.run_dir << "\n";
        return 0;
      }
      if (o->spec.empty()) throw UsageError("run needs exactly one SPEC");
      const auto spec = experiment::LoadSpec(o->spec, o->overrides);
      const auto out = experiment::RunExperiment(spec, o->out);
      std::cout << out.run_dir << "\n";
      return 0;
    };
  });
}

void AddValidate(CLI::App* app, Action* action) {
  struct Options {
    std::string spec;
    std::vector<std::string> overrides;
  };
  auto o = std::make_shared<Options>();
  CLI::App* cmd =
      app->add_subcommand("validate", "check a spec (experiment, her, selection), run nothing");
  cmd->add_option("SPEC", o->spec, "spec (YAML)")->required();
  AddOverrides(cmd, &o->overrides);
  cmd->callback([o, action] {
    *action = [o] {
      const std::string& path = o->spec;
      switch (experiment::DetectSpecKind(path)) {
        case experiment::SpecKind::kTaskSelection: {
          const auto t = experiment::LoadTaskSelectionSpec(path, o->overrides);
          std::cout << path << ": ok (task selection " << t.name << ": " << t.policies.size()
                    << " policies, " << t.subsets.size() << " subsets, " << t.trials
                    << " trials)\n";
          return 0;
        }
        case experiment::SpecKind::kHerTraining: {
          const auto h = experiment::LoadHerSpec(path, o->overrides);
          std::cout << path << ": ok (HER training " << h.name << ": task "
                    << envs::fetch::TaskName(h.task) << ", " << h.her.epochs
                    << " epochs, training dir " << h.training_dir << ")\n";
          return 0;
        }
        case experiment::SpecKind::kExperiment:
          break;
      }
      const auto spec = experiment::LoadSpec(path, o->overrides);
      std::cout << path << ": ok (" << spec.name << ": " << spec.parameters.size()
                << " parameters, simulator " << spec.simulator.type << ", " << spec.inference.rounds
                << " rounds x " << spec.inference.simulations_per_round << " simulations)\n";
      return 0;
    };
  });
}

void AddSample(CLI::App* app, Action* action) {
  struct Options {
    std::string cert, out;
    std::vector<double> context;
    int64_t n = 1000, seed = 0;
  };
  auto o = std::make_shared<Options>();
  CLI::App* cmd =
      app->add_subcommand("sample", "draw parameters from a certificate's posterior (CSV)");
  cmd->add_option("CERT", o->cert, "certificate (.pt)")->required();
  AddContext(cmd, &o->context);
  cmd->add_option("-n", o->n, "number of samples")->check(AtLeast(1))->capture_default_str();
  cmd->add_option("--seed", o->seed, "sampling seed")->capture_default_str();
  cmd->add_option("--out", o->out, "CSV file (default: stdout)")->type_name("F.csv");
  cmd->callback([o, action] {
    *action = [o] {
      const inference::Certificate cert = inference::LoadCertificate(o->cert);
      // SampleEach gives Sample's rows (which depend on n through its proposal
      // batches, so n cannot be split into calls) one accepted batch at a time:
      // memory is flat in n, and the CSV is written as the rows come.
      ChunkedEmit out(o->out, cert.space.names());
      cert.MakePosterior().SampleEach(
          o->n, ContextFor(cert, o->context),
          inference::MakeGenerator(static_cast<uint64_t>(o->seed), 0, inference::Stream::kSampling),
          [&out](const at::Tensor& rows) { out.Append(rows); });
      out.Finish();
      return 0;
    };
  });
}

void AddLogProb(CLI::App* app, Action* action) {
  struct Options {
    std::string cert, theta, out;
    std::vector<double> context;
    bool normalize = false;
  };
  auto o = std::make_shared<Options>();
  CLI::App* cmd = app->add_subcommand("log-prob", "log q(theta | r*) of parameter rows (CSV)");
  cmd->add_option("CERT", o->cert, "certificate (.pt)")->required();
  cmd->add_option("--theta", o->theta,
                  "parameter rows, columns named as the certificate's parameters")
      ->type_name("F.csv")
      ->required();
  AddContext(cmd, &o->context);
  cmd->add_flag("--normalize", o->normalize, "divide by the mass inside the prior box (leakage)");
  cmd->add_option("--out", o->out, "CSV file (default: stdout)")->type_name("F.csv");
  cmd->callback([o, action] {
    *action = [o] {
      const inference::Certificate cert = inference::LoadCertificate(o->cert);
      // log q is per row, so chunks of rows give the numbers of one batch
      // (tests/test_cli.cc LogProbAndSampleStreamInChunks) in flat memory.
      io::CsvChunkReader reader(o->theta);
      io::CsvTable chunk;
      int64_t rows = reader.Next(kChunkRows, &chunk);
      at::Tensor theta = io::SelectColumns(chunk, cert.space.names(), o->theta).to(at::kFloat);
      const inference::Posterior posterior = cert.MakePosterior();
      const at::Tensor context = ContextFor(cert, o->context);
      ChunkedEmit out(o->out, {"log_prob"});
      while (true) {
        out.Append(posterior.LogProb(theta, context, o->normalize).unsqueeze(1));
        if (rows < kChunkRows) break;
        rows = reader.Next(kChunkRows, &chunk);
        if (rows == 0) break;
        theta = io::SelectColumns(chunk, cert.space.names(), o->theta).to(at::kFloat);
      }
      out.Finish();
      return 0;
    };
  });
}

void AddSimulate(CLI::App* app, Action* action) {
  struct Options {
    std::string target, theta, out, png, policy;
    int64_t seed = 0;
    CLI::Option* seed_option = nullptr;
  };
  auto o = std::make_shared<Options>();
  CLI::App* cmd = app->add_subcommand("simulate", "run a simulator on parameter rows (CSV)");
  cmd->add_option(
         "TARGET", o->target,
         "an experiment spec, or a simulator type with default options (a unique family prefix "
         "works: kitchen2d = kitchen2d_pour)")
      ->type_name("SPEC|TYPE")
      ->required();
  cmd->add_option("--theta", o->theta, "parameter rows")->type_name("F.csv")->required();
  cmd->add_option("--policy", o->policy, "TorchScript policy, for envs that take one")
      ->type_name("P.pt");
  o->seed_option =
      cmd->add_option("--seed", o->seed, "batch seed (default: the spec's seed, else 1)");
  cmd->add_option("--out", o->out, "CSV file (default: stdout)")->type_name("F.csv");
  cmd->add_option("--png", o->png, "kitchen2d_pour only: a picture of row 0's final state")
      ->type_name("F.png");
  cmd->callback([o, action] {
    *action = [o] {
      const io::CsvTable table = io::ReadCsv(o->theta);
      experiment::SimulateJob job = experiment::ResolveSimulateTarget(o->target, table, o->theta);
      if (!o->policy.empty()) {
        if (!std::filesystem::is_regular_file(o->policy))
          throw UsageError("--policy: file not found: " + o->policy);
        job.simulator.policy = std::filesystem::absolute(o->policy).string();
      }
      if (!o->png.empty()) {
        try {
          envs::RequestKitchen2dSnapshot(&job.simulator, o->png, 0);
        } catch (const std::invalid_argument&) {
          throw UsageError("--png is only for kitchen2d_pour");
        }
      }
      if (o->seed_option->count() > 0) job.seed = static_cast<uint64_t>(o->seed);
      const at::Tensor x = experiment::RunSimulateJob(job);
      Emit(o->out, experiment::ContextNames(x.size(1)), x);
      return 0;
    };
  });
}

void AddReport(CLI::App* app, Action* action) {
  auto run_dir = std::make_shared<std::string>();
  CLI::App* cmd = app->add_subcommand("report", "plots and summary.md of a run");
  cmd->add_option("RUN_DIR", *run_dir, "run directory")->required();
  cmd->callback([run_dir, action] {
    *action = [run_dir] {
      const auto r = experiment::WriteReport(*run_dir);
      for (const auto& img : r.images) std::cout << img << "\n";
      std::cout << *run_dir << "/summary.md\n";
      return 0;
    };
  });
}

void AddSelect(CLI::App* app, Action* action) {
  struct Options {
    std::vector<std::string> certs;
    std::string belief, criterion = "logprob";
    int64_t samples = 0, seed = 0;
    bool json = false;
    CLI::Option* samples_option = nullptr;
  };
  auto o = std::make_shared<Options>();
  CLI::App* cmd = app->add_subcommand("select", "choose the policy for an uncertain object");
  cmd->add_option("CERT", o->certs, "one certificate per policy")->required();
  cmd->add_option("--belief", o->belief, "belief over the object's parameters")
      ->type_name("BELIEF.yaml")
      ->required();
  cmd->add_option("--criterion", o->criterion, "logprob | success")->capture_default_str();
  o->samples_option = cmd->add_option("--samples", o->samples,
                                      "belief samples (default: the belief file's, else 1000)")
                          ->check(AtLeast(1));
  cmd->add_option("--seed", o->seed, "belief sampling seed")->capture_default_str();
  cmd->add_flag("--json", o->json, "print one JSON object instead of the table");
  cmd->callback([o, action] {
    *action = [o] {
      int64_t samples = 0;
      const selection::Belief belief = selection::LoadBelief(o->belief, &samples);
      if (o->samples_option->count() > 0) samples = o->samples;
      if (samples < 1) throw UsageError("--samples must be >= 1");
      selection::Criterion criterion = selection::Criterion::kLogProb;
      try {
        criterion = selection::ParseCriterion(o->criterion);
      } catch (const std::invalid_argument& e) {
        throw UsageError(std::string("--criterion: ") + e.what());
      }
      std::vector<selection::Candidate> candidates;
      for (const std::string& path : o->certs) {
        candidates.push_back(
            {std::filesystem::path(path).stem().string(), inference::LoadCertificate(path)});
      }
      // The belief is truncated to the box of the first certificate, per name.
      at::Tensor theta;
      try {
        theta = belief.SampleInBox(samples, candidates.front().certificate.space,
                                   static_cast<uint64_t>(o->seed), o->certs.front());
      } catch (const std::invalid_argument& e) {
        throw UsageError(e.what());
      }
      const selection::Selection s = selection::Select(candidates, theta, belief.names, criterion);
      std::cout << (o->json ? selection::FormatSelectionJson(s)
                            : selection::FormatSelectionTable(s));
      return 0;
    };
  });
}

void AddExplain(CLI::App* app, Action* action) {
  struct Options {
    std::string cert, out, plot;
    int64_t bins = 10, samples = 5000, seed = 0;
  };
  auto o = std::make_shared<Options>();
  CLI::App* cmd = app->add_subcommand(
      "explain", "most and least favourable regions of each parameter under r*");
  cmd->add_option("CERT", o->cert, "certificate (.pt)")->required();
  cmd->add_option("--bins", o->bins, "bins per parameter")
      ->check(AtLeast(2))
      ->capture_default_str();
  cmd->add_option("--samples", o->samples, "posterior samples")
      ->check(AtLeast(1))
      ->capture_default_str();
  cmd->add_option("--seed", o->seed, "sampling seed")->capture_default_str();
  cmd->add_option("--out", o->out, "the regions as CSV")->type_name("F.csv");
  cmd->add_option("--plot", o->plot, "a bar chart (needs /usr/bin/python3 with matplotlib)")
      ->type_name("F.png");
  cmd->callback([o, action] {
    *action = [o] {
      const inference::Certificate cert = inference::LoadCertificate(o->cert);
      const auto regions =
          selection::ExplainCertificate(cert, o->samples, o->bins, static_cast<uint64_t>(o->seed));
      std::cout << selection::FormatRegions(regions, cert.calibration.prior_success_rate);
      const std::string csv = selection::RegionsCsv(regions);
      std::string csv_path = o->out;
      if (!o->plot.empty() && csv_path.empty()) csv_path = o->plot + ".csv";
      if (!csv_path.empty()) util::AtomicWriteText(csv_path, csv);
      if (!o->plot.empty()) {
        const util::PythonToolRun drawn =
            util::RunPythonTool("plot_regions.py", {csv_path, o->plot});
        if (!drawn.ok) {
          std::cerr << drawn.problem << "\n";  // the script's own say, then our one line
          throw std::runtime_error("cannot draw " + o->plot + " (" +
                                   util::PythonToolPath("plot_regions.py") + ")");
        }
        std::cerr << "wrote " << o->plot << "\n";
      }
      return 0;
    };
  });
}

void AddSelectExperiment(CLI::App* app, Action* action) {
  struct Options {
    std::string spec;
    std::vector<std::string> overrides;
  };
  auto o = std::make_shared<Options>();
  CLI::App* cmd = app->add_subcommand("select-experiment", "the paper's task-selection experiment");
  cmd->add_option("SPEC", o->spec, "task-selection spec (YAML)")->required();
  AddOverrides(cmd, &o->overrides);
  AddRankOptions(cmd);
  cmd->callback([o, action] {
    *action = [o] {
      // Under mpirun, ranks 1..K-1 run their share of the certificates, then serve.
      if (dist::Rank() != 0) {
        return experiment::ServeTaskSelectionRanks(
            experiment::LoadTaskSelectionSpec(o->spec, o->overrides));
      }
      const experiment::TaskSelectionOutcome out =
          experiment::RunTaskSelection(experiment::LoadTaskSelectionSpec(o->spec, o->overrides));
      std::cout << out.table << "\n" << out.csv_path << "\n" << out.table_path << "\n";
      if (!out.plot_path.empty()) std::cout << out.plot_path << "\n";
      return 0;
    };
  });
}

void AddHer(CLI::App* app, Action* action) {
  struct Options {
    std::string spec;
    std::vector<std::string> overrides;
    bool fresh = false;
  };
  auto o = std::make_shared<Options>();
  CLI::App* her = app->add_subcommand("her", "DDPG+HER on a Fetch task");
  her->require_subcommand(1);
  CLI::App* cmd =
      her->add_subcommand("train", "train; resumes from the spec's training_dir unless --fresh");
  cmd->add_option("SPEC", o->spec, "HER spec (YAML)")->required();
  AddOverrides(cmd, &o->overrides);
  cmd->add_flag("--fresh", o->fresh, "start over instead of resuming");
  cmd->callback([o, action] {
    *action = [o] {
      const rl::HerConfig config = experiment::LoadHerSpec(o->spec, o->overrides);
      const rl::TrainResult r = rl::HerTrainer(config).Train(o->fresh);
      if (!ivpost::dist::IsRoot()) return 0;  // over MPI ranks, rank 0 reports
      if (!r.history.empty()) {
        const rl::EpochRecord& last = r.history.back();
        std::cout << "epochs " << last.epoch << ", env steps " << last.env_steps
                  << ", evaluation success " << last.success_rate << ", wall " << last.wall_s
                  << " s\n";
      }
      if (!r.policy_path.empty()) {
        std::cout << "policy " << r.policy_path;
        if (r.final_success >= 0) {
          std::cout << ": success " << r.final_success << " over " << config.final_eval_episodes
                    << " episodes";
        }
        std::cout << "\n";
      }
      return 0;
    };
  });
}

void AddPolicy(CLI::App* app, Action* action) {
  struct Options {
    std::string policy, task, model;
    int64_t episodes = 1000, seed = 0, workers = 2;
    bool json = false;
  };
  auto o = std::make_shared<Options>();
  CLI::App* policy = app->add_subcommand("policy", "TorchScript policies");
  policy->require_subcommand(1);
  CLI::App* cmd =
      policy->add_subcommand("eval", "success rate of a TorchScript policy on a Fetch task");
  cmd->add_option("POLICY", o->policy, "TorchScript policy (.pt)")->required();
  cmd->add_option("--task", o->task, "reach | push | pickplace")->required();
  cmd->add_option("--episodes", o->episodes, "evaluation episodes")
      ->check(AtLeast(1))
      ->capture_default_str();
  cmd->add_option("--seed", o->seed, "episode seed")->capture_default_str();
  cmd->add_option("--workers", o->workers, "worker threads")
      ->check(ThreadCount())
      ->capture_default_str();
  cmd->add_option("--model", o->model, "MJCF model (default: the Fetch tabletop)")
      ->type_name("MJCF");
  cmd->add_flag("--json", o->json, "print one JSON object");
  cmd->callback([o, action] {
    *action = [o] {
      envs::fetch::Task task;
      try {
        task = envs::fetch::ParseTask(o->task);
      } catch (const std::invalid_argument& e) {
        throw UsageError(std::string("--task: ") + e.what());
      }
      const rl::PolicyEvalResult r = rl::EvaluatePolicyFile(
          o->policy, task, o->episodes, static_cast<uint64_t>(o->seed), o->workers, o->model);
      const util::Interval ci = util::WilsonInterval(r.success_rate, r.episodes);
      if (o->json) {
        const io::Json out = {{"policy", o->policy},
                              {"task", envs::fetch::TaskName(task)},
                              {"episodes", r.episodes},
                              {"successes", r.successes},
                              {"success_rate", r.success_rate},
                              {"ci95", {ci.low, ci.high}},
                              {"diverged", r.diverged},
                              {"lifted_goals", r.lifted_episodes},
                              {"lifted_successes", r.lifted_successes},
                              {"seed", o->seed},
                              {"seconds", r.seconds}};
        std::cout << io::JsonLine(out) << "\n";
      } else {
        std::cout << o->policy << " on " << envs::fetch::TaskName(task) << ": success "
                  << r.success_rate << " (" << r.successes << "/" << r.episodes << ", 95% CI "
                  << ci.low << ".." << ci.high << "), diverged " << r.diverged << ", " << r.seconds
                  << " s\n";
        // Goals above the table need a lift: a pick-and-place policy stuck at
        // pushing succeeds on the table goals only (half the goals are in the
        // air: openai/gym, `gym/envs/robotics/fetch_env.py`, _sample_goal,
        // target_in_the_air with probability 0.5).
        if (r.lifted_episodes > 0) {
          std::cout << "  goals above the table (need a lift): " << r.lifted_successes << "/"
                    << r.lifted_episodes << "; on the table: " << r.successes - r.lifted_successes
                    << "/" << r.episodes - r.lifted_episodes << "\n";
        }
      }
      return 0;
    };
  });
}

void AddExportCert(CLI::App* app, Action* action) {
  struct Options {
    std::string cert, out;
  };
  auto o = std::make_shared<Options>();
  CLI::App* cmd = app->add_subcommand(
      "export-cert",
      "the certificate as a self-contained TorchScript module (docs/certificates.md)");
  cmd->add_option("CERT", o->cert, "certificate (.pt)")->required();
  cmd->add_option("OUT", o->out, "TorchScript file")->type_name("OUT.pt")->required();
  cmd->callback([o, action] {
    *action = [o] {
      inference::ExportCertificate(inference::LoadCertificate(o->cert), o->out);
      std::cerr << "wrote " << o->out << "\n";
      return 0;
    };
  });
}

void AddBench(CLI::App* app, Action* action) {
  CLI::App* bench =
      app->add_subcommand("bench", "benchmarks (figures are printed, never asserted)");
  bench->require_subcommand(1);
  AddBenchApt(bench, action);
  AddBenchPour(bench, action);
  AddBenchHer(bench, action);
  AddBenchRollout(bench, action);
  AddBenchMpi(bench, action);         // cli/bench_mpi.cc
  AddBenchEstimators(bench, action);  // cli/bench_estimators.cc
}

/// "bench apt": the chain of subcommands the parser reached (empty: none).
/// The deepest subcommand the parser reached (`app` itself if none); its
/// path ("bench apt", empty for none) in *path.
CLI::App* LeafCommand(CLI::App* app, std::string* path) {
  path->clear();
  CLI::App* at = app;
  while (true) {
    const auto subs = at->get_subcommands();
    if (subs.empty()) break;
    at = subs.front();
    *path += (path->empty() ? "" : " ") + at->get_name();
  }
  return at;
}

/// A parse error in the words ivpost has always used where it had some: a
/// missing or extra argument names what the command needs, an unknown option
/// is "unknown option '--x'". Otherwise CLI11's own message.
std::string UsageMessage(const CLI::ParseError& e, CLI::App* leaf, const std::string& path) {
  static const std::map<std::string, std::string> kNeeds = {
      {"validate", "validate needs exactly one SPEC"},
      {"sample", "sample needs exactly one CERT"},
      {"log-prob", "log-prob needs CERT and --theta F.csv"},
      {"simulate", "simulate needs SPEC|TYPE and --theta F.csv"},
      {"report", "report needs exactly one RUN_DIR"},
      {"select", "select needs CERT... and --belief BELIEF.yaml"},
      {"explain", "explain needs exactly one CERT"},
      {"select-experiment", "select-experiment needs exactly one SPEC"},
      {"her train", "her train needs exactly one SPEC"},
      {"policy eval", "policy eval needs POLICY and --task"},
      {"export-cert", "export-cert needs CERT and OUT.pt"},
      {"upgrade", "upgrade needs FILE..."},
      {"run", "run needs exactly one SPEC"}};
  const auto needs = kNeeds.find(path);
  if (dynamic_cast<const CLI::ExtrasError*>(&e) != nullptr) {
    const std::vector<std::string> rest = leaf->remaining();
    const bool option =
        !rest.empty() && rest[0].size() > 1 && rest[0][0] == '-' &&
        !(std::isdigit(static_cast<unsigned char>(rest[0][1])) || rest[0][1] == '.');
    if (option) return "unknown option '" + rest[0] + "'";
    if (needs != kNeeds.end()) return needs->second;
  }
  if (dynamic_cast<const CLI::RequiredError*>(&e) != nullptr && needs != kNeeds.end())
    return needs->second;
  return e.what();
}

}  // namespace
}  // namespace ivpost::cli

int main(int argc, char** argv) {
  // First, while this is the only thread: SIGINT and SIGTERM stop the children,
  // say what is saved and exit 130 or 143 (util/signals.h).
  ivpost::util::StartInterruptWatcher("ivpost");
  // Flow training allocates many ~400 KB tensors per step; above glibc's mmap
  // threshold each one is a fresh mmap with page faults. Keeping them on the
  // heap made atomic APT epochs ~30% faster here (ivpost bench apt).
  mallopt(M_MMAP_THRESHOLD, 1 << 30);
  mallopt(M_TRIM_THRESHOLD, 1 << 30);
  mallopt(M_TOP_PAD, 256 << 20);

  using namespace ivpost::cli;
  CLI::App app{"IV-Posterior: policy certificates by sequential neural posterior estimation",
               "ivpost"};
  app.set_version_flag("--version", VersionText,
                       "print the version of ivpost and its libraries and exit");
  app.require_subcommand(1);
  Action action;
  AddRun(&app, &action);
  AddValidate(&app, &action);
  AddSample(&app, &action);
  AddLogProb(&app, &action);
  AddExportCert(&app, &action);
  AddSimulate(&app, &action);
  AddReport(&app, &action);
  AddSelect(&app, &action);
  AddExplain(&app, &action);
  AddSelectExperiment(&app, &action);
  AddHer(&app, &action);
  AddPolicy(&app, &action);
  AddBench(&app, &action);
  AddUpgrade(&app, &action);   // cli/upgrade.cc
  AddCompare(&app, &action);   // cli/compare.cc
  AddRuns(&app, &action);      // cli/runs.cc
  AddDiagnose(&app, &action);  // cli/diagnose.cc
  AddC2st(&app, &action);      // cli/c2st.cc
  app.footer(
      "Run 'ivpost COMMAND --help' for a command's options.");  // after the commands: not inherited

  if (argc < 2) {
    std::cerr << app.help();
    return 2;
  }
  if (std::string(argv[1]) == "help") {
    std::cout << app.help();
    return 0;
  }
  try {
    app.parse(argc, argv);
  } catch (const CLI::Success& e) {  // --help, --version
    return app.exit(e);
  } catch (const CLI::ParseError& e) {
    std::string path;
    CLI::App* leaf = LeafCommand(&app, &path);
    if (path.empty() && argv[1][0] != '-') {
      std::cerr << "ivpost: unknown command '" << argv[1] << "' (ivpost --help lists them)\n";
    } else {
      std::cerr << "ivpost" << (path.empty() ? "" : " " + path) << ": "
                << UsageMessage(e, leaf, path) << "\n";
    }
    return 2;
  }
  std::string path;
  LeafCommand(&app, &path);
  // Data errors keep their old prefix, the first word of the command.
  const std::string command = path.substr(0, path.find(' '));
  // Under mpirun or srun (docs/distributed.md): the commands that spread over
  // ranks start MPI; the others refuse to run K times side by side.
  static const std::set<std::string> kOverRanks = {"run", "her train", "select-experiment",
                                                   "bench mpi"};
  if (ivpost::dist::LaunchedSize() > 1 && kOverRanks.count(path) == 0) {
    std::cerr
        << "ivpost " << path << ": runs in one process; start it without mpirun (the "
        << "commands that run over MPI ranks: run, her train, select-experiment, bench mpi)\n";
    return 2;
  }
  if (kOverRanks.count(path) != 0) {
    try {
      ivpost::dist::Init(&argc, &argv);
    } catch (const std::exception& e) {
      std::cerr << "ivpost " << path << ": " << e.what() << "\n";
      return 2;
    }
  }
  ivpost::io::SetupLogging();
  // An error caused by an interrupt (a simulator the watcher stopped) is not
  // reported: ParkIfInterrupted waits for the watcher to end the process.
  int code = 0;
  // Ranks 1..K-1 of the commands whose simulations spread over ranks only
  // simulate; rank 0 runs the command (docs/distributed.md). select-experiment's
  // first run their share of the certificates (its action calls
  // ServeTaskSelectionRanks).
  // The others (her train) run in lockstep: every rank in each collective.
  const bool dispensing = path == "run" || path == "select-experiment" || path == "bench mpi";
  const bool serving = ivpost::dist::Size() > 1 && ivpost::dist::Rank() != 0 && dispensing;
  if (serving && (path == "run" || path == "bench mpi")) {
    ivpost::util::SetInterruptSilent(true);  // rank 0's line says what is saved
    spdlog::set_level(spdlog::level::warn);  // rank 0 logs the run
  }
  try {
    // select-experiment's action serves itself, after its share of the certificates.
    code = serving && path != "select-experiment" ? ivpost::experiment::ServeExperimentRanks()
                                                  : action();
  } catch (const UsageError& e) {
    ivpost::util::ParkIfInterrupted();
    std::cerr << "ivpost " << path << ": " << e.what() << "\n";
    code = 2;
  } catch (const c10::Error& e) {
    ivpost::util::ParkIfInterrupted();
    std::cerr << "ivpost " << command << ": " << e.what_without_backtrace() << "\n";
    code = 1;
  } catch (const std::exception& e) {
    ivpost::util::ParkIfInterrupted();
    std::cerr << "ivpost " << command << ": " << e.what() << "\n";
    code = 1;
  }
  ivpost::util::FinishInterruptHandling();
  if (ivpost::dist::Active()) {
    // Rank 0 releases the serving ranks, done or failed. A rank that failed
    // while others wait for it, or serving ranks that do not answer, would
    // leave the job waiting: then every rank ends now (after the line above).
    // A lockstep command has no serving ranks to release.
    const bool released = !dispensing || ivpost::inference::ReleaseServingRanks();
    if (!released || (code != 0 && (serving || !dispensing) && ivpost::dist::Size() > 1)) {
      // MPI_Abort ends this rank with SIGTERM too: the line above is the last word.
      ivpost::util::SetInterruptSilent(true);
      ivpost::dist::Abort(code != 0 ? code : 1);
    }
    ivpost::dist::Finalize();
  }
  return code;
}
