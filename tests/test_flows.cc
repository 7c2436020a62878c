// Oracle tests for the conditional MADE / MAF (style habit 9).
#include <ATen/CPUGeneratorImpl.h>
#include <ATen/Parallel.h>
#include <gtest/gtest.h>
#include <torch/autograd.h>
#include <torch/optim/adam.h>
#include <torch/serialize.h>

#include <cmath>
#include <limits>
#include <sstream>
#include <tuple>

#include "ivpost/flows/fast_math.h"
#include "ivpost/flows/fused_flow.h"
#include "ivpost/flows/maf.h"
#include "ivpost/io/csv.h"

namespace ivpost::flows {
namespace {

Maf MakeFlow(int64_t d, int64_t c, uint64_t seed = 3, int64_t hidden = 50) {
  torch::manual_seed(seed);
  return Maf(MafOptions(d, c).hidden(hidden).seed(seed));
}

TEST(FastTanh, MatchesStdTanhEverywhere) {
  std::vector<float> xs;
  for (float x = -30.0f; x <= 30.0f; x += 0.00137f) xs.push_back(x);
  for (float x :
       {0.0f, -0.0f, 1e-30f, -1e-8f, 0.0999999f, 0.1f, 0.1000001f, 43.0f, 44.0f, 1e30f, -1e30f}) {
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

TEST(FastTanh, WideKernelMatchesStdTanhEverywhere) {
  std::vector<float> xs;
  for (float x = -30.0f; x <= 30.0f; x += 0.00137f) xs.push_back(x);
  for (float x :
       {0.0f, -0.0f, 1e-30f, -1e-8f, 3.99e-4f, 4e-4f, 4.01e-4f, 7.9f, 8.0f, 1e30f, -1e30f}) {
    xs.push_back(x);
  }
  const int64_t n = static_cast<int64_t>(xs.size());
  std::vector<float> ys(n);
  if (!detail::WideTanhKernel(xs.data(), ys.data(), n)) GTEST_SKIP() << "no AVX-512F";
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
  EXPECT_LT(max_rel_small, 1e-6);
  const float nan = std::numeric_limits<float>::quiet_NaN();
  float y = 0.0f;
  detail::WideTanhKernel(&nan, &y, 1);
  EXPECT_TRUE(std::isnan(y));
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

// Box support (MafOptions::support_low/high): the flow lives on the box.
Maf MakeBoxFlow(uint64_t seed, int64_t hidden = 50, int64_t transforms = 5) {
  torch::manual_seed(seed);
  return Maf(MafOptions(2, 1)
                 .hidden(hidden)
                 .transforms(transforms)
                 .seed(seed)
                 .support_low({1.245, 0.0})
                 .support_high({1.445, 20.0}));
}

at::Tensor UniformOnTheBox(int64_t n, uint64_t seed) {
  at::Generator gen = at::detail::createCPUGenerator(seed);
  return at::tensor(std::vector<float>{1.245f, 0.0f}) +
         at::rand({n, 2}, gen) * at::tensor(std::vector<float>{0.2f, 20.0f});
}

TEST(Maf, BoxSupportIsABijectionOntoTheBoxWithItsJacobian) {
  Maf flow = MakeBoxFlow(4);
  const at::Tensor ctx = at::randn({200, 1});
  const at::Tensor theta = UniformOnTheBox(200, 1);
  flow->FitStandardization(theta, ctx);
  ASSERT_TRUE(flow->support_low().defined());
  // Inverse(Forward) is the identity, and log|det| is the autograd Jacobian's.
  auto [z, logdet] = flow->Forward(theta, ctx);
  EXPECT_LT(((flow->Inverse(z, ctx) - theta) / at::tensor(std::vector<float>{0.2f, 20.0f}))
                .abs()
                .max()
                .item<double>(),
            1e-4);
  const at::Tensor row = theta.narrow(0, 7, 1).clone().set_requires_grad(true);
  auto [zr, ldr] = flow->Forward(row, ctx.narrow(0, 7, 1));
  at::Tensor jac = at::zeros({2, 2}, at::kDouble);
  for (int64_t i = 0; i < 2; ++i)
    jac[i] = torch::autograd::grad({zr[0][i]}, {row}, {}, true)[0][0].to(at::kDouble);
  EXPECT_NEAR(ldr.item<double>(), std::log(std::abs(at::det(jac).item<double>())), 1e-3);
  // The density integrates to 1 over the box. On a grid in logit space
  // (theta = low + width sigmoid(y)), where q(theta) |d theta / d y| is smooth;
  // Monte Carlo over the box is not a test, as q / p is heavy-tailed at the
  // faces. z-scored on the middle of the box, so that the untrained flow's
  // mass lies well inside the grid (|y| < 12, where float32 theta resolves y).
  Maf narrow = MakeBoxFlow(4);
  narrow->FitStandardization(
      at::tensor(std::vector<float>{1.295f, 5.0f}) +
          0.5f * (UniformOnTheBox(200, 1) - at::tensor(std::vector<float>{1.245f, 0.0f})),
      ctx);
  const double step = 0.04;
  const at::Tensor axis = at::arange(-12.0, 12.0, step, at::kDouble);
  auto mesh = at::meshgrid({axis, axis}, "ij");
  const at::Tensor y = at::stack({mesh[0].flatten(), mesh[1].flatten()}, 1);
  const at::Tensor width = at::tensor(std::vector<double>{0.2, 20.0});
  const at::Tensor s = at::sigmoid(y);
  const at::Tensor on_box =
      (at::tensor(std::vector<double>{1.245, 0.0}) + width * s).to(at::kFloat);
  const at::Tensor log_jacobian = at::log(width * s * (1 - s)).sum(1);
  at::Tensor lp_grid;
  {
    torch::NoGradGuard no_grad;
    lp_grid = narrow->LogProb(on_box, at::full({1}, 0.3)).to(at::kDouble);
  }
  const double mass = (lp_grid + log_jacobian).exp().sum().item<double>() * step * step;
  EXPECT_NEAR(mass, 1.0, 0.01);
  // Samples lie in the box; outside, NaN included, log q = -inf; on a face it is finite.
  const at::Tensor drawn = flow->Sample(5000, at::ones({1}), at::detail::createCPUGenerator(3));
  EXPECT_TRUE(
      (drawn.select(1, 0) >= 1.245f).logical_and(drawn.select(1, 0) <= 1.445f).all().item<bool>());
  EXPECT_TRUE(
      (drawn.select(1, 1) >= 0.0f).logical_and(drawn.select(1, 1) <= 20.0f).all().item<bool>());
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const at::Tensor edge = at::tensor(std::vector<float>{1.245f, 5.0f, 1.445f, 20.0f, 1.2449f, 5.0f,
                                                        1.3f, 20.01f, nan, 1.0f})
                              .view({5, 2});
  const at::Tensor lp = flow->LogProb(edge, at::ones({1}));
  EXPECT_TRUE(std::isfinite(lp[0].item<float>()));
  EXPECT_TRUE(std::isfinite(lp[1].item<float>()));
  for (int64_t i = 2; i < 5; ++i)
    EXPECT_EQ(lp[i].item<float>(), -std::numeric_limits<float>::infinity()) << i;
  // The pairs path adds the same Jacobian.
  const at::Tensor ti = at::randint(0, 200, {300}, at::kLong),
                   ci = at::randint(0, 200, {300}, at::kLong);
  EXPECT_TRUE(at::allclose(flow->LogProbPairs(theta, ctx, ti, ci),
                           flow->LogProb(theta.index_select(0, ti), ctx.index_select(0, ci)), 1e-5,
                           1e-5));
  // Bad bounds are refused.
  EXPECT_THROW(Maf(MafOptions(2, 1).support_low({0.0}).support_high({1.0})), std::invalid_argument);
  EXPECT_THROW(Maf(MafOptions(2, 1).support_low({0.0, 1.0}).support_high({1.0, 1.0})),
               std::invalid_argument);
}

// Why box support exists: fitted to draws that are uniform on the box, an
// unbounded flow has to let its density fall off smoothly across each face,
// so just inside a face it is too low; with box support the density near a
// face is that of the interior. This bias is what made the FetchBox
// certificates' P(success | belief) low for beliefs near a face
// (docs/selection.md, "Calibration").
// (MafSlow: it trains two flows, 76 s under ASan; ctest -E Slow skips it.)
TEST(MafSlow, BoxSupportKeepsTheDensityUpToTheFacesWhereAnUnboundedFlowFallsShort) {
  const at::Tensor data = UniformOnTheBox(4000, 5);
  const at::Tensor ctx = at::zeros({4000, 1});
  auto fit = [&](Maf flow) {
    flow->FitStandardization(data, ctx);
    torch::optim::Adam opt(flow->parameters(), torch::optim::AdamOptions(5e-3));
    for (int step = 0; step < 400; ++step) {
      opt.zero_grad();
      const at::Tensor loss = -flow->LogProb(data, ctx).mean();
      loss.backward();
      opt.step();
    }
    flow->eval();
    return flow;
  };
  torch::manual_seed(6);
  Maf free = fit(Maf(MafOptions(2, 1).hidden(20).transforms(3).seed(6)));
  Maf box = fit(MakeBoxFlow(6, 20, 3));
  // q / p on two strips: within 2% of a face in x (the other coordinate
  // anywhere), and the middle of the box.
  const at::Tensor u = UniformOnTheBox(20000, 7);
  at::Tensor near = u.clone();
  near.select(1, 0).copy_(1.245f + 0.004f * at::rand({20000}, at::detail::createCPUGenerator(8)));
  at::Tensor middle = u.clone();
  middle.select(1, 0).copy_(1.325f + 0.04f * at::rand({20000}, at::detail::createCPUGenerator(9)));
  auto ratio = [&](Maf& flow, const at::Tensor& at) {
    torch::NoGradGuard no_grad;
    return (flow->LogProb(at, at::zeros({1})).exp() * 4.0).mean().item<double>();
  };
  const double free_near = ratio(free, near), free_mid = ratio(free, middle);
  const double box_near = ratio(box, near), box_mid = ratio(box, middle);
  std::printf(
      "q/p within 2%% of a face / in the middle: unbounded %.3f / %.3f, box support %.3f / %.3f\n",
      free_near, free_mid, box_near, box_mid);
  EXPECT_NEAR(box_near, 1.0, 0.15);
  EXPECT_NEAR(box_mid, 1.0, 0.15);
  EXPECT_LT(free_near, 0.8);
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

// Restores the fused-path switches when a test ends.
class FusedSettings {
 public:
  FusedSettings()
      : enabled_(detail::FusedFlowEnabled()),
        blocks_(detail::FusedHiddenBlocks()),
        min_rows_(detail::FusedChunkRows()),
        threads_(at::get_num_threads()),
        wide_(detail::FusedWideKernels()) {}
  ~FusedSettings() {
    detail::SetFusedFlowEnabled(enabled_);
    detail::SetFusedHiddenBlocks(blocks_);
    detail::SetFusedChunkRows(min_rows_);
    at::set_num_threads(threads_);
    detail::SetFusedWideKernels(wide_);
  }

 private:
  bool enabled_;
  int blocks_;
  int64_t min_rows_;
  int threads_;
  bool wide_;
};

double MaxRelDiff(const at::Tensor& a, const at::Tensor& b) {
  const double scale = std::max(b.abs().max().item<double>(), 1e-30);
  return (a - b).abs().max().item<double>() / scale;
}

// An atomic-APT-shaped loss (log-softmax over M atoms) and its gradients with
// respect to every parameter, theta and the context.
struct LossAndGrads {
  double loss = 0.0;
  std::vector<at::Tensor> grads;
};

LossAndGrads AtomicLikeLoss(Maf& flow, const at::Tensor& theta, const at::Tensor& ctx,
                            const at::Tensor& ti, const at::Tensor& ci, int64_t m) {
  const at::Tensor th = theta.clone().set_requires_grad(true);
  const at::Tensor cx = ctx.clone().set_requires_grad(true);
  flow->zero_grad();
  const at::Tensor lq = flow->LogProbPairs(th, cx, ti, ci).view({-1, m});
  const at::Tensor loss = -(lq.select(1, 0) - at::logsumexp(lq, 1)).mean() - 0.1 * lq.mean();
  loss.backward();
  LossAndGrads out;
  out.loss = loss.item<double>();
  for (const auto& p : flow->parameters()) {
    out.grads.push_back(p.grad().defined() ? p.grad().clone() : at::zeros_like(p));
  }
  out.grads.push_back(th.grad().clone());
  out.grads.push_back(cx.grad().clone());
  return out;
}

// The fused pass (hand-written backward, hidden units sorted by degree and
// block-triangular GEMMs, rows split over threads) against autograd of the
// plain per-layer ops: loss and every gradient to 1e-5 relative.
TEST(FusedFlow, MatchesAutogradOfThePlainPath) {
  FusedSettings restore;
  // d = 1 (theta masked out), d = 2 (one degree), 4 (3 blocks), 7 (6 degrees).
  for (auto [d, c, hidden, blocks] : {std::tuple<int64_t, int64_t, int64_t, int64_t>{4, 1, 50, 2},
                                      {1, 2, 8, 2},
                                      {2, 1, 20, 1},
                                      {7, 3, 30, 3},
                                      {4, 2, 50, 0}}) {
    torch::manual_seed(11 + d);
    Maf flow(MafOptions(d, c).hidden(hidden).blocks(blocks).seed(5));
    flow->FitStandardization(at::randn({64, d}) * 2 + 1, at::randn({64, c}));
    const int64_t b = 37, m = 5;
    const at::Tensor theta = at::randn({b, d}) * 2 + 1;
    const at::Tensor ctx = at::randn({b, c});
    const at::Tensor ti = at::randint(0, b, {b * m}, at::kLong);
    const at::Tensor ci = at::arange(b, at::kLong).repeat_interleave(m);
    detail::SetFusedFlowEnabled(false);
    const LossAndGrads plain = AtomicLikeLoss(flow, theta, ctx, ti, ci, m);
    detail::SetFusedFlowEnabled(true);
    for (int variant = 0; variant < 6; ++variant) {
      const int diag = 1 + variant % 3;
      const bool wide = variant >= 3;  // AVX-512 hidden-layer kernels (where the CPU has them)
      std::vector<at::Tensor> one_thread;
      for (int threads : {1, 2}) {
        detail::SetFusedHiddenBlocks(diag);
        detail::SetFusedWideKernels(wide);
        at::set_num_threads(threads);
        detail::SetFusedChunkRows(16);
        const LossAndGrads fused = AtomicLikeLoss(flow, theta, ctx, ti, ci, m);
        const std::string where = "d=" + std::to_string(d) + " blocks=" + std::to_string(diag) +
                                  " wide=" + std::to_string(wide) +
                                  " threads=" + std::to_string(threads);
        EXPECT_NEAR(fused.loss, plain.loss, 1e-5 * std::abs(plain.loss)) << where;
        ASSERT_EQ(fused.grads.size(), plain.grads.size());
        for (size_t i = 0; i < plain.grads.size(); ++i) {
          if (plain.grads[i].abs().max().item<double>() == 0.0) {
            EXPECT_EQ(fused.grads[i].abs().max().item<double>(), 0.0) << where << " grad " << i;
          } else {
            EXPECT_LT(MaxRelDiff(fused.grads[i], plain.grads[i]), 1e-5) << where << " grad " << i;
          }
          // Fixed chunking: the thread count does not change a single bit.
          if (threads == 1) one_thread.push_back(fused.grads[i]);
          if (threads == 2) EXPECT_TRUE(at::equal(fused.grads[i], one_thread[i])) << where;
        }
      }
    }
  }
}

// The own kernels for the thin backward GEMMs (output layer, layer-0 weight
// gradient) against BLAS for them and against autograd of the plain path, for
// widths that fill 1..4 AVX-512 groups and row counts off the 6-row tiles.
TEST(FusedFlow, SmallBackwardKernelsMatchBlasAndThePlainPath) {
  if (!detail::FusedWideKernels()) GTEST_SKIP() << "no AVX-512F";
  FusedSettings restore;
  for (auto [d, c, hidden, rows] : {std::tuple<int64_t, int64_t, int64_t, int64_t>{4, 1, 50, 37},
                                    {3, 2, 20, 41},
                                    {7, 1, 64, 23},
                                    {2, 1, 9, 13}}) {
    torch::manual_seed(21 + d);
    Maf flow(MafOptions(d, c).hidden(hidden).seed(6));
    flow->FitStandardization(at::randn({64, d}), at::randn({64, c}));
    const int64_t m = 4;
    const at::Tensor theta = at::randn({rows, d});
    const at::Tensor ctx = at::randn({rows, c});
    const at::Tensor ti = at::randint(0, rows, {rows * m}, at::kLong);
    const at::Tensor ci = at::arange(rows, at::kLong).repeat_interleave(m);
    detail::SetFusedFlowEnabled(false);
    const LossAndGrads plain = AtomicLikeLoss(flow, theta, ctx, ti, ci, m);
    detail::SetFusedFlowEnabled(true);
    detail::SetFusedChunkRows(50);
    detail::SetFusedSmallKernels(false);
    const LossAndGrads blas = AtomicLikeLoss(flow, theta, ctx, ti, ci, m);
    detail::SetFusedSmallKernels(true);
    const LossAndGrads own = AtomicLikeLoss(flow, theta, ctx, ti, ci, m);
    const std::string where = "d=" + std::to_string(d) + " hidden=" + std::to_string(hidden);
    EXPECT_NEAR(own.loss, blas.loss, 1e-6 * std::abs(blas.loss)) << where;
    EXPECT_NEAR(own.loss, plain.loss, 1e-5 * std::abs(plain.loss)) << where;
    ASSERT_EQ(own.grads.size(), plain.grads.size());
    for (size_t i = 0; i < plain.grads.size(); ++i) {
      EXPECT_LT(MaxRelDiff(own.grads[i], blas.grads[i]), 1e-5) << where << " grad " << i;
      if (plain.grads[i].abs().max().item<double>() > 0) {
        EXPECT_LT(MaxRelDiff(own.grads[i], plain.grads[i]), 1e-5) << where << " grad " << i;
      }
    }
  }
  detail::SetFusedSmallKernels(true);
}

TEST(FusedFlow, ForwardLogProbAndSampleMatchThePlainPath) {
  FusedSettings restore;
  Maf flow = MakeFlow(4, 1);
  flow->FitStandardization(at::randn({64, 4}) * 3, at::randn({64, 1}));
  const at::Tensor theta = at::randn({300, 4}) * 3;
  const at::Tensor ctx = at::randn({300, 1});
  detail::SetFusedFlowEnabled(false);
  auto [z0, ld0] = flow->Forward(theta, ctx);
  const at::Tensor lp0 = flow->LogProb(theta, at::full({1}, 0.7));
  const at::Tensor s0 = flow->Sample(500, at::full({1}, 0.7), at::detail::createCPUGenerator(3));
  detail::SetFusedFlowEnabled(true);
  at::set_num_threads(2);
  detail::SetFusedChunkRows(16);
  auto [z1, ld1] = flow->Forward(theta, ctx);
  const at::Tensor lp1 = flow->LogProb(theta, at::full({1}, 0.7));
  const at::Tensor s1 = flow->Sample(500, at::full({1}, 0.7), at::detail::createCPUGenerator(3));
  EXPECT_LT(MaxRelDiff(z1, z0), 1e-5);
  EXPECT_LT(MaxRelDiff(ld1, ld0), 1e-5);
  EXPECT_LT(MaxRelDiff(lp1, lp0), 1e-5);
  EXPECT_LT(MaxRelDiff(s1, s0), 1e-4);
}

TEST(FusedFlow, ThreadsScopeKeepsOtherOpsSerialAndTheResultUnchanged) {
  FusedSettings restore;
  at::set_num_threads(2);
  detail::SetFusedChunkRows(64);
  Maf flow = MakeFlow(4, 1);
  const at::Tensor theta = at::randn({500, 4});
  const at::Tensor ctx = at::randn({500, 1});
  const at::Tensor outside = flow->LogProb(theta, ctx);
  {
    FusedThreadsScope scope;
    EXPECT_EQ(at::get_num_threads(), 1);                         // ATen/BLAS on this thread: serial
    EXPECT_TRUE(at::equal(flow->LogProb(theta, ctx), outside));  // the pass: 2 workers
  }
  EXPECT_EQ(at::get_num_threads(), 2);
}

TEST(FusedFlow, SoftplusKernelsPropagateNonFiniteValues) {
  Maf flow = MakeFlow(3, 1);
  const at::Tensor theta = at::randn({20, 3});
  theta[3][1] = std::numeric_limits<float>::quiet_NaN();
  const at::Tensor lp = flow->LogProb(theta, at::randn({20, 1}));
  EXPECT_TRUE(std::isnan(lp[3].item<float>()));
  EXPECT_TRUE(at::isfinite(lp.narrow(0, 4, 16)).all().item<bool>());
}

TEST(FusedFlow, BatchNormUsesThePlainPathAndStillWorks) {
  torch::manual_seed(2);
  Maf flow(MafOptions(3, 1).batch_norm(true).seed(2));
  const at::Tensor theta = at::randn({40, 3}).set_requires_grad(true);
  const at::Tensor lp = flow->LogProb(theta, at::randn({40, 1}));
  lp.sum().backward();
  EXPECT_TRUE(at::isfinite(theta.grad()).all().item<bool>());
}

// A probe, not a check (docs/kitchen2d.md, "The paper run"): can a MAF with box
// support represent the Kitchen2D posterior's gap between its two rel_x
// branches? Fitted by maximum likelihood to the successful pours of the shipped
// run (results/kitchen2d_pour, every round), a box-support and an unbounded flow
// of the spec's size (5 transforms, 50 hidden), z-scored on the round-0 prior
// draws as in a run, print the mass each puts at |rel_x| < 1.5, where no pour of
// the run succeeded. Run with --gtest_also_run_disabled_tests.
TEST(MafProbe, DISABLED_BoxSupportFitsTheKitchen2dSuccesses) {
  const std::string run = std::string(IVPOST_SOURCE_DIR) + "/results/kitchen2d_pour";
  std::vector<at::Tensor> successes;
  int64_t dead_pours = 0;
  for (int k = 0; k < 10; ++k) {
    const io::CsvTable t = io::ReadCsv(run + "/round_" + std::to_string(k) + "/simulations.csv");
    const at::Tensor theta = t.values.slice(1, 0, 4).to(at::kFloat);
    const at::Tensor ok = t.values.select(1, 4) >= 1.718;
    successes.push_back(theta.index({ok}));
    dead_pours += (theta.select(1, 1).abs() < 1.5).sum().item<int64_t>();
    EXPECT_EQ((ok & (theta.select(1, 1).abs() < 1.5)).sum().item<int64_t>(), 0);
  }
  const at::Tensor data = at::cat(successes);
  const at::Tensor prior =
      io::ReadCsv(run + "/round_0/simulations.csv").values.slice(1, 0, 4).to(at::kFloat);
  std::printf("%ld successful pours; %ld pours at |rel_x| < 1.5, none successful\n",
              static_cast<long>(data.size(0)), static_cast<long>(dead_pours));
  const std::vector<double> low = {0, -10, 1, M_PI / 2}, high = {1, 10, 10, M_PI};
  for (const bool box : {false, true}) {
    at::manual_seed(2);
    MafOptions o(4, 1);
    o.hidden(50).transforms(5);
    if (box) o.support_low(low).support_high(high);
    Maf flow(o);
    flow->FitStandardization(prior, at::zeros({prior.size(0), 1}));
    torch::optim::Adam opt(flow->parameters(), torch::optim::AdamOptions(5e-4));
    for (int it = 0; it < 3000; ++it) {
      const at::Tensor rows = at::randint(data.size(0), {256}, at::kLong);
      const at::Tensor loss = -flow->LogProb(data.index_select(0, rows), at::zeros({1, 1})).mean();
      opt.zero_grad();
      loss.backward();
      opt.step();
    }
    at::Tensor s = flow->Sample(20000, at::zeros({1}), at::detail::createCPUGenerator(7));
    at::Tensor inside = at::ones({s.size(0)}, at::kBool);
    for (int j = 0; j < 4; ++j)
      inside = inside & (s.select(1, j) >= low[j]) & (s.select(1, j) <= high[j]);
    s = s.index({inside});  // what the rejection sampler keeps
    std::printf("%-10s mass at |rel_x| < 1.5: %.3f (of the in-box draws, %.3f of all); NLL %.3f\n",
                box ? "box" : "unbounded",
                (s.select(1, 1).abs() < 1.5).to(at::kFloat).mean().item<float>(),
                inside.to(at::kFloat).mean().item<float>(),
                -flow->LogProb(data, at::zeros({1, 1})).mean().item<float>());
  }
}

}  // namespace
}  // namespace ivpost::flows
