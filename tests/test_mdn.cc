// Oracle tests for the conditional mixture density network (flows/mdn.h):
// its log density against the mixture's formula worked out independently, its
// normalisation on a grid (1-D and 2-D, on R^D and on a box), its samples'
// moments against the mixture's, seeded initialisation, a fit to an analytic
// posterior, and its place beside MAF and NSF (the handle, checkpoints and
// resume, certificates, `ivpost run` and the commands, the spec keys).
#include <ATen/CPUGeneratorImpl.h>
#include <gtest/gtest.h>
#include <torch/autograd.h>
#include <torch/optim/adam.h>
#include <torch/serialize.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <sstream>
#include <string>
#include <vector>

#include "ivpost/envs/analytic/linear_gaussian.h"
#include "ivpost/experiment/spec.h"
#include "ivpost/flows/conditional_flow.h"
#include "ivpost/flows/mdn.h"
#include "ivpost/inference/apt_trainer.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/inference/certificate_export.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/inference/sequential.h"
#include "ivpost/io/verified_archive.h"
#include "tests/test_support.h"

namespace ivpost {
namespace {
namespace fs = std::filesystem;
using flows::Mdn;
using flows::MdnOptions;

at::Generator Gen(uint64_t seed) { return at::detail::createCPUGenerator(seed); }

// A seeded MDN whose heads are moved away from sbi's near-uniform, near-identity
// start, so that the components differ in weight, place, scale and correlation.
Mdn Perturbed(const MdnOptions& options, uint64_t seed) {
  Mdn mdn(options);
  inference::InitializeFlowParameters(*mdn, Gen(seed));
  at::Generator gen = Gen(seed + 100);
  torch::NoGradGuard no_grad;
  for (auto& p : mdn->named_parameters()) {
    const std::string& key = p.key();
    const bool head = key.rfind("logits", 0) == 0 || key.rfind("means", 0) == 0 ||
                      key.rfind("diagonal", 0) == 0 || key.rfind("upper", 0) == 0;
    if (!head) continue;
    const bool bias = key.find("bias") != std::string::npos;
    const double scale = key.rfind("means", 0) == 0 ? 1.0 : 0.5;
    p.value().add_(at::randn(p.value().sizes(), gen) * (bias ? scale : 0.1 * scale));
  }
  return mdn;
}

// Sets every head's weights to zero and its biases to the given values, so
// that the mixture is the same for every context: log weights up to a
// constant (K), means (K x D, row-major), unconstrained diagonal (K x D) and
// strictly upper part (K x D (D - 1) / 2).
void SetMixture(Mdn& mdn, const std::vector<float>& logits, const std::vector<float>& means,
                const std::vector<float>& diagonal, const std::vector<float>& upper) {
  torch::NoGradGuard no_grad;
  for (auto& p : mdn->named_parameters()) {
    const std::string& key = p.key();
    const std::vector<float>* values = key.rfind("logits", 0) == 0     ? &logits
                                       : key.rfind("means", 0) == 0    ? &means
                                       : key.rfind("diagonal", 0) == 0 ? &diagonal
                                       : key.rfind("upper", 0) == 0    ? &upper
                                                                       : nullptr;
    if (values == nullptr) continue;
    if (key.find("weight") != std::string::npos) {
      p.value().zero_();
    } else {
      ASSERT_EQ(p.value().numel(), static_cast<int64_t>(values->size())) << key;
      p.value().copy_(at::tensor(*values));
    }
  }
}

double Softplus(double u) { return std::log1p(std::exp(u)); }

// log N(theta; mu, Sigma) in double from the covariance, Sigma = (A^T A)^-1
// formed explicitly: the textbook formula, not the MDN's whitened one.
double LogNormal(const at::Tensor& theta, const at::Tensor& mu, const at::Tensor& factor) {
  const at::Tensor a = factor.to(at::kDouble);
  const at::Tensor sigma = at::linalg_inv(a.t().mm(a));
  const at::Tensor d = (theta.to(at::kDouble) - mu.to(at::kDouble)).view({-1, 1});
  const double quad = d.t().mm(at::linalg_inv(sigma)).mm(d).item<double>();
  const int64_t k = theta.numel();
  return -0.5 * k * std::log(2 * M_PI) - 0.5 * at::logdet(sigma).item<double>() - 0.5 * quad;
}

TEST(Mdn, LogProbOfATwoComponentMixtureEqualsTheFormula) {
  // D = 2, K = 2: weights 0.3 and 0.7, known means and precision factors.
  Mdn mdn(MdnOptions(2, 3).components(2).hidden(8));
  const std::vector<float> diag = {0.2f, -0.4f, 1.1f, 0.3f};
  SetMixture(mdn, {std::log(0.3f), std::log(0.7f)}, {0.5f, -1.0f, -0.8f, 0.6f}, diag,
             {0.7f, -0.35f});
  const double eps = flows::kMdnMinDiagonal;
  auto factor = [&](int k, double up) {
    return at::tensor(std::vector<double>{Softplus(diag[2 * k]) + eps, up, 0.0,
                                          Softplus(diag[2 * k + 1]) + eps})
        .view({2, 2});
  };
  const at::Tensor a0 = factor(0, 0.7), a1 = factor(1, -0.35);
  // The mixture's components as the module reports them.
  const flows::MdnMixture m = mdn->Mixture(at::randn({1, 3}));
  EXPECT_NEAR(m.log_weights[0][0].item<double>(), std::log(0.3), 1e-6);
  EXPECT_TRUE(at::allclose(m.factors[0][1].to(at::kDouble), a1, 1e-6, 1e-6));

  const at::Tensor theta = at::randn({40, 2}, Gen(3)) * 1.5;
  const at::Tensor ctx = at::randn({40, 3}, Gen(4));
  for (bool standardized : {false, true}) {
    if (standardized) {
      mdn->FitStandardization(at::randn({30, 2}, Gen(5)) * at::tensor({2.0f, 0.5f}) + 1,
                              at::randn({30, 3}, Gen(6)));
    }
    const at::Tensor lp = mdn->LogProb(theta, ctx);
    const at::Tensor mean = mdn->theta_mean().to(at::kDouble);
    const at::Tensor std = mdn->theta_std().to(at::kDouble);
    for (int64_t i = 0; i < theta.size(0); ++i) {
      // y = (theta - m) / s, and the z-score's Jacobian -sum log s.
      const at::Tensor y = (theta[i].to(at::kDouble) - mean) / std;
      const double l0 = std::log(0.3) + LogNormal(y, at::tensor({0.5, -1.0}), a0);
      const double l1 = std::log(0.7) + LogNormal(y, at::tensor({-0.8, 0.6}), a1);
      const double hi = std::max(l0, l1);
      const double expected =
          hi + std::log(std::exp(l0 - hi) + std::exp(l1 - hi)) - at::log(std).sum().item<double>();
      EXPECT_NEAR(lp[i].item<double>(), expected, 2e-5 * (1 + std::abs(expected)))
          << "row " << i << " standardized " << standardized;
    }
  }
}

TEST(Mdn, LogProbOfAOneDimensionalMixtureEqualsTheFormulaFarFromEveryComponent) {
  Mdn mdn(MdnOptions(1, 1).components(2).hidden(4));
  SetMixture(mdn, {0.0f, std::log(3.0f)}, {-2.0f, 1.0f}, {0.0f, 1.5f}, {});
  const double s0 = 1 / (Softplus(0.0) + flows::kMdnMinDiagonal);
  const double s1 = 1 / (Softplus(1.5) + flows::kMdnMinDiagonal);
  auto log_normal = [](double x, double mu, double s) {
    return -0.5 * std::log(2 * M_PI) - std::log(s) - 0.5 * (x - mu) * (x - mu) / (s * s);
  };
  for (double x : {-2.0, 0.0, 1.0, 3.5, 60.0}) {
    const double l0 = std::log(0.25) + log_normal(x, -2.0, s0);
    const double l1 = std::log(0.75) + log_normal(x, 1.0, s1);
    const double hi = std::max(l0, l1);
    const double expected = hi + std::log(std::exp(l0 - hi) + std::exp(l1 - hi));
    const double got =
        mdn->LogProb(at::full({1, 1}, static_cast<float>(x)), at::zeros({1})).item<double>();
    // At x = 60 both components are below exp(-700): logsumexp keeps the log.
    EXPECT_TRUE(std::isfinite(got)) << x;
    EXPECT_NEAR(got, expected, 2e-5 * (1 + std::abs(expected))) << x;
  }
}

double Mass1d(const Mdn& mdn, double lo, double hi, int64_t cells, double c) {
  const double step = (hi - lo) / cells;
  const at::Tensor grid =
      (at::arange(cells, at::kDouble) * step + (lo + 0.5 * step)).to(at::kFloat).view({cells, 1});
  torch::NoGradGuard no_grad;
  return (mdn->LogProb(grid, at::full({1}, c)).exp().to(at::kDouble) * step).sum().item<double>();
}

TEST(Mdn, DensityIntegratesToOneIn1D) {
  {
    Mdn mdn = Perturbed(MdnOptions(1, 1), 1);
    mdn->FitStandardization(at::randn({100, 1}, Gen(2)) * 0.5 + 1, at::randn({100, 1}, Gen(3)));
    for (double c : {-1.0, 0.5, 2.0}) {
      EXPECT_NEAR(Mass1d(mdn, -60.0, 60.0, 60000, c), 1.0, 2e-3) << "context " << c;
    }
  }
  {
    Mdn mdn = Perturbed(MdnOptions(1, 1).support_low({-2.0}).support_high({3.0}), 4);
    mdn->FitStandardization(at::rand({100, 1}, Gen(5)) * 5 - 2, at::randn({100, 1}, Gen(6)));
    for (double c : {-1.0, 0.5, 2.0}) {
      EXPECT_NEAR(Mass1d(mdn, -2.0, 3.0, 50000, c), 1.0, 2e-3) << "bounded, context " << c;
    }
  }
}

// Midpoint-rule mass over a grid of cells x cells, and the grid's first moments.
std::pair<double, at::Tensor> Mass2d(const Mdn& mdn, double lo0, double hi0, double lo1, double hi1,
                                     int64_t cells, const at::Tensor& c) {
  const double s0 = (hi0 - lo0) / cells, s1 = (hi1 - lo1) / cells;
  const at::Tensor a0 = (at::arange(cells, at::kDouble) * s0 + (lo0 + 0.5 * s0)).to(at::kFloat);
  const at::Tensor a1 = (at::arange(cells, at::kDouble) * s1 + (lo1 + 0.5 * s1)).to(at::kFloat);
  auto mesh = at::meshgrid({a0, a1}, "ij");
  const at::Tensor grid = at::stack({mesh[0].flatten(), mesh[1].flatten()}, 1);
  torch::NoGradGuard no_grad;
  const at::Tensor p = mdn->LogProb(grid, c).exp().to(at::kDouble) * (s0 * s1);
  return {p.sum().item<double>(), (p.unsqueeze(1) * grid.to(at::kDouble)).sum(0)};
}

// The mass on a box [low, high]^2 by the change of variables theta_i = low_i +
// w_i sigmoid(t_i): a midpoint grid of cells x cells over t in [-tmax, tmax]^2,
// weighted by the Jacobian prod_i w_i sigmoid(t_i) (1 - sigmoid(t_i)) worked
// out here (not the module's), so that mass piled against a face, which a
// uniform grid in theta misses, is counted.
double MassOnBox(const Mdn& mdn, const std::vector<double>& low, const std::vector<double>& high,
                 double tmax, int64_t cells, const at::Tensor& c) {
  const double step = 2 * tmax / cells;
  const at::Tensor t = at::arange(cells, at::kDouble) * step + (-tmax + 0.5 * step);
  auto mesh = at::meshgrid({t, t}, "ij");
  const at::Tensor tt = at::stack({mesh[0].flatten(), mesh[1].flatten()}, 1);
  const at::Tensor lo = at::tensor(low, at::kDouble), width = at::tensor(high, at::kDouble) - lo;
  const at::Tensor sig = at::sigmoid(tt);
  const at::Tensor theta = (lo + width * sig).to(at::kFloat);
  const at::Tensor log_jacobian = (at::log(width) + at::log(sig) + at::log1p(-sig)).sum(1);
  torch::NoGradGuard no_grad;
  const at::Tensor lq = mdn->LogProb(theta, c).to(at::kDouble);
  return ((lq + log_jacobian).exp() * (step * step)).sum().item<double>();
}

TEST(Mdn, DensityIntegratesToOneIn2DUnboundedAndOnABox) {
  for (bool bounded : {false, true}) {
    MdnOptions options(2, 1);
    if (bounded) options.support_low({0.0, -1.0}).support_high({1.0, 2.0});
    Mdn mdn = Perturbed(options, 7);
    const at::Tensor theta =
        bounded ? at::rand({100, 2}, Gen(8)) * at::tensor({1.0f, 3.0f}) + at::tensor({0.0f, -1.0f})
                : at::randn({100, 2}, Gen(8)) * 0.3;
    mdn->FitStandardization(theta, at::randn({100, 1}, Gen(9)));
    const at::Tensor c = at::full({1}, 0.3);
    const double mass = bounded ? MassOnBox(mdn, {0.0, -1.0}, {1.0, 2.0}, 16.0, 640, c)
                                : Mass2d(mdn, -8.0, 8.0, -8.0, 8.0, 500, c).first;
    EXPECT_NEAR(mass, 1.0, 2e-3) << "bounded " << bounded;
    if (bounded) {
      const at::Tensor s = mdn->Sample(5000, c, Gen(11));
      EXPECT_TRUE((s >= mdn->support_low()).all().item<bool>());
      EXPECT_TRUE((s <= mdn->support_high()).all().item<bool>());
      // Outside the box: -inf, as MAF.
      EXPECT_EQ(mdn->LogProb(at::tensor({1.5f, 0.0f}).view({1, 2}), c).item<double>(), -INFINITY);
    }
  }
}

TEST(Mdn, SampleMeanAndCovarianceAreTheMixtures) {
  Mdn mdn = Perturbed(MdnOptions(3, 2).components(4), 12);
  mdn->FitStandardization(at::randn({60, 3}, Gen(13)) * at::tensor({1.0f, 2.0f, 0.5f}) + 3,
                          at::randn({60, 2}, Gen(14)));
  const at::Tensor c = at::tensor({0.4f, -0.2f});
  // The mixture's moments in y, then theta = y * s + m:
  // E = sum_k w_k mu_k, Cov = sum_k w_k (Sigma_k + mu_k mu_k^T) - E E^T.
  const flows::MdnMixture m = mdn->Mixture(c);
  const at::Tensor w = m.log_weights[0].exp().to(at::kDouble);
  const at::Tensor mu = m.means[0].to(at::kDouble);
  const at::Tensor a = m.factors[0].to(at::kDouble);
  const at::Tensor sigma = at::linalg_inv(at::matmul(a.transpose(1, 2), a));
  const at::Tensor mean_y = (w.unsqueeze(1) * mu).sum(0);
  const at::Tensor second =
      (w.view({-1, 1, 1}) * (sigma + mu.unsqueeze(2) * mu.unsqueeze(1))).sum(0);
  const at::Tensor cov_y = second - mean_y.unsqueeze(1) * mean_y.unsqueeze(0);
  const at::Tensor s = mdn->theta_std().to(at::kDouble), mt = mdn->theta_mean().to(at::kDouble);
  const at::Tensor mean = mean_y * s + mt;
  const at::Tensor cov = cov_y * s.unsqueeze(1) * s.unsqueeze(0);

  const int64_t n = 40000;
  const at::Tensor draws = mdn->Sample(n, c, Gen(15)).to(at::kDouble);
  ASSERT_EQ(draws.sizes(), (at::IntArrayRef{n, 3}));
  const at::Tensor sample_mean = draws.mean(0);
  const at::Tensor centered = draws - sample_mean;
  const at::Tensor sample_cov = centered.t().mm(centered) / (n - 1);
  for (int64_t i = 0; i < 3; ++i) {
    const double sd = std::sqrt(cov[i][i].item<double>());
    EXPECT_NEAR(sample_mean[i].item<double>(), mean[i].item<double>(), 4 * sd / std::sqrt(n))
        << "mean " << i;
    for (int64_t j = 0; j < 3; ++j) {
      const double sj = std::sqrt(cov[j][j].item<double>());
      // A covariance entry's sampling error is ~ sd_i sd_j sqrt(2 / n) for a
      // Gaussian; a mixture's heavier tails get twice that.
      EXPECT_NEAR(sample_cov[i][j].item<double>(), cov[i][j].item<double>(),
                  8 * sd * sj * std::sqrt(2.0 / n))
          << "cov " << i << " " << j;
    }
  }
}

TEST(Mdn, SampleIsDeterministicForAGeneratorSeedAndLogProbPairsGathers) {
  Mdn mdn = Perturbed(MdnOptions(4, 1), 16);
  mdn->FitStandardization(at::randn({50, 4}) * 3 + 4, at::randn({50, 1}));
  const at::Tensor a = mdn->Sample(100, at::ones({1}), Gen(5));
  EXPECT_TRUE(at::equal(a, mdn->Sample(100, at::ones({1}), Gen(5))));
  EXPECT_FALSE(at::equal(a, mdn->Sample(100, at::ones({1}), Gen(6))));
  EXPECT_EQ(mdn->Sample(0, at::ones({1}), Gen(5)).sizes(), (at::IntArrayRef{0, 4}));

  const at::Tensor theta = at::randn({20, 4});
  const at::Tensor ctx = at::randn({7, 1});
  const at::Tensor ti = at::randint(0, 20, {50}, at::kLong);
  const at::Tensor ci = at::randint(0, 7, {50}, at::kLong);
  const at::Tensor pairs = mdn->LogProbPairs(theta, ctx, ti, ci);
  const at::Tensor direct = mdn->LogProb(theta.index_select(0, ti), ctx.index_select(0, ci));
  EXPECT_TRUE(at::allclose(pairs, direct, 1e-5, 1e-5));
  // One context for all rows equals that context repeated.
  EXPECT_TRUE(at::allclose(mdn->LogProb(theta, ctx[0]), mdn->LogProb(theta, ctx[0].expand({20, 1})),
                           1e-6, 1e-6));
}

TEST(Mdn, GradientsReachEveryParameterThroughTheAtomicLoss) {
  const inference::ParameterSpace space({"a", "b"}, {-3, -3}, {3, 3});
  const flows::Flow flow =
      Perturbed(MdnOptions(2, 2).hidden(16).support_low({-3, -3}).support_high({3, 3}), 17);
  const inference::BoxUniform prior(space);
  const at::Tensor theta = prior.Sample(32, Gen(18));
  const at::Tensor x = theta + 0.3 * at::randn({32, 2}, Gen(19));
  const at::Tensor atoms = inference::DrawAtoms(32, 10, Gen(20));
  const at::Tensor prior_row = at::arange(32) < 16;
  for (bool combined : {false, true}) {
    flow->module().zero_grad();
    const at::Tensor loss =
        inference::AtomicLoss(flow, prior, theta, x, atoms, prior_row, combined);
    ASSERT_TRUE(std::isfinite(loss.item<double>()));
    loss.backward();
    for (const auto& p : flow->named_parameters()) {
      ASSERT_TRUE(p.value().grad().defined()) << p.key();
      EXPECT_TRUE(at::isfinite(p.value().grad()).all().item<bool>()) << p.key();
      EXPECT_GT(p.value().grad().abs().sum().item<double>(), 0.0) << p.key();
    }
  }
}

TEST(Mdn, SeededInitializationIsAPureFunctionOfTheGeneratorAndStartsAsSbi) {
  const MdnOptions options = MdnOptions(3, 2).hidden(12).components(5);
  const flows::Flow a = flows::MakeFlow(options), b = flows::MakeFlow(options),
                    c = flows::MakeFlow(options);
  inference::InitializeFlowParameters(*a, Gen(3));
  inference::InitializeFlowParameters(*b, Gen(3));
  inference::InitializeFlowParameters(*c, Gen(4));
  const auto pa = a->named_parameters(), pb = b->named_parameters(), pc = c->named_parameters();
  ASSERT_EQ(pa.size(), pb.size());
  bool any_differs = false;
  for (size_t i = 0; i < pa.size(); ++i) {
    EXPECT_TRUE(at::equal(pa[i].value(), pb[i].value())) << pa[i].key();
    any_differs |= !at::equal(pa[i].value(), pc[i].value());
  }
  EXPECT_TRUE(any_differs);
  // sbi's start: near-uniform weights, every precision factor near the identity.
  const flows::MdnMixture m = a.mdn()->Mixture(at::randn({6, 2}));
  EXPECT_LT((m.log_weights - std::log(0.2)).abs().max().item<double>(), 1e-2);
  const at::Tensor eye = at::eye(3).expand({6, 5, 3, 3});
  EXPECT_LT((m.factors - eye).abs().max().item<double>(), 1e-2);
}

TEST(Mdn, HandleRefusesForwardAndInverseAndClonesDeeply) {
  const flows::Flow flow = flows::MakeFlow(MdnOptions(2, 1).hidden(8).components(3));
  ASSERT_TRUE(flow.mdn());
  EXPECT_FALSE(flow.maf());
  EXPECT_FALSE(flow.nsf());
  EXPECT_EQ(flow->type(), flows::FlowType::kMdn);
  EXPECT_EQ(flow->flow_options().mdn.components(), 3);
  EXPECT_STREQ(flows::FlowTypeName(flow->type()), "mdn");
  const at::Tensor theta = at::randn({5, 2}), x = at::randn({5, 1});
  try {
    flow->Forward(theta, x);
    ADD_FAILURE() << "an MDN mapped data to noise";
  } catch (const std::logic_error& e) {
    EXPECT_NE(std::string(e.what()).find("not a bijection"), std::string::npos) << e.what();
  }
  EXPECT_THROW(flow->Inverse(theta, x), std::logic_error);

  const flows::Flow copy = flow->Clone();
  EXPECT_TRUE(at::equal(copy->LogProb(theta, x), flow->LogProb(theta, x)));
  {
    torch::NoGradGuard no_grad;
    for (auto& p : copy->parameters()) p.add_(0.5);
  }
  EXPECT_FALSE(at::equal(copy->LogProb(theta, x), flow->LogProb(theta, x)));
}

TEST(Mdn, ShapeErrorsAndBadOptionsAreRefused) {
  Mdn mdn(MdnOptions(2, 3));
  EXPECT_THROW(mdn->LogProb(at::randn({4, 3}), at::randn({4, 3})), std::invalid_argument);
  EXPECT_THROW(mdn->LogProb(at::randn({4, 2}), at::randn({3, 3})), std::invalid_argument);
  EXPECT_THROW(mdn->Sample(-1, at::randn({3}), Gen(1)), std::invalid_argument);
  EXPECT_THROW(mdn->Sample(4, at::randn({2, 3}), Gen(1)), std::invalid_argument);
  EXPECT_THROW(mdn->LogProbPairs(at::randn({4, 2}), at::randn({4, 3}), at::zeros({3}, at::kLong),
                                 at::zeros({2}, at::kLong)),
               std::invalid_argument);
  EXPECT_THROW(Mdn(MdnOptions(2, 3).components(0)), std::invalid_argument);
  EXPECT_THROW(Mdn(MdnOptions(0, 3)), std::invalid_argument);
  EXPECT_THROW(Mdn(MdnOptions(2, 3).support_low({0, 0}).support_high({1})), std::invalid_argument);
}

TEST(Mdn, SaveLoadRoundTripIsBitIdentical) {
  const MdnOptions options =
      MdnOptions(3, 2).support_low({0.0, -1.0, 2.0}).support_high({1.0, 1.0, 9.0});
  Mdn mdn = Perturbed(options, 21);
  auto inside = [&](int64_t n) {
    return mdn->support_low() + at::rand({n, 3}) * (mdn->support_high() - mdn->support_low());
  };
  mdn->FitStandardization(inside(40), at::randn({40, 2}) + 5);
  std::stringstream buffer;
  torch::save(mdn, buffer);
  Mdn loaded(options);  // other initial weights: everything comes from the file
  torch::load(loaded, buffer);
  const at::Tensor theta = inside(30);
  const at::Tensor ctx = at::randn({30, 2});
  const at::Tensor lp = mdn->LogProb(theta, ctx);
  EXPECT_TRUE(at::isfinite(lp).all().item<bool>());
  EXPECT_TRUE(at::equal(lp, loaded->LogProb(theta, ctx)));
}

// x = A theta + 0.3 eps with A = [[1, 0.5], [0, 1]] under U(-3, 3)^2; at
// x_o = A (0.5, -0.4) the posterior is N((0.5, -0.4), 0.09 (A^T A)^-1) up to
// negligible truncation (tests/test_apt.cc).
envs::LinearGaussianSpec TaskSpec() {
  envs::LinearGaussianSpec s;
  s.matrix = {{1.0, 0.5}, {0.0, 1.0}};
  s.noise_std = 0.3;
  return s;
}

inference::ParameterSpace Space() {
  return inference::ParameterSpace({"a", "b"}, {-3, -3}, {3, 3});
}

// Single-round maximum likelihood (plain NLL, Adam 1e-3, 10^4 pairs, 20
// epochs of 200-row batches, no early stopping) on theta | x ~ N(A x + b,
// 0.3^2 I), x ~ N(0, I), sampled directly: the fit tests/test_nsf.cc makes of
// NSF. An MDN's components are Gaussians, so one of them can be the truth.
TEST(MdnSlow, SingleRoundMaximumLikelihoodRecoversAnAnalyticConditionalGaussian) {
  const at::Tensor a = at::tensor({1.0f, 0.5f, -0.3f, 0.8f}).view({2, 2});
  const at::Tensor b = at::tensor({0.5f, -1.0f});
  const double s = 0.3;
  auto simulate = [&](int64_t rows, uint64_t seed) {
    at::Generator gen = Gen(seed);
    const at::Tensor x = at::randn({rows, 2}, gen, at::kFloat);
    const at::Tensor theta = at::matmul(x, a.t()) + b + s * at::randn({rows, 2}, gen, at::kFloat);
    return std::make_pair(theta, x);
  };
  const int64_t n = 10000;
  const auto [theta, x] = simulate(n, 1);
  const flows::Flow flow = flows::MakeFlow(MdnOptions(2, 2));
  inference::InitializeFlowParameters(*flow, Gen(7));
  flow->FitStandardization(theta, x);
  torch::optim::Adam opt(flow->parameters(), torch::optim::AdamOptions(1e-3));
  at::Generator shuffle = Gen(2);
  for (int epoch = 0; epoch < 20; ++epoch) {
    const at::Tensor order = at::randperm(n, shuffle, at::kLong);
    for (int64_t start = 0; start + 200 <= n; start += 200) {
      const at::Tensor rows = order.narrow(0, start, 200);
      opt.zero_grad();
      (-flow->LogProb(theta.index_select(0, rows), x.index_select(0, rows)).mean()).backward();
      opt.step();
    }
  }
  const auto [theta_test, x_test] = simulate(2000, 3);
  torch::NoGradGuard no_grad;
  const double held_out = flow->LogProb(theta_test, x_test).mean().item<double>();
  const at::Tensor residual = (theta_test - at::matmul(x_test, a.t()) - b) / s;
  const double truth = (-0.5 * residual.to(at::kDouble).square().sum(1) -
                        2 * (0.5 * std::log(2 * M_PI) + std::log(s)))
                           .mean()
                           .item<double>();
  EXPECT_GT(held_out, truth - 0.05) << "held-out " << held_out << " truth " << truth;
  for (const auto& context : {at::tensor({0.0f, 0.0f}), at::tensor({1.0f, -1.0f})}) {
    const at::Tensor draws = flow->Sample(5000, context, Gen(4));
    const at::Tensor mean = at::matmul(a, context) + b;
    EXPECT_LT((draws.mean(0) - mean).abs().max().item<double>(), 0.05) << draws.mean(0);
    EXPECT_LT((draws.std(0) - s).abs().max().item<double>(), 0.03) << draws.std(0);
  }
}

inference::SequentialOptions SmallLoop(int64_t rounds) {
  inference::SequentialOptions o;
  o.rounds = rounds;
  o.simulations_per_round = 150;
  o.condition.kind = inference::ConditionRule::Kind::kFixed;
  o.condition.value = {0.3, -0.4};
  o.training.max_epochs = 4;
  o.seed = 11;
  return o;
}

MdnOptions SmallMdn(bool box) {
  MdnOptions o = MdnOptions(2, 2).hidden(8).components(3).seed(11);
  if (box) o.support_low({-3, -3}).support_high({3, 3});
  return o;
}

TEST(MdnSequential, ResumeEqualsUninterruptedAndAMafSpecRefusesTheCheckpoint) {
  envs::LinearGaussianSimulator sim(TaskSpec(), 2);
  const flows::FlowOptions fo = SmallMdn(true);
  inference::SequentialInference a(Space(), sim, fo, SmallLoop(3));
  a.Run();  // rounds 1 and 2 train on the atomic loss
  ASSERT_EQ(a.flow()->type(), flows::FlowType::kMdn);

  const fs::path dir = testing::TempDir("mdn", "resume");
  const std::string ckpt = (dir / "state.pt").string();
  inference::SequentialInference first(Space(), sim, fo, SmallLoop(2));
  first.Run();
  first.SaveCheckpoint(ckpt);
  inference::SequentialInference resumed(Space(), sim, fo, SmallLoop(3));
  resumed.LoadCheckpoint(ckpt);
  EXPECT_EQ(resumed.next_round(), 2);
  resumed.Run();
  const at::Tensor probe = at::rand({64, 2}) * 6 - 3;
  const at::Tensor xo = at::tensor(std::vector<float>{0.3f, -0.4f});
  EXPECT_TRUE(at::equal(a.flow()->LogProb(probe, xo), resumed.flow()->LogProb(probe, xo)));
  EXPECT_TRUE(at::equal(a.data().theta(), resumed.data().theta()));

  inference::SequentialInference maf(
      Space(), sim, flows::MafOptions(2, 2).hidden(8).transforms(2).seed(11), SmallLoop(3));
  try {
    maf.LoadCheckpoint(ckpt);
    ADD_FAILURE() << "a MAF run loaded an MDN checkpoint";
  } catch (const std::runtime_error& e) {
    EXPECT_EQ(std::string(e.what()),
              ckpt + ": checkpoint flow is mdn, the spec's maf (inference.flow.type)");
  }
  fs::remove_all(dir);
}

inference::Certificate MdnCertificate(bool box) {
  inference::Certificate c;
  c.space = Space();
  c.condition = {0.3, -0.4};
  c.context_names = {"x0", "x1"};
  const flows::Flow flow = flows::MakeFlow(SmallMdn(box));
  inference::InitializeFlowParameters(*flow,
                                      inference::MakeGenerator(4, 0, inference::Stream::kInit));
  flow->FitStandardization(at::rand({50, 2}) * 6 - 3, at::randn({50, 2}));
  flow->eval();
  c.set_estimator(flow);
  return c;
}

int64_t FormatVersion(const std::string& path) {
  torch::serialize::InputArchive archive = io::LoadVerifiedArchive(path, "?").archive;
  c10::IValue version;
  archive.read("format_version", version);
  return version.toInt();
}

TEST(MdnCertificate, RoundTripsAsFormatThreeWithItsOptionsAndBitIdenticalLogProb) {
  const fs::path dir = testing::TempDir("mdn", "cert");
  for (bool box : {false, true}) {
    const inference::Certificate c = MdnCertificate(box);
    ASSERT_TRUE(c.mdn);
    ASSERT_FALSE(c.flow);
    ASSERT_FALSE(c.nsf);
    const std::string path = (dir / (box ? "box.pt" : "free.pt")).string();
    inference::SaveCertificate(c, path);
    EXPECT_EQ(FormatVersion(path), 3);
    const inference::Certificate back = inference::LoadCertificate(path);
    ASSERT_TRUE(back.mdn);
    EXPECT_FALSE(back.flow);
    EXPECT_FALSE(back.nsf);
    EXPECT_EQ(back.estimator_options().type, flows::FlowType::kMdn);
    EXPECT_EQ(back.mdn_options.components(), 3);
    EXPECT_EQ(back.mdn_options.hidden(), 8);
    EXPECT_EQ(back.mdn_options.seed(), 11u);
    EXPECT_EQ(back.mdn_options.bounded(), box);
    const at::Tensor theta = at::rand({100, 2}) * 6 - 3;
    const at::Tensor r = c.condition_tensor();
    EXPECT_TRUE(
        at::equal(c.MakePosterior().LogProb(theta, r), back.MakePosterior().LogProb(theta, r)));
    EXPECT_TRUE(at::equal(c.MakePosterior().Sample(50, r, Gen(2)),
                          back.MakePosterior().Sample(50, r, Gen(2))));
  }

  const inference::Certificate mdn = MdnCertificate(false);
  inference::SaveCertificate(mdn, (dir / "mdn.pt").string());
  torch::serialize::InputArchive in =
      io::LoadVerifiedArchive((dir / "mdn.pt").string(), "?").archive;
  c10::IValue metadata;
  in.read("metadata", metadata);
  auto rewrite = [&](const std::string& name, const std::string& from, const std::string& to) {
    std::string text = metadata.toStringRef();
    const size_t at = text.find(from);
    EXPECT_NE(at, std::string::npos) << text;
    if (at != std::string::npos) text.replace(at, from.size(), to);
    torch::serialize::OutputArchive out;
    out.write("format", c10::IValue(std::string("ivpost-certificate")));
    out.write("format_version", c10::IValue(int64_t{3}));
    out.write("metadata", c10::IValue(text));
    torch::serialize::OutputArchive flow;
    mdn.mdn->save(flow);
    out.write("flow", flow);
    const std::string path = (dir / name).string();
    io::SaveVerifiedArchive(out, path);
    try {
      inference::LoadCertificate(path);
    } catch (const std::runtime_error& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  EXPECT_EQ(rewrite("zero.pt", "components: 3", "components: 0"),
            (dir / "zero.pt").string() +
                ": certificate metadata flow (mdn) has hidden 8, components 0; expected hidden "
                ">= 1, components >= 1");
  EXPECT_NE(rewrite("four.pt", "components: 3", "components: 4").find("do not match its options"),
            std::string::npos);
  EXPECT_NE(rewrite("no_components.pt", "components: 3", "comps: 3").find("lacks 'components'"),
            std::string::npos);
  // MDN weights under NSF metadata are refused, not misread.
  EXPECT_NE(rewrite("as_nsf.pt", "type: mdn", "type: nsf").find("lacks 'transforms'"),
            std::string::npos);

  fs::remove_all(dir);
}

// Runs ivpost with `args` (no spaces in them) and waits for it.
testing::ShellResult Ivpost(const std::string& args) {
  return testing::Shell(std::string(IVPOST_BINARY) + " " + args);
}

TEST(MdnRun, LinearGaussianRunWritesACertificateThatServesTheCommandsAndResumes) {
  const fs::path dir = testing::TempDir("mdn", "run");
  ::setenv("IVPOST_TOOLS_DIR", (dir / "no_tools").c_str(), 1);  // no plots: faster
  const std::string spec = std::string(IVPOST_SOURCE_DIR) + "/experiments/linear_gaussian.yaml";
  const std::string small =
      " --set inference.flow.type=mdn --set inference.flow.components=4"
      " --set inference.flow.hidden=16 --set inference.simulations_per_round=100"
      " --set inference.training.max_epochs=3 --set diagnostics.enabled=false";
  const fs::path run = dir / "run";
  testing::ShellResult r =
      Ivpost("run " + spec + small + " --set inference.rounds=2 --out " + run.string());
  ASSERT_EQ(r.code, 0) << r.out;
  const std::string cert_path = (run / "certificate.pt").string();
  EXPECT_EQ(FormatVersion(cert_path), 3);
  const inference::Certificate c = inference::LoadCertificate(cert_path);
  ASSERT_TRUE(c.mdn);
  EXPECT_EQ(c.mdn_options.components(), 4);
  EXPECT_TRUE(c.mdn_options.bounded());  // the default support: the box
  EXPECT_EQ(c.provenance.rounds, 2);
  const inference::Posterior post = c.MakePosterior();
  const at::Tensor samples = post.Sample(500, c.condition_tensor(), Gen(1));
  EXPECT_TRUE(c.space.Contains(samples).all().item<bool>());
  EXPECT_TRUE(at::isfinite(post.LogProb(samples, c.condition_tensor())).all().item<bool>());

  r = Ivpost("sample " + cert_path + " -n 20 --seed 3");
  EXPECT_EQ(r.code, 0) << r.out;
  std::ofstream(dir / "theta.csv") << "a,b\n0.1,0.2\n-1,2.5\n";
  r = Ivpost("log-prob " + cert_path + " --theta " + (dir / "theta.csv").string());
  EXPECT_EQ(r.code, 0) << r.out;
  EXPECT_EQ(r.out.find("inf"), std::string::npos) << r.out;
  EXPECT_EQ(r.out.find("nan"), std::string::npos) << r.out;
  r = Ivpost("export-cert " + cert_path + " " + (dir / "out.pt").string());
  EXPECT_EQ(r.code, 0) << r.out;  // tests/test_certificate_export_mdn.cc checks its numbers
  EXPECT_TRUE(fs::exists(dir / "out.pt"));

  // A run stopped after round 1 and resumed to 2 rounds (inference.rounds
  // raised in its spec.yaml) ends with the uninterrupted run's certificate.
  const fs::path part = dir / "part";
  r = Ivpost("run " + spec + small + " --set inference.rounds=1 --out " + part.string());
  ASSERT_EQ(r.code, 0) << r.out;
  std::string recorded;
  {
    std::ifstream in(part / "spec.yaml");
    recorded.assign(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
  }
  ASSERT_NE(recorded.find("type: mdn"), std::string::npos) << recorded;
  const size_t at = recorded.find("rounds: 1");
  ASSERT_NE(at, std::string::npos) << recorded;
  recorded.replace(at, 9, "rounds: 2");
  std::ofstream(part / "spec.yaml") << recorded;
  r = Ivpost("run --resume " + part.string());
  ASSERT_EQ(r.code, 0) << r.out;
  const inference::Certificate resumed =
      inference::LoadCertificate((part / "certificate.pt").string());
  EXPECT_EQ(resumed.provenance.rounds, 2);
  EXPECT_TRUE(at::equal(resumed.MakePosterior().LogProb(samples, c.condition_tensor()),
                        post.LogProb(samples, c.condition_tensor())));
  ::unsetenv("IVPOST_TOOLS_DIR");
  fs::remove_all(dir);
}

std::string SpecError(const std::string& text) {
  try {
    experiment::ParseSpec(text, "x.yaml");
  } catch (const experiment::SpecError& e) {
    return e.what();
  }
  return "";
}

std::string WithFlow(const std::string& flow) {
  return "name: t\nparameters:\n  - {name: a, low: 0, high: 1}\n"
         "simulator: {type: linear_gaussian}\n"
         "inference:\n  flow: " +
         flow + "\n";
}

TEST(MdnSpec, TypeMdnTakesComponentsAndHiddenAndRefusesTheKeysOfOtherTypes) {
  const experiment::ExperimentSpec s =
      experiment::ParseSpec(WithFlow("{type: mdn, hidden: 9, components: 4}"), "x.yaml");
  ASSERT_EQ(s.flow_type, flows::FlowType::kMdn);
  const flows::FlowOptions fo = experiment::FlowOptionsOf(s);
  ASSERT_EQ(fo.type, flows::FlowType::kMdn);
  EXPECT_EQ(fo.mdn.features(), 1);
  EXPECT_EQ(fo.mdn.context_features(), 1);
  EXPECT_EQ(fo.mdn.hidden(), 9);
  EXPECT_EQ(fo.mdn.components(), 4);
  EXPECT_EQ(fo.mdn.seed(), s.seed);
  EXPECT_TRUE(fo.mdn.bounded());  // the default support: the box
  EXPECT_EQ(fo.mdn.support_high(), std::vector<double>({1.0}));
  const flows::FlowOptions defaults =
      experiment::FlowOptionsOf(experiment::ParseSpec(WithFlow("{type: mdn}"), "x.yaml"));
  EXPECT_EQ(defaults.mdn.components(), 10);
  EXPECT_EQ(defaults.mdn.hidden(), 50);
  EXPECT_FALSE(experiment::FlowOptionsOf(
                   experiment::ParseSpec(WithFlow("{type: mdn, support: unbounded}"), "x.yaml"))
                   .mdn.bounded());

  EXPECT_EQ(SpecError(WithFlow("{type: maf, components: 4}")),
            "x.yaml:6: inference.flow.components: only used with type: mdn (the type is maf)");
  EXPECT_EQ(SpecError(WithFlow("{type: nsf, components: 4}")),
            "x.yaml:6: inference.flow.components: only used with type: mdn (the type is nsf)");
  EXPECT_EQ(
      SpecError(WithFlow("{type: mdn, transforms: 3}")),
      "x.yaml:6: inference.flow.transforms: only used with type: maf or nsf (the type is mdn)");
  EXPECT_EQ(SpecError(WithFlow("{type: mdn, blocks: 1}")),
            "x.yaml:6: inference.flow.blocks: only used with type: maf or nsf (the type is mdn)");
  EXPECT_EQ(SpecError(WithFlow("{type: mdn, bins: 8}")),
            "x.yaml:6: inference.flow.bins: only used with type: nsf (the type is mdn)");
  EXPECT_EQ(SpecError(WithFlow("{type: mdn, batch_norm: true}")),
            "x.yaml:6: inference.flow.batch_norm: only used with type: maf (the type is mdn)");
  EXPECT_NE(SpecError(WithFlow("{type: mdn, components: 0}"))
                .find("x.yaml:6: inference.flow.components: "),
            std::string::npos);
  EXPECT_EQ(SpecError(WithFlow("{type: gmm}")),
            "x.yaml:6: inference.flow.type: unknown flow type 'gmm' (expected one of: maf, nsf, "
            "mdn)");
}

}  // namespace
}  // namespace ivpost
