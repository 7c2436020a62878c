// Oracle tests for the conditional MADE / MAF (style habit 9).
#include "ivpost/flows/fast_math.h"
#include "ivpost/flows/maf.h"

#include <ATen/CPUGeneratorImpl.h>
#include <gtest/gtest.h>
#include <torch/autograd.h>
#include <torch/serialize.h>

#include <cmath>
#include <sstream>

namespace ivpost::flows {
namespace {

Maf MakeFlow(int64_t d, int64_t c, uint64_t seed = 3, int64_t hidden = 50) {
  torch::manual_seed(seed);
  return Maf(MafOptions(d, c).hidden(hidden).seed(seed));
}

TEST(FastTanh, MatchesStdTanhEverywhere) {
  std::vector<float> xs;
  for (float x = -30.0f; x <= 30.0f; x += 0.00137f) xs.push_back(x);
  for (float x : {0.0f, -0.0f, 1e-30f, -1e-8f, 0.0999999f, 0.1f, 0.1000001f, 43.0f, 44.0f, 1e30f,
                  -1e30f}) {
    xs.push_back(x);
  }
  const int64_t n = static_cast<int64_t>(xs.size());
  std::vector<float> ys(n);
  detail::TanhKernel(xs.data(), ys.data(), n);
  double max_abs = 0.0, max_rel_small = 0.0;
  for (int64_t i = 0; i < n; ++i) {
    const double ref = std::tanh(static_cast<double>(xs[i]));
    max_abs = std::max(max_abs, std::abs(ys[i] - ref));
    if (std::abs(xs[i]) < 0.2 && ref != 0.0) {
      max_rel_small = std::max(max_rel_small, std::abs(ys[i] - ref) / std::abs(ref));
    }
    ASSERT_LE(std::abs(ys[i]), 1.0f) << xs[i];
  }
  EXPECT_LT(max_abs, 3e-7);
  EXPECT_LT(max_rel_small, 1e-6);  // no cancellation near 0
}

TEST(FastTanh, GradientIsOneMinusYSquared) {
  at::Tensor x = at::linspace(-4, 4, 1001).set_requires_grad(true);
  at::Tensor y = FastTanh(x);
  y.sum().backward();
  const at::Tensor expected = 1 - at::tanh(x.detach()).pow(2);
  EXPECT_LT((x.grad() - expected).abs().max().item<double>(), 1e-6);
}

TEST(Made, AutoregressiveJacobianIsStrictlyTriangular) {
  for (int64_t d : {2, 3, 5}) {
    torch::manual_seed(d);
    Made made(MafOptions(d, 2).hidden(16));
    const at::Tensor theta = at::randn({1, d}).set_requires_grad(true);
    const at::Tensor ctx_term = made->ContextTerm(at::randn({1, 2}));
    auto [a, t] = made->ScaleShift(theta, ctx_term);
    for (int64_t i = 0; i < d; ++i) {
      for (const at::Tensor& out : {a, t}) {
        auto grad = torch::autograd::grad({out[0][i]}, {theta}, {}, /*retain_graph=*/true,
                                          /*create_graph=*/false, /*allow_unused=*/true)[0];
        for (int64_t j = 0; j < d; ++j) {
          const double g = grad.defined() ? grad[0][j].item<double>() : 0.0;
          if (j >= i) {
            EXPECT_EQ(g, 0.0) << "d=" << d << " output " << i << " depends on input " << j;
          }
        }
      }
    }
    // ... and it is not trivially constant: the last output sees the first input.
    auto grad = torch::autograd::grad({a[0][d - 1]}, {theta}, {}, true, false, true)[0];
    EXPECT_NE(grad[0][0].item<double>(), 0.0);
  }
}

TEST(Maf, InverseOfForwardIsIdentityAndLogDetMatchesJacobian) {
  Maf flow = MakeFlow(3, 2);
  const at::Tensor theta = at::randn({64, 3}) * 2 + 1;
  const at::Tensor ctx = at::randn({64, 2});
  flow->FitStandardization(theta, ctx);
  auto [z, logdet] = flow->Forward(theta, ctx);
  const at::Tensor back = flow->Inverse(z, ctx);
  EXPECT_LT((back - theta).abs().max().item<double>(), 1e-4);

  // log|det J| against the autograd Jacobian of one row.
  const at::Tensor row = theta.narrow(0, 5, 1).clone().set_requires_grad(true);
  const at::Tensor crow = ctx.narrow(0, 5, 1);
  auto [zr, ldr] = flow->Forward(row, crow);
  at::Tensor jac = at::zeros({3, 3}, at::kDouble);
  for (int64_t i = 0; i < 3; ++i) {
    auto g = torch::autograd::grad({zr[0][i]}, {row}, {}, true)[0];
    jac[i] = g[0].to(at::kDouble);
  }
  const double logabsdet = std::log(std::abs(at::det(jac).item<double>()));
  EXPECT_NEAR(ldr.item<double>(), logabsdet, 1e-4);
}

TEST(Maf, DensityIntegratesToOneIn1D) {
  Maf flow = MakeFlow(1, 1);
  // A small data std keeps the untrained flow's mass well inside the grid.
  flow->FitStandardization(at::randn({100, 1}) * 0.1 + 2, at::randn({100, 1}));
  const double step = 1e-3;
  const at::Tensor grid = at::arange(-8.0, 12.0, step).to(at::kFloat).unsqueeze(1);
  for (double c : {-1.0, 0.5, 2.0}) {
    const at::Tensor lp = flow->LogProb(grid, at::full({1}, c));
    const double mass = lp.exp().sum().item<double>() * step;
    EXPECT_NEAR(mass, 1.0, 2e-3) << "context " << c;
  }
}

TEST(Maf, DensityIntegratesToOneIn2D) {
  Maf flow = MakeFlow(2, 1, 7, 20);
  flow->FitStandardization(at::randn({100, 2}) * 0.1, at::randn({100, 1}));
  const double step = 0.02;
  const at::Tensor axis = at::arange(-7.0, 7.0, step).to(at::kFloat);
  auto mesh = at::meshgrid({axis, axis}, "ij");
  const at::Tensor grid = at::stack({mesh[0].flatten(), mesh[1].flatten()}, 1);
  const at::Tensor lp = flow->LogProb(grid, at::full({1}, 0.3));
  const double mass = lp.exp().sum().item<double>() * step * step;
  EXPECT_NEAR(mass, 1.0, 5e-3);
}

TEST(Maf, LogProbPairsEqualsGatheredLogProb) {
  Maf flow = MakeFlow(4, 1);
  const at::Tensor theta = at::randn({20, 4});
  const at::Tensor ctx = at::randn({7, 1});
  const at::Tensor ti = at::randint(0, 20, {50}, at::kLong);
  const at::Tensor ci = at::randint(0, 7, {50}, at::kLong);
  const at::Tensor pairs = flow->LogProbPairs(theta, ctx, ti, ci);
  const at::Tensor direct = flow->LogProb(theta.index_select(0, ti), ctx.index_select(0, ci));
  EXPECT_TRUE(at::allclose(pairs, direct, 1e-5, 1e-5));
}

TEST(Maf, SampleIsDeterministicForAGeneratorSeedAndFollowsTheDensity) {
  Maf flow = MakeFlow(2, 1);
  flow->FitStandardization(at::randn({50, 2}) * 3 + 4, at::randn({50, 1}));
  const at::Tensor a = flow->Sample(100, at::ones({1}), at::detail::createCPUGenerator(5));
  const at::Tensor b = flow->Sample(100, at::ones({1}), at::detail::createCPUGenerator(5));
  EXPECT_TRUE(at::equal(a, b));
  // Samples mapped back to noise are standard normal.
  const at::Tensor s = flow->Sample(20000, at::ones({1}), at::detail::createCPUGenerator(6));
  auto [z, ld] = flow->Forward(s, at::ones({1}));
  EXPECT_NEAR(z.mean().item<double>(), 0.0, 0.03);
  EXPECT_NEAR(z.std().item<double>(), 1.0, 0.03);
}

TEST(Maf, SaveLoadRoundTripIsBitIdentical) {
  Maf flow = MakeFlow(3, 2);
  flow->FitStandardization(at::randn({40, 3}), at::randn({40, 2}) + 5);
  std::stringstream buffer;
  torch::save(flow, buffer);
  Maf loaded(MafOptions(3, 2).seed(999));  // a different seed: the permutations come from the file
  torch::load(loaded, buffer);
  const at::Tensor theta = at::randn({30, 3});
  const at::Tensor ctx = at::randn({30, 2});
  EXPECT_TRUE(at::equal(flow->LogProb(theta, ctx), loaded->LogProb(theta, ctx)));
}

TEST(Maf, ShapeErrorsNameExpectedAndActualShapes) {
  Maf flow = MakeFlow(3, 2);
  try {
    flow->LogProb(at::randn({5, 4}), at::randn({5, 2}));
    FAIL() << "no error";
  } catch (const std::invalid_argument& e) {
    EXPECT_STREQ(e.what(), "MAF forward theta: expected shape [N, 3], got [5, 4]");
  }
  try {
    flow->LogProb(at::randn({5, 3}), at::randn({4, 2}));
    FAIL() << "no error";
  } catch (const std::invalid_argument& e) {
    EXPECT_STREQ(e.what(), "MAF forward context: expected shape [5, 2], got [4, 2]");
  }
  EXPECT_THROW(flow->Sample(3, at::randn({2, 2}), at::detail::createCPUGenerator(1)),
               std::invalid_argument);
  EXPECT_THROW(Maf(MafOptions(0, 1)), std::invalid_argument);
}

TEST(Maf, OneDimensionalThetaWorksAsConditionalGaussian) {
  Maf flow = MakeFlow(1, 2);
  const at::Tensor lp = flow->LogProb(at::randn({10, 1}), at::randn({10, 2}));
  EXPECT_TRUE(at::isfinite(lp).all().item<bool>());
}

}  // namespace
}  // namespace ivpost::flows
