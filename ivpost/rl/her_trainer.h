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
//
// Stand-ins and MPI ranks (docs/her.md, "Over MPI ranks"): her.stand_ins S
// workers, each with its own rollouts, replay buffer and minibatch rows; under
// `mpirun -np K` every rank runs Train on S/K of them, gradients averaged over
// the ranks before each Adam step, normaliser moments added in stand-in order;
// rank 0 alone reads and writes training_dir.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "ivpost/rl/her_config.h"
#include "ivpost/rl/her_metrics.h"

namespace ivpost::rl {

struct TrainResult {
  std::vector<EpochRecord> history;
  bool resumed = false;
  bool stopped_early = false;
  std::string policy_path;    ///< exported policy (empty if policy_out is empty)
  double final_success = -1;  ///< over final_eval_episodes, if run
};

class HerTrainer {
 public:
  explicit HerTrainer(HerConfig config);
  /// Trains to `epochs` (or the stop rule), resuming from training_dir/state.pt
  /// unless `fresh`. Throws std::runtime_error naming the file for a checkpoint
  /// that does not match the spec (task, network shape), or naming the spec
  /// when the MPI rank count does not divide her.stand_ins. Over MPI ranks every
  /// rank must call it; each returns the same history, and only rank 0's
  /// result has the exported policy.
  TrainResult Train(bool fresh = false);

 private:
  HerConfig config_;
};

}  // namespace ivpost::rl
