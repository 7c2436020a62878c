// `ivpost bench her`: what a HER epoch costs here. (a) One DDPG update (actor
// + critic step) at several batch sizes and torch thread counts; (b) Fetch env
// steps/s with random actions, per task, on one thread; (c) lockstep
// exploration episodes with the actor in the loop. Figures are printed; an
// epoch is cycles x (rollouts x 50 env steps + batches updates).
#include <ATen/Parallel.h>

#include <CLI/CLI.hpp>
#include <cstdio>
#include <memory>
#include <string>
#include <vector>

#include "ivpost/cli/commands.h"
#include "ivpost/envs/fetch/fetch_env.h"
#include "ivpost/rl/ddpg.h"
#include "ivpost/rl/evaluate.h"
#include "ivpost/rl/replay_buffer.h"
#include "ivpost/util/random.h"
#include "ivpost/util/timer.h"

namespace ivpost::cli {
namespace {

namespace fetch = envs::fetch;
using util::Clock;
using util::SecondsSince;

int BenchHer(const std::vector<int64_t>& batches, const std::vector<int64_t>& threads,
             int64_t steps) {
  const int prev_threads = at::get_num_threads();

  std::printf("DDPG update (actor + critic step, 3 x 256 ReLU, obs 25 + goal 3):\n");
  std::printf("  %8s %8s %12s %14s\n", "batch", "threads", "ms/update", "s per epoch*");
  for (int64_t b : batches) {
    for (int64_t t : threads) {
      at::set_num_threads(static_cast<int>(t));
      rl::DdpgAgent agent(fetch::kObsDim, fetch::kGoalDim, fetch::kActionDim, rl::DdpgOptions{}, 1);
      rl::Transitions tr;
      tr.obs = at::randn({b, fetch::kObsDim});
      tr.obs_next = at::randn({b, fetch::kObsDim});
      tr.g = at::randn({b, fetch::kGoalDim});
      tr.actions = at::rand({b, fetch::kActionDim}) * 2 - 1;
      tr.reward = -at::randint(0, 2, {b, 1}).to(at::kFloat);
      agent.UpdateNormalizers(tr);
      for (int w = 0; w < 3; ++w) agent.Update(tr);
      const int reps = b >= 2048 ? 10 : 40;
      const auto t0 = Clock::now();
      for (int r = 0; r < reps; ++r) agent.Update(tr);
      const double ms = 1000.0 * SecondsSince(t0) / reps;
      std::printf("  %8lld %8lld %12.2f %14.1f\n", static_cast<long long>(b),
                  static_cast<long long>(t), ms, ms * 2000 / 1000.0);
    }
  }
  std::printf("  * 50 cycles x 40 updates, updates only\n");
  at::set_num_threads(1);

  auto model = fetch::FetchModel::Load(fetch::DefaultTabletopPath());
  std::printf("Fetch env, random actions, one thread (%lld env steps of 20 mj_step each):\n",
              static_cast<long long>(steps));
  for (fetch::Task task : {fetch::Task::kReach, fetch::Task::kPush, fetch::Task::kPickAndPlace}) {
    fetch::FetchEnv env(model, task);
    env.Reset(1, 0);
    const auto t0 = Clock::now();
    for (int64_t s = 0; s < steps; ++s) {
      if (s % fetch::kEpisodeSteps == 0) env.Reset(1, static_cast<uint64_t>(s));
      std::array<float, 4> a;
      for (int j = 0; j < 4; ++j)
        a[j] = static_cast<float>(2 * util::CounterUniform(9, s * 4 + j) - 1);
      env.Step(a);
    }
    const double sec = SecondsSince(t0);
    std::printf("  %-10s %9.0f env steps/s  (%.0f mj_step/s)\n", fetch::TaskName(task).c_str(),
                steps / sec, steps * fetch::kSubsteps / sec);
  }

  std::printf("Exploration episodes in lockstep, actor in the loop (push):\n");
  for (int64_t w : {1, 2}) {
    rl::DdpgAgent agent(fetch::kObsDim, fetch::kGoalDim, fetch::kActionDim, rl::DdpgOptions{}, 1);
    rl::EpisodeRunner runner(model, fetch::Task::kPush, 16, w);
    rl::EpisodeBatch batch;
    const rl::BatchActFn act = [&](const at::Tensor& o, const at::Tensor& g, int64_t) {
      return agent.Act(o, g);
    };
    const auto t0 = Clock::now();
    runner.Run(16, 1, 0, act, &batch);
    const double sec = SecondsSince(t0);
    std::printf("  16 envs, %lld workers: %9.0f env steps/s\n", static_cast<long long>(w),
                16.0 * fetch::kEpisodeSteps / sec);
  }
  at::set_num_threads(prev_threads);
  return 0;
}

}  // namespace

void AddBenchHer(CLI::App* bench, Action* action) {
  struct Options {
    std::vector<int64_t> batches = {256, 2048}, threads = {1, 2};
    int64_t steps = 1000;
  };
  auto o = std::make_shared<Options>();
  CLI::App* cmd = bench->add_subcommand("her", "DDPG update cost, Fetch env steps/s");
  AddIntList(cmd, "--batch", &o->batches, "DDPG batch sizes");
  AddIntList(cmd, "--threads", &o->threads, "torch thread counts", util::kMaxThreads);
  cmd->add_option("--steps", o->steps, "env steps per task")
      ->check(AtLeast(1))
      ->capture_default_str();
  cmd->callback(
      [o, action] { *action = [o] { return BenchHer(o->batches, o->threads, o->steps); }; });
}

}  // namespace ivpost::cli
