// `mpirun -np K ivpost her train SPEC` (docs/her.md, "Over MPI ranks"): K
// ranks holding S/K stand-ins each are the learner of S stand-ins in one
// process. Real mpirun runs of the ivpost binary on a tiny Push spec: the
// normaliser statistics bit-identical, the networks equal up to the summation
// order of the gradient Allreduce, the counters and success rates equal;
// resume under another rank count; stand-ins that do not split over the ranks.
#include <gtest/gtest.h>
#include <torch/serialize/input-archive.h>
#include <unistd.h>

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <map>
#include <sstream>
#include <string>
#include <vector>

#include "ivpost/dist/comm.h"
#include "ivpost/envs/fetch/fetch_env.h"
#include "ivpost/experiment/her_spec.h"
#include "ivpost/experiment/spec.h"
#include "ivpost/io/verified_archive.h"
#include "ivpost/rl/ddpg.h"
#include "ivpost/rl/normalizer.h"
#include "ivpost/rl/replay_buffer.h"
#include "ivpost/util/subprocess.h"
#include "tests/test_support.h"

namespace ivpost {
namespace {

namespace fs = std::filesystem;

class HerMpi : public ::testing::Test {
 protected:
  void SetUp() override {
    if (!dist::BuiltWithMpi()) GTEST_SKIP() << "this build has no MPI (CMake option IVPOST_MPI)";
    mpirun_ = testing::FindMpirun();
    if (mpirun_.empty()) GTEST_SKIP() << "mpirun is not on PATH (Debian: openmpi-bin)";
    dir_ = fs::temp_directory_path() / ("ivpost_test_her_mpi_" + std::to_string(::getpid()));
    fs::remove_all(dir_);
    fs::create_directories(dir_);
  }
  void TearDown() override {
    if (!dir_.empty()) fs::remove_all(dir_);
  }

  /// `ivpost her train` of the tiny spec into `name`, under mpirun -np `ranks`
  /// (1: without mpirun), with `extra` overrides.
  util::ProcessResult Train(int ranks, const std::string& name,
                            const std::vector<std::string>& extra = {}) {
    std::vector<std::string> argv;
    if (ranks > 1) {
      argv = {mpirun_, "--allow-run-as-root", "--oversubscribe", "-np", std::to_string(ranks)};
    }
    const std::string out = (dir_ / name).string();
    for (const std::string& a :
         {std::string(IVPOST_BINARY), std::string("her"), std::string("train"),
          std::string(IVPOST_SOURCE_DIR) + "/experiments/her_push.yaml"}) {
      argv.push_back(a);
    }
    std::vector<std::string> sets = {"her.epochs=1",
                                     "her.cycles=2",
                                     "her.batches=2",
                                     "her.rollouts_per_cycle=4",
                                     "her.stand_ins=2",
                                     "her.batch_size=64",
                                     "her.test_rollouts=4",
                                     "her.buffer_episodes=8",
                                     "her.stop_success=0",
                                     "her.resume_refill_episodes=4",
                                     "workers=1",
                                     "threads=1",
                                     "output.training_dir=" + out,
                                     "output.policy=" + out + "/policy.pt",
                                     "output.final_eval_episodes=0"};
    sets.insert(sets.end(), extra.begin(), extra.end());
    for (const std::string& s : sets) {
      argv.push_back("--set");
      argv.push_back(s);
    }
    util::RunOptions options;
    options.timeout_s = 120;
    options.env = {{"OMP_NUM_THREADS", "1"}};
    return util::RunProcess(argv, options);
  }

  std::string mpirun_;
  fs::path dir_;
};

/// metrics.csv as columns by header name (text values, compared exactly).
std::map<std::string, std::vector<std::string>> Metrics(const fs::path& training_dir) {
  std::ifstream in(training_dir / "metrics.csv");
  std::map<std::string, std::vector<std::string>> cols;
  std::vector<std::string> header;
  std::string line;
  auto split = [](const std::string& l) {
    std::vector<std::string> v;
    std::stringstream ss(l);
    std::string cell;
    while (std::getline(ss, cell, ',')) v.push_back(cell);
    return v;
  };
  if (!std::getline(in, line)) return cols;
  header = split(line);
  while (std::getline(in, line)) {
    const auto v = split(line);
    for (size_t k = 0; k < header.size() && k < v.size(); ++k) cols[header[k]].push_back(v[k]);
  }
  return cols;
}

/// The agent of training_dir/state.pt.
std::unique_ptr<rl::DdpgAgent> LoadAgent(const fs::path& training_dir) {
  auto agent = std::make_unique<rl::DdpgAgent>(envs::fetch::kObsDim, envs::fetch::kGoalDim,
                                               envs::fetch::kActionDim, rl::DdpgOptions{}, 1);
  auto archive = io::LoadVerifiedArchive((training_dir / "state.pt").string(), "no state").archive;
  agent->Load(archive);
  return agent;
}

/// The largest |a - b| / (max |b| + 1e-6) over a network's parameters.
double RelativeDifference(rl::Mlp& a, rl::Mlp& b) {
  double worst = 0;
  auto pa = a->parameters(), pb = b->parameters();
  for (size_t i = 0; i < pa.size(); ++i) {
    const double diff = (pa[i] - pb[i]).abs().max().item<double>();
    const double scale = pb[i].abs().max().item<double>() + 1e-6;
    worst = std::max(worst, diff / scale);
  }
  return worst;
}

TEST_F(HerMpi, TwoRanksAreTwoStandInsInOneProcess) {
  // One cycle: its episodes come from the initial actor, identical on every
  // rank, so the normalisers see the same samples; from the second cycle on the
  // actors differ in the last bits (the updates below) and so may the episodes.
  // Four stand-ins, two per rank: each rank also splits its own episodes and
  // concatenates its own minibatch rows.
  const std::vector<std::string> one_cycle = {"her.cycles=1", "her.batches=4", "her.stand_ins=4"};
  const util::ProcessResult one = Train(1, "one", one_cycle);
  ASSERT_TRUE(one.ok()) << one.Describe() << "\n" << one.stderr_text;
  const util::ProcessResult two = Train(2, "two", one_cycle);
  ASSERT_TRUE(two.ok()) << two.Describe() << "\n" << two.stderr_text;

  const auto m1 = Metrics(dir_ / "one"), m2 = Metrics(dir_ / "two");
  for (const char* col :
       {"epoch", "env_steps", "episodes", "updates", "success_rate", "train_success"}) {
    ASSERT_EQ(m1.count(col), 1u) << col;
    EXPECT_EQ(m1.at(col), m2.at(col)) << col;
  }
  auto a1 = LoadAgent(dir_ / "one"), a2 = LoadAgent(dir_ / "two");
  // The normaliser statistics are added per stand-in in stand-in order: bit-identical.
  EXPECT_TRUE(at::equal(a1->o_norm().mean(), a2->o_norm().mean()));
  EXPECT_TRUE(at::equal(a1->o_norm().std(), a2->o_norm().std()));
  EXPECT_TRUE(at::equal(a1->g_norm().mean(), a2->g_norm().mean()));
  EXPECT_TRUE(at::equal(a1->g_norm().std(), a2->g_norm().std()));
  EXPECT_EQ(a1->o_norm().count(), a2->o_norm().count());
  // The same minibatches; the gradients agree up to float summation order (one
  // matmul over 64 rows vs two of 32 and an Allreduce), so the networks after 4
  // Adam steps agree closely (~2e-6 relative here, printed) but not bitwise.
  std::cout << "2 ranks vs 1 process, largest relative parameter difference: actor "
            << RelativeDifference(a1->actor(), a2->actor()) << ", critic "
            << RelativeDifference(a1->critic(), a2->critic()) << "\n";
  EXPECT_LT(RelativeDifference(a1->actor(), a2->actor()), 1e-4);
  EXPECT_LT(RelativeDifference(a1->critic(), a2->critic()), 1e-4);
  EXPECT_LT(RelativeDifference(a1->critic_target(), a2->critic_target()), 1e-4);
  // Rank 0 alone writes: one log, one events file, the policy.
  EXPECT_TRUE(fs::exists(dir_ / "two" / "policy.pt"));
  int events = 0;
  for (const auto& e : fs::directory_iterator(dir_ / "two")) {
    if (e.path().filename().string().rfind("events.out.tfevents", 0) == 0) ++events;
  }
  EXPECT_EQ(events, 1);
  // stdout: one summary line (rank 0's), not one per rank.
  EXPECT_EQ(std::count(two.stdout_text.begin(), two.stdout_text.end(), '\n'),
            std::count(one.stdout_text.begin(), one.stdout_text.end(), '\n'))
      << two.stdout_text;
}

TEST_F(HerMpi, ResumesUnderAnotherRankCount) {
  const util::ProcessResult first = Train(2, "run");
  ASSERT_TRUE(first.ok()) << first.Describe() << "\n" << first.stderr_text;
  const util::ProcessResult second = Train(1, "run", {"her.epochs=2"});
  ASSERT_TRUE(second.ok()) << second.Describe() << "\n" << second.stderr_text;
  const util::ProcessResult third = Train(2, "run", {"her.epochs=3"});
  ASSERT_TRUE(third.ok()) << third.Describe() << "\n" << third.stderr_text;
  const auto m = Metrics(dir_ / "run");
  ASSERT_EQ(m.count("epoch"), 1u);
  EXPECT_EQ(m.at("epoch"), (std::vector<std::string>{"1", "2", "3"}));
  EXPECT_EQ(m.at("updates"), (std::vector<std::string>{"4", "8", "12"}));
  EXPECT_EQ(m.at("episodes"), (std::vector<std::string>{"8", "16", "24"}));
  EXPECT_NE(second.stderr_text.find("resuming"), std::string::npos) << second.stderr_text;
  EXPECT_NE(third.stderr_text.find("resuming"), std::string::npos) << third.stderr_text;
}

TEST_F(HerMpi, StandInsThatDoNotSplitOverTheRanksAreRefused) {
  const util::ProcessResult r = Train(2, "bad", {"her.stand_ins=1"});
  EXPECT_FALSE(r.ok());
  EXPECT_NE(r.stderr_text.find("her_push.yaml: her.stand_ins: 1 stand-ins cannot be spread "
                               "evenly over 2 MPI ranks"),
            std::string::npos)
      << r.stderr_text;
  EXPECT_FALSE(fs::exists(dir_ / "bad" / "state.pt"));
}

// The pieces the ranks combine, in one process.
TEST(HerStandIns, MomentsAddedInOrderAreTheNormalizersOwnUpdate) {
  const at::Tensor rows = at::randn({40, 5}, at::kFloat) * 3 + 1;
  const float* p = rows.data_ptr<float>();
  rl::Normalizer whole(5), split(5), again(5);
  whole.Update(p, 40);
  // One contribution from zero sums is the normaliser's own update, bit for bit.
  split.Add(rl::Moments::Of(p, 40, 5));
  EXPECT_TRUE(at::equal(whole.mean(), split.mean()));
  EXPECT_TRUE(at::equal(whole.std(), split.std()));
  // Stand-ins' moments added in a fixed order: the same statistics however they were made.
  const rl::Moments a = rl::Moments::Of(p, 15, 5), b = rl::Moments::Of(p + 15 * 5, 25, 5);
  rl::Normalizer first(5);
  first.Add(a);
  first.Add(b);
  again.Add(rl::Moments::Of(p, 15, 5));
  again.Add(rl::Moments::Of(p + 15 * 5, 25, 5));
  EXPECT_TRUE(at::equal(first.mean(), again.mean()));
  EXPECT_TRUE(at::equal(first.std(), again.std()));
  EXPECT_EQ(first.count(), whole.count());
  EXPECT_TRUE(at::allclose(first.mean(), whole.mean(), 1e-6, 1e-6));
  EXPECT_THROW(first.Add(rl::Moments::Of(p, 2, 4)), std::invalid_argument);
}

TEST(HerStandIns, SliceKeepsTheEpisodes) {
  rl::EpisodeBatch b;
  b.Resize(3, 2, 2, 1, 1);
  for (size_t i = 0; i < b.obs.size(); ++i) b.obs[i] = static_cast<float>(i);
  b.success = {0, 1, 1};
  const rl::EpisodeBatch s = b.Slice(1, 2);
  EXPECT_EQ(s.n, 2);
  EXPECT_EQ(s.obs.front(), 6.f);  // episode 1: (T + 1) * obs_dim = 6 values each
  EXPECT_EQ(s.obs.size(), 12u);
  EXPECT_EQ(s.success, (std::vector<uint8_t>{1, 1}));
  EXPECT_THROW(b.Slice(2, 2), std::out_of_range);
}

TEST(HerStandIns, GradientReducerRunsBetweenBackwardAndStep) {
  rl::DdpgOptions o;
  o.hidden = 16;
  o.layers = 2;
  rl::DdpgAgent agent(envs::fetch::kObsDim, envs::fetch::kGoalDim, envs::fetch::kActionDim, o, 5);
  rl::Transitions t;
  t.obs = at::randn({8, envs::fetch::kObsDim});
  t.obs_next = at::randn({8, envs::fetch::kObsDim});
  t.g = at::randn({8, envs::fetch::kGoalDim});
  t.actions = at::rand({8, envs::fetch::kActionDim}) * 2 - 1;
  t.reward = -at::ones({8, 1});
  std::vector<at::Tensor> before;
  for (auto& p : agent.actor()->parameters()) before.push_back(p.detach().clone());
  for (auto& p : agent.critic()->parameters()) before.push_back(p.detach().clone());
  int calls = 0;
  // Zero gradients: Adam's first step is then zero, so nothing may move.
  agent.set_gradient_reducer([&](rl::Mlp& net) {
    EXPECT_EQ(calls == 0 ? agent.actor().get() : agent.critic().get(), net.get());
    ++calls;
    for (auto& p : net->parameters()) {
      ASSERT_TRUE(p.grad().defined());
      p.grad().zero_();
    }
  });
  agent.Update(t);
  EXPECT_EQ(calls, 2);
  size_t i = 0;
  for (auto& p : agent.actor()->parameters()) EXPECT_TRUE(at::equal(p, before[i++]));
  for (auto& p : agent.critic()->parameters()) EXPECT_TRUE(at::equal(p, before[i++]));
}

// The spec's checks need no MPI.
TEST(HerStandIns, SharesMustSplitEvenly) {
  const std::string spec =
      "name: s\ntask: push\nher:\n  rollouts_per_cycle: 4\n  batch_size: 64\n"
      "  buffer_episodes: 16\n  stand_ins: 2\noutput:\n  training_dir: /tmp/x\n";
  EXPECT_EQ(experiment::ParseHerSpec(spec, "s.yaml").her.stand_ins, 2);
  EXPECT_EQ(
      experiment::ParseHerSpec("name: s\ntask: push\noutput:\n  training_dir: /tmp/x\n", "s.yaml")
          .her.stand_ins,
      1);
  try {
    experiment::ParseHerSpec(spec, "s.yaml", {"her.stand_ins=3", "her.rollouts_per_cycle=6"});
    FAIL() << "batch_size 64 over 3 stand-ins was accepted";
  } catch (const experiment::SpecError& e) {
    EXPECT_NE(std::string(e.what()).find(
                  "her.stand_ins: 3 stand-ins cannot share her.batch_size = 64 equally"),
              std::string::npos)
        << e.what();
  }
}

}  // namespace
}  // namespace ivpost
