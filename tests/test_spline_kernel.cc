// The fused CPU pass of the rational-quadratic spline (flows/spline.cc)
// against the plain autograd ops it replaces: outputs, log-derivatives and
// every first-order gradient, forward and inverse, at random points, in the
// identity tails, at +-B and exactly at the knots (the bin edges).
#include <ATen/ATen.h>
#include <ATen/CPUGeneratorImpl.h>
#include <gtest/gtest.h>
#include <torch/autograd.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <functional>
#include <limits>
#include <string>
#include <vector>

#include "ivpost/flows/maf.h"
#include "ivpost/flows/nsf.h"
#include "ivpost/flows/spline.h"

namespace ivpost::flows {
namespace {

constexpr double kBound = 3.0;

struct Case {
  at::Tensor x, widths, heights, derivatives;
};

// The knots of RationalQuadraticSplinePlain for logits u [..., K].
at::Tensor Knots(const at::Tensor& u, double min_size) {
  const int64_t k = u.size(-1);
  const at::Tensor sizes = min_size + (1.0 - min_size * k) * at::softmax(u, -1);
  at::Tensor knots = 2.0 * kBound * at::cumsum(sizes, -1) - kBound;
  knots = at::cat({at::full_like(knots.narrow(-1, 0, 1), -kBound), knots}, -1);
  knots.select(-1, k).fill_(kBound);
  return knots;
}

// rows x dims elements with K bins; the points mix uniform draws over
// [-1.3 B, 1.3 B] (about a quarter in the tails), +-B, 0, and knots of each
// element's own spline (x knots for the forward, y knots for the inverse).
Case MakeCase(int64_t rows, int64_t dims, int64_t bins, bool inverse, uint64_t seed) {
  at::Generator gen = at::detail::createCPUGenerator(seed);
  Case c;
  c.widths = at::randn({rows, dims, bins}, gen) * 1.5;
  c.heights = at::randn({rows, dims, bins}, gen) * 1.5;
  c.derivatives = at::randn({rows, dims, bins - 1}, gen) * 1.5;
  c.x = (at::rand({rows, dims}, gen) * 2.0 - 1.0) * 1.3 * kBound;
  const at::Tensor knots =
      Knots(inverse ? c.heights : c.widths, inverse ? kMinBinHeight : kMinBinWidth);
  auto x = c.x.accessor<float, 2>();
  auto kn = knots.accessor<float, 3>();
  for (int64_t r = 0; r < rows; ++r) {
    for (int64_t d = 0; d < dims; ++d) {
      const int64_t which = (r * dims + d) % 8;
      if (which == 0) x[r][d] = kn[r][d][(r + d) % (bins + 1)];  // a knot, the ends included
      if (which == 1) x[r][d] = static_cast<float>(r % 2 ? kBound : -kBound);
      if (which == 2) x[r][d] = 0.0f;
    }
  }
  return c;
}

double MaxAbsDiff(const at::Tensor& a, const at::Tensor& b) {
  return (a - b).abs().max().item<double>();
}

// |a - b| <= atol + rtol |b| everywhere; prints the worst offender on failure.
void ExpectClose(const at::Tensor& got, const at::Tensor& want, double rtol, double atol,
                 const std::string& what) {
  ASSERT_EQ(got.sizes(), want.sizes()) << what;
  const at::Tensor excess = (got - want).abs() - (atol + rtol * want.abs());
  const double worst = excess.max().item<double>();
  if (worst > 0) {
    const int64_t i = excess.flatten().argmax().item<int64_t>();
    ADD_FAILURE() << what << ": fused " << got.flatten()[i].item<double>() << " vs plain "
                  << want.flatten()[i].item<double>() << " at flat index " << i << " (max |diff| "
                  << MaxAbsDiff(got, want) << ")";
  }
}

void CompareWithPlain(int64_t rows, int64_t dims, int64_t bins, bool inverse, uint64_t seed) {
  const Case c = MakeCase(rows, dims, bins, inverse, seed);
  const std::string tag = std::string(inverse ? "inverse" : "forward") +
                          " D=" + std::to_string(dims) + " K=" + std::to_string(bins);
  at::Generator gen = at::detail::createCPUGenerator(seed + 1);
  // Random upstream gradients for both outputs, so that every path is weighted.
  const at::Tensor g_out = at::randn({rows, dims}, gen), g_ld = at::randn({rows, dims}, gen);
  std::vector<at::Tensor> results[2];
  for (int fused = 0; fused < 2; ++fused) {
    std::vector<at::Tensor> leaves;
    for (const at::Tensor* t : {&c.x, &c.widths, &c.heights, &c.derivatives}) {
      leaves.push_back(t->clone().requires_grad_(true));
    }
    // The fused pass takes the derivative logits as nsf.cc passes them: a
    // non-contiguous narrow of the conditioner's output.
    const at::Tensor derivatives =
        bins > 1 ? at::cat({leaves[3], leaves[3].narrow(-1, 0, 1)}, -1).narrow(-1, 0, bins - 1)
                 : leaves[3];
    auto spline = fused ? RationalQuadraticSpline : RationalQuadraticSplinePlain;
    auto [out, ld] = spline(leaves[0], leaves[1], leaves[2], derivatives, kBound, inverse);
    const at::Tensor loss = (out * g_out).sum() + (ld * g_ld).sum();
    std::vector<at::Tensor> grads = torch::autograd::grad({loss}, leaves);
    results[fused] = {out.detach(), ld.detach()};
    for (auto& g : grads) results[fused].push_back(g);
  }
  const char* names[] = {"output",    "log-derivative", "d/dinput",
                         "d/dwidths", "d/dheights",     "d/dderivatives"};
  // Values: a few float32 ulps (the knots are the plain pass's bit for bit).
  for (size_t i = 0; i < 2; ++i) {
    ExpectClose(results[1][i], results[0][i], 1e-5, 2e-6, tag + " " + names[i]);
  }
  // Gradients: autograd's float32 chain of ~40 ops against the fused pass's
  // double-precision backward. Both are exact up to float32 round-off of the
  // element's own terms, and some of those terms cancel (at a knot of a
  // narrow bin dLD/dx ~ 1e5 multiplies dx/dwidths ~ 0.1 into a sum near 0),
  // so the absolute tolerance of each element is relative to its largest
  // partial: 1e-5 of it. The relative tolerance, 1e-3, is that of a narrow
  // bin: its width, the difference of two knots of size ~B, carries a
  // relative error of up to ~1e-4 in float32 in either pass, and the
  // gradient's terms divide by it several times.
  at::Tensor element_scale = results[0][2].abs().unsqueeze(-1);
  for (size_t i = 3; i < 6; ++i) {
    if (results[0][i].numel() == 0) continue;  // K = 1: no interior derivative
    element_scale =
        at::maximum(element_scale, std::get<0>(results[0][i].abs().max(-1, /*keepdim=*/true)));
  }
  element_scale = element_scale.clamp_min(1.0);
  double worst = 0.0;
  for (size_t i = 2; i < 6; ++i) {
    if (results[0][i].numel() == 0) continue;
    const at::Tensor scale = i == 2 ? element_scale.squeeze(-1) : element_scale;
    const at::Tensor ratio =
        ((results[1][i] - results[0][i]).abs() / (1e-3 * results[0][i].abs() + 1e-5 * scale));
    worst = std::max(worst, ratio.max().item<double>());
    ExpectClose(results[1][i] / scale, results[0][i] / scale, 1e-3, 1e-5, tag + " " + names[i]);
  }
  std::printf("%s: worst gradient difference %.3g of the tolerance\n", tag.c_str(), worst);
  // The tails are the identity, exactly, in both.
  const at::Tensor tails = (c.x.abs() > kBound);
  ASSERT_GT(tails.sum().item<int64_t>(), 0);
  EXPECT_TRUE(at::equal(results[1][0].masked_select(tails), c.x.masked_select(tails))) << tag;
  EXPECT_EQ(results[1][1].masked_select(tails).abs().max().item<double>(), 0.0) << tag;
}

TEST(SplineKernel, MatchesPlainForward) {
  for (int64_t dims : {1, 2, 5}) CompareWithPlain(400, dims, 10, /*inverse=*/false, 11 + dims);
}

TEST(SplineKernel, MatchesPlainInverse) {
  for (int64_t dims : {1, 2, 5}) CompareWithPlain(400, dims, 10, /*inverse=*/true, 21 + dims);
}

TEST(SplineKernel, MatchesPlainOtherBinCounts) {
  for (int64_t bins : {1, 2, 3, 17}) {
    CompareWithPlain(200, 2, bins, false, 31 + bins);
    CompareWithPlain(200, 2, bins, true, 41 + bins);
  }
}

// The fused pass inverts itself: x = g^-1(g(x)) up to the float32 rounding
// of y = g(x) (half an ulp of |y| <= B, 2.4e-7 / 2), magnified by the inverse's
// slope 1 / g'(x) (up to ~1e3 in a bin of the minimum height and a wide width).
TEST(SplineKernel, InverseOfForward) {
  const Case c = MakeCase(500, 3, 10, false, 5);
  auto [y, ld] = RationalQuadraticSpline(c.x, c.widths, c.heights, c.derivatives, kBound, false);
  auto [x, ld_inv] = RationalQuadraticSpline(y, c.widths, c.heights, c.derivatives, kBound, true);
  const at::Tensor bound = 4.0 * 2.4e-7 * at::exp(-ld) + 1e-6;
  EXPECT_TRUE(((x - c.x).abs() <= bound).all().item<bool>()) << MaxAbsDiff(x, c.x);
  EXPECT_TRUE(at::isfinite(ld_inv).all().item<bool>());
}

// NaN passes through as the plain pass has it (the identity, log-derivative 0).
TEST(SplineKernel, NonFiniteInputsPassThrough) {
  Case c = MakeCase(4, 1, 10, false, 3);
  c.x.fill_(std::numeric_limits<float>::quiet_NaN());
  c.x[1][0] = std::numeric_limits<float>::infinity();
  auto [y, ld] = RationalQuadraticSpline(c.x, c.widths, c.heights, c.derivatives, kBound, false);
  EXPECT_TRUE(at::isnan(y[0][0]).item<bool>());
  EXPECT_EQ(y[1][0].item<float>(), std::numeric_limits<float>::infinity());
  EXPECT_EQ(ld.abs().sum().item<double>(), 0.0);
}

// A whole NSF's log-prob and its parameter gradients (the conditioner, LU
// layers and splines), with the fused spline pass and with the plain ops.
TEST(SplineKernel, NsfLogProbAndGradientsMatchPlain) {
  for (const int64_t dims : {1, 2, 5}) {
    torch::manual_seed(3);
    Nsf flow(NsfOptions(dims, 2)
                 .support_low(std::vector<double>(dims, -4.0))
                 .support_high(std::vector<double>(dims, 4.0)));
    at::Generator gen = at::detail::createCPUGenerator(9);
    const at::Tensor theta = at::rand({256, dims}, gen) * 7.8 - 3.9;
    const at::Tensor ctx = at::randn({256, 2}, gen);
    flow->FitStandardization(theta, ctx);
    // Away from the identity initialisation, so that the splines bend.
    {
      torch::NoGradGuard no_grad;
      for (auto& p : flow->parameters()) p.add_(at::randn(p.sizes(), gen) * 0.3);
    }
    std::vector<at::Tensor> lp, grads[2];
    for (int fused = 0; fused < 2; ++fused) {
      detail::SetFusedSplineEnabled(fused == 1);
      flow->zero_grad();
      const at::Tensor l = flow->LogProb(theta, ctx);
      l.sum().backward();
      lp.push_back(l.detach());
      for (const auto& p : flow->parameters()) grads[fused].push_back(p.grad().clone());
    }
    detail::SetFusedSplineEnabled(true);
    const std::string tag = "NSF D=" + std::to_string(dims);
    ExpectClose(lp[1], lp[0], 1e-5, 1e-5, tag + " log_prob");
    for (size_t i = 0; i < grads[0].size(); ++i) {
      const double scale = grads[0][i].abs().max().item<double>();
      ExpectClose(grads[1][i], grads[0][i], 1e-3, 1e-4 * std::max(1.0, scale),
                  tag + " gradient " + std::to_string(i));
    }
  }
}

// Where an NSF step's time goes (not a test: prints; run with
// --gtest_also_run_disabled_tests --gtest_filter='*Profile*', OMP_NUM_THREADS=1):
// one forward + backward of LogProb(theta, x).mean() for D = 4, C = 1 with
// the default options, beside the spline alone (the 5 layers' calls, 2
// transformed dimensions each) and the conditioner alone, plain and fused.
TEST(SplineKernel, DISABLED_ProfileNsfStep) {
  auto time_ms = [](const std::function<void()>& step) {
    for (int i = 0; i < 20; ++i) step();
    const int reps = 200;
    const auto t0 = std::chrono::steady_clock::now();
    for (int i = 0; i < reps; ++i) step();
    return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0)
               .count() /
           reps;
  };
  for (const int64_t batch : {200, 2000}) {
    const at::Tensor theta = at::randn({batch, 4}), ctx = at::randn({batch, 1});
    Nsf nsf(NsfOptions(4, 1));
    Maf maf(MafOptions(4, 1));
    const int64_t bins = 10, layers = 5;
    std::vector<at::Tensor> params;
    for (int64_t k = 0; k < layers; ++k) {
      params.push_back(at::randn({batch, 2, 3 * bins - 1}).requires_grad_(true));
    }
    const at::Tensor y = at::randn({batch, 2}).requires_grad_(true);
    auto spline_only = [&] {
      at::Tensor total = at::zeros({batch});
      at::Tensor v = y;
      for (const auto& p : params) {
        auto [out, ld] =
            RationalQuadraticSpline(v, p.narrow(2, 0, bins) * 0.14, p.narrow(2, bins, bins) * 0.14,
                                    p.narrow(2, 2 * bins, bins - 1), 3.0, false);
        v = out;
        total = total + ld.sum(1);
      }
      (total.mean() + v.sum()).backward();
    };
    SplineConditioner conditioner(NsfOptions(4, 1), 2, 2 * (3 * bins - 1));
    const at::Tensor identity = at::randn({batch, 2});
    auto conditioner_only = [&] {
      at::Tensor total = at::zeros({});
      for (int64_t k = 0; k < layers; ++k)
        total = total + conditioner->Forward(identity, ctx).sum();
      total.backward();
    };
    for (const bool fused : {false, true}) {
      detail::SetFusedSplineEnabled(fused);
      std::printf("batch %lld, spline %s: NSF step %.3f ms | splines alone %.3f ms\n",
                  static_cast<long long>(batch), fused ? "fused" : "plain", time_ms([&] {
                    nsf->zero_grad();
                    nsf->LogProb(theta, ctx).mean().backward();
                  }),
                  time_ms(spline_only));
    }
    std::printf("batch %lld: conditioners alone %.3f ms | MAF step %.3f ms\n",
                static_cast<long long>(batch), time_ms(conditioner_only), time_ms([&] {
                  maf->zero_grad();
                  maf->LogProb(theta, ctx).mean().backward();
                }));
  }
}

}  // namespace
}  // namespace ivpost::flows
