#include "ivpost/rollout/fetch_rollout.h"

#include "ivpost/util/shape_string.h"

#include <mujoco/mujoco.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <stdexcept>

namespace ivpost::rollout {
namespace {

namespace fetch = envs::fetch;
using Clock = std::chrono::steady_clock;

double Seconds(Clock::time_point since) { return std::chrono::duration<double>(Clock::now() - since).count(); }

bool SamePuck(const fetch::PuckParams& a, const fetch::PuckParams& b) {
  return a.mass == b.mass && a.radius == b.radius && a.half_height == b.half_height &&
         a.sliding_friction == b.sliding_friction && a.torsional_friction == b.torsional_friction &&
         a.rolling_friction == b.rolling_friction;
}

void CheckOption(int64_t v, const char* name) {
  if (v < 1) throw std::invalid_argument(std::string("FetchRolloutOptions.") + name + " must be >= 1, got " + std::to_string(v));
}

}  // namespace

FetchRolloutPool::FetchRolloutPool(std::shared_ptr<const fetch::FetchModel> model, fetch::Task task,
                                   const FetchRolloutOptions& options, GoalFn goal)
    : model_(std::move(model)),
      task_(task),
      options_(options),
      goal_(std::move(goal)),
      pool_((CheckOption(options.workers, "workers"), options.workers)) {
  CheckOption(options.envs_per_worker, "envs_per_worker");
  CheckOption(options.slices_per_worker, "slices_per_worker");
  CheckOption(options.policy_chunk, "policy_chunk");
  if (options.policy_steps < 0 || options.settle_steps < 0 || options.settle_rest_steps < 0) {
    throw std::invalid_argument("FetchRolloutOptions: policy_steps, settle_steps and settle_rest_steps must be >= 0");
  }
  if (!model_) throw std::invalid_argument("FetchRolloutPool: null FetchModel");
  if (!goal_) throw std::invalid_argument("FetchRolloutPool: no goal function");
  object_site_ = mj_name2id(model_->model(), mjOBJ_SITE, "object0");
  const int64_t n = options.workers * options.envs_per_worker;
  envs_.reserve(static_cast<size_t>(n));
  for (int64_t i = 0; i < n; ++i) {
    envs_.push_back(std::make_unique<fetch::FetchEnv>(model_, task_));
    // Every env state then comes from SetPuck (docs/fetch.md: SetPuck(p) after
    // any other puck equals SetPuck(p) on a fresh env), never from construction.
    envs_.back()->SetPuck(envs_.back()->puck());
  }
  env_job_.assign(static_cast<size_t>(n), -1);
  env_live_.assign(static_cast<size_t>(n), 0);
  env_changed_.assign(static_cast<size_t>(n), 0);
  env_chunk_.assign(static_cast<size_t>(n), 0);
  env_slot_.assign(static_cast<size_t>(n), 0);
}

FetchRolloutPool::~FetchRolloutPool() = default;

void FetchRolloutPool::Run(const std::vector<FetchRolloutJob>& jobs, const BatchPolicyFn& policy,
                           std::vector<FetchRolloutResult>* results,
                           const std::function<void(int64_t)>& progress) {
  for (size_t i = 1; i < jobs.size(); ++i) {
    if (jobs[i].row <= jobs[i - 1].row) {
      throw std::invalid_argument("FetchRolloutPool::Run: rows must be strictly increasing (job " + std::to_string(i) +
                                  " has row " + std::to_string(jobs[i].row) + " after " +
                                  std::to_string(jobs[i - 1].row) + ")");
    }
  }
  if (!jobs.empty() && jobs.front().row < 0) throw std::invalid_argument("FetchRolloutPool::Run: rows must be >= 0");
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
  stats_.total_seconds = Seconds(start);
}

void FetchRolloutPool::RunWave(size_t first, size_t count, const BatchPolicyFn& policy) {
  const int64_t K = options_.policy_chunk, W = options_.workers;
  const int64_t n = static_cast<int64_t>(count);
  wave_first_ = first;
  wave_size_ = n;
  // Env e runs wave job e; the phases split envs 0 .. n-1 into `slices_`
  // contiguous, balanced slices. Which env or thread runs a job cannot change
  // its numbers (see the header).
  slices_ = std::min<int64_t>(n, W * options_.slices_per_worker);
  std::fill(env_job_.begin(), env_job_.end(), -1);
  std::fill(env_live_.begin(), env_live_.end(), 0);
  std::fill(env_changed_.begin(), env_changed_.end(), 0);
  for (int64_t e = 0; e < n; ++e) env_job_[static_cast<size_t>(e)] = static_cast<int64_t>(first) + e;
  // Chunk buffers: one per distinct row / K among the wave's jobs (rows increase).
  wave_chunks_ = 0;
  int64_t last_chunk = -1;
  std::vector<int64_t> job_chunk_buffer;  // per wave job; allocated per wave, not per step
  job_chunk_buffer.resize(count);
  for (size_t j = 0; j < count; ++j) {
    const int64_t c = (*jobs_)[first + j].row / K;
    if (c != last_chunk) {
      last_chunk = c;
      ++wave_chunks_;
    }
    job_chunk_buffer[j] = wave_chunks_ - 1;
  }
  while (static_cast<int64_t>(obs_chunks_.size()) < wave_chunks_) {
    obs_chunks_.push_back(at::zeros({K, fetch::kObsDim}, at::kFloat));
    goal_chunks_.push_back(at::zeros({K, fetch::kGoalDim}, at::kFloat));
    act_chunks_.emplace_back();
    act_ptr_.push_back(nullptr);
  }
  for (int64_t b = 0; b < wave_chunks_; ++b) {
    obs_chunks_[b].zero_();
    goal_chunks_[b].zero_();
  }
  for (size_t e = 0; e < envs_.size(); ++e) {
    if (env_job_[e] < 0) continue;
    const size_t j = static_cast<size_t>(env_job_[e]) - first;
    env_chunk_[e] = job_chunk_buffer[j];
    env_slot_[e] = (*jobs_)[first + j].row % K;
  }

  const util::WorkerPool::ItemFn setup = [this](int64_t i, int64_t) { SetupSlice(i); };
  const util::WorkerPool::ItemFn step = [this](int64_t i, int64_t) { StepSlice(i); };
  const util::WorkerPool::ItemFn settle = [this](int64_t i, int64_t) { SettleSlice(i); };

  auto t0 = Clock::now();
  pool_.ParallelFor(slices_, setup);
  stats_.setup_seconds += Seconds(t0);
  for (char c : env_changed_) stats_.puck_changes += c;

  for (int64_t t = 0; t < options_.policy_steps; ++t) {
    t0 = Clock::now();
    for (int64_t b = 0; b < wave_chunks_; ++b) {
      at::Tensor a = policy(obs_chunks_[b], goal_chunks_[b]);
      if (a.dim() != 2 || a.size(0) != K || a.size(1) != fetch::kActionDim) {
        throw std::runtime_error("policy returned actions of shape " + util::ShapeString(a.sizes()) +
                                 ", expected [" + std::to_string(K) + ", " + std::to_string(fetch::kActionDim) + "]");
      }
      // The workers overwrite the obs buffers while they read the actions: never let them alias.
      if (a.is_alias_of(obs_chunks_[b]) || a.is_alias_of(goal_chunks_[b])) a = a.clone();
      act_chunks_[b] = a.to(at::kFloat).contiguous();
      act_ptr_[b] = act_chunks_[b].data_ptr<float>();
      ++stats_.policy_calls;
    }
    stats_.policy_seconds += Seconds(t0);
    t0 = Clock::now();
    pool_.ParallelFor(slices_, step);
    stats_.step_seconds += Seconds(t0);
  }
  t0 = Clock::now();
  pool_.ParallelFor(slices_, settle);
  stats_.settle_seconds += Seconds(t0);
  for (size_t e = 0; e < envs_.size(); ++e) {
    if (env_live_[e]) stats_.env_steps += envs_[e]->steps();  // policy + settle steps since ResetTo
  }
  // Drop the last actions so that the policy's tensors are not kept alive.
  for (int64_t b = 0; b < wave_chunks_; ++b) {
    act_chunks_[b] = at::Tensor();
    act_ptr_[b] = nullptr;
  }
}

void FetchRolloutPool::SetupSlice(int64_t slice) {
  const int64_t lo = wave_size_ * slice / slices_, hi = wave_size_ * (slice + 1) / slices_;
  for (int64_t e = lo; e < hi; ++e) {
    const int64_t job = env_job_[static_cast<size_t>(e)];
    if (job < 0) continue;
    const FetchRolloutJob& spec = (*jobs_)[static_cast<size_t>(job)];
    FetchRolloutResult& r = (*results_)[static_cast<size_t>(job)];
    fetch::FetchEnv& env = *envs_[static_cast<size_t>(e)];
    if (!std::isfinite(spec.object_xy[0]) || !std::isfinite(spec.object_xy[1])) {
      r.error = "non-finite start (" + std::to_string(spec.object_xy[0]) + ", " + std::to_string(spec.object_xy[1]) + ")";
      continue;
    }
    if (!SamePuck(spec.puck, env.puck())) {
      try {
        env.SetPuck(spec.puck);  // nothing changes when it throws
      } catch (const std::invalid_argument& ex) {
        r.error = ex.what();
        continue;
      }
      env_changed_[static_cast<size_t>(e)] = 1;
    }
    r.goal = goal_(env);
    r.height_offset = env.height_offset();
    const fetch::Observation o = env.ResetTo(spec.object_xy, r.goal);
    float* obs = obs_chunks_[env_chunk_[e]].data_ptr<float>() + env_slot_[e] * fetch::kObsDim;
    float* goal = goal_chunks_[env_chunk_[e]].data_ptr<float>() + env_slot_[e] * fetch::kGoalDim;
    std::memcpy(obs, o.obs.data(), sizeof(float) * fetch::kObsDim);
    std::memcpy(goal, o.desired_goal.data(), sizeof(float) * fetch::kGoalDim);
    r.ok = true;
    env_live_[static_cast<size_t>(e)] = 1;
  }
}

void FetchRolloutPool::StepSlice(int64_t slice) {
  const int64_t lo = wave_size_ * slice / slices_, hi = wave_size_ * (slice + 1) / slices_;
  for (int64_t e = lo; e < hi; ++e) {
    if (!env_live_[static_cast<size_t>(e)]) continue;
    std::array<float, fetch::kActionDim> action;
    std::memcpy(action.data(), act_ptr_[env_chunk_[e]] + env_slot_[e] * fetch::kActionDim,
                sizeof(float) * fetch::kActionDim);
    const fetch::Observation o = envs_[static_cast<size_t>(e)]->Step(action);
    float* obs = obs_chunks_[env_chunk_[e]].data_ptr<float>() + env_slot_[e] * fetch::kObsDim;
    std::memcpy(obs, o.obs.data(), sizeof(float) * fetch::kObsDim);
  }
}

void FetchRolloutPool::SettleSlice(int64_t slice) {
  const int64_t lo = wave_size_ * slice / slices_, hi = wave_size_ * (slice + 1) / slices_;
  for (int64_t e = lo; e < hi; ++e) {
    if (!env_live_[static_cast<size_t>(e)]) continue;
    fetch::FetchEnv& env = *envs_[static_cast<size_t>(e)];
    FetchRolloutResult& r = (*results_)[static_cast<size_t>(env_job_[static_cast<size_t>(e)])];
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
}

}  // namespace ivpost::rollout
