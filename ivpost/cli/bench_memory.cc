// Memory over a 10-round sequential run: sbi users saw 6 GB grow to 24 GB over
// 30 rounds from per-round copies of the network (sbi-dev/sbi issue #812).
// Here the flow is trained in place, the dataset grows by B rows per round and
// nothing else accumulates; this prints the resident set after every round so
// that growth is visible.
#include <cstdio>
#include <fstream>
#include <string>

#include "ivpost/cli/commands.h"
#include "ivpost/envs/analytic/linear_gaussian.h"
#include "ivpost/inference/sequential.h"

namespace ivpost::cli {
namespace {

// kB from a "/proc/self/status" field such as VmRSS or VmHWM.
long StatusKb(const std::string& field) {
  std::ifstream in("/proc/self/status");
  for (std::string line; std::getline(in, line);) {
    if (line.rfind(field + ":", 0) == 0) return std::stol(line.substr(field.size() + 1));
  }
  return -1;
}

class RssObserver : public inference::SequentialObserver {
 public:
  void OnRoundEnd(const inference::RoundSummary& s,
                  const inference::SequentialInference& state) override {
    const long rss = StatusKb("VmRSS");
    rss_mb.push_back(rss / 1024.0);
    std::printf("    round %2lld: %5lld pooled rows, %3lld epochs, RSS %.1f MB\n",
                static_cast<long long>(s.round + 1), static_cast<long long>(state.data().size()),
                static_cast<long long>(s.training.epochs), rss / 1024.0);
  }
  std::vector<double> rss_mb;
};

}  // namespace

int BenchAptMemory(int64_t rounds, int64_t simulations, int64_t max_epochs, flows::FlowType flow) {
  // theta dim 4, context dim 1 (a reward-like scalar x = sum(theta) + noise).
  envs::LinearGaussianSpec task;
  task.matrix = {{1.0, 1.0, 1.0, 1.0}};
  task.noise_std = 0.1;
  envs::LinearGaussianSimulator sim(task, 4);
  inference::SequentialOptions opt;
  opt.rounds = rounds;
  opt.simulations_per_round = simulations;
  // A fixed x inside the range: with max_reward, r* lands on the support's
  // corner (sum = 4) and the posterior leaks, which is not what this measures.
  opt.condition.kind = inference::ConditionRule::Kind::kFixed;
  opt.condition.value = {2.0};
  opt.training.max_epochs = max_epochs;
  inference::SequentialInference inference(
      inference::ParameterSpace({"p0", "p1", "p2", "p3"}, {0, 0, 0, 0}, {1, 1, 1, 1}), sim,
      flows::DefaultFlowOptions(flow, 4, 1, /*seed=*/1), opt);
  std::printf(
      "  memory over a %lld-round%s%s run (%lld simulations per round, <= %lld epochs per "
      "round):\n",
      static_cast<long long>(rounds), flow == flows::FlowType::kMaf ? "" : " ",
      flow == flows::FlowType::kMaf ? "" : flows::FlowTypeName(flow),
      static_cast<long long>(simulations), static_cast<long long>(max_epochs));
  RssObserver obs;
  inference.Run(&obs);
  const double growth = obs.rss_mb.size() > 1 ? (obs.rss_mb.back() - obs.rss_mb[1]) /
                                                    static_cast<double>(obs.rss_mb.size() - 2)
                                              : 0.0;
  std::printf(
      "  peak RSS %.1f MB; RSS after round 2 %.1f MB, after round %lld %.1f MB "
      "(%.2f MB per round)\n",
      StatusKb("VmHWM") / 1024.0, obs.rss_mb.size() > 1 ? obs.rss_mb[1] : 0.0,
      static_cast<long long>(rounds), obs.rss_mb.back(), growth);
  return 0;
}

}  // namespace ivpost::cli
