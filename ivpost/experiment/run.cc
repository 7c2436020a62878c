#include "ivpost/experiment/run.h"

#include "ivpost/envs/registry.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/io/csv.h"
#include "ivpost/io/log.h"
#include "ivpost/util/atomic_file.h"

#include <ATen/Parallel.h>
#include <spdlog/spdlog.h>
#include <yaml-cpp/yaml.h>

#include <chrono>
#include <ctime>
#include <filesystem>
#include <fstream>
#include <iomanip>
#include <sstream>

#ifndef IVPOST_VERSION
#define IVPOST_VERSION "0.1.0"
#endif

namespace ivpost::experiment {
namespace fs = std::filesystem;
namespace {

constexpr int64_t kPosteriorSamplesPerRound = 1000;

std::string UtcNow(const char* format) {
  const std::time_t t = std::time(nullptr);
  std::tm tm{};
  gmtime_r(&t, &tm);
  std::ostringstream os;
  os << std::put_time(&tm, format);
  return os.str();
}

std::string NewRunDir(const ExperimentSpec& spec) {
  const fs::path base = fs::path(spec.output.dir) / spec.name;
  const std::string stamp = UtcNow("%Y%m%d-%H%M%S");
  fs::path dir = base / stamp;
  for (int i = 1; fs::exists(dir); ++i) dir = base / (stamp + "-" + std::to_string(i));
  return dir.string();
}

std::string Fmt(double v) {
  std::ostringstream os;
  os << std::setprecision(4) << v;
  return os.str();
}

std::string Join(const std::vector<double>& v) {
  std::string s;
  for (double x : v) s += (s.empty() ? "" : ", ") + Fmt(x);
  return s;
}

ParameterSpace SpaceOf(const ExperimentSpec& spec) {
  std::vector<std::string> names;
  std::vector<double> low, high;
  for (const auto& p : spec.parameters) {
    names.push_back(p.name);
    low.push_back(p.low);
    high.push_back(p.high);
  }
  return ParameterSpace(names, low, high);
}

std::string SpecDir(const ExperimentSpec& spec) {
  return fs::absolute(fs::path(spec.source_path)).parent_path().string();
}

// Everything a round leaves in the run directory. The order matters for
// resume: round files, metrics and certificate first, the checkpoint last, so
// a checkpoint always describes files that exist.
class RunWriter : public SequentialObserver {
 public:
  RunWriter(const ExperimentSpec& spec, std::string run_dir, std::vector<std::vector<double>> rows)
      : spec_(spec), run_dir_(std::move(run_dir)), metrics_rows_(std::move(rows)) {}

  void OnRoundStart(int64_t round, int64_t simulations) override {
    spdlog::info("round {}/{}: simulating {} parameter sets", round + 1, spec_.inference.rounds,
                 simulations);
  }
  void OnEpoch(int64_t round, const EpochRecord& r) override {
    if (r.epoch % 25 == 0) {
      spdlog::info("round {}: epoch {} train {:.4f} validation {:.4f} ({:.3f} s/epoch)", round + 1,
                   r.epoch, r.train_loss, r.validation_loss, r.seconds);
    }
  }
  void OnRoundEnd(const RoundSummary& s, const SequentialInference& state) override;

  std::string certificate_path() const { return (fs::path(run_dir_) / "certificate.pt").string(); }

 private:
  void WriteMetrics() const;
  void WriteSummary() const;

  const ExperimentSpec& spec_;
  std::string run_dir_;
  std::vector<std::vector<double>> metrics_rows_;
};

std::vector<std::string> MetricsHeader(int64_t c) {
  std::vector<std::string> h = {"round", "simulations", "invalid", "reward_mean", "reward_std",
                                "reward_min", "reward_max"};
  for (const auto& n : ContextNames(c)) h.push_back("r_star_" + n);
  for (const char* n : {"acceptance", "epochs", "best_epoch", "best_validation_loss",
                        "final_train_loss", "simulate_seconds", "train_seconds", "round_seconds"}) {
    h.emplace_back(n);
  }
  return h;
}

void RunWriter::OnRoundEnd(const RoundSummary& s, const SequentialInference& state) {
  const fs::path round_dir = fs::path(run_dir_) / ("round_" + std::to_string(s.round));
  fs::create_directories(round_dir);
  const int64_t c = state.data().x_dim();
  std::vector<std::string> header = state.space().names();
  for (const auto& n : ContextNames(c)) header.push_back(n);
  const int64_t end = state.data().size();
  const int64_t begin = end - s.simulations;
  const at::Tensor rows = at::cat({state.data().theta().slice(0, begin, end),
                                   state.data().x().slice(0, begin, end)}, 1);
  io::WriteCsv((round_dir / "simulations.csv").string(), header, rows);

  const Posterior post = state.posterior();
  const at::Tensor r = at::tensor(s.condition, at::kDouble).to(at::kFloat);
  const at::Tensor samples = post.Sample(kPosteriorSamplesPerRound, r,
                                         MakeGenerator(spec_.seed, s.round, Stream::kSampling));
  io::WriteCsv((round_dir / "posterior_samples.csv").string(), state.space().names(), samples);

  std::vector<double> m = {static_cast<double>(s.round), static_cast<double>(s.simulations),
                           static_cast<double>(s.invalid), s.reward_mean, s.reward_std,
                           s.reward_min, s.reward_max};
  m.insert(m.end(), s.condition.begin(), s.condition.end());
  const double final_train = s.training.history.empty() ? std::nan("") : s.training.history.back().train_loss;
  for (double v : {s.acceptance, static_cast<double>(s.training.epochs),
                   static_cast<double>(s.training.best_epoch), s.training.best_validation_loss,
                   final_train, s.simulate_seconds, s.train_seconds, s.round_seconds}) {
    m.push_back(v);
  }
  metrics_rows_.push_back(m);
  WriteMetrics();

  Certificate cert;
  cert.space = state.space();
  cert.flow_options = state.flow_options();
  cert.flow = state.flow();
  cert.condition = s.condition;
  cert.context_names = ContextNames(c);
  cert.sampling = spec_.inference.sampling;
  cert.provenance.name = spec_.name;
  cert.provenance.spec_hash = SpecHash(spec_);
  cert.provenance.seed = spec_.seed;
  cert.provenance.rounds = s.round + 1;
  cert.provenance.simulations = state.data().size();
  cert.provenance.simulator = spec_.simulator.type;
  cert.provenance.created = UtcNow("%Y-%m-%dT%H:%M:%SZ");
  cert.provenance.ivpost_version = IVPOST_VERSION;
  SaveCertificate(cert, certificate_path());
  WriteSummary();

  fs::create_directories(fs::path(run_dir_) / "checkpoint");
  state.SaveCheckpoint((fs::path(run_dir_) / "checkpoint" / "state.pt").string());
  spdlog::info("round {}/{} done: reward mean {} max {} | r* = [{}] | {} epochs ({:.1f} s) | "
               "proposal acceptance {:.3f} | {:.1f} s", s.round + 1, spec_.inference.rounds,
               Fmt(s.reward_mean), Fmt(s.reward_max), Join(s.condition), s.training.epochs,
               s.train_seconds, s.acceptance, s.round_seconds);
}

void RunWriter::WriteMetrics() const {
  const int64_t cols = static_cast<int64_t>(metrics_rows_.front().size());
  at::Tensor t = at::empty({static_cast<int64_t>(metrics_rows_.size()), cols}, at::kDouble);
  for (size_t i = 0; i < metrics_rows_.size(); ++i) {
    for (int64_t j = 0; j < cols; ++j) t[i][j] = metrics_rows_[i][j];
  }
  io::WriteCsv((fs::path(run_dir_) / "metrics.csv").string(),
               MetricsHeader(cols - 15), t);  // 7 + C + 8 columns
}

void RunWriter::WriteSummary() const {
  std::ostringstream md;
  md << "# " << spec_.name << "\n\n";
  md << "Spec: `spec.yaml` (hash " << SpecHash(spec_) << "), seed " << spec_.seed
     << ", simulator `" << spec_.simulator.type << "`.\n\n";
  md << "| round | sims | invalid | reward mean | reward max | r* | acceptance | epochs | seconds |\n";
  md << "|---|---|---|---|---|---|---|---|---|\n";
  const size_t c = metrics_rows_.front().size() - 15;
  for (const auto& m : metrics_rows_) {
    std::vector<double> r(m.begin() + 7, m.begin() + 7 + c);
    md << "| " << static_cast<int64_t>(m[0]) + 1 << " | " << static_cast<int64_t>(m[1]) << " | "
       << static_cast<int64_t>(m[2]) << " | " << Fmt(m[3]) << " | " << Fmt(m[6]) << " | "
       << Join(r) << " | " << Fmt(m[7 + c]) << " | " << static_cast<int64_t>(m[8 + c]) << " | "
       << Fmt(m[14 + c]) << " |\n";
  }
  md << "\nCertificate: `certificate.pt`. Query it with\n\n"
     << "    ivpost sample " << certificate_path() << " -n 1000 --out samples.csv\n\n"
     << "Per-round files: `round_<k>/simulations.csv` (what was simulated), "
        "`round_<k>/posterior_samples.csv` (1000 draws of q(theta | r*) after round k); "
        "`metrics.csv`; `log.txt`. Resume with `ivpost run --resume " << run_dir_ << "`.\n";
  util::AtomicWriteText((fs::path(run_dir_) / "summary.md").string(), md.str());
}

RunOutcome Execute(const ExperimentSpec& spec, const std::string& run_dir, bool resume) {
  io::SetupLogging((fs::path(run_dir) / "log.txt").string());
  at::set_num_threads(static_cast<int>(spec.threads));
  const c10::Device device(spec.device);
  if (!device.is_cpu() && !at::hasCUDA()) {
    throw std::runtime_error(spec.source_path + ": device '" + spec.device +
                             "' requested but this LibTorch build has no CUDA");
  }
  const ParameterSpace space = SpaceOf(spec);
  std::unique_ptr<Simulator> simulator =
      envs::MakeSimulator(spec.simulator, space.dim(), SpecDir(spec));
  SequentialInference inference(space, *simulator, spec.flow, spec.inference, device);

  std::vector<std::vector<double>> previous_rows;
  const std::string checkpoint = (fs::path(run_dir) / "checkpoint" / "state.pt").string();
  if (resume) {
    inference.LoadCheckpoint(checkpoint);
    const std::string metrics = (fs::path(run_dir) / "metrics.csv").string();
    if (fs::exists(metrics)) {
      const io::CsvTable t = io::ReadCsv(metrics);
      for (int64_t i = 0; i < t.values.size(0); ++i) {
        if (t.values[i][0].item<double>() >= inference.next_round()) continue;  // after the checkpoint
        const at::Tensor row = t.values[i].contiguous();
        previous_rows.emplace_back(row.data_ptr<double>(), row.data_ptr<double>() + row.numel());
      }
    }
    spdlog::info("resuming {} at round {}/{}", run_dir, inference.next_round() + 1,
                 spec.inference.rounds);
  } else {
    spdlog::info("run {}: {} rounds x {} simulations, {} parameters, simulator {}, seed {}",
                 run_dir, spec.inference.rounds, spec.inference.simulations_per_round, space.dim(),
                 spec.simulator.type, spec.seed);
  }
  RunWriter writer(spec, run_dir, previous_rows);
  RunOutcome out;
  out.run_dir = run_dir;
  out.certificate_path = writer.certificate_path();
  try {
    out.rounds = inference.Run(&writer);
  } catch (const std::exception& e) {
    spdlog::error("{}", e.what());
    spdlog::error("rounds 1..{} are saved; continue with: ivpost run --resume {}",
                  inference.next_round(), run_dir);
    throw;
  }
  spdlog::info("done: certificate {}", out.certificate_path);
  return out;
}

}  // namespace

std::vector<std::string> ContextNames(int64_t c) {
  if (c == 1) return {"reward"};
  std::vector<std::string> names;
  for (int64_t i = 0; i < c; ++i) names.push_back("x" + std::to_string(i));
  return names;
}

RunOutcome RunExperiment(const ExperimentSpec& spec, const std::string& run_dir_arg) {
  const std::string run_dir = run_dir_arg.empty() ? NewRunDir(spec) : run_dir_arg;
  fs::create_directories(run_dir);
  util::AtomicWriteText((fs::path(run_dir) / "spec.yaml").string(), spec.resolved_yaml);
  YAML::Emitter info;
  info << YAML::BeginMap << YAML::Key << "spec_path" << YAML::Value
       << fs::absolute(spec.source_path).string() << YAML::Key << "created" << YAML::Value
       << UtcNow("%Y-%m-%dT%H:%M:%SZ") << YAML::Key << "ivpost_version" << YAML::Value
       << IVPOST_VERSION << YAML::EndMap;
  util::AtomicWriteText((fs::path(run_dir) / "run.yaml").string(), std::string(info.c_str()) + "\n");
  return Execute(spec, run_dir, /*resume=*/false);
}

RunOutcome ResumeExperiment(const std::string& run_dir) {
  const fs::path info_path = fs::path(run_dir) / "run.yaml";
  const fs::path spec_path = fs::path(run_dir) / "spec.yaml";
  const fs::path checkpoint = fs::path(run_dir) / "checkpoint" / "state.pt";
  for (const fs::path& p : {info_path, spec_path}) {
    if (!fs::exists(p)) throw std::runtime_error(p.string() + ": missing; is " + run_dir + " a run directory?");
  }
  if (!fs::exists(checkpoint)) {
    throw std::runtime_error(checkpoint.string() + ": no checkpoint yet (the run stopped before its "
                             "first round completed); start it again with ivpost run");
  }
  const YAML::Node info = YAML::LoadFile(info_path.string());
  std::ifstream in(spec_path);
  std::stringstream text;
  text << in.rdbuf();
  // Parse as if from the original spec's location, so relative paths (command
  // argv, policy files) resolve exactly as in the first run.
  const std::string original = info["spec_path"] ? info["spec_path"].as<std::string>() : spec_path.string();
  ExperimentSpec spec = ParseSpec(text.str(), original);
  return Execute(spec, run_dir, /*resume=*/true);
}

}  // namespace ivpost::experiment
