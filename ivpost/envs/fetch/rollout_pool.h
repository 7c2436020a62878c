// Batched, lockstep policy rollouts on Fetch-like MuJoCo envs (docs/fetchbox.md
// "Batched rollouts"): the FetchBox simulator's engine, built on LockstepEnvs
// (envs/fetch/lockstep.h, which HER's episode runner shares).
//
// A FetchRolloutPool owns workers x envs_per_worker FetchEnvs and `workers`
// threads (a LockstepEnvs). Run() takes the rollouts in waves of at most
// workers x envs_per_worker. Per wave: every env gets its job's puck (SetPuck
// only when it differs from the env's current one) and start, then all envs of
// the wave step in lockstep: one batched policy call per chunk on the caller's
// thread, then the threads step the envs in parallel, in contiguous slices
// (slices_per_worker per thread). After `policy_steps` env steps the grippers
// open and the scene settles for up to `settle_steps` steps
// (FetchEnv::SettleUntilRest), and the final puck state is read.
//
// Determinism (tests/test_fetchbox.cc, tests/test_rollout.cc): a rollout's
// result depends only on its job (puck, start, global row) and the policy,
// never on the worker count, the wave size or the batch split:
//  - an env's state is a pure function of its current puck (SetPuck re-runs the
//    setup from mj_resetData) and ResetTo restores that snapshot bit for bit;
//  - the policy sees fixed-shape chunks (LockstepPlacement::ByRow): row r of
//    the experiment always sits in slot r % policy_chunk of a [policy_chunk, .]
//    batch whose other slots hold other rollouts or zeros, so no action depends
//    on how rows are grouped (see lockstep.h).
//
// Nothing is allocated per env step by this code (buffers are sized per wave,
// the per-step work functions are built once per Run); the TorchScript forward
// allocates its own intermediate tensors.
#pragma once

#include <ATen/core/Tensor.h>

#include <array>
#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "ivpost/envs/fetch/fetch_env.h"
#include "ivpost/envs/fetch/lockstep.h"

namespace ivpost::envs::fetch {

/// The batched controller: obs [K, 25], goal [K, 3] float32 -> actions [K, 4]
/// (float32, or anything .to(kFloat) converts), K = policy_chunk. Called on the
/// thread that called Run, once per chunk per env step. Slots without a live
/// rollout hold zeros and their actions are ignored. A TorchScript policy is
/// `[p](auto& o, auto& g) { return p.Act(o, g); }`.
using BatchPolicyFn = std::function<at::Tensor(const at::Tensor& obs, const at::Tensor& goal)>;

/// The goal of a rollout, given its env after SetPuck (so it may use
/// height_offset()). Called on worker threads: must be pure.
using GoalFn = std::function<std::array<double, 3>(const FetchEnv& env)>;

struct FetchRolloutOptions {
  int64_t workers = 1;           ///< threads (>= 1)
  int64_t envs_per_worker = 32;  ///< envs per thread (>= 1); ~2.5 MB resident each
  int64_t slices_per_worker =
      4;  ///< work items per thread and phase (>= 1); does not change results
  int64_t policy_steps = kEpisodeSteps;  ///< 50 (gym's max_episode_steps)
  int64_t settle_steps = 20;  ///< at most this many settle steps after the policy (0.04 s each)
  /// The settle phase ends early after this many consecutive steps at rest
  /// (FetchEnv::SettleUntilRest: puck slower than 0.01 m/s, 0.1 rad/s, fingers
  /// open); 0 always runs settle_steps. A rollout's own state decides, so this
  /// keeps results independent of workers and batching.
  int64_t settle_rest_steps = 3;
  /// Rows per policy call. Part of what defines the numbers (see above): keep
  /// it fixed across runs that must agree. 64 = 2.5 % of one env step's cost
  /// for the 3 x 256 actor.
  int64_t policy_chunk = 64;
};

/// One rollout. Rows must be strictly increasing within a Run.
struct FetchRolloutJob {
  PuckParams puck;
  std::array<double, 2> object_xy{};  ///< start on the table, m
  int64_t row = 0;                    ///< global row index (BatchInfo::first_row + i)
};

struct FetchRolloutResult {
  bool ok = false;               ///< false: refused before running (bad puck or start); see `error`
  bool diverged = false;         ///< the physics diverged (FetchEnv::diverged) at some step
  std::string error;             ///< why a job was refused
  std::array<double, 3> goal{};  ///< what the policy was given
  double height_offset = 0.0;    ///< the puck's resting centre z
  std::array<double, 3> object_policy_end{};  ///< puck centre after the policy steps
  std::array<double, 3> object_end{};         ///< puck centre after settling (double, site object0)
  int64_t settle_steps = 0;  ///< settle steps run (<= the option: early stop at rest)
  Observation final_obs;     ///< the observation after settling
};

/// Where the time of the last Run went (wall seconds on the calling thread).
struct FetchRolloutStats {
  int64_t rollouts = 0;
  int64_t waves = 0;
  int64_t env_steps = 0;     ///< policy + settle steps of the rollouts that ran (settle: those run)
  int64_t puck_changes = 0;  ///< SetPuck calls (the rest reused an env's puck)
  int64_t policy_calls = 0;  ///< chunk forwards
  double setup_seconds = 0, policy_seconds = 0, step_seconds = 0, settle_seconds = 0,
         total_seconds = 0;
};

class FetchRolloutPool {
 public:
  /// Builds workers x envs_per_worker envs of `task` (each SetPuck'd once to the
  /// model's puck, so every env state comes from SetPuck) and starts the
  /// threads. std::invalid_argument for options < 1 or a null model / goal.
  FetchRolloutPool(std::shared_ptr<const FetchModel> model, Task task,
                   const FetchRolloutOptions& options, GoalFn goal);
  ~FetchRolloutPool();
  FetchRolloutPool(const FetchRolloutPool&) = delete;
  FetchRolloutPool& operator=(const FetchRolloutPool&) = delete;

  /// Runs every job; `results` is resized to jobs.size() and entry i belongs to
  /// job i. A job with a puck SetPuck refuses or a non-finite start gets
  /// ok = false and does not run. Exceptions from `policy` (or actions of the
  /// wrong shape: std::runtime_error) propagate; the pool stays usable.
  /// `progress(done)` is called on the calling thread after each wave.
  void Run(const std::vector<FetchRolloutJob>& jobs, const BatchPolicyFn& policy,
           std::vector<FetchRolloutResult>* results,
           const std::function<void(int64_t done)>& progress = nullptr);

  int64_t capacity() const { return lockstep_.size(); }
  int64_t workers() const { return options_.workers; }
  const FetchRolloutOptions& options() const { return options_; }
  Task task() const { return task_; }
  const FetchRolloutStats& last_stats() const { return stats_; }

 private:
  // Per-wave phases for env e (job wave_first_ + e), run on a worker thread.
  void SetupEnv(int64_t e);
  void SettleEnv(int64_t e);
  void RunWave(size_t first, size_t count, const BatchPolicyFn& policy);

  std::shared_ptr<const FetchModel> model_;
  Task task_;
  FetchRolloutOptions options_;
  GoalFn goal_;
  int object_site_ = -1;
  LockstepEnvs lockstep_;
  const LockstepEnvs::EnvFn setup_, settle_;

  // The current wave (valid during Run).
  const std::vector<FetchRolloutJob>* jobs_ = nullptr;
  std::vector<FetchRolloutResult>* results_ = nullptr;
  size_t wave_first_ = 0;
  std::vector<int64_t> wave_rows_;  // per wave env: its job's row
  std::vector<char> env_changed_;   // per env: SetPuck ran in this wave's setup
  FetchRolloutStats stats_;
};

}  // namespace ivpost::envs::fetch
