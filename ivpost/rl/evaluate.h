// HER's episodes over a fixed set of Fetch envs, run on envs::fetch::LockstepEnvs
// (envs/fetch/lockstep.h, shared with the FetchBox rollouts): every env step is
// one batched action call for all the call's episodes, then the envs step in
// parallel on the worker threads. Used for HER exploration, per-epoch
// evaluation and `ivpost policy eval`.
//
// Determinism: episode i of a call is reset from (seed, first_episode + i) and
// the action function sees the whole batch (one chunk of n rows, episode i in
// row i), so results do not depend on the worker count (tests/test_rl.cc).
#pragma once

#include <ATen/core/Tensor.h>

#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "ivpost/envs/fetch/fetch_env.h"
#include "ivpost/envs/fetch/lockstep.h"
#include "ivpost/rl/replay_buffer.h"

namespace ivpost::rl {

/// (obs [n, 25], goal [n, 3], t) -> actions [n, 4] float32. Called once per env step.
using BatchActFn = envs::fetch::LockstepPolicyFn;

class EpisodeRunner {
 public:
  /// `envs` env copies of `task` with puck `puck`, stepped by min(workers, envs)
  /// threads (at least one).
  EpisodeRunner(std::shared_ptr<const envs::fetch::FetchModel> model, envs::fetch::Task task,
                int64_t envs, int64_t workers, const envs::fetch::PuckParams& puck = {});

  int64_t envs() const { return lockstep_.size(); }

  /// From the next Run on, episode (seed, e) starts grasped (FetchEnv::ResetGrasped)
  /// when a counter coin keyed by (seed, e) falls below `fraction`; 0 turns it
  /// off. Exploration only: evaluation episodes always start from Reset.
  void set_grasped_start(double fraction);

  /// Runs n <= envs() episodes of kEpisodeSteps steps; fills `out` (resized to n).
  /// std::runtime_error for actions that are not [n, 4].
  void Run(int64_t n, uint64_t seed, uint64_t first_episode, const BatchActFn& act,
           EpisodeBatch* out);

  /// Episodes whose goal lies more than the success threshold above the
  /// puck's resting height: no push along the table can reach it, so their
  /// success rate says whether a pick-and-place policy has learnt to lift.
  struct LiftedGoals {
    int64_t episodes = 0, successes = 0;
  };

  /// Runs `episodes` episodes in chunks of envs() and returns the fraction that
  /// succeed at the last step (the HER evaluation: deterministic actor, success
  /// at step 50; TianhongDai/hindsight-experience-replay rl_modules/ddpg_agent.py
  /// `_eval_agent`); `lifted`, when given, receives the counts over the lifted
  /// goals.
  double SuccessRate(int64_t episodes, uint64_t seed, uint64_t first_episode, const BatchActFn& act,
                     LiftedGoals* lifted = nullptr);

  /// Episodes whose physics diverged in the last Run (their success counts as 0).
  int64_t diverged() const { return diverged_; }

 private:
  envs::fetch::LockstepEnvs lockstep_;
  double grasped_fraction_ = 0.0;
  int64_t diverged_ = 0;
};

}  // namespace ivpost::rl

namespace ivpost::rl {

/// `ivpost policy eval`: loads a TorchScript policy and returns its success rate
/// over `episodes` episodes of `task` (episodes keyed by (seed, 0..episodes-1)),
/// `envs_per_batch` envs in lockstep. Throws std::runtime_error naming the file
/// for a policy that cannot be loaded or returns bad actions.
struct PolicyEvalResult {
  double success_rate = 0;
  int64_t episodes = 0, successes = 0, diverged = 0;
  int64_t lifted_episodes = 0, lifted_successes = 0;  ///< EpisodeRunner::LiftedGoals
  double seconds = 0;
};
PolicyEvalResult EvaluatePolicyFile(const std::string& policy_path, envs::fetch::Task task,
                                    int64_t episodes, uint64_t seed, int64_t workers,
                                    const std::string& model_path = "",
                                    const envs::fetch::PuckParams& puck = {},
                                    int64_t envs_per_batch = 100);

}  // namespace ivpost::rl
