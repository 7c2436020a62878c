// `ivpost bench rollout`: env steps/s of FetchBox (docs/fetchbox.md) for
//   (a) raw physics: each worker steps its own envs of the FetchBox model with
//       random actions (a ResetTo every 50 steps), no policy, no lockstep;
//   (b) the full rollout: fetch::FetchRolloutPool with a TorchScript policy,
//       a new puck per rollout (SetPuck), 50 policy steps + the settle steps,
//       one batched policy call per chunk and env step;
//   (c) the same pool driven by random actions instead of the policy: the
//       physics of (a) with the machinery of (b), so (c)/(a) is the cost of
//       the machinery alone (a policy's steps touch the puck and the walls
//       more often than random ones, and contacts are what MuJoCo pays for);
// on 1 and 2 workers (or --workers). Targets (issue 5): (b) >= 80 % of (a), and
// 2 workers >= 1.7x one. Figures are printed, never asserted; the load
// average is printed with them because the project machines are shared.
#include <ATen/Parallel.h>
#include <time.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "ivpost/cli/commands.h"
#include "ivpost/envs/fetch/rollout_pool.h"
#include "ivpost/envs/fetchbox/fetchbox.h"
#include "ivpost/policies/torchscript_policy.h"
#include "ivpost/util/random.h"
#include "ivpost/util/timer.h"
#include "ivpost/util/worker_pool.h"

namespace ivpost::cli {
namespace {

namespace fetch = envs::fetch;
namespace fetchbox = envs::fetchbox;
using util::Clock;
using util::SecondsSince;

// CPU seconds of the whole process (all threads): CPU / wall = cores actually used.
double CpuSeconds() {
  timespec ts{};
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
  return static_cast<double>(ts.tv_sec) + 1e-9 * static_cast<double>(ts.tv_nsec);
}

// The kernel's autogroup scheduling shares the CPU between sessions, not
// threads: next to a busy session, a second worker thread may get no more CPU.
std::string Autogroup() {
  std::ifstream enabled("/proc/sys/kernel/sched_autogroup_enabled");
  int on = 0;
  enabled >> on;
  return on ? "on" : "off";
}

std::string LoadAverage() {
  std::ifstream in("/proc/loadavg");
  std::string a, b, c;
  in >> a >> b >> c;
  return a + " " + b + " " + c;
}

// A 3 x 256 actor with random weights (torch Linear's init scale) and unit
// normalisers: the cost of the trained actor, with arbitrary but smooth actions.
std::string WriteRandomPolicy(fetch::Task task) {
  at::Generator gen = at::detail::createCPUGenerator(7);
  policies::ActorWeights a;
  a.o_mean = at::zeros({fetch::kObsDim});
  a.o_std = at::full({fetch::kObsDim}, 0.1);
  a.g_mean = at::zeros({fetch::kGoalDim});
  a.g_std = at::full({fetch::kGoalDim}, 0.1);
  int64_t in = fetch::kObsDim + fetch::kGoalDim;
  for (int64_t out : {256, 256, 256, static_cast<int>(fetch::kActionDim)}) {
    const double bound = 1.0 / std::sqrt(static_cast<double>(in));
    a.weights.push_back((2 * at::rand({out, in}, gen) - 1) * bound);
    a.biases.push_back((2 * at::rand({out}, gen) - 1) * bound);
    in = out;
  }
  policies::PolicyMetadata meta;
  meta.task = fetch::TaskName(task);
  meta.source = "ivpost bench rollout (random weights)";
  const std::string path = (std::filesystem::temp_directory_path() /
                            ("ivpost_bench_rollout_" + std::to_string(getpid()) + ".pt"))
                               .string();
  policies::SavePolicy(a, meta, path);
  return path;
}

// The paper's prior over every FetchBox parameter, drawn from (seed 11, row).
fetch::PuckParams BenchPuck(int64_t row, std::array<double, 2>* start) {
  const auto& names = fetchbox::ParameterNames();
  double v[8];
  for (size_t k = 0; k < names.size(); ++k) {
    const auto r = fetchbox::PaperRange(names[k]);
    v[k] = r[0] + (r[1] - r[0]) * util::CounterUniform(11, static_cast<uint64_t>(row * 8 + k));
  }
  *start = {v[0], v[1]};
  fetch::PuckParams p;
  p.mass = v[2];
  p.radius = v[3];
  p.half_height = v[4];
  p.sliding_friction = v[5];
  p.torsional_friction = v[6];
  p.rolling_friction = v[7];
  return p;
}

// (a): every worker steps its envs independently; returns env steps/s.
double RawPhysics(const std::shared_ptr<const fetch::FetchModel>& model, fetch::Task task,
                  int64_t workers, int64_t envs_per_worker, int64_t steps_per_env) {
  std::vector<std::unique_ptr<fetch::FetchEnv>> envs;
  for (int64_t i = 0; i < workers * envs_per_worker; ++i)
    envs.push_back(std::make_unique<fetch::FetchEnv>(model, task));
  util::WorkerPool pool(workers);
  const auto start = Clock::now();
  pool.ParallelFor(workers, [&](int64_t w, int64_t) {
    for (int64_t e = w * envs_per_worker; e < (w + 1) * envs_per_worker; ++e) {
      fetch::FetchEnv& env = *envs[static_cast<size_t>(e)];
      for (int64_t t = 0; t < steps_per_env; ++t) {
        const uint64_t key = static_cast<uint64_t>(e * steps_per_env + t);
        if (t % fetch::kEpisodeSteps == 0) {
          std::array<double, 2> xy;
          BenchPuck(e * 1000 + t, &xy);
          env.ResetTo(xy, {1.345, 0.85, env.height_offset()});
        }
        std::array<float, fetch::kActionDim> a;
        for (int k = 0; k < fetch::kActionDim; ++k) {
          a[k] =
              static_cast<float>(2.0 * util::CounterUniform(key, static_cast<uint64_t>(k)) - 1.0);
        }
        env.Step(a);
      }
    }
  });
  return static_cast<double>(workers * envs_per_worker * steps_per_env) / SecondsSince(start);
}

struct RolloutBenchConfig {
  std::vector<int64_t> workers = {1, 2};
  int64_t envs_per_worker = 32, rollouts = 256, settle = 20, settle_rest = 3;
  std::string policy_path, task_name = "push";
};

int BenchRollout(const RolloutBenchConfig& cfg) {
  const std::vector<int64_t>& workers = cfg.workers;
  const int64_t envs_per_worker = cfg.envs_per_worker, rollouts = cfg.rollouts, settle = cfg.settle,
                settle_rest = cfg.settle_rest;
  std::string policy_path = cfg.policy_path;
  const std::string& task_name = cfg.task_name;
  fetch::Task task;
  try {
    task = fetch::ParseTask(task_name);
  } catch (const std::invalid_argument& e) {
    throw UsageError(std::string("--task: ") + e.what());
  }
  at::set_num_threads(
      1);  // the rollout's policy calls run on one thread (docs/policies.md, "Cost")
  const std::string model_path = fetchbox::DefaultFetchBoxPath();
  auto model = fetch::FetchModel::Load(model_path);
  const fetchbox::BoxGeometry box = fetchbox::ReadBox(model->model(), model_path);
  const bool random_policy = policy_path.empty();
  if (random_policy) policy_path = WriteRandomPolicy(task);
  const policies::Policy policy = policies::Policy::Load(policy_path);
  const fetch::BatchPolicyFn act = [&policy](const at::Tensor& o, const at::Tensor& g) {
    return policy.Act(o, g);
  };
  const int64_t steps_per_rollout = fetch::kEpisodeSteps + settle;

  std::printf(
      "ivpost bench rollout: FetchBox %s, %lld rollouts x (%d policy + <= %lld settle, early stop "
      "after %lld "
      "at rest) env steps, %lld envs per worker, policy %s\n",
      task_name.c_str(), static_cast<long long>(rollouts), fetch::kEpisodeSteps,
      static_cast<long long>(settle), static_cast<long long>(settle_rest),
      static_cast<long long>(envs_per_worker),
      random_policy ? "3 x 256 random weights" : policy_path.c_str());
  std::printf("  machine: %u hardware threads, load average %s (other jobs included)\n",
              std::thread::hardware_concurrency(), LoadAverage().c_str());
  std::printf("  sched_autogroup: %s\n", Autogroup().c_str());
  std::printf("  %7s %13s %13s %8s %13s %8s | %8s %8s %8s %8s | %7s %7s | %s\n", "workers",
              "(a) raw st/s", "(b) full st/s", "(b)/(a)", "(c) rand st/s", "(c)/(a)", "setup s",
              "policy s", "step s", "settle s", "SetPuck", "settle", "cores used (a) (b) (c)");
  double a1 = 0, b1 = 0, c1 = 0;
  at::Generator gen = at::detail::createCPUGenerator(5);
  const fetch::BatchPolicyFn random_actions = [&gen](const at::Tensor& o, const at::Tensor&) {
    return 2 * at::rand({o.size(0), fetch::kActionDim}, gen) - 1;
  };
  for (int64_t w : workers) {
    double cpu0 = CpuSeconds();
    auto wall0 = Clock::now();
    const double raw = RawPhysics(
        model, task, w, envs_per_worker,
        std::max<int64_t>(steps_per_rollout, rollouts * steps_per_rollout / (w * envs_per_worker)));
    const double cores_a = (CpuSeconds() - cpu0) / SecondsSince(wall0);
    fetch::FetchRolloutOptions opt;
    opt.workers = w;
    opt.envs_per_worker = envs_per_worker;
    opt.settle_steps = settle;
    opt.settle_rest_steps = settle_rest;
    fetch::FetchRolloutPool pool(model, task, opt, [box, task](const fetch::FetchEnv& env) {
      return fetchbox::GoalFor(task, box, env.height_offset(), 0.18);
    });
    std::vector<fetch::FetchRolloutJob> jobs(static_cast<size_t>(rollouts));
    for (int64_t i = 0; i < rollouts; ++i) {
      jobs[i].puck = BenchPuck(i, &jobs[i].object_xy);
      jobs[i].row = i;
    }
    std::vector<fetch::FetchRolloutResult> results;
    cpu0 = CpuSeconds();
    pool.Run(jobs, random_actions, &results);
    const double rand =
        static_cast<double>(pool.last_stats().env_steps) / pool.last_stats().total_seconds;
    const double cores_c = (CpuSeconds() - cpu0) / pool.last_stats().total_seconds;
    cpu0 = CpuSeconds();
    pool.Run(jobs, act, &results);
    const double cores_b = (CpuSeconds() - cpu0) / pool.last_stats().total_seconds;
    const fetch::FetchRolloutStats& s = pool.last_stats();
    const double full = static_cast<double>(s.env_steps) / s.total_seconds;
    double settle_mean = 0;
    for (const auto& r : results)
      settle_mean += static_cast<double>(r.settle_steps) / static_cast<double>(rollouts);
    if (w == workers.front()) {
      a1 = raw;
      b1 = full;
      c1 = rand;
    }
    std::printf(
        "  %7lld %13.0f %13.0f %7.0f%% %13.0f %7.0f%% | %8.2f %8.2f %8.2f %8.2f | %7lld %7.1f | "
        "%.2f %.2f %.2f\n",
        static_cast<long long>(w), raw, full, 100.0 * full / raw, rand, 100.0 * rand / raw,
        s.setup_seconds, s.policy_seconds, s.step_seconds, s.settle_seconds,
        static_cast<long long>(s.puck_changes), settle_mean, cores_a, cores_b, cores_c);
    if (w != workers.front()) {
      std::printf("          speed-up over %lld worker(s): (a) %.2fx, (b) %.2fx, (c) %.2fx\n",
                  static_cast<long long>(workers.front()), raw / a1, full / b1, rand / c1);
    }
  }
  std::printf(
      "  st/s = env steps (20 mj_step) per second; (b), (c) count policy and settle steps, not "
      "SetPuck's setup.\n"
      "  setup = SetPuck (a 200-substep settle of the new puck, ~2 ms) + ResetTo per rollout; "
      "times are (b)'s;\n"
      "  settle = mean settle steps run (early stop at rest); cores used = process CPU s / wall s: "
      "with\n"
      "  other busy processes on the machine, 2 workers can only be faster if the scheduler gives "
      "them 2 cores\n");
  std::printf("  load average after: %s\n", LoadAverage().c_str());
  if (random_policy) {
    std::error_code ec;
    std::filesystem::remove(policy_path, ec);
    std::filesystem::remove(policies::MetadataPath(policy_path), ec);
  }
  return 0;
}

}  // namespace

void AddBenchRollout(CLI::App* bench, Action* action) {
  auto o = std::make_shared<RolloutBenchConfig>();
  CLI::App* cmd =
      bench->add_subcommand("rollout", "FetchBox env steps/s, raw physics vs full rollouts");
  AddIntList(cmd, "--workers", &o->workers, "worker counts", util::kMaxThreads);
  cmd->add_option("--envs", o->envs_per_worker, "envs per worker")
      ->check(AtLeast(1))
      ->capture_default_str();
  cmd->add_option("--rollouts", o->rollouts, "rollouts per run")
      ->check(AtLeast(1))
      ->capture_default_str();
  cmd->add_option("--settle", o->settle, "settle steps after the policy's 50")
      ->check(AtLeast(0))
      ->capture_default_str();
  cmd->add_option("--settle-rest", o->settle_rest, "early stop after this many steps at rest")
      ->check(AtLeast(0))
      ->capture_default_str();
  cmd->add_option("--policy", o->policy_path,
                  "TorchScript policy (default: random 3 x 256 weights)")
      ->type_name("P.pt");
  cmd->add_option("--task", o->task_name, "push | pickplace")->capture_default_str();
  cmd->callback([o, action] { *action = [o] { return BenchRollout(*o); }; });
}

}  // namespace ivpost::cli
