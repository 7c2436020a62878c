#include "ivpost/rl/evaluate.h"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <stdexcept>
#include <string>

#include "ivpost/policies/torchscript_policy.h"
#include "ivpost/util/random.h"
#include "ivpost/util/timer.h"

namespace ivpost::rl {

namespace fetch = envs::fetch;

namespace {

int64_t CheckedEnvs(int64_t envs) {
  if (envs < 1) throw std::invalid_argument("EpisodeRunner: envs must be >= 1");
  return envs;
}

}  // namespace

EpisodeRunner::EpisodeRunner(std::shared_ptr<const fetch::FetchModel> model, fetch::Task task,
                             int64_t envs, int64_t workers, const fetch::PuckParams& puck)
    : lockstep_(std::move(model), task, CheckedEnvs(envs),
                std::max<int64_t>(1, std::min(workers, envs)),
                /*slices_per_worker=*/1, puck) {}

void EpisodeRunner::set_grasped_start(double fraction) {
  if (!(fraction >= 0.0 && fraction <= 1.0)) {
    throw std::invalid_argument("EpisodeRunner: grasped-start fraction must be in [0, 1], got " +
                                std::to_string(fraction));
  }
  if (fraction > 0.0 && lockstep_.task() != fetch::Task::kPickAndPlace) {
    throw std::invalid_argument("EpisodeRunner: grasped starts need the PickAndPlace task");
  }
  grasped_fraction_ = fraction;
}

void EpisodeRunner::Run(int64_t n, uint64_t seed, uint64_t first_episode, const BatchActFn& act,
                        EpisodeBatch* out) {
  if (n < 1 || n > envs()) {
    throw std::invalid_argument("EpisodeRunner::Run: n must be in [1, " + std::to_string(envs()) +
                                "], got " + std::to_string(n));
  }
  constexpr int64_t T = fetch::kEpisodeSteps, od = fetch::kObsDim, gd = fetch::kGoalDim,
                    ad = fetch::kActionDim;
  out->Resize(n, T, od, gd, ad);
  // The actor sees the whole call as one [n, .] batch, episode i in row i.
  lockstep_.Place(fetch::LockstepPlacement::OneChunk(n));
  int64_t t_next = 0;  // the step whose observations the workers record
  auto record = [&](int64_t i, int64_t t, const fetch::Observation& o) {
    std::memcpy(out->obs.data() + (i * (T + 1) + t) * od, o.obs.data(), sizeof(float) * od);
    std::memcpy(out->ag.data() + (i * (T + 1) + t) * gd, o.achieved_goal.data(),
                sizeof(float) * gd);
  };
  // The grasp coin has its own key so that it is independent of the env's
  // own draws for the same (seed, episode).
  constexpr uint64_t kGraspCoinSalt = 0x6772617370ULL;  // "grasp"
  const uint64_t coin_key = util::Mix64(seed ^ kGraspCoinSalt);
  lockstep_.ForEach([&](int64_t i) {
    const uint64_t episode = first_episode + static_cast<uint64_t>(i);
    const bool grasped =
        grasped_fraction_ > 0.0 && util::CounterUniform(coin_key, episode) < grasped_fraction_;
    fetch::FetchEnv& env = lockstep_.env(i);
    const fetch::Observation o =
        grasped ? env.ResetGrasped(seed, episode) : env.Reset(seed, episode);
    lockstep_.Load(i, o);
    record(i, 0, o);
  });

  const fetch::LockstepEnvs::ObservedFn observed = [&](int64_t i, const fetch::Observation& o) {
    record(i, t_next, o);
  };
  for (int64_t t = 0; t < T; ++t) {
    lockstep_.Act(act, t);
    for (int64_t i = 0; i < n; ++i) {
      std::memcpy(out->g.data() + (i * T + t) * gd, lockstep_.goal(i), sizeof(float) * gd);
      std::memcpy(out->actions.data() + (i * T + t) * ad, lockstep_.action(i), sizeof(float) * ad);
    }
    t_next = t + 1;
    lockstep_.Step(observed);
  }
  lockstep_.ReleaseActions();
  diverged_ = 0;
  for (int64_t i = 0; i < n; ++i) {
    const float* ag = out->ag.data() + (i * (T + 1) + T) * gd;
    const bool bad = lockstep_.env(i).diverged();
    diverged_ += bad ? 1 : 0;
    out->success[i] = !bad && fetch::FetchEnv::IsSuccess(ag, lockstep_.goal(i)) ? 1 : 0;
  }
}

double EpisodeRunner::SuccessRate(int64_t episodes, uint64_t seed, uint64_t first_episode,
                                  const BatchActFn& act, LiftedGoals* lifted) {
  if (episodes < 1)
    throw std::invalid_argument("EpisodeRunner::SuccessRate: episodes must be >= 1");
  EpisodeBatch batch;
  int64_t successes = 0, total_diverged = 0;
  if (lifted) *lifted = {};
  constexpr int64_t T = fetch::kEpisodeSteps, gd = fetch::kGoalDim;
  for (int64_t done = 0; done < episodes;) {
    const int64_t n = std::min(envs(), episodes - done);
    Run(n, seed, first_episode + static_cast<uint64_t>(done), act, &batch);
    for (int64_t i = 0; i < n; ++i) {
      successes += batch.success[i];
      const float goal_z = batch.g[(i * T + T - 1) * gd + 2];
      if (lifted && goal_z > lockstep_.env(i).height_offset() + fetch::kDistanceThreshold) {
        ++lifted->episodes;
        lifted->successes += batch.success[i];
      }
    }
    total_diverged += diverged_;
    done += n;
  }
  diverged_ = total_diverged;
  return static_cast<double>(successes) / static_cast<double>(episodes);
}

PolicyEvalResult EvaluatePolicyFile(const std::string& policy_path, envs::fetch::Task task,
                                    int64_t episodes, uint64_t seed, int64_t workers,
                                    const std::string& model_path,
                                    const envs::fetch::PuckParams& puck, int64_t envs_per_batch) {
  const auto start = util::Clock::now();
  const policies::Policy policy = policies::Policy::Load(policy_path);
  // A policy trained for one task evaluated on another is allowed (a push
  // policy on pickplace measures how far pushing gets) but is easily a typo.
  const std::string& trained = policy.metadata().task;
  if (!trained.empty()) {
    bool same = false;
    try {
      same = envs::fetch::ParseTask(trained) == task;
    } catch (const std::invalid_argument&) {
    }
    if (!same) {
      spdlog::warn(
          "policy eval: {} was trained for task '{}' (its metadata {}) but is evaluated on '{}'",
          policy_path, trained, policies::MetadataPath(policy_path), envs::fetch::TaskName(task));
    }
  }
  auto model = envs::fetch::FetchModel::Load(model_path.empty() ? envs::fetch::DefaultTabletopPath()
                                                                : model_path);
  EpisodeRunner runner(model, task, std::min(episodes, envs_per_batch), workers, puck);
  const BatchActFn act = [&](const at::Tensor& obs, const at::Tensor& goal, int64_t) {
    return policy.Act(obs, goal);
  };
  PolicyEvalResult r;
  r.episodes = episodes;
  EpisodeRunner::LiftedGoals lifted;
  r.success_rate = runner.SuccessRate(episodes, seed, 0, act, &lifted);
  r.lifted_episodes = lifted.episodes;
  r.lifted_successes = lifted.successes;
  r.successes = static_cast<int64_t>(std::llround(r.success_rate * static_cast<double>(episodes)));
  r.diverged = runner.diverged();
  r.seconds = util::SecondsSince(start);
  return r;
}

}  // namespace ivpost::rl
