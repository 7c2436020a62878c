// Lockstep stepping of many Fetch envs with one batched policy: the single
// home of the batching that both FetchRolloutPool (FetchBox simulations,
// envs/fetch/rollout_pool.h) and HER's rl::EpisodeRunner (exploration and
// evaluation episodes, rl/evaluate.h) run on.
//
// A LockstepEnvs owns N FetchEnvs (each its own mjModel copy and mjData, so the
// puck can differ per env) and a util::WorkerPool. The caller places the envs
// that take part (0 .. n-1) into policy chunks, loads each env's first
// observation, then repeats Act (one policy call per chunk, on the calling
// thread) and Step (the workers step the envs in parallel). Work is handed out
// in contiguous slices of envs, slices_per_worker per thread and one at a time,
// so that a thread slowed by another process on its core takes fewer: a
// lockstep step waits for its slowest slice.
//
// Determinism: an env's numbers depend only on its own state and on its row of
// the policy's output; which thread or slice steps it cannot change them. The
// policy sees fixed-shape chunks: env e always sits in row slot(e) of chunk
// chunk(e), a [chunk_rows, .] batch whose other rows hold other envs or zeros.
// A float GEMM's row results can depend on the number of rows (OpenBLAS takes
// other kernels for small M, gemv for M = 1) but not on the values in other
// rows, so fixing the shape and the slot makes every action independent of how
// rows are grouped (tests/test_rollout.cc).
//
// Nothing is allocated per env step by this code; the policy allocates its own
// tensors.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <vector>

#include "ivpost/envs/fetch/fetch_env.h"
#include "ivpost/util/worker_pool.h"

namespace ivpost::envs::fetch {

/// The batched controller of one lockstep step: obs [K, 25], goal [K, 3]
/// float32 and the step t (0-based) -> actions [K, 4] (float32, or anything
/// .to(kFloat) converts), K = the placement's chunk_rows. Called on the thread
/// that calls LockstepEnvs::Act, once per chunk, chunks in order. Rows without
/// a live env hold zeros and their actions are ignored.
using LockstepPolicyFn =
    std::function<at::Tensor(const at::Tensor& obs, const at::Tensor& goal, int64_t t)>;

/// Which policy row each taking-part env uses: envs 0 .. n-1, n = chunk.size().
struct LockstepPlacement {
  int64_t chunk_rows = 1;      ///< K: rows of every policy call (>= 1)
  std::vector<int64_t> chunk;  ///< per env: its chunk (>= 0); chunks are called 0 .. max
  std::vector<int64_t> slot;   ///< per env: its row within the chunk, in [0, K)

  /// All n envs in one chunk of n rows, env e in row e (HER's episode batches).
  static LockstepPlacement OneChunk(int64_t n);
  /// Env e runs global row rows[e] (strictly increasing, >= 0): row r sits in
  /// slot r % K, and every distinct r / K gets its own chunk, in order. The
  /// rows of an experiment then meet the policy in the same batch positions
  /// whatever the batch split (FetchRolloutPool).
  static LockstepPlacement ByRow(const std::vector<int64_t>& rows, int64_t chunk_rows);
};

class LockstepEnvs {
 public:
  /// fn(e) for one env; ObservedFn(e, observation after its step).
  using EnvFn = std::function<void(int64_t env)>;
  using ObservedFn = std::function<void(int64_t env, const Observation& o)>;

  /// Builds `envs` envs of `task`, each SetPuck'd to `puck` (default: the
  /// model's own puck), so that every env state comes from SetPuck, and starts
  /// `workers` threads. std::invalid_argument for a count < 1 or a null model.
  LockstepEnvs(std::shared_ptr<const FetchModel> model, Task task, int64_t envs, int64_t workers,
               int64_t slices_per_worker = 1, const std::optional<PuckParams>& puck = std::nullopt);
  ~LockstepEnvs();
  LockstepEnvs(const LockstepEnvs&) = delete;
  LockstepEnvs& operator=(const LockstepEnvs&) = delete;

  int64_t size() const { return static_cast<int64_t>(envs_.size()); }
  int64_t workers() const { return pool_.size(); }
  Task task() const { return task_; }
  FetchEnv& env(int64_t e) { return *envs_[static_cast<size_t>(e)]; }
  const FetchEnv& env(int64_t e) const { return *envs_[static_cast<size_t>(e)]; }

  /// Starts a batch: envs 0 .. n-1 take part, placed as given; every policy row
  /// is zeroed and no env is live until Load. std::invalid_argument (and
  /// nothing changes) for n outside [1, size()], chunk and slot of different
  /// lengths, chunk_rows < 1, a negative chunk, a slot outside [0, chunk_rows)
  /// or two envs in the same row of the same chunk.
  void Place(const LockstepPlacement& placement);
  int64_t placed() const { return placed_; }
  int64_t chunks() const { return chunks_; }
  int64_t chunk_rows() const { return chunk_rows_; }

  /// fn(e) for every placed env (live or not), on the workers. Exceptions
  /// propagate (the lowest failing slice's, util::WorkerPool).
  void ForEach(const EnvFn& fn);
  /// Writes env e's observation and goal into its policy row and marks it
  /// live. Safe on a worker thread for distinct envs (ForEach).
  void Load(int64_t e, const Observation& o);
  bool live(int64_t e) const { return live_[static_cast<size_t>(e)] != 0; }

  /// One policy call per chunk (chunks 0 .. chunks()-1) at step t; returns the
  /// number of calls. std::runtime_error for actions that are not [K, 4]; the
  /// envs are then not stepped and Act may be called again.
  int64_t Act(const LockstepPolicyFn& policy, int64_t t);
  /// Steps every live env once with its row of the last Act, on the workers,
  /// and writes the new observation and goal into its policy row; then
  /// `observed(e, o)` runs on the same worker thread when given.
  void Step(const ObservedFn& observed = nullptr);
  /// Drops the last actions (so that the policy's tensors are not kept alive).
  void ReleaseActions();

  /// Env e's row of the policy input (obs [25], goal [3]) and of the last Act's
  /// output (action [4], nullptr before Act).
  const float* obs(int64_t e) const;
  const float* goal(int64_t e) const;
  const float* action(int64_t e) const;

 private:
  void StepEnv(int64_t e);

  Task task_;
  std::vector<std::unique_ptr<FetchEnv>> envs_;
  util::WorkerPool pool_;
  int64_t slices_per_worker_ = 1;

  // The current batch (Place).
  int64_t placed_ = 0, chunk_rows_ = 0, chunks_ = 0, slices_ = 0;
  std::vector<int64_t> chunk_, slot_;         // per env
  std::vector<char> live_;                    // per env
  std::vector<at::Tensor> obs_, goal_, act_;  // per chunk buffer
  std::vector<float*> obs_ptr_, goal_ptr_;
  std::vector<const float*> act_ptr_;

  // ForEach's and Step's work items, built once: slices of envs.
  const EnvFn* each_ = nullptr;
  const ObservedFn* observed_ = nullptr;
  util::WorkerPool::ItemFn each_item_, step_item_;
};

}  // namespace ivpost::envs::fetch
