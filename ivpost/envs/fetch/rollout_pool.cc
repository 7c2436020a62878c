#include "ivpost/envs/fetch/rollout_pool.h"

#include <mujoco/mujoco.h>

#include <algorithm>
#include <cmath>
#include <stdexcept>

#include "ivpost/util/timer.h"

namespace ivpost::envs::fetch {
namespace {

using util::Clock;

bool SamePuck(const PuckParams& a, const PuckParams& b) {
  return a.mass == b.mass && a.radius == b.radius && a.half_height == b.half_height &&
         a.sliding_friction == b.sliding_friction && a.torsional_friction == b.torsional_friction &&
         a.rolling_friction == b.rolling_friction;
}

void CheckOption(int64_t v, const char* name) {
  if (v < 1)
    throw std::invalid_argument(std::string("FetchRolloutOptions.") + name + " must be >= 1, got " +
                                std::to_string(v));
}

// The pool's own checks, before any env or thread exists.
const FetchRolloutOptions& Checked(const FetchRolloutOptions& options, const FetchModel* model,
                                   const GoalFn& goal) {
  CheckOption(options.workers, "workers");
  CheckOption(options.envs_per_worker, "envs_per_worker");
  CheckOption(options.slices_per_worker, "slices_per_worker");
  CheckOption(options.policy_chunk, "policy_chunk");
  if (options.policy_steps < 0 || options.settle_steps < 0 || options.settle_rest_steps < 0) {
    throw std::invalid_argument(
        "FetchRolloutOptions: policy_steps, settle_steps and settle_rest_steps must be >= 0");
  }
  if (!model) throw std::invalid_argument("FetchRolloutPool: null FetchModel");
  if (!goal) throw std::invalid_argument("FetchRolloutPool: no goal function");
  return options;
}

}  // namespace

FetchRolloutPool::FetchRolloutPool(std::shared_ptr<const FetchModel> model, Task task,
                                   const FetchRolloutOptions& options, GoalFn goal)
    : model_(std::move(model)),
      task_(task),
      options_(Checked(options, model_.get(), goal)),
      goal_(std::move(goal)),
      object_site_(mj_name2id(model_->model(), mjOBJ_SITE, "object0")),
      lockstep_(model_, task_, options_.workers * options_.envs_per_worker, options_.workers,
                options_.slices_per_worker),
      setup_([this](int64_t e) { SetupEnv(e); }),
      settle_([this](int64_t e) { SettleEnv(e); }) {
  env_changed_.assign(static_cast<size_t>(lockstep_.size()), 0);
}

FetchRolloutPool::~FetchRolloutPool() = default;

void FetchRolloutPool::Run(const std::vector<FetchRolloutJob>& jobs, const BatchPolicyFn& policy,
                           std::vector<FetchRolloutResult>* results,
                           const std::function<void(int64_t)>& progress) {
  for (size_t i = 1; i < jobs.size(); ++i) {
    if (jobs[i].row <= jobs[i - 1].row) {
      throw std::invalid_argument("FetchRolloutPool::Run: rows must be strictly increasing (job " +
                                  std::to_string(i) + " has row " + std::to_string(jobs[i].row) +
                                  " after " + std::to_string(jobs[i - 1].row) + ")");
    }
  }
  if (!jobs.empty() && jobs.front().row < 0)
    throw std::invalid_argument("FetchRolloutPool::Run: rows must be >= 0");
  const auto start = Clock::now();
  stats_ = FetchRolloutStats{};
  results->assign(jobs.size(), FetchRolloutResult{});
  jobs_ = &jobs;
  results_ = results;
  const size_t cap = static_cast<size_t>(capacity());
  for (size_t first = 0; first < jobs.size(); first += cap) {
    RunWave(first, std::min(cap, jobs.size() - first), policy);
    ++stats_.waves;
    if (progress) progress(static_cast<int64_t>(first + std::min(cap, jobs.size() - first)));
  }
  jobs_ = nullptr;
  results_ = nullptr;
  stats_.rollouts = static_cast<int64_t>(jobs.size());
  stats_.total_seconds = util::SecondsSince(start);
}

void FetchRolloutPool::RunWave(size_t first, size_t count, const BatchPolicyFn& policy) {
  // Env e runs wave job e. Which env or thread runs a job cannot change its
  // numbers (see the header).
  wave_first_ = first;
  wave_rows_.resize(count);
  for (size_t j = 0; j < count; ++j) wave_rows_[j] = (*jobs_)[first + j].row;
  lockstep_.Place(LockstepPlacement::ByRow(wave_rows_, options_.policy_chunk));
  std::fill(env_changed_.begin(), env_changed_.end(), 0);
  const LockstepPolicyFn act = [&policy](const at::Tensor& obs, const at::Tensor& goal, int64_t) {
    return policy(obs, goal);
  };

  auto t0 = Clock::now();
  lockstep_.ForEach(setup_);
  stats_.setup_seconds += util::SecondsSince(t0);
  for (char c : env_changed_) stats_.puck_changes += c;

  for (int64_t t = 0; t < options_.policy_steps; ++t) {
    t0 = Clock::now();
    stats_.policy_calls += lockstep_.Act(act, t);
    stats_.policy_seconds += util::SecondsSince(t0);
    t0 = Clock::now();
    lockstep_.Step();
    stats_.step_seconds += util::SecondsSince(t0);
  }
  t0 = Clock::now();
  lockstep_.ForEach(settle_);
  stats_.settle_seconds += util::SecondsSince(t0);
  for (int64_t e = 0; e < lockstep_.placed(); ++e) {
    if (lockstep_.live(e))
      stats_.env_steps += lockstep_.env(e).steps();  // policy + settle steps since ResetTo
  }
  lockstep_.ReleaseActions();
}

void FetchRolloutPool::SetupEnv(int64_t e) {
  const size_t job = wave_first_ + static_cast<size_t>(e);
  const FetchRolloutJob& spec = (*jobs_)[job];
  FetchRolloutResult& r = (*results_)[job];
  FetchEnv& env = lockstep_.env(e);
  if (!std::isfinite(spec.object_xy[0]) || !std::isfinite(spec.object_xy[1])) {
    r.error = "non-finite start (" + std::to_string(spec.object_xy[0]) + ", " +
              std::to_string(spec.object_xy[1]) + ")";
    return;
  }
  if (!SamePuck(spec.puck, env.puck())) {
    try {
      env.SetPuck(spec.puck);  // nothing changes when it throws
    } catch (const std::invalid_argument& ex) {
      r.error = ex.what();
      return;
    }
    env_changed_[static_cast<size_t>(e)] = 1;
  }
  r.goal = goal_(env);
  r.height_offset = env.height_offset();
  lockstep_.Load(e, env.ResetTo(spec.object_xy, r.goal));
  r.ok = true;
}

void FetchRolloutPool::SettleEnv(int64_t e) {
  if (!lockstep_.live(e)) return;
  FetchEnv& env = lockstep_.env(e);
  FetchRolloutResult& r = (*results_)[wave_first_ + static_cast<size_t>(e)];
  const mjtNum* p = env.data()->site_xpos + 3 * object_site_;
  r.object_policy_end = {p[0], p[1], p[2]};
  const int before = env.steps();
  r.final_obs = env.SettleUntilRest(static_cast<int>(options_.settle_steps),
                                    static_cast<int>(options_.settle_rest_steps));
  r.settle_steps = env.steps() - before;
  p = env.data()->site_xpos + 3 * object_site_;  // Settle ends with mj_forward: current
  r.object_end = {p[0], p[1], p[2]};
  r.diverged = env.diverged();
}

}  // namespace ivpost::envs::fetch
