// The ivpost command: thin argument parsing over the library (no logic a test
// would want to reach lives here).
#include "ivpost/cli/commands.h"

#include "ivpost/envs/kitchen2d/kitchen2d_options.h"
#include "ivpost/envs/registry.h"
#include "ivpost/experiment/her_spec.h"
#include "ivpost/experiment/report.h"
#include "ivpost/experiment/run.h"
#include "ivpost/experiment/spec.h"
#include "ivpost/experiment/task_selection.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/inference/certificate_export.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/io/csv.h"
#include "ivpost/io/log.h"
#include "ivpost/rl/evaluate.h"
#include "ivpost/rl/her_trainer.h"
#include "ivpost/selection/explain.h"
#include "ivpost/selection/selection.h"
#include "ivpost/util/atomic_file.h"

#include <ATen/Parallel.h>
#include <malloc.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <iostream>
#include <map>
#include <set>
#include <sstream>
#include <stdexcept>

namespace ivpost::cli {
namespace {

/// Bad command-line usage (exit 2), as opposed to bad input data (exit 1).
struct UsageError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

struct Parsed {
  std::vector<std::string> positional;
  std::map<std::string, std::vector<std::string>> values;
  std::set<std::string> flags;
  bool has(const std::string& k) const { return values.count(k) || flags.count(k); }
  std::string get(const std::string& k, const std::string& fallback = "") const {
    auto it = values.find(k);
    return it == values.end() ? fallback : it->second.back();
  }
};

// `with_value` options take the next argument; `flags` take none.
Parsed Parse(const Args& args, const std::set<std::string>& with_value,
             const std::set<std::string>& flags) {
  Parsed p;
  for (size_t i = 0; i < args.size(); ++i) {
    const std::string& a = args[i];
    if (a.size() > 1 && a[0] == '-' && !(a.size() > 1 && (std::isdigit(a[1]) || a[1] == '.'))) {
      if (with_value.count(a)) {
        if (i + 1 >= args.size()) throw UsageError(a + " needs a value");
        p.values[a].push_back(args[++i]);
      } else if (flags.count(a)) {
        p.flags.insert(a);
      } else {
        throw UsageError("unknown option '" + a + "'");
      }
    } else {
      p.positional.push_back(a);
    }
  }
  return p;
}

int64_t ParseInt(const std::string& text, const std::string& what) {
  try {
    size_t used = 0;
    const long long v = std::stoll(text, &used);
    if (used == text.size()) return v;
  } catch (const std::exception&) {
  }
  throw UsageError(what + ": expected an integer, got '" + text + "'");
}

std::vector<double> ParseNumbers(const std::string& text, const std::string& what) {
  std::vector<double> out;
  std::stringstream ss(text);
  std::string item;
  while (std::getline(ss, item, ',')) {
    try {
      size_t used = 0;
      out.push_back(std::stod(item, &used));
      if (used != item.size()) throw std::invalid_argument(item);
    } catch (const std::exception&) {
      throw UsageError(what + ": cannot parse '" + item + "' as a number");
    }
  }
  if (out.empty()) throw UsageError(what + ": no values");
  return out;
}

void Emit(const std::string& out_path, const std::vector<std::string>& header, const at::Tensor& t) {
  if (out_path.empty() || out_path == "-") {
    std::cout << io::FormatCsv(header, t);
  } else {
    io::WriteCsv(out_path, header, t);
    std::cerr << "wrote " << t.size(0) << " rows to " << out_path << "\n";
  }
}

at::Tensor ContextFor(const Certificate& cert, const Parsed& p) {
  if (!p.has("--context")) return cert.condition_tensor();
  const std::vector<double> v = ParseNumbers(p.get("--context"), "--context");
  if (static_cast<int64_t>(v.size()) != cert.flow_options.context_features()) {
    throw UsageError("--context: the certificate takes " +
                     std::to_string(cert.flow_options.context_features()) + " values, got " +
                     std::to_string(v.size()));
  }
  return at::tensor(v, at::kDouble).to(at::kFloat);
}

int Usage() {
  std::cerr << "usage: ivpost <command> ...\n"
               "  run SPEC [--set key.path=value ...] [--out RUN_DIR]   run an experiment\n"
               "  run --resume RUN_DIR                                  continue a stopped run\n"
               "  validate SPEC [--set key.path=value ...]              check a spec (experiment, her, selection), run nothing\n"
               "  sample CERT [--context V[,V...]] [-n N] [--seed S] [--out F.csv]\n"
               "  log-prob CERT --theta F.csv [--context V[,V...]] [--normalize] [--out F.csv]\n"
               "  export-cert CERT OUT.pt                               self-contained TorchScript certificate\n"
               "  simulate SPEC|TYPE --theta F.csv [--policy P.pt] [--seed S] [--out F.csv] [--png F.png]\n"
               "                       (TYPE may be a unique family prefix: kitchen2d = kitchen2d_pour;\n"
               "                        --png: kitchen2d's final state of row 0)\n"
               "  report RUN_DIR                                        plots and summary.md\n"
               "  select CERT... --belief BELIEF.yaml [--criterion logprob|success] [--samples N] [--seed S] [--json]\n"
               "                       choose the policy for an uncertain object\n"
               "  explain CERT [--bins 10] [--samples 5000] [--out F.csv] [--plot F.png]\n"
               "                       most and least favourable regions of each parameter under r*\n"
               "  select-experiment SPEC [--set key.path=value ...]    the paper's task-selection experiment\n"
               "  her train SPEC [--set key.path=value ...] [--fresh]  DDPG+HER on a Fetch task; resumes\n"
               "                       from the spec's training_dir unless --fresh\n"
               "  policy eval POLICY.pt --task reach|push|pickplace [--episodes N] [--seed S] [--workers W]\n"
               "                       [--model MJCF] [--json]        success rate of a TorchScript policy\n"
               "  bench apt [--threads 1,2] [--rows N] [--epochs E]\n"
               "  bench pour [--n N | --compare K] [--seed S] [--workers W]   Kitchen2D pour cost, fast vs literal\n"
               "  bench her [--batch 256,2048] [--threads 1,2]         DDPG update cost, Fetch env steps/s\n";
  return 2;
}

}  // namespace

int Run(const Args& args) {
  const Parsed p = Parse(args, {"--set", "--out", "--resume"}, {});
  if (p.has("--resume")) {
    if (!p.positional.empty() || p.has("--set")) throw UsageError("--resume takes only RUN_DIR");
    const auto out = experiment::ResumeExperiment(p.get("--resume"));
    std::cout << out.run_dir << "\n";
    return 0;
  }
  if (p.positional.size() != 1) throw UsageError("run needs exactly one SPEC");
  const auto spec = experiment::LoadSpec(p.positional[0], p.values.count("--set") ? p.values.at("--set") : Args{});
  const auto out = experiment::RunExperiment(spec, p.get("--out"));
  std::cout << out.run_dir << "\n";
  return 0;
}

int Validate(const Args& args) {
  const Parsed p = Parse(args, {"--set"}, {});
  if (p.positional.size() != 1) throw UsageError("validate needs exactly one SPEC");
  const Args overrides = p.values.count("--set") ? p.values.at("--set") : Args{};
  switch (experiment::DetectSpecKind(p.positional[0])) {
    case experiment::SpecKind::kTaskSelection: {
      const auto t = experiment::LoadTaskSelectionSpec(p.positional[0], overrides);
      std::cout << p.positional[0] << ": ok (task selection " << t.name << ": " << t.policies.size() << " policies, "
                << t.subsets.size() << " subsets, " << t.trials << " trials)\n";
      return 0;
    }
    case experiment::SpecKind::kHerTraining: {
      const auto h = experiment::LoadHerSpec(p.positional[0], overrides);
      std::cout << p.positional[0] << ": ok (HER training " << h.name << ": task " << envs::fetch::TaskName(h.task)
                << ", " << h.her.epochs << " epochs, training dir " << h.training_dir << ")\n";
      return 0;
    }
    case experiment::SpecKind::kExperiment:
      break;
  }
  const auto spec = experiment::LoadSpec(p.positional[0], overrides);
  std::cout << p.positional[0] << ": ok (" << spec.name << ": " << spec.parameters.size()
            << " parameters, simulator " << spec.simulator.type << ", " << spec.inference.rounds
            << " rounds x " << spec.inference.simulations_per_round << " simulations)\n";
  return 0;
}

int Sample(const Args& args) {
  const Parsed p = Parse(args, {"--context", "-n", "--seed", "--out"}, {});
  if (p.positional.size() != 1) throw UsageError("sample needs exactly one CERT");
  const Certificate cert = LoadCertificate(p.positional[0]);
  const int64_t n = ParseInt(p.get("-n", "1000"), "-n");
  if (n < 1) throw UsageError("-n must be >= 1");
  const uint64_t seed = static_cast<uint64_t>(ParseInt(p.get("--seed", "0"), "--seed"));
  const at::Tensor samples = cert.MakePosterior().Sample(
      n, ContextFor(cert, p), MakeGenerator(seed, 0, Stream::kSampling));
  Emit(p.get("--out"), cert.space.names(), samples);
  return 0;
}

int LogProb(const Args& args) {
  const Parsed p = Parse(args, {"--context", "--theta", "--out"}, {"--normalize"});
  if (p.positional.size() != 1 || !p.has("--theta")) throw UsageError("log-prob needs CERT and --theta F.csv");
  const Certificate cert = LoadCertificate(p.positional[0]);
  const std::string theta_path = p.get("--theta");
  const io::CsvTable table = io::ReadCsv(theta_path);
  const at::Tensor theta = io::SelectColumns(table, cert.space.names(), theta_path).to(at::kFloat);
  const at::Tensor lp = cert.MakePosterior().LogProb(theta, ContextFor(cert, p), p.has("--normalize"));
  Emit(p.get("--out"), {"log_prob"}, lp.unsqueeze(1));
  return 0;
}

int Simulate(const Args& args) {
  const Parsed p = Parse(args, {"--theta", "--seed", "--out", "--png", "--policy"}, {});
  if (p.positional.size() != 1 || !p.has("--theta")) throw UsageError("simulate needs SPEC|TYPE and --theta F.csv");
  const std::string theta_path = p.get("--theta");
  const io::CsvTable table = io::ReadCsv(theta_path);
  envs::SimulatorSpec sim_spec;
  std::string spec_dir = ".";
  at::Tensor theta;
  uint64_t seed = 1;
  const std::string target = p.positional[0];
  if (std::filesystem::is_regular_file(target)) {
    const auto spec = experiment::LoadSpec(target);
    sim_spec = spec.simulator;
    spec_dir = std::filesystem::absolute(target).parent_path().string();
    std::vector<std::string> names;
    for (const auto& q : spec.parameters) names.push_back(q.name);
    theta = io::SelectColumns(table, names, theta_path);
    seed = spec.seed;
  } else {
    sim_spec.type = target;  // an env type with its default options
    // A family name stands for its only registered type ("kitchen2d" -> "kitchen2d_pour").
    const std::vector<std::string> types = envs::SimulatorTypes();
    if (std::find(types.begin(), types.end(), target) == types.end()) {
      std::vector<std::string> family;
      for (const auto& t : types) {
        if (t.rfind(target + "_", 0) == 0) family.push_back(t);
      }
      if (family.size() == 1) sim_spec.type = family[0];
    }
    theta = table.values;
    // With a bare type the CSV header names the parameters (fetchbox maps
    // columns by name) and --policy gives the policy file.
    sim_spec.parameter_names = table.header;
  }
  if (p.has("--policy")) {
    const std::string policy = p.get("--policy");
    if (!std::filesystem::is_regular_file(policy)) throw UsageError("--policy: file not found: " + policy);
    sim_spec.policy = std::filesystem::absolute(policy).string();
  }
  if (p.has("--png")) {
    // The env-specific snapshot hook (envs::Kitchen2dSpec::snapshot_png), row 0.
    if (sim_spec.type != "kitchen2d_pour") throw UsageError("--png is only for kitchen2d_pour");
    sim_spec.mutable_options<envs::Kitchen2dSpec>().snapshot_png = p.get("--png");
    sim_spec.mutable_options<envs::Kitchen2dSpec>().snapshot_row = 0;
  }
  if (p.has("--seed")) seed = static_cast<uint64_t>(ParseInt(p.get("--seed"), "--seed"));
  auto sim = envs::MakeSimulator(sim_spec, theta.size(1), spec_dir);
  BatchInfo batch;
  batch.seed = seed;
  const at::Tensor x = sim->simulate(theta.to(at::kFloat), batch);
  Emit(p.get("--out"), experiment::ContextNames(x.size(1)), x);
  return 0;
}

int Report(const Args& args) {
  const Parsed p = Parse(args, {}, {});
  if (p.positional.size() != 1) throw UsageError("report needs exactly one RUN_DIR");
  const auto r = experiment::WriteReport(p.positional[0]);
  for (const auto& img : r.images) std::cout << img << "\n";
  std::cout << p.positional[0] << "/summary.md\n";
  return 0;
}

int Select(const Args& args) {
  const Parsed p = Parse(args, {"--belief", "--samples", "--seed", "--criterion"}, {"--json"});
  if (p.positional.empty() || !p.has("--belief")) throw UsageError("select needs CERT... and --belief BELIEF.yaml");
  int64_t samples = 0;
  const selection::Belief belief = selection::LoadBelief(p.get("--belief"), &samples);
  if (p.has("--samples")) samples = ParseInt(p.get("--samples"), "--samples");
  if (samples < 1) throw UsageError("--samples must be >= 1");
  selection::Criterion criterion = selection::Criterion::kLogProb;
  if (p.has("--criterion")) {
    try {
      criterion = selection::ParseCriterion(p.get("--criterion"));
    } catch (const std::invalid_argument& e) {
      throw UsageError(std::string("--criterion: ") + e.what());
    }
  }
  std::vector<selection::Candidate> candidates;
  for (const std::string& path : p.positional) {
    candidates.push_back({std::filesystem::path(path).stem().string(), LoadCertificate(path)});
  }
  // The belief is truncated to the box of the first certificate, per name.
  const ParameterSpace& box = candidates.front().certificate.space;
  std::vector<double> low, high;
  for (const std::string& name : belief.names) {
    const auto& names = box.names();
    auto it = std::find(names.begin(), names.end(), name);
    if (it == names.end()) throw UsageError("belief parameter '" + name + "' is not a parameter of " + p.positional[0]);
    low.push_back(box.low()[it - names.begin()]);
    high.push_back(box.high()[it - names.begin()]);
  }
  const at::Tensor theta = belief.Sample(samples, low, high, static_cast<uint64_t>(ParseInt(p.get("--seed", "0"), "--seed")));
  const selection::Selection s = selection::Select(candidates, theta, belief.names, criterion);
  std::cout << (p.has("--json") ? selection::FormatSelectionJson(s) : selection::FormatSelectionTable(s));
  return 0;
}

int Explain(const Args& args) {
  const Parsed p = Parse(args, {"--bins", "--samples", "--seed", "--out", "--plot"}, {});
  if (p.positional.size() != 1) throw UsageError("explain needs exactly one CERT");
  const int64_t bins = ParseInt(p.get("--bins", "10"), "--bins");
  const int64_t samples = ParseInt(p.get("--samples", "5000"), "--samples");
  if (bins < 2 || samples < 1) throw UsageError("--bins must be >= 2 and --samples >= 1");
  const Certificate cert = LoadCertificate(p.positional[0]);
  const auto regions = selection::ExplainCertificate(cert, samples, bins,
                                                     static_cast<uint64_t>(ParseInt(p.get("--seed", "0"), "--seed")));
  std::cout << selection::FormatRegions(regions, cert.calibration.prior_success_rate);
  const std::string csv = selection::RegionsCsv(regions);
  std::string csv_path = p.get("--out");
  if (p.has("--plot") && csv_path.empty()) csv_path = p.get("--plot") + ".csv";
  if (!csv_path.empty()) util::AtomicWriteText(csv_path, csv);
  if (p.has("--plot")) {
    const std::string script = (std::filesystem::path(experiment::ToolsDir()) / "plot_regions.py").string();
    const std::string cmd = "/usr/bin/python3 '" + script + "' '" + csv_path + "' '" + p.get("--plot") + "' >/dev/null";
    if (std::system(cmd.c_str()) != 0) throw std::runtime_error("cannot draw " + p.get("--plot") + " (" + script + ")");
    std::cerr << "wrote " << p.get("--plot") << "\n";
  }
  return 0;
}

int SelectExperiment(const Args& args) {
  const Parsed p = Parse(args, {"--set"}, {});
  if (p.positional.size() != 1) throw UsageError("select-experiment needs exactly one SPEC");
  std::vector<std::string> overrides;
  if (auto it = p.values.find("--set"); it != p.values.end()) overrides = it->second;
  const experiment::TaskSelectionOutcome out =
      experiment::RunTaskSelection(experiment::LoadTaskSelectionSpec(p.positional[0], overrides));
  std::cout << out.table << "\n" << out.csv_path << "\n" << out.table_path << "\n";
  if (!out.plot_path.empty()) std::cout << out.plot_path << "\n";
  return 0;
}

int Her(const Args& args) {
  if (args.empty() || args[0] != "train") throw UsageError("expected 'her train SPEC'");
  const Parsed p = Parse(Args(args.begin() + 1, args.end()), {"--set"}, {"--fresh"});
  if (p.positional.size() != 1) throw UsageError("her train needs exactly one SPEC");
  std::vector<std::string> overrides;
  if (auto it = p.values.find("--set"); it != p.values.end()) overrides = it->second;
  const rl::HerConfig config = experiment::LoadHerSpec(p.positional[0], overrides);
  const rl::TrainResult r = rl::HerTrainer(config).Train(p.has("--fresh"));
  if (!r.history.empty()) {
    const rl::EpochRecord& last = r.history.back();
    std::cout << "epochs " << last.epoch << ", env steps " << last.env_steps << ", evaluation success "
              << last.success_rate << ", wall " << last.wall_s << " s\n";
  }
  if (!r.policy_path.empty()) {
    std::cout << "policy " << r.policy_path;
    if (r.final_success >= 0) std::cout << ": success " << r.final_success << " over " << config.final_eval_episodes
                                        << " episodes";
    std::cout << "\n";
  }
  return 0;
}

int PolicyCmd(const Args& args) {
  if (args.empty() || args[0] != "eval") throw UsageError("expected 'policy eval POLICY --task T'");
  const Parsed p = Parse(Args(args.begin() + 1, args.end()), {"--task", "--episodes", "--seed", "--workers", "--model"},
                         {"--json"});
  if (p.positional.size() != 1 || !p.has("--task")) throw UsageError("policy eval needs POLICY and --task");
  envs::fetch::Task task;
  try {
    task = envs::fetch::ParseTask(p.get("--task"));
  } catch (const std::invalid_argument& e) {
    throw UsageError(std::string("--task: ") + e.what());
  }
  const int64_t episodes = ParseInt(p.get("--episodes", "1000"), "--episodes");
  const int64_t workers = ParseInt(p.get("--workers", "2"), "--workers");
  const int64_t seed = ParseInt(p.get("--seed", "0"), "--seed");
  if (episodes < 1) throw UsageError("--episodes must be >= 1");
  if (workers < 1) throw UsageError("--workers must be >= 1");
  const rl::PolicyEvalResult r = rl::EvaluatePolicyFile(p.positional[0], task, episodes,
                                                        static_cast<uint64_t>(seed), workers, p.get("--model"));
  // Wilson 95% interval: honest at rates near 0 or 1, where the normal one is not.
  const double n = static_cast<double>(r.episodes), ph = r.success_rate, z = 1.959964;
  const double centre = (ph + z * z / (2 * n)) / (1 + z * z / n);
  const double half = z * std::sqrt(ph * (1 - ph) / n + z * z / (4 * n * n)) / (1 + z * z / n);
  if (p.has("--json")) {
    std::cout << "{\"policy\": \"" << p.positional[0] << "\", \"task\": \"" << envs::fetch::TaskName(task)
              << "\", \"episodes\": " << r.episodes << ", \"successes\": " << r.successes
              << ", \"success_rate\": " << r.success_rate << ", \"ci95\": [" << centre - half << ", " << centre + half
              << "], \"diverged\": " << r.diverged << ", \"lifted_goals\": " << r.lifted_episodes
              << ", \"lifted_successes\": " << r.lifted_successes << ", \"seed\": " << seed
              << ", \"seconds\": " << r.seconds << "}\n";
  } else {
    std::cout << p.positional[0] << " on " << envs::fetch::TaskName(task) << ": success " << r.success_rate << " ("
              << r.successes << "/" << r.episodes << ", 95% CI " << centre - half << ".." << centre + half
              << "), diverged " << r.diverged << ", " << r.seconds << " s\n";
    // Goals above the table need a lift: a pick-and-place policy stuck at pushing
    // succeeds on the table goals only (research §1.5: half the goals are in the air).
    if (r.lifted_episodes > 0) {
      std::cout << "  goals above the table (need a lift): " << r.lifted_successes << "/" << r.lifted_episodes
                << "; on the table: " << r.successes - r.lifted_successes << "/" << r.episodes - r.lifted_episodes
                << "\n";
    }
  }
  return 0;
}

// export-cert CERT OUT.pt: the certificate as a TorchScript module (docs/certificates.md).
int ExportCert(const Args& args) {
  const Parsed p = Parse(args, {}, {});
  if (p.positional.size() != 2) throw UsageError("export-cert needs CERT and OUT.pt");
  ExportCertificate(LoadCertificate(p.positional[0]), p.positional[1]);
  std::cerr << "wrote " << p.positional[1] << "\n";
  return 0;
}

}  // namespace ivpost::cli

int main(int argc, char** argv) {
  // Flow training allocates many ~400 KB tensors per step; above glibc's mmap
  // threshold each one is a fresh mmap with page faults. Keeping them on the
  // heap made atomic APT epochs ~30% faster here (ivpost bench apt).
  mallopt(M_MMAP_THRESHOLD, 1 << 30);
  mallopt(M_TRIM_THRESHOLD, 1 << 30);
  mallopt(M_TOP_PAD, 256 << 20);

  using namespace ivpost::cli;
  const std::vector<std::string> all(argv + 1, argv + argc);
  if (all.empty() || all[0] == "-h" || all[0] == "--help" || all[0] == "help") return Usage();
  const std::string command = all[0];
  const Args args(all.begin() + 1, all.end());
  ivpost::io::SetupLogging();
  const std::map<std::string, int (*)(const Args&)> commands = {
      {"run", Run}, {"validate", Validate}, {"sample", Sample}, {"log-prob", LogProb},
      {"simulate", Simulate}, {"bench", Bench}, {"report", Report}, {"her", Her}, {"policy", PolicyCmd},
      {"export-cert", ExportCert}, {"select", Select}, {"select-experiment", SelectExperiment}, {"explain", Explain}};
  auto it = commands.find(command);
  if (it == commands.end()) {
    std::cerr << "ivpost: unknown command '" << command << "'\n";
    return Usage();
  }
  try {
    return it->second(args);
  } catch (const UsageError& e) {
    std::cerr << "ivpost " << command << ": " << e.what() << "\n";
    return 2;
  } catch (const c10::Error& e) {
    std::cerr << "ivpost " << command << ": " << e.what_without_backtrace() << "\n";
    return 1;
  } catch (const std::exception& e) {
    std::cerr << "ivpost " << command << ": " << e.what() << "\n";
    return 1;
  }
}
