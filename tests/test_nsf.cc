// Oracle tests for the rational-quadratic spline and the conditional NSF
// (style habit 9): exact identities (inverse, Jacobian, normalisation) and a
// fit to an analytic posterior.
#include <ATen/CPUGeneratorImpl.h>
#include <gtest/gtest.h>
#include <torch/autograd.h>
#include <torch/optim/adam.h>
#include <torch/serialize.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <sstream>

#include "ivpost/flows/fused_flow.h"
#include "ivpost/flows/maf.h"
#include "ivpost/flows/nsf.h"
#include "ivpost/flows/spline.h"

namespace ivpost::flows {
namespace {

constexpr int64_t kBins = 10;
constexpr double kBound = 3.0;

struct SplineParams {
  at::Tensor widths, heights, derivatives;
};

// Random spline parameters for n elements, spread enough that bins and
// derivatives differ by an order of magnitude.
SplineParams RandomParams(int64_t n, at::ScalarType dtype, uint64_t seed) {
  at::Generator gen = at::detail::createCPUGenerator(seed);
  const auto opt = at::TensorOptions().dtype(dtype);
  return {at::randn({n, kBins}, gen, opt) * 1.5, at::randn({n, kBins}, gen, opt) * 1.5,
          at::randn({n, kBins - 1}, gen, opt) * 1.5};
}

std::pair<at::Tensor, at::Tensor> Spline(const at::Tensor& x, const SplineParams& p, bool inverse) {
  return RationalQuadraticSpline(x, p.widths, p.heights, p.derivatives, kBound, inverse);
}

// n rows of one value each, a grid over [lo, hi] including +-B and values
// just inside and outside them.
at::Tensor Grid(int64_t n, double lo, double hi, at::ScalarType dtype) {
  at::Tensor x = at::linspace(lo, hi, n, at::TensorOptions().dtype(dtype));
  const at::Tensor edges = at::tensor(
      {-kBound, kBound, -kBound + 1e-6, kBound - 1e-6, -kBound - 1e-6, kBound + 1e-6, 0.0},
      at::TensorOptions().dtype(dtype));
  return at::cat({x, edges});
}

TEST(RationalQuadraticSpline, InverseOfForwardIsIdentityInsideAndOutsideTheTailBound) {
  for (auto dtype : {at::kFloat, at::kDouble}) {
    const at::Tensor x = Grid(4000, -6.0, 6.0, dtype);
    const SplineParams p = RandomParams(x.size(0), dtype, 1);
    auto [y, ld] = Spline(x, p, false);
    auto [back, ld_inv] = Spline(y, p, true);
    const at::Tensor err = (back - x).abs().to(at::kDouble);
    const at::Tensor ld_err = (ld + ld_inv).abs().to(at::kDouble);
    if (dtype == at::kDouble) {
      EXPECT_LT(err.max().item<double>(), 1e-10);
      // The inverse's log-derivative is minus the forward's at the same point.
      EXPECT_LT(ld_err.max().item<double>(), 1e-9);
    } else {
      // float32: 1e-5 wherever g' >= 0.05; where the random parameters make
      // g nearly flat (g' down to ~3e-5 here) x is ill-determined by y, and
      // the round trip holds in y instead: |dx| g' <= 1e-5 (a few float32
      // steps of y ~ 3).
      const at::Tensor conditioned = ld.to(at::kDouble) > std::log(0.05);
      EXPECT_LT(err.masked_select(conditioned).max().item<double>(), 1e-5);
      EXPECT_LT(ld_err.masked_select(conditioned).max().item<double>(), 5e-4);
      EXPECT_LT((err * ld.to(at::kDouble).exp()).max().item<double>(), 1e-5);
    }
  }
}

TEST(RationalQuadraticSpline, IdentityOutsideTheTailBoundAndBoundsMapToThemselves) {
  const at::Tensor x = at::cat({at::linspace(-50.0, -kBound - 1e-4, 500, at::kDouble),
                                at::linspace(kBound + 1e-4, 50.0, 500, at::kDouble)});
  const SplineParams p = RandomParams(x.size(0), at::kDouble, 2);
  for (bool inverse : {false, true}) {
    auto [y, ld] = Spline(x, p, inverse);
    EXPECT_TRUE(at::equal(y, x));
    EXPECT_TRUE(at::equal(ld, at::zeros_like(ld)));
  }
  // The knots are pinned: g(+-B) = +-B for any parameters, so g is continuous at the bounds.
  const at::Tensor edges = at::tensor({-kBound, kBound}, at::kDouble);
  auto [y, ld] = Spline(edges, RandomParams(2, at::kDouble, 3), false);
  EXPECT_NEAR(y[0].item<double>(), -kBound, 1e-12);
  EXPECT_NEAR(y[1].item<double>(), kBound, 1e-12);
  // ... and g'(+-B) = 1, the tails' slope.
  EXPECT_NEAR(ld[0].item<double>(), 0.0, 1e-9);
  EXPECT_NEAR(ld[1].item<double>(), 0.0, 1e-9);
  // Non-finite inputs pass through.
  const at::Tensor odd = at::tensor({NAN, INFINITY, -INFINITY}, at::kDouble);
  auto [yo, ldo] = Spline(odd, RandomParams(3, at::kDouble, 4), false);
  EXPECT_TRUE(std::isnan(yo[0].item<double>()));
  EXPECT_EQ(yo[1].item<double>(), INFINITY);
  EXPECT_EQ(ldo.abs().sum().item<double>(), 0.0);
}

TEST(RationalQuadraticSpline, StrictlyMonotoneInsideForEachParameterSet) {
  // 64 parameter sets, each evaluated on a fine grid over [-B, B].
  const int64_t sets = 64, points = 2001;
  const SplineParams base = RandomParams(sets, at::kDouble, 5);
  auto expand = [&](const at::Tensor& t) {
    return t.unsqueeze(1).expand({sets, points, t.size(1)}).contiguous();
  };
  const SplineParams p{expand(base.widths), expand(base.heights), expand(base.derivatives)};
  const at::Tensor x =
      at::linspace(-kBound, kBound, points, at::kDouble).unsqueeze(0).expand({sets, points});
  auto [y, ld] = Spline(x.contiguous(), p, false);
  const at::Tensor steps = y.narrow(1, 1, points - 1) - y.narrow(1, 0, points - 1);
  EXPECT_GT(steps.min().item<double>(), 0.0);
  EXPECT_TRUE(at::isfinite(ld).all().item<bool>());
}

TEST(RationalQuadraticSpline, LogDerivativeEqualsAutogradDerivative) {
  for (bool inverse : {false, true}) {
    const at::Tensor x0 = Grid(3000, -4.0, 4.0, at::kDouble);
    const SplineParams p = RandomParams(x0.size(0), at::kDouble, 6);
    const at::Tensor x = x0.clone().set_requires_grad(true);
    auto [y, ld] = Spline(x, p, inverse);
    // Elementwise map: the gradient of sum(y) is each element's derivative.
    const at::Tensor dydx = torch::autograd::grad({y.sum()}, {x})[0];
    EXPECT_GT(dydx.min().item<double>(), 0.0);
    EXPECT_LT((at::log(dydx) - ld.detach()).abs().max().item<double>(), 1e-9) << inverse;
  }
}

TEST(RationalQuadraticSpline, GradientsReachEveryParameterAndStayFinite) {
  const at::Tensor x = Grid(500, -5.0, 5.0, at::kFloat);
  SplineParams p = RandomParams(x.size(0), at::kFloat, 7);
  for (auto* t : {&p.widths, &p.heights, &p.derivatives}) t->set_requires_grad(true);
  auto [y, ld] = Spline(x, p, false);
  (y.sum() + ld.sum()).backward();
  for (auto* t : {&p.widths, &p.heights, &p.derivatives}) {
    EXPECT_TRUE(at::isfinite(t->grad()).all().item<bool>());
    EXPECT_GT(t->grad().abs().sum().item<double>(), 0.0);
  }
}

// An untrained NSF moved well away from the identity: the residual nets'
// near-zero block outputs and the identity LU layers get random perturbations.
Nsf MakeFlow(NsfOptions options, uint64_t seed = 3) {
  torch::manual_seed(seed);
  Nsf flow(options.seed(seed));
  torch::NoGradGuard no_grad;
  for (auto& p : flow->named_parameters()) {
    const bool lu = p.key().rfind("lu_", 0) == 0;
    p.value().add_(at::randn_like(p.value()) * (lu ? 0.3 : 0.1));
  }
  return flow;
}

TEST(Nsf, InverseOfForwardIsIdentityAndLogDetMatchesTheAutogradJacobian) {
  // Unbounded, box support, and coupling layers without the LU layers.
  for (int variant = 0; variant < 3; ++variant) {
    const bool bounded = variant == 1;
    NsfOptions options(3, 2);
    if (bounded) options.support_low({-1.0, 0.0, 2.0}).support_high({1.0, 5.0, 2.5});
    if (variant == 2) options.lu_linear(false);
    Nsf flow = MakeFlow(options);
    at::Tensor theta = at::rand({64, 3});
    theta = bounded ? theta * (flow->support_high() - flow->support_low()) + flow->support_low()
                    : theta * 6 - 2;
    const at::Tensor ctx = at::randn({64, 2});
    flow->FitStandardization(theta, ctx);
    auto [z, logdet] = flow->Forward(theta, ctx);
    const at::Tensor back = flow->Inverse(z, ctx);
    EXPECT_LT((back - theta).abs().max().item<double>(), 1e-4) << variant;
    if (!bounded) {
      // Rows far outside the tail bound (|z-scored theta| ~ 20): identity
      // tails in every layer for some coordinates, splines at extreme
      // conditioner outputs for others. The round trip holds in z to float
      // precision; in theta it is as good as the map's conditioning allows
      // (rows whose Jacobian compresses by e^-11 lose about 3 digits).
      const at::Tensor far = at::randn({16, 3}) * 35;
      const at::Tensor far_ctx = ctx.narrow(0, 0, 16);
      const at::Tensor far_z = flow->Forward(far, far_ctx).first;
      const at::Tensor far_back = flow->Inverse(far_z, far_ctx);
      const at::Tensor z_again = flow->Forward(far_back, far_ctx).first;
      EXPECT_LT(((z_again - far_z).abs() / (1 + far_z.abs())).max().item<double>(), 1e-5);
      EXPECT_LT(((far_back - far).abs() / (1 + far.abs())).max().item<double>(), 2e-2);
    }

    // log|det dz/dtheta| against autograd's full Jacobian, row by row (rows
    // are independent).
    const int64_t rows = 6;
    const at::Tensor th = theta.narrow(0, 0, rows).clone().set_requires_grad(true);
    auto [zr, ldr] = flow->Forward(th, ctx.narrow(0, 0, rows));
    at::Tensor jac = at::zeros({rows, 3, 3}, at::kDouble);
    for (int64_t i = 0; i < 3; ++i) {
      const at::Tensor g = torch::autograd::grad({zr.select(1, i).sum()}, {th}, {}, true)[0];
      jac.select(1, i).copy_(g);
    }
    const at::Tensor expected = std::get<1>(at::linalg_slogdet(jac));
    EXPECT_LT((ldr.to(at::kDouble) - expected).abs().max().item<double>(), 1e-3) << variant;
    // The flow is far from the identity (the test would be weak otherwise).
    EXPECT_GT((ldr.to(at::kDouble) - ldr.mean().item<double>()).abs().max().item<double>(), 0.05);
  }
}

TEST(Nsf, OneDimensionalThetaIsConditionedOnTheContextAlone) {
  Nsf flow = MakeFlow(NsfOptions(1, 2));
  EXPECT_EQ(flow->transform_features(0).numel(), 1);
  const at::Tensor theta = at::randn({50, 1});
  const at::Tensor ctx = at::randn({50, 2});
  auto [z, ld] = flow->Forward(theta, ctx);
  EXPECT_LT((flow->Inverse(z, ctx) - theta).abs().max().item<double>(), 1e-4);
  // Another context changes the map.
  auto [z2, ld2] = flow->Forward(theta, ctx + 1);
  EXPECT_GT((z2 - z).abs().max().item<double>(), 1e-3);
  // No LU layers for D = 1 (sbi adds them only for D > 1).
  for (const auto& p : flow->named_parameters()) EXPECT_NE(p.key().rfind("lu_", 0), 0u);
}

double Mass1d(const Nsf& flow, double lo, double hi, int64_t cells, double c) {
  const double step = (hi - lo) / cells;
  const at::Tensor grid =
      (at::arange(cells, at::kDouble) * step + (lo + 0.5 * step)).to(at::kFloat).unsqueeze(1);
  return flow->LogProb(grid, at::full({1}, c)).exp().sum().item<double>() * step;
}

TEST(Nsf, DensityIntegratesToOneIn1D) {
  {
    Nsf flow = MakeFlow(NsfOptions(1, 1));
    flow->FitStandardization(at::randn({100, 1}) * 0.5 + 1, at::randn({100, 1}));
    for (double c : {-1.0, 0.5, 2.0}) {
      EXPECT_NEAR(Mass1d(flow, -15.0, 17.0, 32000, c), 1.0, 2e-3) << "context " << c;
    }
  }
  {
    Nsf flow = MakeFlow(NsfOptions(1, 1).support_low({-2.0}).support_high({3.0}));
    flow->FitStandardization(at::rand({100, 1}) * 5 - 2, at::randn({100, 1}));
    for (double c : {-1.0, 0.5, 2.0}) {
      EXPECT_NEAR(Mass1d(flow, -2.0, 3.0, 50000, c), 1.0, 2e-3) << "bounded, context " << c;
    }
  }
}

// Midpoint-rule mass over a [lo, hi]^2 grid of cells x cells, and the grid's
// first moments E[theta_i] under the density.
std::pair<double, at::Tensor> Mass2d(const Nsf& flow, double lo0, double hi0, double lo1,
                                     double hi1, int64_t cells, const at::Tensor& c) {
  const double s0 = (hi0 - lo0) / cells, s1 = (hi1 - lo1) / cells;
  const at::Tensor a0 = (at::arange(cells, at::kDouble) * s0 + (lo0 + 0.5 * s0)).to(at::kFloat);
  const at::Tensor a1 = (at::arange(cells, at::kDouble) * s1 + (lo1 + 0.5 * s1)).to(at::kFloat);
  auto mesh = at::meshgrid({a0, a1}, "ij");
  const at::Tensor grid = at::stack({mesh[0].flatten(), mesh[1].flatten()}, 1);
  torch::NoGradGuard no_grad;
  const at::Tensor p = flow->LogProb(grid, c).exp().to(at::kDouble) * (s0 * s1);
  return {p.sum().item<double>(), (p.unsqueeze(1) * grid.to(at::kDouble)).sum(0)};
}

TEST(Nsf, DensityIntegratesToOneIn2DAndSamplesHaveItsMoments) {
  for (bool bounded : {false, true}) {
    NsfOptions options(2, 1);
    if (bounded) options.support_low({0.0, -1.0}).support_high({1.0, 2.0});
    Nsf flow = MakeFlow(options, 7);
    const at::Tensor theta =
        bounded ? at::rand({100, 2}) * at::tensor({1.0f, 3.0f}) + at::tensor({0.0f, -1.0f})
                : at::randn({100, 2}) * 0.5;
    flow->FitStandardization(theta, at::randn({100, 1}));
    const at::Tensor c = at::full({1}, 0.3);
    auto [mass, mean] = bounded ? Mass2d(flow, 0.0, 1.0, -1.0, 2.0, 400, c)
                                : Mass2d(flow, -6.0, 6.0, -6.0, 6.0, 400, c);
    EXPECT_NEAR(mass, 1.0, bounded ? 5e-3 : 1e-2) << bounded;
    const at::Tensor s = flow->Sample(20000, c, at::detail::createCPUGenerator(11));
    if (bounded) {
      EXPECT_TRUE((s >= flow->support_low()).all().item<bool>());
      EXPECT_TRUE((s <= flow->support_high()).all().item<bool>());
    }
    const at::Tensor sample_mean = s.to(at::kDouble).mean(0);
    const at::Tensor sample_se = s.to(at::kDouble).std(0) / std::sqrt(20000.0);
    for (int64_t i = 0; i < 2; ++i) {
      EXPECT_NEAR(sample_mean[i].item<double>(), mean[i].item<double>() / mass,
                  4 * sample_se[i].item<double>() + 5e-3)
          << bounded << " dim " << i;
    }
  }
}

TEST(Nsf, SampleIsDeterministicForAGeneratorSeedAndLogProbPairsGathers) {
  Nsf flow = MakeFlow(NsfOptions(4, 1));
  flow->FitStandardization(at::randn({50, 4}) * 3 + 4, at::randn({50, 1}));
  const at::Tensor a = flow->Sample(100, at::ones({1}), at::detail::createCPUGenerator(5));
  const at::Tensor b = flow->Sample(100, at::ones({1}), at::detail::createCPUGenerator(5));
  EXPECT_TRUE(at::equal(a, b));
  const at::Tensor other = flow->Sample(100, at::ones({1}), at::detail::createCPUGenerator(6));
  EXPECT_FALSE(at::equal(a, other));
  // Samples mapped back to noise are standard normal.
  const at::Tensor s = flow->Sample(20000, at::ones({1}), at::detail::createCPUGenerator(6));
  auto [z, ld] = flow->Forward(s, at::ones({1}));
  EXPECT_NEAR(z.mean().item<double>(), 0.0, 0.03);
  EXPECT_NEAR(z.std().item<double>(), 1.0, 0.03);

  const at::Tensor theta = at::randn({20, 4});
  const at::Tensor ctx = at::randn({7, 1});
  const at::Tensor ti = at::randint(0, 20, {50}, at::kLong);
  const at::Tensor ci = at::randint(0, 7, {50}, at::kLong);
  const at::Tensor pairs = flow->LogProbPairs(theta, ctx, ti, ci);
  const at::Tensor direct = flow->LogProb(theta.index_select(0, ti), ctx.index_select(0, ci));
  EXPECT_TRUE(at::allclose(pairs, direct, 1e-5, 1e-5));
}

TEST(Nsf, ShapeErrorsAndBadOptionsAreRefused) {
  Nsf flow(NsfOptions(2, 3));
  EXPECT_THROW(flow->LogProb(at::randn({4, 3}), at::randn({4, 3})), std::invalid_argument);
  EXPECT_THROW(flow->LogProb(at::randn({4, 2}), at::randn({3, 3})), std::invalid_argument);
  EXPECT_THROW(flow->Sample(3, at::randn({2, 3}), at::detail::createCPUGenerator(1)),
               std::invalid_argument);
  EXPECT_EQ(flow->Sample(0, at::randn({3}), at::detail::createCPUGenerator(1)).sizes(),
            (std::vector<int64_t>{0, 2}));
  EXPECT_THROW(Nsf(NsfOptions(2, 1).bins(0)), std::invalid_argument);
  EXPECT_THROW(Nsf(NsfOptions(2, 1).tail_bound(0.0)), std::invalid_argument);
  EXPECT_THROW(Nsf(NsfOptions(2, 1).support_low({0.0, 1.0}).support_high({1.0, 1.0})),
               std::invalid_argument);
  // Outside the box: log q = -inf.
  Nsf boxed(NsfOptions(1, 1).support_low({0.0}).support_high({1.0}));
  const at::Tensor lp =
      boxed->LogProb(at::tensor({-0.5f, 0.5f, 1.5f}).view({3, 1}), at::zeros({1}));
  EXPECT_EQ(lp[0].item<double>(), -INFINITY);
  EXPECT_TRUE(std::isfinite(lp[1].item<double>()));
  EXPECT_EQ(lp[2].item<double>(), -INFINITY);
}

TEST(Nsf, CloneAndResetParametersKeepTheLayout) {
  Nsf flow = MakeFlow(NsfOptions(3, 1));
  flow->FitStandardization(at::randn({30, 3}) * 2, at::randn({30, 1}));
  auto copy = std::dynamic_pointer_cast<NsfImpl>(flow->clone());
  const at::Tensor theta = at::randn({10, 3});
  EXPECT_TRUE(at::equal(copy->LogProb(theta, at::ones({1})), flow->LogProb(theta, at::ones({1}))));
  flow->ResetParameters();
  // After a reset the LU layers are the identity again and the statistics stay.
  EXPECT_TRUE(at::equal(flow->theta_std(), copy->theta_std()));
  for (const auto& p : flow->named_parameters()) {
    if (p.key().rfind("lu_lower", 0) == 0) EXPECT_EQ(p.value().abs().sum().item<double>(), 0.0);
  }
}

TEST(Nsf, SaveLoadRoundTripIsBitIdentical) {
  const NsfOptions options =
      NsfOptions(3, 2).support_low({0.0, -1.0, 2.0}).support_high({1.0, 1.0, 9.0});
  Nsf flow = MakeFlow(options);
  auto inside = [&](int64_t n) {
    return flow->support_low() + at::rand({n, 3}) * (flow->support_high() - flow->support_low());
  };
  flow->FitStandardization(inside(40), at::randn({40, 2}) + 5);
  std::stringstream buffer;
  torch::save(flow, buffer);
  torch::manual_seed(123);  // other initial weights: everything comes from the file
  Nsf loaded(options);
  torch::load(loaded, buffer);
  const at::Tensor theta = inside(30);
  const at::Tensor ctx = at::randn({30, 2});
  const at::Tensor lp = flow->LogProb(theta, ctx);
  EXPECT_TRUE(at::isfinite(lp).all().item<bool>());
  EXPECT_TRUE(at::equal(lp, loaded->LogProb(theta, ctx)));
}

// Single-round maximum likelihood (plain NLL, Adam, no early stopping) on
// theta | x ~ N(A x + b, s^2 I), x ~ N(0, I), sampled directly.
struct LinearGaussianFit {
  double test_log_prob = 0.0, true_log_prob = 0.0, train_log_prob = 0.0;
  std::vector<at::Tensor> contexts, means, stds;  // sample moments at held-out contexts
  at::Tensor a, b;
  double s = 0.3;
};

template <typename Flow>
LinearGaussianFit FitLinearGaussian(Flow flow, int64_t n, int epochs, double lr) {
  LinearGaussianFit fit;
  fit.a = at::tensor({1.0f, 0.5f, -0.3f, 0.8f}).view({2, 2});
  fit.b = at::tensor({0.5f, -1.0f});
  auto simulate = [&](int64_t rows, at::Generator gen) {
    const auto opt = at::TensorOptions().dtype(at::kFloat);
    const at::Tensor x = at::randn({rows, 2}, gen, opt);
    const at::Tensor theta =
        at::matmul(x, fit.a.t()) + fit.b + fit.s * at::randn({rows, 2}, gen, opt);
    return std::make_pair(theta, x);
  };
  auto [theta, x] = simulate(n, at::detail::createCPUGenerator(1));
  flow->FitStandardization(theta, x);
  torch::optim::Adam opt(flow->parameters(), torch::optim::AdamOptions(lr));
  at::Generator shuffle = at::detail::createCPUGenerator(2);
  for (int epoch = 0; epoch < epochs; ++epoch) {
    const at::Tensor order = at::randperm(n, shuffle, at::kLong);
    for (int64_t start = 0; start + 200 <= n; start += 200) {
      const at::Tensor rows = order.narrow(0, start, 200);
      opt.zero_grad();
      (-flow->LogProb(theta.index_select(0, rows), x.index_select(0, rows)).mean()).backward();
      opt.step();
    }
  }
  auto [theta_test, x_test] = simulate(2000, at::detail::createCPUGenerator(3));
  torch::NoGradGuard no_grad;
  fit.test_log_prob = flow->LogProb(theta_test, x_test).mean().template item<double>();
  fit.train_log_prob = flow->LogProb(theta, x).mean().template item<double>();
  // The true conditional's log density on the same held-out pairs.
  const at::Tensor residual = (theta_test - at::matmul(x_test, fit.a.t()) - fit.b) / fit.s;
  fit.true_log_prob = (-0.5 * residual.to(at::kDouble).square().sum(1) -
                       2 * (0.5 * std::log(2 * M_PI) + std::log(fit.s)))
                          .mean()
                          .item<double>();
  for (const auto& context : {at::tensor({0.0f, 0.0f}), at::tensor({1.0f, -1.0f})}) {
    const at::Tensor samples = flow->Sample(5000, context, at::detail::createCPUGenerator(4));
    fit.contexts.push_back(context);
    fit.means.push_back(samples.mean(0));
    fit.stds.push_back(samples.std(0));
  }
  return fit;
}

TEST(NsfSlow, SingleRoundMaximumLikelihoodRecoversAnAnalyticConditionalGaussian) {
  torch::manual_seed(0);
  const LinearGaussianFit fit =
      FitLinearGaussian(Nsf(NsfOptions(2, 2).transforms(3)), 10000, 20, 3e-3);
  // With 10^4 pairs and 10^3 Adam steps the held-out log-likelihood is within 0.1 nats of the
  // truth's (the train/test gap of a flow without early stopping is part of it).
  EXPECT_GT(fit.test_log_prob, fit.true_log_prob - 0.1)
      << "held-out " << fit.test_log_prob << " truth " << fit.true_log_prob << " train "
      << fit.train_log_prob;
  for (size_t i = 0; i < fit.contexts.size(); ++i) {
    const at::Tensor mean = at::matmul(fit.a, fit.contexts[i]) + fit.b;
    EXPECT_LT((fit.means[i] - mean).abs().max().item<double>(), 0.06) << fit.means[i];
    EXPECT_LT((fit.stds[i] - fit.s).abs().max().item<double>(), 0.05) << fit.stds[i];
  }
}

// Not a test: the same fit with NSF (default 5 transforms) and MAF, printed.
TEST(Nsf, DISABLED_LinearGaussianFitAgainstMaf) {
  for (int which = 0; which < 3; ++which) {
    torch::manual_seed(0);
    const LinearGaussianFit fit =
        which == 0   ? FitLinearGaussian(Nsf(NsfOptions(2, 2).transforms(3)), 10000, 20, 3e-3)
        : which == 1 ? FitLinearGaussian(Nsf(NsfOptions(2, 2)), 10000, 20, 3e-3)
                     : FitLinearGaussian(Maf(MafOptions(2, 2)), 10000, 20, 3e-3);
    std::printf("%s: held-out %.4f train %.4f truth %.4f, std at 0: %.3f %.3f\n",
                which == 0   ? "NSF-3"
                : which == 1 ? "NSF-5"
                             : "MAF-5",
                fit.test_log_prob, fit.train_log_prob, fit.true_log_prob,
                fit.stds[0][0].item<double>(), fit.stds[0][1].item<double>());
  }
}

// Not a test: one forward + backward of batch 200, D = 4, C = 1, NSF against
// a MAF of the same sizes. Run with --gtest_also_run_disabled_tests
// --gtest_filter=*Timing*.
TEST(Nsf, DISABLED_TimingAgainstMaf) {
  for (int64_t batch : {200, 2000}) {
    const at::Tensor theta = at::randn({batch, 4});
    const at::Tensor ctx = at::randn({batch, 1});
    auto time = [&](auto& flow, const char* name) {
      auto step = [&] {
        flow->zero_grad();
        flow->LogProb(theta, ctx).mean().backward();
      };
      for (int i = 0; i < 20; ++i) step();
      const int reps = 200;
      const auto t0 = std::chrono::steady_clock::now();
      for (int i = 0; i < reps; ++i) step();
      const double ms =
          std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count() /
          reps;
      std::printf("%s forward+backward, batch %lld, D 4, C 1: %.3f ms\n", name,
                  static_cast<long long>(batch), ms);
    };
    Nsf nsf(NsfOptions(4, 1));
    Maf maf(MafOptions(4, 1));
    time(nsf, "NSF");
    time(maf, "MAF (fused CPU pass)");
    detail::SetFusedFlowEnabled(false);
    time(maf, "MAF (plain autograd ops)");
    detail::SetFusedFlowEnabled(true);
  }
}

}  // namespace
}  // namespace ivpost::flows
