#include "ivpost/rl/her_trainer.h"

#include <ATen/Parallel.h>
#include <spdlog/spdlog.h>
#include <torch/serialize/input-archive.h>
#include <torch/serialize/output-archive.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <optional>
#include <sstream>
#include <stdexcept>

#include "ivpost/dist/comm.h"
#include "ivpost/io/csv.h"
#include "ivpost/io/log.h"
#include "ivpost/io/progress.h"
#include "ivpost/io/tfevents.h"
#include "ivpost/io/verified_archive.h"
#include "ivpost/policies/torchscript_policy.h"
#include "ivpost/rl/ddpg.h"
#include "ivpost/rl/evaluate.h"
#include "ivpost/rl/replay_buffer.h"
#include "ivpost/util/atomic_file.h"
#include "ivpost/util/random.h"
#include "ivpost/util/signals.h"
#include "ivpost/util/timer.h"

namespace ivpost::rl {
namespace {

namespace fs = std::filesystem;
namespace fetch = envs::fetch;
using util::Clock;

constexpr int64_t kStateVersion = 1;
constexpr int64_t kT = fetch::kEpisodeSteps;

// Random-stream purposes: every draw of training is keyed by (seed, purpose, index).
enum Purpose : uint64_t {
  kResetStream = 1,  // exploration episodes' initial states and goals
  kNoiseStream,      // Gaussian action noise
  kRandomActStream,  // the random_eps coin and the uniform action
  kStoreStream,      // replay overwrite slots
  kSampleStream,     // minibatches
  kNormStream,       // normaliser samples
  kEvalStream,       // per-epoch evaluation episodes
  kFinalEvalStream,  // the exported policy's measurement
  kRefillStream,     // episodes that refill the buffer after a resume
  kInitStream,       // network initialisation
  kStandInStream,    // a stand-in's minibatch key from the one-stand-in key
};

uint64_t StreamKey(uint64_t seed, uint64_t purpose, uint64_t index = 0) {
  return util::Mix64(util::Mix64(util::Mix64(seed) ^ purpose) ^ index);
}

/// Stand-in j's key of the S derived from the key one stand-in uses (that key itself for S = 1).
uint64_t StandInKey(uint64_t key, int64_t stand_ins, int64_t j) {
  return stand_ins == 1 ? key : StreamKey(key, kStandInStream, static_cast<uint64_t>(j));
}

/// Stand-in j's share [first, end) of `count` items split over `stand_ins`, in order.
int64_t ShareStart(int64_t count, int64_t stand_ins, int64_t j) { return count * j / stand_ins; }

void AppendMoments(std::string* out, const Moments& m) {
  const int64_t n = static_cast<int64_t>(m.sum.size());
  const size_t at = out->size();
  out->resize(at + sizeof(int64_t) + sizeof(double) * (2 * n + 1));
  char* p = out->data() + at;
  std::memcpy(p, &n, sizeof n);
  p += sizeof n;
  std::memcpy(p, m.sum.data(), sizeof(double) * n);
  p += sizeof(double) * n;
  std::memcpy(p, m.sumsq.data(), sizeof(double) * n);
  p += sizeof(double) * n;
  std::memcpy(p, &m.count, sizeof(double));
}

Moments ReadMoments(const std::string& in, size_t* pos) {
  Moments m;
  int64_t n = 0;
  if (*pos + sizeof n > in.size()) throw std::runtime_error("her: truncated normaliser moments");
  std::memcpy(&n, in.data() + *pos, sizeof n);
  *pos += sizeof n;
  const size_t bytes = sizeof(double) * (2 * static_cast<size_t>(n) + 1);
  if (n < 0 || *pos + bytes > in.size())
    throw std::runtime_error("her: truncated normaliser moments");
  const char* p = in.data() + *pos;
  m.sum.resize(n);
  m.sumsq.resize(n);
  std::memcpy(m.sum.data(), p, sizeof(double) * n);
  std::memcpy(m.sumsq.data(), p + sizeof(double) * n, sizeof(double) * n);
  std::memcpy(&m.count, p + 2 * sizeof(double) * n, sizeof(double));
  *pos += bytes;
  return m;
}

/// Rows of several minibatches, concatenated in order.
Transitions Concat(const std::vector<Transitions>& parts) {
  if (parts.size() == 1) return parts[0];
  auto cat = [&](at::Tensor Transitions::*field) {
    std::vector<at::Tensor> v;
    for (const Transitions& t : parts) v.push_back(t.*field);
    return at::cat(v, 0);
  };
  Transitions out;
  out.obs = cat(&Transitions::obs);
  out.obs_next = cat(&Transitions::obs_next);
  out.g = cat(&Transitions::g);
  out.actions = cat(&Transitions::actions);
  out.reward = cat(&Transitions::reward);
  return out;
}

/// Replaces the network's gradients (each the mean over this rank's rows) by
/// their average over the ranks: with equal shares, the mean over all rows.
void AverageGradientsOverRanks(Mlp& network) {
  at::NoGradGuard no_grad;
  std::vector<at::Tensor> grads, flat;
  for (auto& p : network->parameters()) {
    if (p.grad().defined()) {
      grads.push_back(p.grad());
      flat.push_back(p.grad().reshape(-1).to(at::kCPU));
    }
  }
  if (grads.empty()) return;
  at::Tensor all = at::cat(flat).contiguous();
  dist::AllreduceSum(all);
  all.div_(static_cast<double>(dist::Size()));
  int64_t off = 0;
  for (at::Tensor& g : grads) {
    g.copy_(all.narrow(0, off, g.numel()).view(g.sizes()));
    off += g.numel();
  }
}

// The history as a [epochs, columns] double tensor: state.pt's copy and metrics.csv's rows.
at::Tensor HistoryTensor(const std::vector<EpochRecord>& h) {
  const int64_t cols = static_cast<int64_t>(kEpochColumns.size());
  at::Tensor t = at::zeros({static_cast<int64_t>(h.size()), cols}, at::kDouble);
  auto a = t.accessor<double, 2>();
  for (size_t i = 0; i < h.size(); ++i) {
    for (int64_t k = 0; k < cols; ++k) a[i][k] = kEpochColumns[k].get(h[i]);
  }
  return t;
}

std::vector<EpochRecord> HistoryFromTensor(const at::Tensor& t) {
  std::vector<EpochRecord> h;
  const int64_t cols = static_cast<int64_t>(kEpochColumns.size());
  if (!t.defined() || t.dim() != 2 || t.size(1) != cols) return h;
  at::Tensor d = t.to(at::kDouble).contiguous();
  auto a = d.accessor<double, 2>();
  for (int64_t i = 0; i < d.size(0); ++i) {
    EpochRecord r;
    for (int64_t k = 0; k < cols; ++k) kEpochColumns[k].set(r, a[i][k]);
    h.push_back(r);
  }
  return h;
}

struct Counters {
  int64_t epoch = 0, env_steps = 0, episodes = 0, updates = 0, resumes = 0;
  double wall_s = 0;
};

void WriteState(torch::serialize::OutputArchive& archive, const HerConfig& c,
                const DdpgAgent& agent, const Counters& n,
                const std::vector<EpochRecord>& history) {
  archive.write("version", c10::IValue(kStateVersion));
  archive.write("task", c10::IValue(fetch::TaskName(c.task)));
  archive.write("hidden", c10::IValue(c.ddpg.hidden));
  archive.write("layers", c10::IValue(c.ddpg.layers));
  archive.write("epoch", c10::IValue(n.epoch));
  archive.write("env_steps", c10::IValue(n.env_steps));
  archive.write("episodes", c10::IValue(n.episodes));
  archive.write("updates", c10::IValue(n.updates));
  archive.write("resumes", c10::IValue(n.resumes));
  archive.write("wall_s", c10::IValue(n.wall_s));
  archive.write("history", HistoryTensor(history));
  agent.Save(archive);
}

void SaveState(const std::string& path, const HerConfig& c, const DdpgAgent& agent,
               const Counters& n, const std::vector<EpochRecord>& history) {
  torch::serialize::OutputArchive archive;
  WriteState(archive, c, agent, n, history);
  io::SaveVerifiedArchive(archive, path);
}

int64_t ReadInt(torch::serialize::InputArchive& a, const std::string& key,
                const std::string& path) {
  c10::IValue v;
  if (!a.try_read(key, v) || !v.isInt())
    throw std::runtime_error(path + ": checkpoint has no integer '" + key + "'");
  return v.toInt();
}

/// Reads a state written by WriteState; `path` names it in errors.
void ReadState(torch::serialize::InputArchive& archive, const std::string& path, const HerConfig& c,
               DdpgAgent* agent, Counters* n, std::vector<EpochRecord>* history) {
  if (ReadInt(archive, "version", path) != kStateVersion) {
    throw std::runtime_error(path + ": unsupported checkpoint version");
  }
  c10::IValue task;
  if (!archive.try_read("task", task) || !task.isString())
    throw std::runtime_error(path + ": checkpoint has no task");
  if (task.toStringRef() != fetch::TaskName(c.task)) {
    throw std::runtime_error(path + ": checkpoint is for task '" + task.toStringRef() +
                             "', the spec trains '" + fetch::TaskName(c.task) +
                             "' (use another training_dir or --fresh)");
  }
  const int64_t hidden = ReadInt(archive, "hidden", path),
                layers = ReadInt(archive, "layers", path);
  if (hidden != c.ddpg.hidden || layers != c.ddpg.layers) {
    throw std::runtime_error(path + ": checkpoint networks are " + std::to_string(layers) + " x " +
                             std::to_string(hidden) + ", the spec asks for " +
                             std::to_string(c.ddpg.layers) + " x " + std::to_string(c.ddpg.hidden));
  }
  n->epoch = ReadInt(archive, "epoch", path);
  n->env_steps = ReadInt(archive, "env_steps", path);
  n->episodes = ReadInt(archive, "episodes", path);
  n->updates = ReadInt(archive, "updates", path);
  n->resumes = ReadInt(archive, "resumes", path);
  c10::IValue wall;
  if (archive.try_read("wall_s", wall) && wall.isDouble()) n->wall_s = wall.toDouble();
  at::Tensor h;
  if (archive.try_read("history", h)) *history = HistoryFromTensor(h);
  try {
    agent->Load(archive);
  } catch (const std::exception& e) {
    throw std::runtime_error(path + ": " + e.what());
  }
}

void LoadState(const std::string& path, const HerConfig& c, DdpgAgent* agent, Counters* n,
               std::vector<EpochRecord>* history) {
  // Checks the integrity record (io/verified_archive.h) before anything is parsed.
  torch::serialize::InputArchive archive =
      io::LoadVerifiedArchive(path, "not a HER checkpoint").archive;
  ReadState(archive, path, c, agent, n, history);
}

/// Rank 0's whole training state (agent, counters, history; `resumed` first)
/// on every rank, so that all ranks start from identical networks, Adam states
/// and normalisers.
void BroadcastState(const HerConfig& c, DdpgAgent* agent, Counters* n,
                    std::vector<EpochRecord>* history, bool* resumed) {
  std::string bytes;
  if (dist::IsRoot()) {
    torch::serialize::OutputArchive archive;
    WriteState(archive, c, *agent, *n, *history);
    std::ostringstream os;
    archive.save_to(os);
    bytes = std::string(1, *resumed ? '1' : '0') + os.str();
  }
  dist::Broadcast(&bytes);
  if (dist::IsRoot()) return;
  if (bytes.empty()) throw std::runtime_error("her: rank 0 broadcast an empty training state");
  *resumed = bytes[0] == '1';
  std::istringstream is(bytes.substr(1));
  torch::serialize::InputArchive archive;
  archive.load_from(is);
  ReadState(archive, "rank 0's training state", c, agent, n, history);
}

/// The exported policy's metadata after `n` of training.
policies::PolicyMetadata Metadata(const HerConfig& c, const Counters& n) {
  policies::PolicyMetadata meta;
  meta.task = fetch::TaskName(c.task);
  meta.training_env_steps = n.env_steps;
  meta.training_epochs = n.epoch;
  meta.seed = c.seed;
  meta.train_wall_seconds = n.wall_s;
  meta.source = "ivpost her train " + c.source_path;
  return meta;
}

void WriteMetrics(const std::string& path, const std::vector<EpochRecord>& history) {
  io::WriteCsv(path, EpochRecordHeader(), HistoryTensor(history));
}

}  // namespace

HerTrainer::HerTrainer(HerConfig config) : config_(std::move(config)) {
  if (config_.training_dir.empty())
    throw std::invalid_argument("HerTrainer: training_dir is empty");
}

TrainResult HerTrainer::Train(bool fresh) {
  const HerConfig& c = config_;
  const HerOptions& h = c.her;
  // Stand-ins and ranks (docs/her.md, "Over MPI ranks"): this rank holds
  // stand-ins [first_stand_in, first_stand_in + local) of the S.
  const int64_t S = h.stand_ins, K = dist::Size();
  if (S < 1 || h.rollouts_per_cycle % S != 0 || h.batch_size % S != 0 ||
      h.buffer_episodes % S != 0 || (h.normalizer_samples > 0 && h.normalizer_samples % S != 0)) {
    throw std::invalid_argument(
        "HerTrainer: stand_ins must be >= 1 and divide rollouts_per_cycle, batch_size, "
        "buffer_episodes and normalizer_samples");
  }
  if (S % K != 0) {
    throw std::runtime_error((c.source_path.empty() ? std::string() : c.source_path + ": ") +
                             "her.stand_ins: " + std::to_string(S) +
                             " stand-ins cannot be spread evenly over " + std::to_string(K) +
                             " MPI ranks (stand_ins must be a multiple of the rank count; "
                             "--set her.stand_ins=N changes it)");
  }
  const bool root = dist::IsRoot();
  const int64_t local = S / K, first_stand_in = dist::Rank() * local;
  const std::string state_path = (fs::path(c.training_dir) / "state.pt").string();
  const std::string metrics_path = (fs::path(c.training_dir) / "metrics.csv").string();
  const std::string latest_path = (fs::path(c.training_dir) / "policy_latest.pt").string();
  if (root) {
    fs::create_directories(c.training_dir);
    io::SetupLogging((fs::path(c.training_dir) / "log.txt").string());
  } else {
    io::Logger()->set_level(spdlog::level::warn);  // rank 0 reports; the others only warn
  }
  at::set_num_threads(static_cast<int>(c.threads));

  auto model =
      fetch::FetchModel::Load(c.model_path.empty() ? fetch::DefaultTabletopPath() : c.model_path);
  DdpgAgent agent(fetch::kObsDim, fetch::kGoalDim, fetch::kActionDim, c.ddpg,
                  StreamKey(c.seed, kInitStream), at::Device(c.device));
  if (K > 1) agent.set_gradient_reducer(AverageGradientsOverRanks);
  std::vector<ReplayBuffer> buffers;  // this rank's stand-ins', in order
  buffers.reserve(static_cast<size_t>(local));
  for (int64_t j = 0; j < local; ++j) {
    buffers.emplace_back(h.buffer_episodes / S, kT, fetch::kObsDim, fetch::kGoalDim,
                         fetch::kActionDim, h.replay_k, fetch::kDistanceThreshold);
  }
  EpisodeRunner explore(model, c.task, h.rollouts_per_cycle / K, c.workers, c.puck);
  // Every stand-in evaluates its share of test_rollouts in runs of the same
  // size whatever K, so that the actor sees the same batches.
  EpisodeRunner evaluator(model, c.task, std::min<int64_t>((h.test_rollouts + S - 1) / S, 100),
                          c.workers, c.puck);

  TrainResult result;
  Counters n;
  std::vector<EpochRecord>& history = result.history;
  if (root && !fresh && fs::exists(state_path)) {
    util::RemoveStaleTemporaries(c.training_dir);  // left by a run killed mid-write
    LoadState(state_path, c, &agent, &n, &history);
    ++n.resumes;
    result.resumed = true;
    spdlog::info("resuming {} from {}: epoch {}/{}, {} env steps, {} updates", c.name, state_path,
                 n.epoch, h.epochs, n.env_steps, n.updates);
  } else if (root) {
    spdlog::info("training {} ({} task) from scratch into {}", c.name, fetch::TaskName(c.task),
                 c.training_dir);
  }
  if (K > 1) BroadcastState(c, &agent, &n, &history, &result.resumed);
  // The epochs state.pt holds, for the line on SIGINT or SIGTERM (util/signals.h).
  std::atomic<int64_t> saved_epochs(result.resumed ? n.epoch : 0);
  std::optional<util::InterruptNote> note;
  if (root) {
    note.emplace([&saved_epochs, state_path]() -> std::string {
      const int64_t e = saved_epochs.load();
      if (e == 0) return "no epoch of this training is saved yet";
      return state_path + (e == 1 ? " has epoch 1" : " has epochs 1.." + std::to_string(e)) +
             " saved; run the same command again (without --fresh) to continue";
    });
  }
  spdlog::info(
      "her: {} rollouts/cycle, batch {}, {} cycles x {} updates per epoch, {} torch threads, {} "
      "env workers",
      h.rollouts_per_cycle, h.batch_size, h.cycles, h.batches, c.threads, c.workers);
  if (S > 1 || K > 1) {
    spdlog::info("her: {} stand-ins ({} rollouts, batch {} each) over {} MPI rank{}", S,
                 h.rollouts_per_cycle / S, h.batch_size / S, K, K == 1 ? "" : "s");
  }
  if (h.grasped_start > 0) {
    spdlog::info("her: {:.0f}% of exploration episodes start grasped from epoch {} on",
                 100 * h.grasped_start, h.grasped_start_from_epoch);
  }

  const double max_a = c.ddpg.max_action;
  // The actor on rows [bounds[k], bounds[k+1]) separately: one call per
  // stand-in, so its batches do not depend on how many stand-ins this rank holds.
  auto act_by_stand_in = [&](const at::Tensor& obs, const at::Tensor& goal,
                             const std::vector<int64_t>& bounds) {
    if (bounds.size() <= 2) return agent.Act(obs, goal);
    std::vector<at::Tensor> parts;
    for (size_t k = 0; k + 1 < bounds.size(); ++k) {
      const int64_t m = bounds[k + 1] - bounds[k];
      if (m > 0)
        parts.push_back(agent.Act(obs.narrow(0, bounds[k], m), goal.narrow(0, bounds[k], m)));
    }
    return at::cat(parts, 0);
  };
  // Exploration (TD _select_actions): pi(s) + noise_eps * max * N(0, I), clipped;
  // with probability random_eps the whole action is replaced by U(-max, max)^4.
  auto explore_act = [&](uint64_t first_episode, uint64_t noise_key, uint64_t random_key,
                         std::vector<int64_t> bounds) -> BatchActFn {
    return [&, first_episode, noise_key, random_key, bounds](const at::Tensor& obs,
                                                             const at::Tensor& goal, int64_t t) {
      at::Tensor a = act_by_stand_in(obs, goal, bounds).contiguous();
      float* p = a.data_ptr<float>();
      const int64_t rows = a.size(0), ad = a.size(1);
      for (int64_t i = 0; i < rows; ++i) {
        const uint64_t step =
            (first_episode + static_cast<uint64_t>(i)) * kT + static_cast<uint64_t>(t);
        float* row = p + i * ad;
        for (int64_t j = 0; j < ad; ++j) {
          const double noise = h.noise_eps * max_a * util::CounterNormal(noise_key, step * ad + j);
          row[j] = static_cast<float>(std::clamp(row[j] + noise, -max_a, max_a));
        }
        if (util::CounterUniform(random_key, step * (ad + 1)) < h.random_eps) {
          for (int64_t j = 0; j < ad; ++j) {
            row[j] = static_cast<float>(
                max_a * (2.0 * util::CounterUniform(random_key, step * (ad + 1) + 1 + j) - 1.0));
          }
        }
      }
      return a;
    };
  };
  const BatchActFn greedy = [&](const at::Tensor& obs, const at::Tensor& goal, int64_t) {
    return agent.Act(obs, goal);
  };

  EpisodeBatch batch;
  const int64_t norm_samples =
      h.normalizer_samples > 0 ? h.normalizer_samples : kT * h.rollouts_per_cycle;

  // Global episodes [first, first + count): stand-in j's share is
  // [first + ShareStart(count, S, j), first + ShareStart(count, S, j + 1)).
  // This rank runs its stand-ins' shares (one contiguous block) in one
  // lockstep call and returns them per local stand-in, with each one's first
  // global episode.
  struct Share {
    EpisodeBatch episodes;
    uint64_t first = 0;
  };
  auto collect = [&](int64_t count, uint64_t reset_key, uint64_t first, uint64_t noise_key,
                     uint64_t random_key) {
    const int64_t lo = ShareStart(count, S, first_stand_in),
                  hi = ShareStart(count, S, first_stand_in + local);
    std::vector<int64_t> bounds;
    for (int64_t j = first_stand_in; j <= first_stand_in + local; ++j)
      bounds.push_back(ShareStart(count, S, j) - lo);
    std::vector<Share> shares(static_cast<size_t>(local));
    if (hi > lo) {
      explore.Run(hi - lo, reset_key, first + static_cast<uint64_t>(lo),
                  explore_act(first + static_cast<uint64_t>(lo), noise_key, random_key, bounds),
                  &batch);
    }
    for (int64_t j = 0; j < local; ++j) {
      shares[j].first = first + static_cast<uint64_t>(lo + bounds[j]);
      if (hi <= lo) continue;
      shares[j].episodes = local == 1 ? batch : batch.Slice(bounds[j], bounds[j + 1] - bounds[j]);
    }
    return shares;
  };

  // The grasped-start schedule is a function of the epoch, so a resumed run
  // (and its refill) explores exactly as an uninterrupted one would.
  auto set_grasped_for_epoch = [&](int64_t epoch) {
    explore.set_grasped_start(epoch >= h.grasped_start_from_epoch ? h.grasped_start : 0.0);
  };
  if (result.resumed && n.epoch < h.epochs) {
    set_grasped_for_epoch(n.epoch + 1);
    const int64_t refill =
        h.resume_refill_episodes >= 0 ? h.resume_refill_episodes : h.cycles * h.rollouts_per_cycle;
    const uint64_t refill_seed = StreamKey(c.seed, kRefillStream, static_cast<uint64_t>(n.resumes));
    for (int64_t done = 0; done < refill; done += h.rollouts_per_cycle) {
      const int64_t k = std::min(h.rollouts_per_cycle, refill - done);
      std::vector<Share> shares =
          collect(k, refill_seed, static_cast<uint64_t>(done), StreamKey(refill_seed, kNoiseStream),
                  StreamKey(refill_seed, kRandomActStream));
      for (int64_t j = 0; j < local; ++j) {
        if (shares[j].episodes.n == 0) continue;
        buffers[j].Store(shares[j].episodes, StreamKey(refill_seed, kStoreStream, shares[j].first));
      }
    }
    int64_t stored = 0;
    for (const ReplayBuffer& b : buffers) stored += b.size();
    stored = dist::AllreduceSum(stored);
    spdlog::info("refilled the replay buffer with {} episodes of the current policy", stored);
  }

  // This rank's rows of update `u`'s minibatch: its stand-ins' minibatches in order.
  auto sample = [&](int64_t u) {
    const uint64_t key = StreamKey(c.seed, kSampleStream, static_cast<uint64_t>(u));
    std::vector<Transitions> parts;
    for (int64_t j = 0; j < local; ++j) {
      parts.push_back(buffers[j].Sample(h.batch_size / S, StandInKey(key, S, first_stand_in + j)));
    }
    return Concat(parts);
  };

  const auto session_start = Clock::now();
  const double wall_before = n.wall_s;
  int64_t good_epochs = 0;
  for (const auto& r : history)
    good_epochs = (h.stop_success > 0 && r.success_rate >= h.stop_success) ? good_epochs + 1 : 0;
  std::optional<io::EventWriter> events;
  if (root) events.emplace(c.training_dir);

  while (n.epoch < h.epochs && !(h.stop_success > 0 && good_epochs >= h.stop_epochs)) {
    EpochRecord rec;
    rec.epoch = n.epoch + 1;
    double train_success = 0;
    UpdateStats sum;
    int64_t epoch_updates = 0;
    set_grasped_for_epoch(rec.epoch);
    std::optional<io::Progress> progress;
    if (root) {
      progress.emplace("epoch " + std::to_string(rec.epoch) + "/" + std::to_string(h.epochs),
                       h.cycles, "cycles");
    }
    for (int64_t cycle = 0; cycle < h.cycles; ++cycle) {
      auto t0 = Clock::now();
      const uint64_t first = static_cast<uint64_t>(n.episodes);
      std::vector<Share> shares =
          collect(h.rollouts_per_cycle, StreamKey(c.seed, kResetStream), first,
                  StreamKey(c.seed, kNoiseStream), StreamKey(c.seed, kRandomActStream));
      int64_t successes = 0;
      for (const Share& sh : shares) {
        for (uint8_t v : sh.episodes.success) successes += v;
      }
      successes = dist::AllreduceSum(successes);
      train_success += static_cast<double>(successes) / static_cast<double>(h.rollouts_per_cycle);
      for (int64_t j = 0; j < local; ++j) {
        buffers[j].Store(shares[j].episodes, StreamKey(c.seed, kStoreStream, shares[j].first));
      }
      if (S == 1) {
        agent.UpdateNormalizers(ReplayBuffer::SampleFrom(
            shares[0].episodes, norm_samples, StreamKey(c.seed, kNormStream, first),
            buffers[0].future_p(), fetch::kDistanceThreshold));
      } else {
        // Each stand-in's moments from zero, then all of them added in
        // stand-in order on every rank: the same statistics for any K.
        std::string mine;
        for (int64_t j = 0; j < local; ++j) {
          const auto [mo, mg] = agent.NormalizerMoments(ReplayBuffer::SampleFrom(
              shares[j].episodes, norm_samples / S, StreamKey(c.seed, kNormStream, shares[j].first),
              buffers[j].future_p(), fetch::kDistanceThreshold));
          AppendMoments(&mine, mo);
          AppendMoments(&mine, mg);
        }
        for (const std::string& from_rank : dist::Allgather(mine)) {
          size_t pos = 0;
          while (pos < from_rank.size()) {
            const Moments mo = ReadMoments(from_rank, &pos);
            const Moments mg = ReadMoments(from_rank, &pos);
            agent.AddNormalizerMoments(mo, mg);
          }
        }
      }
      n.episodes += h.rollouts_per_cycle;
      n.env_steps += h.rollouts_per_cycle * kT;
      rec.collect_s += util::SecondsSince(t0);

      t0 = Clock::now();
      for (int64_t b = 0; b < h.batches; ++b) {
        const UpdateStats s = agent.Update(sample(n.updates));
        sum.actor_loss += s.actor_loss;
        sum.critic_loss += s.critic_loss;
        sum.q_mean += s.q_mean;
        ++n.updates;
        ++epoch_updates;
      }
      agent.SoftUpdateTargets();  // once per cycle (TD)
      rec.update_s += util::SecondsSince(t0);
      if (progress) {
        progress->Update(
            cycle + 1,
            fmt::format("critic {:.4f}", sum.critic_loss / std::max<int64_t>(1, epoch_updates)));
      }
    }
    if (progress) progress->Finish();
    if (K > 1) {
      // The losses are means over this rank's rows: their average over ranks.
      at::Tensor l = at::tensor({sum.actor_loss, sum.critic_loss, sum.q_mean}, at::kDouble);
      dist::AllreduceSum(l);
      l.div_(static_cast<double>(K));
      sum.actor_loss = l[0].item<double>();
      sum.critic_loss = l[1].item<double>();
      sum.q_mean = l[2].item<double>();
    }

    auto t0 = Clock::now();
    // Stand-in j evaluates episodes [ShareStart(test_rollouts, S, j), ...) of
    // this epoch's; the successes are summed over ranks.
    int64_t successes = 0;
    for (int64_t j = first_stand_in; j < first_stand_in + local; ++j) {
      const int64_t lo = ShareStart(h.test_rollouts, S, j),
                    m = ShareStart(h.test_rollouts, S, j + 1) - lo;
      if (m == 0) continue;
      const double rate =
          evaluator.SuccessRate(m, StreamKey(c.seed, kEvalStream),
                                static_cast<uint64_t>(n.epoch) * h.test_rollouts + lo, greedy);
      successes += std::llround(rate * static_cast<double>(m));
    }
    successes = dist::AllreduceSum(successes);
    rec.success_rate = static_cast<double>(successes) / static_cast<double>(h.test_rollouts);
    rec.eval_s = util::SecondsSince(t0);
    n.epoch = rec.epoch;
    rec.env_steps = n.env_steps;
    rec.episodes = n.episodes;
    rec.updates = n.updates;
    rec.train_success = train_success / static_cast<double>(h.cycles);
    const double inv = 1.0 / static_cast<double>(std::max<int64_t>(1, epoch_updates));
    rec.actor_loss = sum.actor_loss * inv;
    rec.critic_loss = sum.critic_loss * inv;
    rec.q_mean = sum.q_mean * inv;
    n.wall_s = wall_before + util::SecondsSince(session_start);
    rec.wall_s = n.wall_s;
    history.push_back(rec);

    if (root) {
      // Persist in the order that keeps them consistent: state last, so a crash
      // between writes at worst repeats this epoch's files.
      policies::PolicyMetadata meta = Metadata(c, n);
      meta.source += " (epoch " + std::to_string(n.epoch) + ", not yet measured)";
      policies::SavePolicy(agent.ExportActor(), meta, latest_path);
      WriteMetrics(metrics_path, history);
      {
        const util::CommitSection commit;  // the checkpoint and the count together
        SaveState(state_path, c, agent, n, history);
        saved_epochs.store(n.epoch);
      }

      for (const EpochColumn& col : kEpochColumns) {
        if (col.tag != nullptr) events->AddScalar(col.tag, rec.epoch, col.get(rec));
      }
      events->Flush();
    }
    spdlog::info(
        "epoch {}/{}: success {:.3f} (exploration {:.3f}) | actor {:.4f} critic {:.5f} Q {:.3f} | "
        "{} steps | "
        "collect {:.1f}s update {:.1f}s eval {:.1f}s",
        rec.epoch, h.epochs, rec.success_rate, rec.train_success, rec.actor_loss, rec.critic_loss,
        rec.q_mean, rec.env_steps, rec.collect_s, rec.update_s, rec.eval_s);
    good_epochs = (h.stop_success > 0 && rec.success_rate >= h.stop_success) ? good_epochs + 1 : 0;
  }
  result.stopped_early = n.epoch < h.epochs;
  if (result.stopped_early) {
    spdlog::info("stopping: success >= {} in {} consecutive evaluations", h.stop_success,
                 h.stop_epochs);
  }

  // The export and its measurement: rank 0 alone (the others have the same
  // actor, and only rank 0 writes files).
  if (root && !c.policy_out.empty()) {
    policies::PolicyMetadata meta = Metadata(c, n);
    fs::create_directories(fs::path(c.policy_out).parent_path().empty()
                               ? fs::path(".")
                               : fs::path(c.policy_out).parent_path());
    policies::SavePolicy(agent.ExportActor(), meta, c.policy_out);
    result.policy_path = c.policy_out;
    if (c.final_eval_episodes > 0) {
      // Measured through the exported TorchScript file, exactly what users load.
      const PolicyEvalResult r =
          EvaluatePolicyFile(c.policy_out, c.task, c.final_eval_episodes,
                             StreamKey(c.seed, kFinalEvalStream), c.workers, c.model_path, c.puck);
      meta.measured_success = r.success_rate;
      meta.eval_episodes = r.episodes;
      policies::SaveMetadata(meta, c.policy_out);
      result.final_success = r.success_rate;
      spdlog::info("exported {}: success {:.3f} over {} episodes ({:.0f} s)", c.policy_out,
                   r.success_rate, r.episodes, r.seconds);
    }
  }
  return result;
}

}  // namespace ivpost::rl
