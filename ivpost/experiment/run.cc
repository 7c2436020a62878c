#include "ivpost/experiment/run.h"

#include <ATen/Parallel.h>
#include <spdlog/spdlog.h>
#include <yaml-cpp/yaml.h>

#include <chrono>
#include <ctime>
#include <filesystem>
#include <fstream>
#include <iomanip>
#include <sstream>

#include "ivpost/envs/registry.h"
#include "ivpost/experiment/report.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/io/csv.h"
#include "ivpost/io/log.h"
#include "ivpost/io/progress.h"
#include "ivpost/io/tfevents.h"
#include "ivpost/util/atomic_file.h"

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

std::string SpecDir(const ExperimentSpec& spec) {
  return fs::absolute(fs::path(spec.source_path)).parent_path().string();
}

SummaryInfo SummaryInfoOf(const ExperimentSpec& spec) {
  return {spec.name, SpecHash(spec), spec.seed, spec.simulator.type};
}

// Everything a round leaves in the run directory. The order matters for
// resume: round files, metrics and certificate first, the checkpoint last, so
// a checkpoint always describes files that exist.
class RunWriter : public inference::SequentialObserver {
 public:
  RunWriter(const ExperimentSpec& spec, std::string run_dir, std::vector<std::vector<double>> rows,
            int64_t epoch_offset)
      : spec_(spec),
        run_dir_(std::move(run_dir)),
        metrics_rows_(std::move(rows)),
        events_(run_dir_),
        global_epoch_(epoch_offset) {
    events_.AddText("spec", 0, "```yaml\n" + spec_.resolved_yaml + "\n```");
    events_.Flush();
  }

  void OnRoundStart(int64_t round, int64_t simulations) override {
    spdlog::info("round {}/{}: simulating {} parameter sets", round + 1, spec_.inference.rounds,
                 simulations);
    sim_progress_ = std::make_unique<io::Progress>(
        "round " + std::to_string(round + 1) + " rollouts", simulations, "rollouts");
  }
  void OnSimulationProgress(int64_t, int64_t done, int64_t) override {
    if (sim_progress_) sim_progress_->Update(done);
  }
  void OnSimulated(int64_t round, const at::Tensor& theta, const at::Tensor&) override {
    if (sim_progress_) {
      sim_progress_->Update(theta.size(0));
      sim_progress_->Finish();
    }
    epoch_progress_ = std::make_unique<io::Progress>(
        "round " + std::to_string(round + 1) + " training", -1, "epochs");
  }
  void OnEpoch(int64_t round, const inference::EpochRecord& r) override {
    ++global_epoch_;
    events_.AddScalar("training/train_loss", global_epoch_, r.train_loss);
    events_.AddScalar("training/validation_loss", global_epoch_, r.validation_loss);
    events_.AddScalar("training/round", global_epoch_, static_cast<double>(round + 1));
    if (epoch_progress_) {
      char note[96];
      std::snprintf(note, sizeof note, "train %.4f | validation %.4f", r.train_loss,
                    r.validation_loss);
      epoch_progress_->Update(r.epoch, note);
    }
  }
  void OnRoundEnd(const inference::RoundSummary& s,
                  const inference::SequentialInference& state) override;

  std::string certificate_path() const { return (fs::path(run_dir_) / "certificate.pt").string(); }
  io::EventWriter& events() { return events_; }

 private:
  void WriteMetrics() const;
  void LogTensorBoard(const inference::RoundSummary& s, const inference::SequentialInference& state,
                      const at::Tensor& samples, double success_rate);

  const ExperimentSpec& spec_;
  std::string run_dir_;
  std::vector<std::vector<double>> metrics_rows_;
  io::EventWriter events_;
  int64_t global_epoch_;
  std::unique_ptr<io::Progress> sim_progress_, epoch_progress_;
};

void RunWriter::OnRoundEnd(const inference::RoundSummary& s,
                           const inference::SequentialInference& state) {
  const fs::path round_dir = fs::path(run_dir_) / ("round_" + std::to_string(s.round));
  fs::create_directories(round_dir);
  const int64_t c = state.data().x_dim();
  std::vector<std::string> header = state.space().names();
  for (const auto& n : ContextNames(c)) header.push_back(n);
  const int64_t end = state.data().size();
  const int64_t begin = end - s.simulations;
  const at::Tensor rows = at::cat(
      {state.data().theta().slice(0, begin, end), state.data().x().slice(0, begin, end)}, 1);
  io::WriteCsv((round_dir / "simulations.csv").string(), header, rows);

  const inference::Posterior post = state.posterior();
  const at::Tensor r = at::tensor(s.condition, at::kDouble).to(at::kFloat);
  const at::Tensor samples =
      post.Sample(kPosteriorSamplesPerRound, r,
                  inference::MakeGenerator(spec_.seed, s.round, inference::Stream::kSampling));
  io::WriteCsv((round_dir / "posterior_samples.csv").string(), state.space().names(), samples);
  if (epoch_progress_) {
    epoch_progress_->Finish("best epoch " + std::to_string(s.training.best_epoch));
    epoch_progress_.reset();
  }
  at::Tensor curve = at::empty({static_cast<int64_t>(s.training.history.size()), 4}, at::kDouble);
  for (size_t i = 0; i < s.training.history.size(); ++i) {
    const auto& e = s.training.history[i];
    curve[i][0] = static_cast<double>(e.epoch);
    curve[i][1] = e.train_loss;
    curve[i][2] = e.validation_loss;
    curve[i][3] = e.seconds;
  }
  io::WriteCsv((round_dir / "training.csv").string(),
               {"epoch", "train_loss", "validation_loss", "seconds"}, curve);

  // Success: a simulation of this round whose reward reaches r* (for
  // success/failure tasks with r* = 1 this is the success rate).
  const at::Tensor xr = state.data().x().slice(0, begin, end).select(1, 0).to(at::kDouble);
  const double success_rate = xr.ge(s.condition[0] - 1e-9).to(at::kDouble).mean().item<double>();
  LogTensorBoard(s, state, samples, success_rate);

  std::vector<double> m = {static_cast<double>(s.round),
                           static_cast<double>(s.simulations),
                           static_cast<double>(s.invalid),
                           s.reward_mean,
                           s.reward_std,
                           s.reward_min,
                           s.reward_max};
  m.insert(m.end(), s.condition.begin(), s.condition.end());
  m.push_back(success_rate);
  const double final_train =
      s.training.history.empty() ? std::nan("") : s.training.history.back().train_loss;
  for (double v : {s.acceptance, static_cast<double>(s.training.epochs),
                   static_cast<double>(s.training.best_epoch), s.training.best_validation_loss,
                   final_train, s.simulate_seconds, s.train_seconds, s.round_seconds}) {
    m.push_back(v);
  }
  metrics_rows_.push_back(m);
  WriteMetrics();

  inference::Certificate cert;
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
  if (c == 1 && state.data().size() > 0) {
    // P(x >= r* | theta ~ prior), from the prior round's valid simulations.
    const inference::Dataset& d = state.data();
    const at::Tensor prior_rows = d.round().eq(0).logical_and(d.valid());
    const int64_t n = prior_rows.sum().item<int64_t>();
    if (n > 0) {
      const float r_star = static_cast<float>(s.condition[0]);
      const at::Tensor hits = d.x().select(1, 0).ge(r_star).logical_and(prior_rows);
      cert.calibration.prior_success_rate = static_cast<double>(hits.sum().item<int64_t>()) / n;
      cert.calibration.prior_simulations = n;
    }
  }
  inference::SaveCertificate(cert, certificate_path());
  // Each round's certificate too (~0.3 MB): plots of the posterior at chosen
  // rounds (tools/plot_fetchbox.py draws 5000 samples at rounds 1, 7, 15) and
  // counterfactual queries against earlier rounds need them.
  inference::SaveCertificate(cert, (round_dir / "certificate.pt").string());
  WriteSummary(run_dir_, SummaryInfoOf(spec_), metrics_rows_, {});

  fs::create_directories(fs::path(run_dir_) / "checkpoint");
  state.SaveCheckpoint((fs::path(run_dir_) / "checkpoint" / "state.pt").string());
  spdlog::info(
      "round {}/{} done: reward mean {} max {} | r* = [{}] | {} epochs ({:.1f} s) | "
      "proposal acceptance {:.3f} | {:.1f} s",
      s.round + 1, spec_.inference.rounds, Fmt(s.reward_mean), Fmt(s.reward_max), Join(s.condition),
      s.training.epochs, s.train_seconds, s.acceptance, s.round_seconds);
}

void RunWriter::LogTensorBoard(const inference::RoundSummary& s,
                               const inference::SequentialInference& state,
                               const at::Tensor& samples, double success_rate) {
  const int64_t step = s.round + 1;
  events_.AddScalar("round/reward_mean", step, s.reward_mean);
  events_.AddScalar("round/reward_std", step, s.reward_std);
  events_.AddScalar("round/reward_min", step, s.reward_min);
  events_.AddScalar("round/reward_max", step, s.reward_max);
  events_.AddScalar("round/success_rate", step, success_rate);
  events_.AddScalar("round/invalid", step, static_cast<double>(s.invalid));
  events_.AddScalar("round/proposal_acceptance", step, s.acceptance);
  events_.AddScalar("round/epochs", step, static_cast<double>(s.training.epochs));
  events_.AddScalar("round/best_validation_loss", step, s.training.best_validation_loss);
  const auto names = ContextNames(static_cast<int64_t>(s.condition.size()));
  for (size_t i = 0; i < s.condition.size(); ++i) {
    events_.AddScalar("round/r_star_" + names[i], step, s.condition[i]);
  }
  events_.AddScalar("time/simulate_seconds", step, s.simulate_seconds);
  events_.AddScalar("time/train_seconds", step, s.train_seconds);
  events_.AddScalar("time/round_seconds", step, s.round_seconds);
  const at::Tensor sd = samples.to(at::kDouble).contiguous();
  for (int64_t j = 0; j < sd.size(1); ++j) {
    const at::Tensor col = sd.select(1, j).contiguous();
    events_.AddHistogram(
        "posterior/" + state.space().names()[j], step,
        std::vector<double>(col.data_ptr<double>(), col.data_ptr<double>() + col.numel()));
  }
  events_.Flush();
}

void RunWriter::WriteMetrics() const {
  const int64_t cols = static_cast<int64_t>(metrics_rows_.front().size());
  at::Tensor t = at::empty({static_cast<int64_t>(metrics_rows_.size()), cols}, at::kDouble);
  for (size_t i = 0; i < metrics_rows_.size(); ++i) {
    for (int64_t j = 0; j < cols; ++j) t[i][j] = metrics_rows_[i][j];
  }
  io::WriteCsv((fs::path(run_dir_) / "metrics.csv").string(),
               MetricsHeader(cols - kMetricsFixedColumns), t);
}

RunOutcome Execute(const ExperimentSpec& spec, const std::string& run_dir, bool resume) {
  io::SetupLogging((fs::path(run_dir) / "log.txt").string());
  at::set_num_threads(static_cast<int>(spec.threads));
  const c10::Device device(spec.device);
  if (!device.is_cpu() && !at::hasCUDA()) {
    throw std::runtime_error(spec.source_path + ": device '" + spec.device +
                             "' requested but this LibTorch build has no CUDA");
  }
  const inference::ParameterSpace space = SpaceOf(spec);
  std::unique_ptr<inference::Simulator> simulator =
      envs::MakeSimulator(spec.simulator, space.dim(), SpecDir(spec));
  inference::SequentialInference inference(space, *simulator, spec.flow, spec.inference, device);

  std::vector<std::vector<double>> previous_rows;
  const std::string checkpoint = (fs::path(run_dir) / "checkpoint" / "state.pt").string();
  if (resume) {
    util::RemoveStaleTemporaries(run_dir);  // left by a run killed mid-write
    inference.LoadCheckpoint(checkpoint);
    const std::string metrics = (fs::path(run_dir) / "metrics.csv").string();
    if (fs::exists(metrics)) {
      const io::CsvTable t = io::ReadCsv(metrics);
      for (int64_t i = 0; i < t.values.size(0); ++i) {
        if (t.values[i][0].item<double>() >= inference.next_round())
          continue;  // after the checkpoint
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
  int64_t epoch_offset = 0;
  for (const auto& row : previous_rows)
    epoch_offset += static_cast<int64_t>(row[MetricsColumn(row, "epochs")]);
  RunWriter writer(spec, run_dir, previous_rows, epoch_offset);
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
  const ReportResult report = WriteReport(run_dir);
  for (const auto& png : report.images) {
    std::ifstream in(png, std::ios::binary);
    const std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
    try {
      writer.events().AddImagePng("plots/" + fs::path(png).stem().string(), spec.inference.rounds,
                                  bytes);
    } catch (const std::invalid_argument& e) {
      spdlog::warn("{}: {}", png, e.what());
    }
  }
  writer.events().Flush();
  spdlog::info("summary: {}/summary.md; TensorBoard: tensorboard --logdir {}", run_dir, run_dir);
  return out;
}

}  // namespace

inference::ParameterSpace SpaceOf(const ExperimentSpec& spec) {
  std::vector<std::string> names;
  std::vector<double> low, high;
  for (const auto& p : spec.parameters) {
    names.push_back(p.name);
    low.push_back(p.low);
    high.push_back(p.high);
  }
  return inference::ParameterSpace(names, low, high);
}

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
  util::AtomicWriteText((fs::path(run_dir) / "run.yaml").string(),
                        std::string(info.c_str()) + "\n");
  return Execute(spec, run_dir, /*resume=*/false);
}

RunOutcome ResumeExperiment(const std::string& run_dir) {
  const fs::path info_path = fs::path(run_dir) / "run.yaml";
  const fs::path spec_path = fs::path(run_dir) / "spec.yaml";
  const fs::path checkpoint = fs::path(run_dir) / "checkpoint" / "state.pt";
  for (const fs::path& p : {info_path, spec_path}) {
    if (!fs::exists(p))
      throw std::runtime_error(p.string() + ": missing; is " + run_dir + " a run directory?");
  }
  if (!fs::exists(checkpoint)) {
    throw std::runtime_error(checkpoint.string() +
                             ": no checkpoint yet (the run stopped before its "
                             "first round completed); start it again with ivpost run");
  }
  const YAML::Node info = YAML::LoadFile(info_path.string());
  std::ifstream in(spec_path);
  std::stringstream text;
  text << in.rdbuf();
  // Parse as if from the original spec's location, so relative paths (command
  // argv, policy files) resolve exactly as in the first run.
  const std::string original =
      info["spec_path"] ? info["spec_path"].as<std::string>() : spec_path.string();
  ExperimentSpec spec = ParseSpec(text.str(), original);
  return Execute(spec, run_dir, /*resume=*/true);
}

}  // namespace ivpost::experiment
