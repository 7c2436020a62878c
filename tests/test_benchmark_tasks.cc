// The benchmark tasks (envs/benchmark/benchmark_tasks.h), their reference
// posteriors (envs/benchmark/reference.h: the slice sampler validated against
// the exact samplers) and C2ST (inference/c2st.h).
#include <ATen/ATen.h>
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>

#include "ivpost/envs/benchmark/benchmark_tasks.h"
#include "ivpost/envs/benchmark/reference.h"
#include "ivpost/envs/registry.h"
#include "ivpost/experiment/spec.h"
#include "ivpost/inference/c2st.h"
#include "ivpost/util/random.h"
#include "test_support.h"

namespace ivpost {
namespace {

envs::Box Cube(int64_t d, double bound) {
  return {std::vector<double>(static_cast<size_t>(d), -bound),
          std::vector<double>(static_cast<size_t>(d), bound)};
}

at::Tensor UniformTheta(int64_t n, int64_t d, double bound, uint64_t seed) {
  at::Tensor t = at::empty({n, d}, at::kDouble);
  for (int64_t i = 0; i < n; ++i)
    for (int64_t j = 0; j < d; ++j)
      t[i][j] = -bound + 2 * bound * util::CounterUniform(seed, static_cast<uint64_t>(i * d + j));
  return t.to(at::kFloat);
}

std::unique_ptr<inference::Simulator> Make(const std::string& type, int64_t d) {
  envs::SimulatorSpec s;
  s.type = type;
  return envs::MakeSimulator(s, d, ".");
}

TEST(BenchmarkTasks, RowsDoNotDependOnTheBatchSplit) {
  for (const auto& [type, d] : std::vector<std::pair<std::string, int64_t>>{
           {"two_moons", 2}, {"slcp", 5}, {"gaussian_linear_uniform", 10}}) {
    SCOPED_TRACE(type);
    auto sim = Make(type, d);
    const at::Tensor theta = UniformTheta(10, d, 1.0, 3);
    inference::BatchInfo all{7, 0, 0};
    const at::Tensor whole = sim->simulate(theta, all);
    EXPECT_EQ(whole.size(1), sim->output_dim());
    inference::BatchInfo first{7, 0, 0}, second{7, 0, 4};
    const at::Tensor split = at::cat(
        {sim->simulate(theta.slice(0, 0, 4), first), sim->simulate(theta.slice(0, 4), second)});
    EXPECT_TRUE(at::equal(whole, split));
    inference::BatchInfo other{8, 0, 0};
    EXPECT_FALSE(at::equal(whole, sim->simulate(theta, other)));
  }
}

TEST(BenchmarkTasks, TwoMoonsMatchesItsDefinition) {
  // At theta = 0 the shift vanishes: x = p, on the half ring of radius ~0.1 around (0.25, 0).
  auto sim = Make("two_moons", 2);
  const at::Tensor x = sim->simulate(at::zeros({4000, 2}), {1, 0, 0}).to(at::kDouble);
  const at::Tensor r = at::sqrt((x.select(1, 0) - 0.25).square() + x.select(1, 1).square());
  EXPECT_NEAR(r.mean().item<double>(), 0.1, 1e-3);
  EXPECT_NEAR(r.std().item<double>(), 0.01, 1e-3);
  EXPECT_GT((x.select(1, 0) - 0.25).min().item<double>(), 0.0);  // cos a > 0
  // theta = (0.3, 0.1): x - p = (-|0.4| / sqrt2, -0.2 / sqrt2).
  const at::Tensor t = at::tensor({0.3f, 0.1f}).reshape({1, 2}).expand({4000, 2}).contiguous();
  const at::Tensor shifted = sim->simulate(t, {1, 0, 0}).to(at::kDouble) - x;
  EXPECT_NEAR(shifted.select(1, 0).mean().item<double>(), -0.4 / std::sqrt(2.0), 1e-6);
  EXPECT_NEAR(shifted.select(1, 1).mean().item<double>(), -0.2 / std::sqrt(2.0), 1e-6);
}

TEST(BenchmarkTasks, SlcpDrawsHaveItsMeanAndCovariance) {
  auto sim = Make("slcp", 5);
  const double th[5] = {0.5, -1.0, 1.1, -0.9, 0.7};
  const at::Tensor theta =
      at::tensor(std::vector<double>(th, th + 5)).to(at::kFloat).reshape({1, 5}).expand({5000, 5});
  const at::Tensor x =
      sim->simulate(theta.contiguous(), {2, 0, 0}).to(at::kDouble).reshape({-1, 2});
  const at::Tensor mean = x.mean(0);
  const at::Tensor c = (x - mean).t().mm(x - mean) / (x.size(0) - 1);
  const double s1 = std::pow(static_cast<float>(th[2]), 2),
               s2 = std::pow(static_cast<float>(th[3]), 2);
  const double rho = std::tanh(static_cast<float>(th[4]));
  EXPECT_NEAR(mean[0].item<double>(), 0.5, 0.03);
  EXPECT_NEAR(mean[1].item<double>(), -1.0, 0.03);
  EXPECT_NEAR(c[0][0].item<double>(), s1 * s1, 0.05 * s1 * s1);
  EXPECT_NEAR(c[1][1].item<double>(), s2 * s2, 0.05 * s2 * s2);
  EXPECT_NEAR(c[0][1].item<double>(), rho * s1 * s2, 0.05 * s1 * s2);
  // The log-likelihood is the density the draws come from: finite, and
  // higher at the true theta than at a shifted one.
  const at::Tensor xo = x.slice(0, 0, 4).reshape({-1}).contiguous();
  const double at_truth = envs::SlcpLogLikelihood(th, xo.data_ptr<double>());
  const double away[5] = {1.5, -1.0, 1.1, -0.9, 0.7};
  EXPECT_TRUE(std::isfinite(at_truth));
  EXPECT_GT(at_truth, envs::SlcpLogLikelihood(away, xo.data_ptr<double>()));
}

TEST(BenchmarkTasks, SpecsCheckTheDimension) {
  const auto dir = testing::TempDir("bench", "spec");
  const auto path = dir / "s.yaml";
  std::ofstream(path) << "name: t\nparameters:\n  - {name: a, low: -1, high: 1}\n"
                         "simulator: {type: two_moons}\ninference: {condition: {value: [0, 0]}}\n";
  try {
    experiment::LoadSpec(path.string());
    FAIL() << "a one-parameter two_moons spec was accepted";
  } catch (const std::exception& e) {
    EXPECT_NE(std::string(e.what()).find("two_moons takes 2 parameters, the spec has 1"),
              std::string::npos)
        << e.what();
  }
  std::ofstream(path) << "name: t\nparameters:\n  - {name: a, low: -1, high: 1}\n"
                         "  - {name: b, low: -1, high: 1}\n"
                         "simulator: {type: two_moons}\ninference: {condition: {value: [0, 0]}}\n";
  EXPECT_EQ(experiment::LoadSpec(path.string()).simulator.type, "two_moons");
}

// ---- references ------------------------------------------------------------

at::Tensor TwoMoonsObservation() {
  // x_o of theta* = (0.2, 0.5): a crescent well inside the box.
  auto sim = Make("two_moons", 2);
  return sim->simulate(at::tensor({0.2f, 0.5f}).reshape({1, 2}), {11, 0, 0});
}

TEST(BenchmarkReference, TwoMoonsExactDrawsHaveLikelihoodAndBothMoons) {
  const at::Tensor xo = TwoMoonsObservation().to(at::kDouble).reshape({-1}).contiguous();
  const at::Tensor s = envs::TwoMoonsReference(xo, Cube(2, 1.0), 2000, 5);
  ASSERT_EQ(s.size(0), 2000);
  EXPECT_LE(s.abs().max().item<double>(), 1.0);
  int64_t upper = 0;
  for (int64_t i = 0; i < s.size(0); ++i) {
    const double th[2] = {s[i][0].item<double>(), s[i][1].item<double>()};
    ASSERT_TRUE(std::isfinite(envs::TwoMoonsLogLikelihood(th, xo.data_ptr<double>())));
    upper += th[0] + th[1] > 0;
  }
  // The two moons are mirror images (theta1 + theta2 -> -(theta1 + theta2)).
  EXPECT_NEAR(static_cast<double>(upper) / 2000, 0.5, 0.06);
  EXPECT_TRUE(at::equal(s, envs::TwoMoonsReference(xo, Cube(2, 1.0), 2000, 5)));
}

TEST(BenchmarkReference, SliceSamplerMatchesTheExactTwoMoonsPosterior) {
  // The MCMC used for SLCP, run where the answer is known: C2ST of its draws
  // against the exact sampler's must be near chance.
  const at::Tensor xo = TwoMoonsObservation().to(at::kDouble).reshape({-1}).contiguous();
  const double* x = xo.data_ptr<double>();
  const int64_t n = 1000;
  at::Tensor mcmc = envs::SliceSample(
      [x](const double* t) { return envs::TwoMoonsLogLikelihood(t, x); }, Cube(2, 1.0), n, 9);
  // The chains stay in the moon they start in; the posterior is symmetric
  // under (theta1, theta2) -> (-theta2, -theta1), so a fair coin per draw
  // restores the mirror moon exactly (as SlcpReference does for its signs).
  for (int64_t i = 0; i < n; ++i) {
    if (util::CounterUniform(77, static_cast<uint64_t>(i)) < 0.5) {
      const double a = mcmc[i][0].item<double>(), b = mcmc[i][1].item<double>();
      mcmc[i][0] = -b;
      mcmc[i][1] = -a;
    }
  }
  const at::Tensor exact = envs::TwoMoonsReference(xo, Cube(2, 1.0), n, 10);
  const double c2st = inference::C2st(exact, mcmc);
  EXPECT_LT(c2st, 0.56) << "slice sampling does not reproduce the exact two moons posterior";
}

TEST(BenchmarkReference, SliceSamplerMatchesTheTruncatedNormal) {
  const int64_t d = 10, n = 2000;
  at::Tensor xo = at::empty({d}, at::kDouble);
  for (int64_t j = 0; j < d; ++j) xo[j] = -1.1 + 0.24 * j;  // some near and beyond the faces
  const envs::Box box = Cube(d, 1.0);
  const at::Tensor exact = envs::GaussianLinearUniformReference(xo, box, n, 3);
  ASSERT_LE(exact.abs().max().item<double>(), 1.0);
  const double* x = xo.data_ptr<double>();
  envs::SliceOptions o;
  o.burn_in = 200;
  o.thin = 5;
  const at::Tensor mcmc = envs::SliceSample(
      [x, d](const double* t) {
        double s = 0;
        for (int64_t j = 0; j < d; ++j) s += -0.5 * (t[j] - x[j]) * (t[j] - x[j]) / 0.1;
        return s;
      },
      box, n, 4, o);
  // Per-dimension means and standard deviations agree to sampling error
  // (sd <= 0.32, so the mean's standard error is <= 0.01 for each set).
  EXPECT_LT((exact.mean(0) - mcmc.mean(0)).abs().max().item<double>(), 0.04);
  EXPECT_LT((exact.std(0) - mcmc.std(0)).abs().max().item<double>(), 0.03);
}

TEST(BenchmarkReference, SlcpDrawsAreSymmetricAndNearTheData) {
  auto sim = Make("slcp", 5);
  const at::Tensor theta = at::tensor({0.7f, -0.6f, -1.0f, 0.8f, -0.5f}).reshape({1, 5});
  const at::Tensor xo = sim->simulate(theta, {21, 0, 0}).to(at::kDouble).reshape({-1});
  envs::SliceOptions o;
  o.chains = 50;
  o.burn_in = 300;
  o.thin = 5;
  const at::Tensor s = envs::SlcpReference(xo, Cube(5, 3.0), 2000, 8, o);
  EXPECT_LE(s.abs().max().item<double>(), 3.0);
  for (int64_t j : {2, 3}) {
    EXPECT_NEAR((s.select(1, j) > 0).to(at::kDouble).mean().item<double>(), 0.5, 0.05);
  }
  // m = (theta1, theta2) is pinned near the mean of the four draws.
  const at::Tensor data_mean = xo.reshape({4, 2}).mean(0);
  EXPECT_LT((s.slice(1, 0, 2).mean(0) - data_mean).abs().max().item<double>(), 0.5);
  EXPECT_THROW(envs::SlcpReference(xo, {{-3, -3, -1, -3, -3}, {3, 3, 3, 3, 3}}, 10, 1, o),
               std::invalid_argument);
}

// Not a unit test (30 s of CPU): SlcpReference's defaults against far longer
// chains from other inits, at the ablation's seed-1 observation shape. Run
// with --gtest_also_run_disabled_tests --gtest_filter='*SlcpLongChains*'.
TEST(BenchmarkReference, DISABLED_SlcpLongChainsAgree) {
  auto sim = Make("slcp", 5);
  for (uint64_t seed : {1, 2, 3}) {
    const at::Tensor theta = UniformTheta(1, 5, 3.0, seed);
    const at::Tensor xo = sim->simulate(theta, {seed, 0, 0}).to(at::kDouble).reshape({-1});
    const at::Tensor fast = envs::SlcpReference(xo, Cube(5, 3.0), 2000, seed);
    envs::SliceOptions slow;
    slow.chains = 20;
    slow.burn_in = 20000;
    slow.thin = 100;
    slow.init_draws = 200000;
    const at::Tensor careful = envs::SlcpReference(xo, Cube(5, 3.0), 2000, seed + 100, slow);
    const double c2st = inference::C2st(careful, fast);
    std::printf("seed %d: C2ST(long chains, defaults) = %.3f\n", static_cast<int>(seed), c2st);
    EXPECT_LT(c2st, 0.56);
  }
}

// ---- C2ST -------------------------------------------------------------------

at::Tensor Normal(int64_t n, int64_t d, double shift, uint64_t seed) {
  at::Tensor t = at::empty({n, d}, at::kDouble);
  for (int64_t i = 0; i < n; ++i)
    for (int64_t j = 0; j < d; ++j)
      t[i][j] = shift + util::CounterNormal(seed, static_cast<uint64_t>(i * d + j));
  return t;
}

TEST(C2st, SameDistributionIsChanceAndSeparatedIsOne) {
  const double same = inference::C2st(Normal(300, 2, 0, 1), Normal(300, 2, 0, 2));
  EXPECT_GT(same, 0.4);
  EXPECT_LT(same, 0.6);
  const double apart = inference::C2st(Normal(300, 2, 0, 1), Normal(300, 2, 4, 2));
  EXPECT_GT(apart, 0.97);
}

TEST(C2st, DeterministicInTheSeedAndChecksItsInput) {
  inference::C2stOptions o;
  o.max_epochs = 30;
  const at::Tensor a = Normal(200, 3, 0, 1), b = Normal(150, 3, 0.5, 2);
  const double first = inference::C2st(a, b, o);
  EXPECT_EQ(first, inference::C2st(a, b, o));
  o.seed = 2;
  EXPECT_NE(first, inference::C2st(a, b, o));
  EXPECT_THROW(inference::C2st(a, Normal(10, 2, 0, 3)), std::invalid_argument);
  EXPECT_THROW(inference::C2st(at::zeros({10, 3}), b), std::invalid_argument);
}

}  // namespace
}  // namespace ivpost
