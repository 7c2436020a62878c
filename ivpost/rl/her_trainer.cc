#include "ivpost/rl/her_trainer.h"

#include <ATen/Parallel.h>
#include <spdlog/spdlog.h>
#include <torch/serialize/input-archive.h>
#include <torch/serialize/output-archive.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <filesystem>
#include <stdexcept>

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
};

uint64_t StreamKey(uint64_t seed, uint64_t purpose, uint64_t index = 0) {
  return util::Mix64(util::Mix64(util::Mix64(seed) ^ purpose) ^ index);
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

void SaveState(const std::string& path, const HerConfig& c, const DdpgAgent& agent,
               const Counters& n, const std::vector<EpochRecord>& history) {
  torch::serialize::OutputArchive archive;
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
  io::SaveVerifiedArchive(archive, path);
}

int64_t ReadInt(torch::serialize::InputArchive& a, const std::string& key,
                const std::string& path) {
  c10::IValue v;
  if (!a.try_read(key, v) || !v.isInt())
    throw std::runtime_error(path + ": checkpoint has no integer '" + key + "'");
  return v.toInt();
}

void LoadState(const std::string& path, const HerConfig& c, DdpgAgent* agent, Counters* n,
               std::vector<EpochRecord>* history) {
  // Checks the integrity record (io/verified_archive.h) before anything is parsed.
  torch::serialize::InputArchive archive =
      io::LoadVerifiedArchive(path, "not a HER checkpoint").archive;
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
  fs::create_directories(c.training_dir);
  io::SetupLogging((fs::path(c.training_dir) / "log.txt").string());
  at::set_num_threads(static_cast<int>(c.threads));
  const std::string state_path = (fs::path(c.training_dir) / "state.pt").string();
  const std::string metrics_path = (fs::path(c.training_dir) / "metrics.csv").string();
  const std::string latest_path = (fs::path(c.training_dir) / "policy_latest.pt").string();

  auto model =
      fetch::FetchModel::Load(c.model_path.empty() ? fetch::DefaultTabletopPath() : c.model_path);
  DdpgAgent agent(fetch::kObsDim, fetch::kGoalDim, fetch::kActionDim, c.ddpg,
                  StreamKey(c.seed, kInitStream), at::Device(c.device));
  ReplayBuffer buffer(h.buffer_episodes, kT, fetch::kObsDim, fetch::kGoalDim, fetch::kActionDim,
                      h.replay_k, fetch::kDistanceThreshold);
  EpisodeRunner explore(model, c.task, h.rollouts_per_cycle, c.workers, c.puck);
  EpisodeRunner evaluator(model, c.task, std::min<int64_t>(h.test_rollouts, 100), c.workers,
                          c.puck);

  TrainResult result;
  Counters n;
  std::vector<EpochRecord>& history = result.history;
  if (!fresh && fs::exists(state_path)) {
    util::RemoveStaleTemporaries(c.training_dir);  // left by a run killed mid-write
    LoadState(state_path, c, &agent, &n, &history);
    ++n.resumes;
    result.resumed = true;
    spdlog::info("resuming {} from {}: epoch {}/{}, {} env steps, {} updates", c.name, state_path,
                 n.epoch, h.epochs, n.env_steps, n.updates);
  } else {
    spdlog::info("training {} ({} task) from scratch into {}", c.name, fetch::TaskName(c.task),
                 c.training_dir);
  }
  // The epochs state.pt holds, for the line on SIGINT or SIGTERM (util/signals.h).
  std::atomic<int64_t> saved_epochs(result.resumed ? n.epoch : 0);
  const util::InterruptNote note([&saved_epochs, state_path]() -> std::string {
    const int64_t e = saved_epochs.load();
    if (e == 0) return "no epoch of this training is saved yet";
    return state_path + (e == 1 ? " has epoch 1" : " has epochs 1.." + std::to_string(e)) +
           " saved; run the same command again (without --fresh) to continue";
  });
  spdlog::info(
      "her: {} rollouts/cycle, batch {}, {} cycles x {} updates per epoch, {} torch threads, {} "
      "env workers",
      h.rollouts_per_cycle, h.batch_size, h.cycles, h.batches, c.threads, c.workers);
  if (h.grasped_start > 0) {
    spdlog::info("her: {:.0f}% of exploration episodes start grasped from epoch {} on",
                 100 * h.grasped_start, h.grasped_start_from_epoch);
  }

  const double max_a = c.ddpg.max_action;
  // Exploration (TD _select_actions): pi(s) + noise_eps * max * N(0, I), clipped;
  // with probability random_eps the whole action is replaced by U(-max, max)^4.
  auto explore_act = [&](uint64_t first_episode, uint64_t noise_key,
                         uint64_t random_key) -> BatchActFn {
    return [&, first_episode, noise_key, random_key](const at::Tensor& obs, const at::Tensor& goal,
                                                     int64_t t) {
      at::Tensor a = agent.Act(obs, goal).contiguous();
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
      explore.Run(k, refill_seed, static_cast<uint64_t>(done),
                  explore_act(static_cast<uint64_t>(done), StreamKey(refill_seed, kNoiseStream),
                              StreamKey(refill_seed, kRandomActStream)),
                  &batch);
      buffer.Store(batch, StreamKey(refill_seed, kStoreStream, static_cast<uint64_t>(done)));
    }
    spdlog::info("refilled the replay buffer with {} episodes of the current policy",
                 buffer.size());
  }

  const auto session_start = Clock::now();
  const double wall_before = n.wall_s;
  int64_t good_epochs = 0;
  for (const auto& r : history)
    good_epochs = (h.stop_success > 0 && r.success_rate >= h.stop_success) ? good_epochs + 1 : 0;
  io::EventWriter events(c.training_dir);

  while (n.epoch < h.epochs && !(h.stop_success > 0 && good_epochs >= h.stop_epochs)) {
    EpochRecord rec;
    rec.epoch = n.epoch + 1;
    double train_success = 0;
    UpdateStats sum;
    int64_t epoch_updates = 0;
    set_grasped_for_epoch(rec.epoch);
    io::Progress progress("epoch " + std::to_string(rec.epoch) + "/" + std::to_string(h.epochs),
                          h.cycles, "cycles");
    for (int64_t cycle = 0; cycle < h.cycles; ++cycle) {
      auto t0 = Clock::now();
      const uint64_t first = static_cast<uint64_t>(n.episodes);
      explore.Run(
          h.rollouts_per_cycle, StreamKey(c.seed, kResetStream), first,
          explore_act(first, StreamKey(c.seed, kNoiseStream), StreamKey(c.seed, kRandomActStream)),
          &batch);
      train_success += batch.SuccessRate();
      buffer.Store(batch, StreamKey(c.seed, kStoreStream, first));
      agent.UpdateNormalizers(
          ReplayBuffer::SampleFrom(batch, norm_samples, StreamKey(c.seed, kNormStream, first),
                                   buffer.future_p(), fetch::kDistanceThreshold));
      n.episodes += h.rollouts_per_cycle;
      n.env_steps += h.rollouts_per_cycle * kT;
      rec.collect_s += util::SecondsSince(t0);

      t0 = Clock::now();
      for (int64_t b = 0; b < h.batches; ++b) {
        const UpdateStats s = agent.Update(buffer.Sample(
            h.batch_size, StreamKey(c.seed, kSampleStream, static_cast<uint64_t>(n.updates))));
        sum.actor_loss += s.actor_loss;
        sum.critic_loss += s.critic_loss;
        sum.q_mean += s.q_mean;
        ++n.updates;
        ++epoch_updates;
      }
      agent.SoftUpdateTargets();  // once per cycle (TD)
      rec.update_s += util::SecondsSince(t0);
      progress.Update(
          cycle + 1,
          fmt::format("critic {:.4f}", sum.critic_loss / std::max<int64_t>(1, epoch_updates)));
    }
    progress.Finish();

    auto t0 = Clock::now();
    rec.success_rate =
        evaluator.SuccessRate(h.test_rollouts, StreamKey(c.seed, kEvalStream),
                              static_cast<uint64_t>(n.epoch) * h.test_rollouts, greedy);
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
      if (col.tag != nullptr) events.AddScalar(col.tag, rec.epoch, col.get(rec));
    }
    events.Flush();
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

  if (!c.policy_out.empty()) {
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
