// `ivpost bench pour`: the cost of a Kitchen2D pour on the fast path and on
// the literal port, over the paper's prior, feasible and infeasible pours
// reported apart; `--compare K` checks on K fixed feasible pours spread over
// the prior that the fast path's x stays within 0.02 of the literal path's.
// Costs are per-thread CPU seconds, so they mean "on one core" even when other
// work shares the machine or --workers runs pours side by side.
#include <time.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <memory>
#include <string>
#include <vector>

#include "ivpost/cli/commands.h"
#include "ivpost/envs/kitchen2d/pour.h"
#include "ivpost/util/random.h"
#include "ivpost/util/worker_pool.h"

namespace ivpost::cli {
namespace {

namespace k2d = envs::kitchen2d;

constexpr double kPi = 3.14159265358979323846;
// The paper's prior box: grasp 0..1, rel_x -10..10, rel_y 1..10, dangle pi/2..pi (the
// first four x_range bounds in zi-w/Kitchen2D, `kitchen2d/pour.py`, Pour.__init__).
constexpr double kLow[4] = {0.0, -10.0, 1.0, kPi / 2};
constexpr double kHigh[4] = {1.0, 10.0, 10.0, kPi};

double ThreadCpuSeconds() {
  timespec ts{};
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return double(ts.tv_sec) + 1e-9 * double(ts.tv_nsec);
}

/// Prior draw i of stream `seed`: a pure function of (seed, i), like every simulator row.
k2d::PourAction PriorDraw(uint64_t seed, int64_t i) {
  double v[4];
  for (int j = 0; j < 4; ++j) {
    v[j] = kLow[j] +
           (kHigh[j] - kLow[j]) * util::CounterUniform(seed, static_cast<uint64_t>(4 * i + j));
  }
  return {v[0], v[1], v[2], v[3]};
}

struct Timed {
  k2d::PourResult result;
  double cpu_s = 0;
};

/// Runs every (action, path) pair on the pool; out[2 i] fast, out[2 i + 1] literal.
std::vector<Timed> RunBoth(const std::vector<k2d::PourAction>& actions, int64_t workers) {
  std::vector<Timed> out(actions.size() * 2);
  util::WorkerPool pool(workers);
  const k2d::CupContext cups;
  pool.ParallelFor(static_cast<int64_t>(out.size()), [&](int64_t item, int64_t) {
    k2d::PourOptions opt;
    opt.literal = item % 2 == 1;
    const double t0 = ThreadCpuSeconds();
    out[item].result = k2d::SimulatePour(actions[item / 2], cups, opt);
    out[item].cpu_s = ThreadCpuSeconds() - t0;
  });
  return out;
}

struct Tally {
  int64_t n = 0;
  double seconds = 0;
  int64_t steps = 0;
  void Add(const Timed& t) {
    ++n;
    seconds += t.cpu_s;
    steps += t.result.check_steps + t.result.pour_steps + t.result.return_steps;
  }
  double Mean() const { return n > 0 ? seconds / double(n) : 0.0; }
};

int Cost(int64_t n, uint64_t seed, int64_t workers) {
  std::vector<k2d::PourAction> actions;
  for (int64_t i = 0; i < n; ++i) actions.push_back(PriorDraw(seed, i));
  std::printf(
      "ivpost bench pour: %lld prior draws (seed %llu), default cups (4.174, 4.060, 3.614, 4.511), "
      "%lld worker(s); CPU s per pour on one core\n",
      static_cast<long long>(n), static_cast<unsigned long long>(seed),
      static_cast<long long>(workers));
  std::fflush(stdout);
  const std::vector<Timed> runs = RunBoth(actions, workers);
  std::printf("%-8s %22s %22s %14s %12s\n", "path", "feasible: n, mean s", "infeasible: n, mean s",
              "prior mean s", "env-steps/s");
  double prior_mean[2] = {0, 0};
  for (int path = 0; path < 2; ++path) {
    Tally feasible, infeasible, all;
    for (int64_t i = 0; i < n; ++i) {
      const Timed& t = runs[2 * i + path];
      (t.result.feasible ? feasible : infeasible).Add(t);
      all.Add(t);
    }
    prior_mean[path] = all.Mean();
    std::printf("%-8s %10lld %11.3f %10lld %11.4f %14.3f %12.0f\n", path == 0 ? "fast" : "literal",
                static_cast<long long>(feasible.n), feasible.Mean(),
                static_cast<long long>(infeasible.n), infeasible.Mean(), all.Mean(),
                all.seconds > 0 ? double(all.steps) / all.seconds : 0.0);
  }
  std::printf("prior mean: fast %.3f s vs literal %.3f s per pour (%.2fx; target <= 1.5 s)\n",
              prior_mean[0], prior_mean[1],
              prior_mean[0] > 0 ? prior_mean[1] / prior_mean[0] : 0.0);
  return 0;
}

int Compare(int64_t k, uint64_t seed, int64_t workers, double tolerance) {
  // The first k feasible prior draws of the stream: fixed, spread over the prior.
  std::vector<k2d::PourAction> actions;
  const k2d::CupContext cups;
  for (int64_t i = 0; static_cast<int64_t>(actions.size()) < k; ++i) {
    const k2d::PourAction a = PriorDraw(seed, i);
    if (k2d::PourFeasible(a, cups)) actions.push_back(a);
  }
  std::printf(
      "ivpost bench pour --compare %lld: fast vs literal x on the first %lld feasible prior draws "
      "(seed %llu), %lld worker(s)\n",
      static_cast<long long>(k), static_cast<long long>(k), static_cast<unsigned long long>(seed),
      static_cast<long long>(workers));
  std::fflush(stdout);
  const std::vector<Timed> runs = RunBoth(actions, workers);
  std::printf("%3s %6s %7s %6s %6s | %7s %7s %7s | %6s %6s %8s\n", "#", "grasp", "rel_x", "rel_y",
              "dangle", "x_fast", "x_lit", "dx", "fast_s", "lit_s", "retired");
  double max_dx = 0, fast_s = 0, lit_s = 0;
  int64_t within = 0;
  for (size_t i = 0; i < actions.size(); ++i) {
    const Timed& f = runs[2 * i];
    const Timed& l = runs[2 * i + 1];
    const double dx = f.result.fraction - l.result.fraction;
    max_dx = std::max(max_dx, std::fabs(dx));
    within += std::fabs(dx) <= tolerance ? 1 : 0;
    fast_s += f.cpu_s;
    lit_s += l.cpu_s;
    const auto& a = actions[i];
    std::printf("%3zu %6.3f %7.3f %6.3f %6.3f | %7.3f %7.3f %+7.3f | %6.2f %6.2f %8lld\n", i,
                a.grasp_ratio, a.rel_x, a.rel_y, a.dangle, f.result.fraction, l.result.fraction, dx,
                f.cpu_s, l.cpu_s, static_cast<long long>(f.result.retired));
  }
  const double nk = double(actions.size());
  std::printf(
      "within %.3f: %lld / %lld; max |dx| = %.4f; mean CPU s per feasible pour: fast %.3f, literal "
      "%.3f "
      "(%.2fx)\n",
      tolerance, static_cast<long long>(within), static_cast<long long>(actions.size()), max_dx,
      fast_s / nk, lit_s / nk, fast_s > 0 ? lit_s / fast_s : 0.0);
  return within == static_cast<int64_t>(actions.size()) ? 0 : 1;
}

}  // namespace

void AddBenchPour(CLI::App* bench, Action* action) {
  struct Options {
    int64_t n = 40, compare = 0, workers = 1;
    uint64_t seed = 1;
    double tolerance = 0.02;
  };
  auto o = std::make_shared<Options>();
  CLI::App* cmd = bench->add_subcommand(
      "pour",
      "Kitchen2D pour cost, fast vs literal path (--compare K: their x on K feasible pours)");
  cmd->add_option("--n", o->n, "prior draws to time")->check(AtLeast(1))->capture_default_str();
  cmd->add_option("--compare", o->compare, "instead: compare x on the first K feasible prior draws")
      ->type_name("K")
      ->check(AtLeast(0));
  cmd->add_option("--seed", o->seed, "prior draw stream")->capture_default_str();
  cmd->add_option("--workers", o->workers, "pours run side by side")
      ->check(ThreadCount())
      ->capture_default_str();
  cmd->add_option("--tolerance", o->tolerance, "--compare: largest |x_fast - x_literal| accepted")
      ->check(CLI::Validator(
          [](std::string& text) -> std::string {
            return std::strtod(text.c_str(), nullptr) >= 0 ? "" : "must be >= 0, got " + text;
          },
          ">=0"))
      ->capture_default_str();
  cmd->callback([o, action] {
    *action = [o] {
      return o->compare > 0 ? Compare(o->compare, o->seed, o->workers, o->tolerance)
                            : Cost(o->n, o->seed, o->workers);
    };
  });
}

}  // namespace ivpost::cli
