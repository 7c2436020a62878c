// The HER training loop (TD rl_modules/ddpg_agent.py::learn; docs/her.md):
// per epoch, `cycles` x [collect `rollouts_per_cycle` exploration episodes in
// lockstep, store them, update the normalisers from HER-relabelled samples of
// them, `batches` DDPG updates, one soft target update], then an evaluation.
//
// Persistence: everything lives in `training_dir` (kept in the repository):
// state.pt (networks, targets, Adam states, normalisers, counters, the metrics
// history), metrics.csv, log.txt, TensorBoard events and policy_latest.pt,
// rewritten atomically after every epoch. A later `ivpost her train` with the
// same spec resumes from state.pt on any machine; the replay buffer is not
// saved (it would be ~100 MB) and is refilled with the current policy first.
#pragma once

#include "ivpost/rl/her_config.h"

#include <cstdint>
#include <string>
#include <vector>

namespace ivpost::rl {

/// One row of metrics.csv.
struct EpochRecord {
  int64_t epoch = 0;             ///< 1-based
  int64_t env_steps = 0;         ///< exploration steps so far (not counting evaluation)
  int64_t episodes = 0;
  int64_t updates = 0;
  double success_rate = 0;       ///< deterministic evaluation after the epoch
  double train_success = 0;      ///< the epoch's exploration episodes
  double actor_loss = 0, critic_loss = 0, q_mean = 0;  ///< means over the epoch's updates
  double collect_s = 0, update_s = 0, eval_s = 0, wall_s = 0;  ///< wall_s: total so far
};

/// Column names of metrics.csv, in EpochRecord order.
std::vector<std::string> EpochRecordHeader();

struct TrainResult {
  std::vector<EpochRecord> history;
  bool resumed = false;
  bool stopped_early = false;
  std::string policy_path;   ///< exported policy (empty if policy_out is empty)
  double final_success = -1; ///< over final_eval_episodes, if run
};

class HerTrainer {
 public:
  explicit HerTrainer(HerConfig config);
  /// Trains to `epochs` (or the stop rule), resuming from training_dir/state.pt
  /// unless `fresh`. Throws std::runtime_error naming the file for a checkpoint
  /// that does not match the spec (task, network shape).
  TrainResult Train(bool fresh = false);

 private:
  HerConfig config_;
};

}  // namespace ivpost::rl
