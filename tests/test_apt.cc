// APT against analytic posteriors (oracles), and the sequential loop's
// determinism and resume behaviour.
#include <gtest/gtest.h>
#include <spdlog/sinks/ringbuffer_sink.h>
#include <spdlog/spdlog.h>

#include <filesystem>

#include "ivpost/envs/analytic/linear_gaussian.h"
#include "ivpost/inference/apt_trainer.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/inference/sequential.h"

namespace ivpost::inference {
namespace {

// x = A theta + 0.3 eps with A = [[1, 0.5], [0, 1]] under U(-3, 3)^2. At
// x_o = A theta_true the posterior is (up to negligible truncation)
// N(theta_true, 0.09 (A^T A)^-1) = N(theta_true, [[0.1125, -0.045], [-0.045, 0.09]]).
constexpr double kNoise = 0.3;
const std::vector<double> kThetaTrue = {0.5, -0.4};

envs::LinearGaussianSpec TaskSpec() {
  envs::LinearGaussianSpec s;
  s.matrix = {{1.0, 0.5}, {0.0, 1.0}};
  s.noise_std = kNoise;
  return s;
}

ParameterSpace Space() { return ParameterSpace({"a", "b"}, {-3, -3}, {3, 3}); }

at::Tensor Observation() { return at::tensor(std::vector<float>{0.5f + 0.5f * -0.4f, -0.4f}); }

at::Tensor TrueCovariance() {
  return at::tensor(std::vector<double>{0.1125, -0.045, -0.045, 0.09}).view({2, 2});
}

struct Moments {
  at::Tensor mean, cov;
};

Moments SampleMoments(const Posterior& post, const at::Tensor& x, int64_t n = 8000) {
  const at::Tensor s = post.Sample(n, x, at::detail::createCPUGenerator(99)).to(at::kDouble);
  const at::Tensor m = s.mean(0);
  const at::Tensor c = s - m;
  return {m, c.t().mm(c) / (n - 1)};
}

void ExpectCloseToTruth(const Moments& mo, double mean_tol, double sd_rel_tol, double corr_tol) {
  const at::Tensor truth = TrueCovariance();
  for (int i = 0; i < 2; ++i) {
    EXPECT_NEAR(mo.mean[i].item<double>(), kThetaTrue[i], mean_tol) << "mean " << i;
    const double sd = std::sqrt(mo.cov[i][i].item<double>());
    const double sd_true = std::sqrt(truth[i][i].item<double>());
    EXPECT_NEAR(sd / sd_true, 1.0, sd_rel_tol) << "sd " << i;
  }
  const double corr = mo.cov[0][1].item<double>() /
                      std::sqrt(mo.cov[0][0].item<double>() * mo.cov[1][1].item<double>());
  EXPECT_NEAR(corr, -0.045 / std::sqrt(0.1125 * 0.09), corr_tol);
}

Dataset Simulate(envs::LinearGaussianSimulator& sim, const at::Tensor& theta, int64_t round,
                 Dataset data) {
  BatchInfo b;
  b.seed = 5;
  b.round = round;
  b.first_row = data.size();
  data.Append(theta, sim.simulate(theta, b), round);
  return data;
}

flows::Maf NewFlow(uint64_t seed) {
  flows::Maf flow(flows::MafOptions(2, 2).seed(seed));
  InitializeFlowParameters(*flow, MakeGenerator(seed, 0, Stream::kInit));
  return flow;
}

TEST(AptSlow, SingleRoundRecoversTheAnalyticLinearGaussianPosterior) {
  envs::LinearGaussianSimulator sim(TaskSpec(), 2);
  BoxUniform prior(Space());
  Dataset data(2, 2);
  data = Simulate(sim, prior.Sample(3000, at::detail::createCPUGenerator(1)), 0, data);
  flows::Maf flow = NewFlow(1);
  AptTrainer trainer(flow, prior, TrainingOptions{});
  const TrainResult r = trainer.Train(data, 0, 1);
  EXPECT_FALSE(r.atomic);
  EXPECT_LT(r.epochs, 1000);
  ExpectCloseToTruth(SampleMoments(Posterior(flow, prior), Observation()), 0.08, 0.2, 0.15);
}

TEST(AptSlow, NarrowOffsetProposalStillGivesThePosteriorNotTheProposalPosterior) {
  envs::LinearGaussianSimulator sim(TaskSpec(), 2);
  BoxUniform prior(Space());
  Dataset data(2, 2);
  data = Simulate(sim, prior.Sample(1000, at::detail::createCPUGenerator(2)), 0, data);
  // Round 1: a proposal 3x narrower than the posterior and one posterior sd off-centre.
  at::Generator g = at::detail::createCPUGenerator(3);
  const at::Tensor centre = at::tensor(std::vector<float>{0.8f, -0.1f});
  const at::Tensor narrow = centre + 0.1 * at::randn({2500, 2}, g);
  data = Simulate(sim, narrow, 1, data);

  flows::Maf flow = NewFlow(2);
  AptTrainer trainer(flow, prior, TrainingOptions{});
  trainer.Train(data.Slice(0, 1000), 0, 2);
  const TrainResult r = trainer.Train(data, 1, 2);
  EXPECT_TRUE(r.atomic);
  EXPECT_EQ(r.atoms, 10);
  const Moments apt = SampleMoments(Posterior(flow, prior), Observation());
  ExpectCloseToTruth(apt, 0.1, 0.25, 0.2);

  // The oracle can fail: maximum likelihood on the same pooled data (all rows
  // treated as prior draws) fits the proposal posterior, pulled to the
  // proposal and too narrow, and must be far from the truth.
  Dataset as_prior(2, 2);
  as_prior.Append(data.theta(), data.x(), 0);
  flows::Maf naive = NewFlow(2);
  AptTrainer naive_trainer(naive, prior, TrainingOptions{});
  naive_trainer.Train(as_prior, 0, 2);
  const Moments mle = SampleMoments(Posterior(naive, prior), Observation());
  const double sd0 = std::sqrt(mle.cov[0][0].item<double>());
  const double mean_err = (mle.mean - at::tensor(kThetaTrue, at::kDouble)).norm().item<double>();
  EXPECT_TRUE(sd0 < 0.7 * std::sqrt(0.1125) || mean_err > 0.15)
      << "naive sd " << sd0 << ", mean error " << mean_err;
}

TEST(Apt, AtomsAreDistinctOtherRowsAndRowZeroIsSelf) {
  const at::Tensor atoms = DrawAtoms(50, 10, at::detail::createCPUGenerator(4));
  ASSERT_EQ(atoms.sizes(), (std::vector<int64_t>{50, 10}));
  for (int64_t i = 0; i < 50; ++i) {
    EXPECT_EQ(atoms[i][0].item<int64_t>(), i);
    const at::Tensor row = std::get<0>(at::sort(atoms[i]));
    EXPECT_EQ(std::get<0>(at::unique_consecutive(row)).numel(), 10);
  }
  EXPECT_THROW(DrawAtoms(5, 6, at::detail::createCPUGenerator(1)), std::invalid_argument);
  EXPECT_THROW(DrawAtoms(5, 1, at::detail::createCPUGenerator(1)), std::invalid_argument);
}

TEST(Apt, AtomsAreUniformOverTheOtherRows) {
  // Each other row is an atom of row i with probability (M-1)/(B-1).
  const int64_t b = 20, m = 5, draws = 4000;
  at::Generator gen = at::detail::createCPUGenerator(6);
  std::vector<std::vector<int64_t>> count(b, std::vector<int64_t>(b, 0));
  for (int64_t d = 0; d < draws; ++d) {
    const at::Tensor a = DrawAtoms(b, m, gen);
    for (int64_t i = 0; i < b; ++i) {
      for (int64_t j = 1; j < m; ++j) ++count[i][a[i][j].item<int64_t>()];
    }
  }
  const double p = static_cast<double>(m - 1) / (b - 1);
  const double sd = std::sqrt(draws * p * (1 - p));
  for (int64_t i = 0; i < b; ++i) {
    EXPECT_EQ(count[i][i], 0);
    for (int64_t j = 0; j < b; ++j) {
      if (j != i) EXPECT_NEAR(count[i][j], draws * p, 5 * sd) << i << " " << j;
    }
  }
}

TEST(Apt, AtomicLossWithOneAtomSetEqualsTheSoftmaxFormula) {
  flows::Maf flow = NewFlow(7);
  BoxUniform prior(Space());
  const at::Tensor theta = at::rand({4, 2}) * 2 - 1;
  const at::Tensor x = at::randn({4, 2});
  const at::Tensor atoms = DrawAtoms(4, 3, at::detail::createCPUGenerator(8));
  const double loss = AtomicLoss(flow, prior, theta, x, atoms, {}, false).item<double>();
  double expected = 0.0;
  for (int64_t i = 0; i < 4; ++i) {
    std::vector<double> logits;
    for (int64_t j = 0; j < 3; ++j) {
      const at::Tensor th = theta[atoms[i][j].item<int64_t>()].unsqueeze(0);
      logits.push_back(flow->LogProb(th, x[i].unsqueeze(0)).item<double>() -
                       prior.LogProb(th).item<double>());
    }
    double lse = 0.0;
    for (double l : logits) lse += std::exp(l);
    expected += -(logits[0] - std::log(lse));
  }
  EXPECT_NEAR(loss, expected / 4.0, 1e-4);
}

SequentialOptions SmallLoop() {
  SequentialOptions o;
  o.rounds = 3;
  o.simulations_per_round = 200;
  o.condition.kind = ConditionRule::Kind::kFixed;
  o.condition.value = {0.3, -0.4};
  o.training.max_epochs = 15;
  o.seed = 11;
  return o;
}

TEST(Sequential, SameSeedSameNumbersAndResumeEqualsUninterrupted) {
  envs::LinearGaussianSimulator sim(TaskSpec(), 2);
  const flows::MafOptions fo = flows::MafOptions(2, 2).hidden(20).transforms(2).seed(11);
  SequentialInference a(Space(), sim, fo, SmallLoop());
  a.Run();
  SequentialInference b(Space(), sim, fo, SmallLoop());
  b.Run();
  const at::Tensor probe = at::rand({64, 2}) * 6 - 3;
  const at::Tensor xo = at::tensor(std::vector<float>{0.3f, -0.4f});
  EXPECT_TRUE(at::equal(a.flow()->LogProb(probe, xo), b.flow()->LogProb(probe, xo)));
  EXPECT_TRUE(at::equal(a.data().x(), b.data().x()));

  // Stop after round 1, checkpoint, resume in a fresh object: identical result.
  const std::string ckpt = (std::filesystem::temp_directory_path() / "ivpost_seq_ckpt.pt").string();
  SequentialOptions two = SmallLoop();
  two.rounds = 2;
  SequentialInference first(Space(), sim, fo, two);
  first.Run();
  first.SaveCheckpoint(ckpt);
  SequentialInference resumed(Space(), sim, fo, SmallLoop());
  resumed.LoadCheckpoint(ckpt);
  EXPECT_EQ(resumed.next_round(), 2);
  resumed.Run();
  EXPECT_TRUE(at::equal(a.flow()->LogProb(probe, xo), resumed.flow()->LogProb(probe, xo)));
  EXPECT_TRUE(at::equal(a.data().theta(), resumed.data().theta()));
  std::filesystem::remove(ckpt);
}

TEST(Sequential, ProposalsAfterRoundZeroStayInsideThePriorAndRoundsAreRecorded) {
  envs::LinearGaussianSimulator sim(TaskSpec(), 2);
  const flows::MafOptions fo = flows::MafOptions(2, 2).hidden(20).transforms(2).seed(3);
  SequentialInference s(Space(), sim, fo, SmallLoop());
  const auto summaries = s.Run();
  ASSERT_EQ(summaries.size(), 3u);
  EXPECT_EQ(s.data().size(), 600);
  EXPECT_TRUE(Space().Contains(s.data().theta()).all().item<bool>());
  EXPECT_EQ(s.data().round().max().item<int64_t>(), 2);
  EXPECT_FALSE(summaries[0].training.atomic);
  EXPECT_TRUE(summaries[1].training.atomic);
}

// The same x as `inner`, declared a reward (Simulator's default).
class AsReward : public Simulator {
 public:
  explicit AsReward(Simulator& inner) : inner_(inner) {}
  at::Tensor simulate(const at::Tensor& theta, const BatchInfo& b) override {
    return inner_.simulate(theta, b);
  }
  int64_t output_dim() const override { return inner_.output_dim(); }
  std::string name() const override { return inner_.name(); }

 private:
  Simulator& inner_;
};

// A fixed r* above every simulation: a reward simulator gets the warning that
// q(theta | r*) is an extrapolation; an observation simulator (linear_gaussian,
// x_o never reached exactly) does not.
TEST(Sequential, WarnsOfAnUnreachedFixedConditionOnlyForRewards) {
  envs::LinearGaussianSimulator observation(TaskSpec(), 2);
  ASSERT_FALSE(observation.x_is_reward());
  AsReward reward(observation);
  SequentialOptions o = SmallLoop();
  o.rounds = 1;
  o.condition.value = {50.0, 50.0};
  const flows::MafOptions fo = flows::MafOptions(2, 2).hidden(10).transforms(1).seed(2);
  const auto warnings = [&](Simulator& sim) {
    auto sink = std::make_shared<spdlog::sinks::ringbuffer_sink_mt>(64);
    auto previous = spdlog::default_logger();
    spdlog::set_default_logger(std::make_shared<spdlog::logger>("unreached_test", sink));
    SequentialInference s(Space(), sim, fo, o);
    s.Run();
    spdlog::set_default_logger(previous);
    int n = 0;
    for (const auto& line : sink->last_formatted())
      n += line.find("none of the 200 simulations so far reached r*") != std::string::npos;
    return n;
  };
  EXPECT_EQ(warnings(reward), 1);
  EXPECT_EQ(warnings(observation), 0);
}

class FailingSimulator : public Simulator {
 public:
  explicit FailingSimulator(int64_t fail_on_call) : fail_on_call_(fail_on_call) {}
  at::Tensor simulate(const at::Tensor& theta, const BatchInfo& b) override {
    if (++calls_ == fail_on_call_)
      throw SimulatorError("batch " + std::to_string(calls_) + ": boom");
    at::Tensor x = theta.sum(1, true);
    x[0][0] = std::nanf("");  // one failed rollout per batch: data, not an error
    return x;
  }
  int64_t output_dim() const override { return 1; }
  std::string name() const override { return "failing"; }

 private:
  int64_t fail_on_call_, calls_ = 0;
};

class CountingObserver : public SequentialObserver {
 public:
  void OnRoundEnd(const RoundSummary& s, const SequentialInference& state) override {
    ++completed;
    invalid += s.invalid;
    state.SaveCheckpoint(path);
  }
  std::string path;
  int completed = 0;
  int64_t invalid = 0;
};

TEST(Sequential, SimulatorErrorKeepsFinishedRoundsAndNanRowsAreExcluded) {
  FailingSimulator sim(/*fail_on_call=*/3);
  SequentialOptions o = SmallLoop();
  o.condition.kind = ConditionRule::Kind::kMaxReward;
  const flows::MafOptions fo = flows::MafOptions(2, 1).hidden(10).transforms(1).seed(1);
  SequentialInference s(Space(), sim, fo, o);
  CountingObserver obs;
  obs.path = (std::filesystem::temp_directory_path() / "ivpost_fail_ckpt.pt").string();
  EXPECT_THROW(s.Run(&obs), SimulatorError);
  EXPECT_EQ(obs.completed, 2);
  EXPECT_EQ(obs.invalid, 2);
  // The checkpoint of round 1 is intact and resumable.
  FailingSimulator healthy(/*fail_on_call=*/-1);
  SequentialInference resumed(Space(), healthy, fo, o);
  resumed.LoadCheckpoint(obs.path);
  EXPECT_EQ(resumed.next_round(), 2);
  EXPECT_EQ(resumed.data().size(), 400);
  EXPECT_EQ(resumed.data().num_valid(), 398);
  resumed.Run();
  EXPECT_EQ(resumed.data().size(), 600);
  std::filesystem::remove(obs.path);
}

TEST(Sequential, ConditionRules) {
  Dataset d(1, 1);
  d.Append(at::zeros({5, 1}),
           at::tensor(std::vector<float>{1, 5, std::nanf(""), 3, 2}).view({5, 1}), 0);
  ConditionRule max;
  EXPECT_EQ(ChooseCondition(max, d), std::vector<double>{5.0});
  ConditionRule q;
  q.kind = ConditionRule::Kind::kQuantile;
  q.quantile = 0.5;
  EXPECT_DOUBLE_EQ(ChooseCondition(q, d)[0], 2.5);
  ConditionRule fixed;
  fixed.kind = ConditionRule::Kind::kFixed;
  fixed.value = {1.0};
  EXPECT_EQ(ChooseCondition(fixed, d), std::vector<double>{1.0});
  Dataset bad(1, 1);
  bad.Append(at::zeros({2, 1}), at::full({2, 1}, std::nanf("")), 0);
  EXPECT_THROW(ChooseCondition(max, bad), std::runtime_error);
}

}  // namespace
}  // namespace ivpost::inference
