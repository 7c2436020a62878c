#include "ivpost/experiment/run.h"

#include <ATen/Parallel.h>
#include <fcntl.h>
#include <spdlog/sinks/basic_file_sink.h>
#include <spdlog/spdlog.h>
#include <sys/file.h>
#include <unistd.h>
#include <yaml-cpp/yaml.h>

#include <atomic>
#include <cerrno>
#include <chrono>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <filesystem>
#include <fstream>
#include <iomanip>
#include <optional>
#include <sstream>

#include "ivpost/envs/registry.h"
#include "ivpost/experiment/diagnose.h"
#include "ivpost/experiment/distributed.h"
#include "ivpost/experiment/report.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/io/csv.h"
#include "ivpost/io/log.h"
#include "ivpost/io/progress.h"
#include "ivpost/io/tfevents.h"
#include "ivpost/util/atomic_file.h"
#include "ivpost/util/signals.h"

#ifndef IVPOST_VERSION
#define IVPOST_VERSION "0.3.0"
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

double WallClock() {
  return std::chrono::duration<double>(std::chrono::system_clock::now().time_since_epoch()).count();
}

// The simulator's output size as the spec's flow records it.
int64_t ContextDim(const ExperimentSpec& spec) { return spec.flow.context_features(); }

SummaryInfo SummaryInfoOf(const ExperimentSpec& spec) {
  return {spec.name, SpecHash(spec), spec.seed, spec.simulator.type};
}

// The lock file of a run directory: one process runs a directory at a time.
constexpr const char* kLockFile = "ivpost.lock";

// An exclusive flock(2) on RUN/ivpost.lock for as long as the run executes; the
// file holds the holder's PID so that a second process can name it. The kernel
// drops the lock when the process dies (SIGKILL included), so a stale file
// never blocks a resume. O_CLOEXEC: simulator children must not inherit it.
class RunLock {
 public:
  explicit RunLock(const fs::path& dir) {
    const std::string path = (dir / kLockFile).string();
    fd_ = ::open(path.c_str(), O_RDWR | O_CREAT | O_CLOEXEC, 0644);
    if (fd_ < 0)
      throw std::runtime_error(path + ": cannot open the run lock: " + std::strerror(errno));
    if (::flock(fd_, LOCK_EX | LOCK_NB) != 0) {
      const int err = errno;
      std::string holder;
      char buf[32] = {};
      if (::pread(fd_, buf, sizeof buf - 1, 0) > 0) holder = buf;
      while (!holder.empty() && (holder.back() == '\n' || holder.back() == ' ')) holder.pop_back();
      ::close(fd_);
      if (err == EWOULDBLOCK) {
        throw std::runtime_error(dir.string() + ": in use by another ivpost process" +
                                 (holder.empty() ? std::string() : " (PID " + holder + ")") +
                                 "; wait for it to finish or stop it (lock: " + path + ")");
      }
      throw std::runtime_error(path + ": cannot lock: " + std::strerror(err));
    }
    const std::string pid = std::to_string(::getpid()) + "\n";
    if (::ftruncate(fd_, 0) != 0 || ::pwrite(fd_, pid.data(), pid.size(), 0) < 0) {
      spdlog::warn("{}: cannot record the PID: {}", path, std::strerror(errno));
    }
  }
  ~RunLock() { ::close(fd_); }  // closing the descriptor releases the flock
  RunLock(const RunLock&) = delete;
  RunLock& operator=(const RunLock&) = delete;

 private:
  int fd_ = -1;
};

// True when `dir` holds nothing but (possibly) a lock file and the temp files
// of writes that a kill interrupted (NAME.tmp.PID).
bool EmptyButLock(const fs::path& dir) {
  for (const auto& e : fs::directory_iterator(dir)) {
    const std::string name = e.path().filename().string();
    if (name != kLockFile && name.find(".tmp.") == std::string::npos) return false;
  }
  return true;
}

std::string ReadText(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream text;
  text << in.rdbuf();
  return text.str();
}

// Whether a new run may write into `dir`: absent or empty, or the same spec
// started there before and stopped before its first checkpoint (a restart of
// that run, as after a kill during round 1). Anything else belongs to another
// run or to the user; one line says so and how to go on.
void CheckNewRunDir(const fs::path& dir, const ExperimentSpec& spec) {
  std::error_code ec;
  if (!fs::exists(dir, ec)) return;
  if (!fs::is_directory(dir, ec))
    throw std::runtime_error(dir.string() + ": exists and is not a directory; pick another --out");
  if (EmptyButLock(dir)) return;
  const bool is_run = fs::exists(dir / "spec.yaml");
  const bool checkpointed = fs::exists(dir / "checkpoint" / "state.pt");
  if (is_run && !checkpointed && IsRunOfSpec(dir.string(), spec)) return;
  if (is_run && checkpointed) {
    throw std::runtime_error(dir.string() +
                             ": already holds a run; continue it with: ivpost run --resume " +
                             dir.string() + ", or pick another --out");
  }
  throw std::runtime_error(dir.string() + ": exists and is not empty" +
                           (is_run ? " (a run of another spec)" : "") +
                           "; pick another --out (or an empty directory)");
}

// A YAML scalar as text, or "(not set)".
std::string Show(const YAML::Node& n) {
  if (!n || n.IsNull()) return "(not set)";
  if (n.IsScalar()) return n.Scalar();
  YAML::Emitter e;
  e << YAML::Flow << n;
  return e.c_str();
}

bool SameScalar(const std::string& a, const std::string& b) {
  if (a == b) return true;
  char* end_a = nullptr;
  char* end_b = nullptr;
  const double x = std::strtod(a.c_str(), &end_a);
  const double y = std::strtod(b.c_str(), &end_b);
  return !a.empty() && !b.empty() && *end_a == '\0' && *end_b == '\0' && x == y;
}

// The first key path (a.b[2].c) where two resolved specs differ, or "".
std::string FirstDifference(const YAML::Node& a, const YAML::Node& b, const std::string& path) {
  const bool a_set = a && !a.IsNull(), b_set = b && !b.IsNull();
  if (!a_set || !b_set) return a_set == b_set ? "" : path;
  if (a.Type() != b.Type()) return path;
  if (a.IsScalar()) return SameScalar(a.Scalar(), b.Scalar()) ? "" : path;
  if (a.IsSequence()) {
    if (a.size() != b.size()) return path;
    for (size_t i = 0; i < a.size(); ++i) {
      const std::string d = FirstDifference(a[i], b[i], path + "[" + std::to_string(i) + "]");
      if (!d.empty()) return d;
    }
    return "";
  }
  std::vector<std::string> keys;
  for (const auto& kv : a) keys.push_back(kv.first.Scalar());
  for (const auto& kv : b) {
    if (!a[kv.first.Scalar()]) keys.push_back(kv.first.Scalar());
  }
  for (const auto& k : keys) {
    const std::string d = FirstDifference(a[k], b[k], path.empty() ? k : path + "." + k);
    if (!d.empty()) return d;
  }
  return "";
}

// The node at a key path built by FirstDifference (keys joined by '.', indices
// in []); an undefined node when the path leaves the tree.
YAML::Node At(const YAML::Node& root, const std::string& path) {
  YAML::Node n;
  n.reset(root);  // rebinds; operator= would overwrite the tree's node
  size_t i = 0;
  while (i < path.size()) {
    if (path[i] == '.') ++i;
    const YAML::Node& cur = n;
    size_t next = 0;
    // Copy-constructed, not assigned: assigning a missing key's node throws.
    const YAML::Node child = [&] {
      if (path[i] == '[') {
        const size_t close = path.find(']', i);
        next = close + 1;
        return cur[std::stoul(path.substr(i + 1, close - i - 1))];
      }
      const size_t stop = path.find_first_of(".[", i);
      next = stop == std::string::npos ? path.size() : stop;
      return cur[path.substr(i, next - i)];
    }();
    i = next;
    if (!child) return YAML::Node(YAML::NodeType::Undefined);
    n.reset(child);
  }
  return n;
}

// Keys that may change on resume: they choose how the run executes, not which
// model it fits (worker and thread counts, the device, where outputs go, the
// end-of-run diagnosis, the posterior-sampling limits, envs per worker, which docs/specs.md says
// changes no result, and Kitchen2D's snapshot picture). inference.rounds is checked on its own: it
// may be raised.
YAML::Node ModelKeys(const std::string& resolved_yaml) {
  YAML::Node n = YAML::Clone(YAML::Load(resolved_yaml));
  // A started_spec of ivpost 0.1 names no flow support: it was unbounded
  // (kLegacyFlowSupport); specs parsed now always name theirs.
  if (!n["inference"] || !n["inference"]["flow"] || !n["inference"]["flow"]["support"])
    n["inference"]["flow"]["support"] = kLegacyFlowSupport;
  // Nor, before ivpost 0.3, a flow type: it was MAF (kLegacyFlowType).
  if (!n["inference"]["flow"]["type"]) n["inference"]["flow"]["type"] = kLegacyFlowType;
  for (const char* k : {"name", "device", "threads", "output", "base", "diagnostics"}) n.remove(k);
  if (n["simulator"]) {
    n["simulator"].remove("workers");
    if (n["simulator"]["fetchbox"]) n["simulator"]["fetchbox"].remove("envs_per_worker");
    if (n["simulator"]["kitchen2d"]) {
      n["simulator"]["kitchen2d"].remove("snapshot_png");
      n["simulator"]["kitchen2d"].remove("snapshot_row");
    }
  }
  if (n["inference"]) {
    n["inference"].remove("rounds");
    n["inference"].remove("sampling");
  }
  return n;
}

// Refuses a resume whose RUN/spec.yaml changed a model-defining key since the
// run started (recorded in run.yaml): the pooled rounds would mix two models'
// data (say, two prior boxes) under one certificate.
void CheckResumedSpec(const fs::path& spec_path, const std::string& started_yaml,
                      const ExperimentSpec& now) {
  const YAML::Node a = ModelKeys(started_yaml);
  const YAML::Node b = ModelKeys(now.resolved_yaml);
  const std::string key = FirstDifference(a, b, "");
  if (key.empty()) return;
  throw std::runtime_error(spec_path.string() + ": " + key + " is " + Show(At(b, key)) +
                           " but the run was started with " + Show(At(a, key)) +
                           "; a resumed run keeps every key that defines its model (only "
                           "inference.rounds may be raised, and workers or threads changed); "
                           "start a new run for the new value");
}

// Everything a round leaves in the run directory. The order matters for
// resume: round files, metrics and certificate first, the checkpoint last, so
// a checkpoint always describes files that exist.
class RunWriter : public inference::SequentialObserver {
 public:
  // `saved_rounds`: how many rounds the checkpoint on disk holds, for the line
  // on interrupt (util/signals.h); updated with each checkpoint.
  // `write_events`: false for a run that is already complete, which only has
  // its report written again; TensorBoard already holds all of it.
  RunWriter(const ExperimentSpec& spec, std::string run_dir, std::vector<std::vector<double>> rows,
            int64_t epoch_offset, std::atomic<int64_t>* saved_rounds, bool write_events)
      : spec_(spec),
        saved_rounds_(saved_rounds),
        run_dir_(std::move(run_dir)),
        metrics_rows_(std::move(rows)),
        global_epoch_(epoch_offset) {
    if (!write_events) return;
    events_.emplace(run_dir_);
    events_->AddText("spec", 0, "```yaml\n" + spec_.resolved_yaml + "\n```");
    events_->AddHParams(RunHParams(spec_), RunHParamMetrics(ContextDim(spec_)), WallClock());
    events_->Flush();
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
    events_->AddScalar("training/train_loss", global_epoch_, r.train_loss);
    events_->AddScalar("training/validation_loss", global_epoch_, r.validation_loss);
    events_->AddScalar("training/round", global_epoch_, static_cast<double>(round + 1));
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
  /// nullptr when the writer was made without event files.
  io::EventWriter* events() { return events_ ? &*events_ : nullptr; }

 private:
  void WriteMetrics() const;
  void LogTensorBoard(const inference::RoundSummary& s, const inference::SequentialInference& state,
                      const at::Tensor& samples, double success_rate);

  const ExperimentSpec& spec_;
  std::atomic<int64_t>* saved_rounds_;
  std::string run_dir_;
  std::vector<std::vector<double>> metrics_rows_;
  std::optional<io::EventWriter> events_;  // set whenever rounds are run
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
  cert.set_estimator(state.flow());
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
  {
    // The checkpoint and the count the interrupt line reports change together:
    // an interrupt waits for both, and the rename inside leaves the old
    // checkpoint or the new one, never a torn file.
    const util::CommitSection commit;
    state.SaveCheckpoint((fs::path(run_dir_) / "checkpoint" / "state.pt").string());
    saved_rounds_->store(s.round + 1);
  }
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
  events_->AddScalar("round/reward_mean", step, s.reward_mean);
  events_->AddScalar("round/reward_std", step, s.reward_std);
  events_->AddScalar("round/reward_min", step, s.reward_min);
  events_->AddScalar("round/reward_max", step, s.reward_max);
  events_->AddScalar("round/success_rate", step, success_rate);
  events_->AddScalar("round/invalid", step, static_cast<double>(s.invalid));
  events_->AddScalar("round/proposal_acceptance", step, s.acceptance);
  events_->AddScalar("round/epochs", step, static_cast<double>(s.training.epochs));
  events_->AddScalar("round/best_validation_loss", step, s.training.best_validation_loss);
  const auto names = ContextNames(static_cast<int64_t>(s.condition.size()));
  for (size_t i = 0; i < s.condition.size(); ++i) {
    events_->AddScalar("round/r_star_" + names[i], step, s.condition[i]);
  }
  events_->AddScalar("time/simulate_seconds", step, s.simulate_seconds);
  events_->AddScalar("time/train_seconds", step, s.train_seconds);
  events_->AddScalar("time/round_seconds", step, s.round_seconds);
  // The rounds' time so far, this process's and the earlier ones' (metrics.csv):
  // the HParams dashboard shows its last value as the run's wall time.
  double wall = s.round_seconds;
  for (const auto& row : metrics_rows_) wall += row[MetricsColumn(row, "round_seconds")];
  events_->AddScalar("time/wall_seconds", step, wall);
  const at::Tensor sd = samples.to(at::kDouble).contiguous();
  for (int64_t j = 0; j < sd.size(1); ++j) {
    const at::Tensor col = sd.select(1, j).contiguous();
    events_->AddHistogram(
        "posterior/" + state.space().names()[j], step,
        std::vector<double>(col.data_ptr<double>(), col.data_ptr<double>() + col.numel()));
  }
  events_->Flush();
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

// Writes `message` to the run's log.txt only: an error that propagates is
// printed on stderr once, by the command line ("ivpost run: ..."), and would
// otherwise appear there twice.
void LogErrorToFileOnly(const std::string& message) {
  for (const auto& sink : io::Logger()->sinks()) {
    if (std::dynamic_pointer_cast<spdlog::sinks::basic_file_sink_mt>(sink)) {
      spdlog::details::log_msg msg(io::Logger()->name(), spdlog::level::err, message);
      sink->log(msg);
      sink->flush();
    }
  }
}

// The note for the line on SIGINT or SIGTERM (util/signals.h): the rounds the
// checkpoint holds, `*saved_rounds`; -1 while a resume has not read it yet (the
// run is then as the last process left it).
std::unique_ptr<util::InterruptNote> RunNote(const std::atomic<int64_t>* saved_rounds,
                                             const std::string& run_dir) {
  return std::make_unique<util::InterruptNote>([saved_rounds, run_dir]() -> std::string {
    const int64_t n = saved_rounds->load();
    if (n == 0) {
      return "no round of " + run_dir +
             " is saved yet; run the same command again to start it over";
    }
    const std::string saved = n < 0    ? " is as the last process left it"
                              : n == 1 ? " has round 1 saved"
                                       : " has rounds 1.." + std::to_string(n) + " saved";
    return run_dir + saved + "; continue with: ivpost run --resume " + run_dir;
  });
}

// `ivpost diagnose` on the run's own simulator, into the run directory, when
// the spec asks for it and the simulator returns one reward (what "reached r*"
// means for SBC and success; a run conditioned on an observation x_o of several
// outputs has no success). A failure here loses nothing (the certificate and
// the checkpoint are written): it is a warning, and `ivpost diagnose RUN` can
// be run again. `events` (null: none) gets the headline figures and plots.
void DiagnoseAtEnd(const ExperimentSpec& spec, const std::string& run_dir,
                   inference::Simulator* simulator, io::EventWriter* events) {
  const DiagnosticsSpec& d = spec.diagnostics;
  if (!d.enabled) return;
  if (ContextDim(spec) != 1) {
    spdlog::info(
        "diagnostics skipped: the simulator returns {} outputs, and SBC at r* and success "
        "calibration need one reward",
        ContextDim(spec));
    return;
  }
  DiagnoseOptions o;
  o.prior_rollouts = d.prior_rollouts;
  o.certificate_rollouts = d.certificate_rollouts;
  o.posterior_samples = d.posterior_samples;
  o.seed = spec.seed;
  spdlog::info(
      "diagnostics: SBC at r* and {} + {} fresh rollouts (diagnostics.enabled: false "
      "skips them)",
      o.prior_rollouts, o.certificate_rollouts);
  try {
    const DiagnosticsFiles files = DiagnoseRun(run_dir, o, simulator);
    if (!files.plot_warning.empty()) spdlog::warn("{}", files.plot_warning);
    spdlog::info("diagnostics: {}", files.markdown);
    if (events == nullptr) return;
    for (const auto& [tag, value] : files.scalars) {
      events->AddScalar("diagnostics/" + tag, spec.inference.rounds, value);
    }
    for (const auto& png : files.images) {
      std::ifstream in(png, std::ios::binary);
      const std::string bytes((std::istreambuf_iterator<char>(in)),
                              std::istreambuf_iterator<char>());
      try {
        events->AddImagePng("plots/" + fs::path(png).stem().string(), spec.inference.rounds, bytes);
      } catch (const std::invalid_argument& e) {
        spdlog::warn("{}: {}", png, e.what());
      }
    }
  } catch (const std::exception& e) {
    util::ParkIfInterrupted();  // an interrupted simulator: the watcher reports
    spdlog::warn("diagnostics not written: {} (the certificate is; run ivpost diagnose {} again)",
                 e.what(), run_dir);
  }
}

// `started_rounds`: inference.rounds when the run started (0: not recorded).
// `saved_rounds`: see RunNote; kept up to date with each checkpoint.
RunOutcome Execute(const ExperimentSpec& spec, const std::string& run_dir, bool resume,
                   std::atomic<int64_t>* saved_rounds, int64_t started_rounds = 0) {
  io::SetupLogging((fs::path(run_dir) / "log.txt").string());
  at::set_num_threads(static_cast<int>(spec.threads));
  const c10::Device device(spec.device);
  if (!device.is_cpu() && !at::hasCUDA()) {
    throw std::runtime_error(spec.source_path + ": device '" + spec.device +
                             "' requested but this LibTorch build has no CUDA");
  }
  const inference::ParameterSpace space = SpaceOf(spec);
  // Over MPI ranks, a DistributedSimulator: the other ranks simulate chunks.
  std::unique_ptr<inference::Simulator> simulator =
      MakeRankedSimulator(spec, space.dim(), SpecDir(spec));
  inference::SequentialInference inference(space, *simulator, FlowOptionsOf(spec), spec.inference,
                                           device);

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
    const int64_t done = inference.next_round();
    const std::string spec_yaml = (fs::path(run_dir) / "spec.yaml").string();
    if (done > spec.inference.rounds) {
      throw std::runtime_error(
          spec_yaml + ": inference.rounds is " + std::to_string(spec.inference.rounds) + " but " +
          std::to_string(done) + " rounds are already done; rounds can only be raised");
    }
    if (started_rounds > 0 && spec.inference.rounds > started_rounds) {
      spdlog::info("inference.rounds raised from {} to {} ({})", started_rounds,
                   spec.inference.rounds, spec_yaml);
    }
    if (done == spec.inference.rounds) {
      spdlog::info(
          "run {} is complete ({} of {} rounds); writing its report again (raise "
          "inference.rounds in {} to run more)",
          run_dir, done, spec.inference.rounds, spec_yaml);
    } else {
      spdlog::info("resuming {} at round {}/{}", run_dir, done + 1, spec.inference.rounds);
    }
  } else {
    spdlog::info("run {}: {} rounds x {} simulations, {} parameters, simulator {}, seed {}",
                 run_dir, spec.inference.rounds, spec.inference.simulations_per_round, space.dim(),
                 spec.simulator.type, spec.seed);
  }
  int64_t epoch_offset = 0;
  for (const auto& row : previous_rows)
    epoch_offset += static_cast<int64_t>(row[MetricsColumn(row, "epochs")]);
  saved_rounds->store(inference.next_round());
  const bool complete = inference.next_round() == spec.inference.rounds;
  RunWriter writer(spec, run_dir, previous_rows, epoch_offset, saved_rounds, !complete);
  RunOutcome out;
  out.run_dir = run_dir;
  out.certificate_path = writer.certificate_path();
  try {
    out.rounds = inference.Run(&writer);
  } catch (const std::exception& e) {
    util::ParkIfInterrupted();  // a simulator the interrupt stopped: the watcher reports
    LogErrorToFileOnly(e.what());
    if (inference.next_round() == 0) {
      spdlog::error(
          "no round is saved (round 1 did not complete); run the same command again "
          "to start {} over",
          run_dir);
    } else {
      spdlog::error("rounds 1..{} are saved; continue with: ivpost run --resume {}",
                    inference.next_round(), run_dir);
    }
    throw;
  }
  spdlog::info("done: certificate {}", out.certificate_path);
  // The diagnosis of the finished certificate (docs/diagnostics.md), before the
  // report that links it; a run that was complete has it already unless
  // diagnostics.json is gone.
  if (!complete || !fs::exists(fs::path(run_dir) / "diagnostics.json")) {
    DiagnoseAtEnd(spec, run_dir, simulator.get(), writer.events());
  }
  const ReportResult report = WriteReport(run_dir);
  // A run that was complete already has the plots and the session end in its
  // event files: no new file for it.
  if (!complete) {
    for (const auto& png : report.images) {
      std::ifstream in(png, std::ios::binary);
      const std::string bytes((std::istreambuf_iterator<char>(in)),
                              std::istreambuf_iterator<char>());
      try {
        writer.events()->AddImagePng("plots/" + fs::path(png).stem().string(),
                                     spec.inference.rounds, bytes);
      } catch (const std::invalid_argument& e) {
        spdlog::warn("{}: {}", png, e.what());
      }
    }
    writer.events()->EndHParamsSession(io::SessionStatus::kSuccess, WallClock());
    writer.events()->Flush();
  }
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

std::vector<io::HParam> RunHParams(const ExperimentSpec& spec) {
  using io::HParam;
  std::string parameters;
  for (const auto& p : spec.parameters) parameters += (parameters.empty() ? "" : ",") + p.name;
  const inference::ConditionRule& rule = spec.inference.condition;
  std::string condition = "max_reward";
  if (rule.kind == inference::ConditionRule::Kind::kQuantile) {
    condition = "quantile " + io::FormatNumber(rule.quantile);
  } else if (rule.kind == inference::ConditionRule::Kind::kFixed) {
    condition = "fixed";
    for (double v : rule.value) condition += " " + io::FormatNumber(v);
  }
  const inference::TrainingOptions& t = spec.inference.training;
  const bool mixture = spec.flow_type == flows::FlowType::kMdn;
  return {
      HParam::String("name", spec.name, "the spec's name"),
      HParam::Number("seed", static_cast<double>(spec.seed)),
      HParam::Number("rounds", static_cast<double>(spec.inference.rounds), "inference.rounds"),
      HParam::Number("simulations", static_cast<double>(spec.inference.simulations_per_round),
                     "inference.simulations_per_round"),
      HParam::String("simulator", spec.simulator.type, "simulator.type"),
      HParam::String("policy", spec.simulator.policy, "simulator.policy as the spec gives it"),
      HParam::String("parameters", parameters, "the inferred parameters, in order"),
      HParam::String("flow", flows::FlowTypeName(spec.flow_type), "the density estimator"),
      // A mixture (mdn) has neither transforms nor residual blocks: 0, not MAF's defaults.
      HParam::Number("flow_transforms",
                     mixture ? 0.0 : static_cast<double>(spec.flow.transforms())),
      HParam::Number("flow_hidden", static_cast<double>(spec.flow.hidden())),
      HParam::Number("flow_blocks", mixture ? 0.0 : static_cast<double>(spec.flow.blocks())),
      HParam::String("loss", t.combined_loss ? "atomic+nll" : "atomic",
                     "APT's atomic loss, with the plain NLL on prior rows when combined"),
      HParam::Number("atoms", static_cast<double>(t.atoms)),
      HParam::String("support", spec.flow.bounded() ? "box" : "unbounded",
                     "inference.flow.support"),
      HParam::String("condition", condition, "how r* is chosen (inference.condition)"),
      HParam::Number("batch_size", static_cast<double>(t.batch_size)),
      HParam::Number("learning_rate", t.learning_rate),
  };
}

std::vector<io::HParamMetric> RunHParamMetrics(int64_t context_dim) {
  std::vector<io::HParamMetric> m = {
      {"round/success_rate", "success",
       "share of the last round's simulations (drawn from the last proposal) that reach r*"}};
  for (const auto& name : ContextNames(context_dim)) {
    m.push_back({"round/r_star_" + name, "r* " + name, "the last round's r*"});
  }
  m.push_back(
      {"round/best_validation_loss", "validation loss", "the last round's best validation loss"});
  m.push_back({"time/wall_seconds", "wall s", "seconds spent in rounds, over every process"});
  m.push_back({"diagnostics/calibration/ece", "ECE",
               "expected calibration error of P(success | theta) on fresh rollouts "
               "(diagnostics.md)"});
  return m;
}

std::vector<std::string> ContextNames(int64_t c) {
  if (c == 1) return {"reward"};
  std::vector<std::string> names;
  for (int64_t i = 0; i < c; ++i) names.push_back("x" + std::to_string(i));
  return names;
}

RunOutcome RunExperiment(const ExperimentSpec& spec, const std::string& run_dir_arg) {
  const std::string run_dir = run_dir_arg.empty() ? NewRunDir(spec) : run_dir_arg;
  CheckNewRunDir(run_dir, spec);
  fs::create_directories(run_dir);
  const RunLock lock(run_dir);
  std::atomic<int64_t> saved_rounds(0);
  const auto note = RunNote(&saved_rounds, run_dir);
  CheckNewRunDir(run_dir, spec);  // again under the lock: another run may have just written it
  if (!EmptyButLock(run_dir)) {
    spdlog::info("{}: restarting this spec's run from round 1 (it stopped before saving a round)",
                 run_dir);
    // The aborted attempt's event files would repeat its scalars in TensorBoard.
    for (const auto& e : fs::directory_iterator(run_dir)) {
      if (e.path().filename().string().rfind("events.out.tfevents.", 0) == 0) fs::remove(e.path());
    }
  }
  util::AtomicWriteText((fs::path(run_dir) / "spec.yaml").string(), spec.resolved_yaml);
  YAML::Emitter info;
  info << YAML::BeginMap << YAML::Key << "spec_path" << YAML::Value
       << fs::absolute(spec.source_path).string() << YAML::Key << "created" << YAML::Value
       << UtcNow("%Y-%m-%dT%H:%M:%SZ") << YAML::Key << "ivpost_version" << YAML::Value
       << IVPOST_VERSION << YAML::Key << "started_spec" << YAML::Value << YAML::Literal
       << spec.resolved_yaml << YAML::EndMap;
  util::AtomicWriteText((fs::path(run_dir) / "run.yaml").string(),
                        std::string(info.c_str()) + "\n");
  return Execute(spec, run_dir, /*resume=*/false, &saved_rounds);
}

bool IsRunOfSpec(const std::string& run_dir, const ExperimentSpec& spec) {
  const fs::path path = fs::path(run_dir) / "spec.yaml";
  const std::string text = ReadText(path);
  if (text == spec.resolved_yaml) return true;
  // A run of ivpost 0.1 recorded no flow support (its flow was unbounded):
  // compared with the support written in.
  try {
    return ParseRunSpec(text, path.string()).resolved_yaml == spec.resolved_yaml;
  } catch (const SpecError&) {
    return false;
  }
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
  const RunLock lock(run_dir);
  std::atomic<int64_t> saved_rounds(-1);
  const auto note = RunNote(&saved_rounds, run_dir);
  const YAML::Node info = YAML::LoadFile(info_path.string());
  // Parse as if from the original spec's location, so relative paths (command
  // argv, policy files) resolve exactly as in the first run; but a problem in
  // the file is reported under the name of the file that has it.
  const std::string original =
      info["spec_path"] ? info["spec_path"].as<std::string>() : spec_path.string();
  ExperimentSpec spec;
  try {
    spec = ParseRunSpec(ReadText(spec_path), original);
  } catch (const SpecError& e) {
    std::string what = e.what();
    if (what.rfind(original, 0) == 0) what = spec_path.string() + what.substr(original.size());
    throw SpecError(what);
  }
  int64_t started_rounds = 0;
  if (info["started_spec"]) {
    const std::string started = info["started_spec"].as<std::string>();
    CheckResumedSpec(spec_path, started, spec);
    const YAML::Node root = YAML::Load(started);
    const YAML::Node inf = root["inference"];
    started_rounds = inf && inf.IsMap() && inf["rounds"] ? inf["rounds"].as<int64_t>()
                                                         : inference::SequentialOptions{}.rounds;
  } else {
    spdlog::warn(
        "{}: records no started_spec (a run of an older ivpost); the model-defining "
        "keys of {} are not compared",
        info_path.string(), spec_path.string());
  }
  return Execute(spec, run_dir, /*resume=*/true, &saved_rounds, started_rounds);
}

}  // namespace ivpost::experiment
