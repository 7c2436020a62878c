#include "ivpost/flows/mdn.h"

#include <ATen/ATen.h>
#include <c10/util/Optional.h>
#include <torch/autograd.h>

#include <cmath>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "ivpost/flows/box_support.h"
#include "ivpost/flows/maf.h"  // kThetaMinStd, kContextMinStd, CheckShape2d
#include "ivpost/flows/standardize.h"
#include "ivpost/util/shape_string.h"

namespace ivpost::flows {
namespace {

constexpr double kHalfLog2Pi = 0.91893853320467274178;  // 0.5 log(2 pi)

// softplus^-1(1 - kMdnMinDiagonal): the unconstrained diagonal whose A_ii is 1
// (sbi's _initialize sets the diagonal head's bias to softplus^-1(1 - epsilon)).
double UnitDiagonal() { return std::log(std::expm1(1.0 - kMdnMinDiagonal)); }

at::Tensor Apply(const torch::nn::Linear& layer, const at::Tensor& x) {
  return at::linear(x, layer->weight, layer->bias);
}

}  // namespace

MdnImpl::MdnImpl(MdnOptions options) : options_(std::move(options)) { reset(); }

void MdnImpl::reset() {
  const int64_t d = options_.features(), c = options_.context_features();
  const int64_t h = options_.hidden(), k = options_.components();
  if (d < 1 || c < 1) {
    throw std::invalid_argument("MDN: features and context_features must be >= 1, got " +
                                std::to_string(d) + " and " + std::to_string(c));
  }
  if (h < 1 || k < 1) {
    throw std::invalid_argument("MDN: need hidden >= 1 and components >= 1, got " +
                                std::to_string(h) + " and " + std::to_string(k));
  }
  hidden_first_ = register_module("hidden_first", torch::nn::Linear(c, h));
  hidden_second_ = register_module("hidden_second", torch::nn::Linear(h, h));
  logits_layer_ = register_module("logits", torch::nn::Linear(h, k));
  means_layer_ = register_module("means", torch::nn::Linear(h, k * d));
  diagonal_layer_ = register_module("diagonal", torch::nn::Linear(h, k * d));
  upper_layer_ = nullptr;
  if (d > 1) upper_layer_ = register_module("upper", torch::nn::Linear(h, k * d * (d - 1) / 2));
  std::vector<int64_t> index;
  for (int64_t i = 0; i < d; ++i) index.push_back(i * d + i);
  for (int64_t i = 0; i < d; ++i) {
    for (int64_t j = i + 1; j < d; ++j) index.push_back(i * d + j);
  }
  factor_index_ = at::tensor(index, at::kLong);
  InitializeHeads(at::Generator());
  if (options_.bounded() || !options_.support_high().empty()) {
    auto [lo, hi] = BoxSupportBounds("MDN", d, options_.support_low(), options_.support_high());
    support_low_ = register_buffer("support_low", lo);
    support_high_ = register_buffer("support_high", hi);
  } else {
    support_low_ = support_high_ = at::Tensor();
  }
  theta_mean_ = register_buffer("theta_mean", at::zeros({d}));
  theta_std_ = register_buffer("theta_std", at::ones({d}));
  context_mean_ = register_buffer("context_mean", at::zeros({c}));
  context_std_ = register_buffer("context_std", at::ones({c}));
}

void MdnImpl::InitializeHeads(const at::Generator& generator) {
  torch::NoGradGuard no_grad;
  const c10::optional<at::Generator> gen =
      generator.defined() ? c10::optional<at::Generator>(generator) : c10::nullopt;
  // sbi MultivariateGaussianMDN._initialize: near-uniform mixture weights ...
  logits_layer_->weight.normal_(0.0, kMdnInitStd, gen);
  logits_layer_->bias.normal_(0.0, kMdnInitStd, gen);
  // ... and precision factors near the identity (A_ii = 1, zero upper part).
  diagonal_layer_->weight.normal_(0.0, kMdnInitStd, gen);
  diagonal_layer_->bias.fill_(UnitDiagonal());
  if (upper_layer_) {
    upper_layer_->weight.normal_(0.0, kMdnInitStd, gen);
    upper_layer_->bias.zero_();
  }
}

void MdnImpl::ResetParameters() {
  hidden_first_->reset_parameters();
  hidden_second_->reset_parameters();
  logits_layer_->reset_parameters();
  means_layer_->reset_parameters();
  diagonal_layer_->reset_parameters();
  if (upper_layer_) upper_layer_->reset_parameters();
  InitializeHeads(at::Generator());
}

void MdnImpl::ResetParameters(at::Generator generator) {
  torch::NoGradGuard no_grad;
  // torch's default law, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and
  // bias, in registration order (the order modules() visits); the heads that
  // sbi initialises itself are then overwritten, also from `generator`.
  for (torch::nn::Linear* layer : {&hidden_first_, &hidden_second_, &logits_layer_, &means_layer_,
                                   &diagonal_layer_, &upper_layer_}) {
    if (!*layer) continue;
    const double bound = 1.0 / std::sqrt(static_cast<double>((*layer)->weight.size(1)));
    (*layer)->weight.uniform_(-bound, bound, generator);
    (*layer)->bias.uniform_(-bound, bound, generator);
  }
  InitializeHeads(generator);
}

void MdnImpl::FitStandardization(const at::Tensor& theta, const at::Tensor& context) {
  CheckShape2d(theta, -1, options_.features(), "MDN standardization theta");
  CheckShape2d(context, theta.size(0), options_.context_features(), "MDN standardization context");
  if (theta.size(0) < 1) throw std::invalid_argument("MDN standardization: no rows");
  torch::NoGradGuard no_grad;
  at::Tensor unbounded = CheckTheta(theta, "MDN standardization theta");
  if (options_.bounded()) unbounded = BoxToUnbounded(unbounded, support_low_, support_high_).first;
  auto [tm, ts] = MeanStd(unbounded, kThetaMinStd);
  auto [cm, cs] = MeanStd(context, kContextMinStd);
  theta_mean_.copy_(tm);
  theta_std_.copy_(ts);
  context_mean_.copy_(cm);
  context_std_.copy_(cs);
}

at::Tensor MdnImpl::CheckTheta(const at::Tensor& theta, const char* what) const {
  CheckShape2d(theta, -1, options_.features(), what);
  return theta.to(theta_mean_.device(), at::kFloat);
}

at::Tensor MdnImpl::CheckContext(const at::Tensor& context, const char* what) const {
  const at::Tensor c = (context.defined() && context.dim() == 1) ? context.unsqueeze(0) : context;
  CheckShape2d(c, -1, options_.context_features(), what);
  return c.to(theta_mean_.device(), at::kFloat);
}

std::pair<at::Tensor, at::Tensor> MdnImpl::Standardize(const at::Tensor& theta) const {
  at::Tensor unbounded = theta, support_logdet;
  if (options_.bounded()) {
    std::tie(unbounded, support_logdet) = BoxToUnbounded(theta, support_low_, support_high_);
  }
  const at::Tensor y = (unbounded - theta_mean_) / theta_std_;
  at::Tensor logdet = at::zeros({theta.size(0)}, y.options()) - at::log(theta_std_).sum();
  return {y, support_logdet.defined() ? logdet + support_logdet : logdet};
}

MdnMixture MdnImpl::MixtureStandardized(const at::Tensor& context) const {
  const int64_t n = context.size(0), d = options_.features(), k = options_.components();
  const at::Tensor h = at::relu(Apply(hidden_second_, at::relu(Apply(hidden_first_, context))));
  MdnMixture m;
  // log_softmax = logits - logsumexp(logits): the normalised log weights
  // without forming exp(logits), which could overflow.
  m.log_weights = at::log_softmax(Apply(logits_layer_, h), 1);
  m.means = Apply(means_layer_, h).view({n, k, d});
  // softplus is linear for large inputs and ~exp for very negative ones, so
  // the diagonal stays positive without the overflow of an exp; the floor
  // kMdnMinDiagonal bounds each component's spread (mdn.h).
  const at::Tensor diagonal =
      at::softplus(Apply(diagonal_layer_, h)).view({n, k, d}) + kMdnMinDiagonal;
  m.log_diagonal = at::log(diagonal).sum(2);
  at::Tensor entries = diagonal;
  if (upper_layer_) {
    entries = at::cat({diagonal, Apply(upper_layer_, h).view({n, k, d * (d - 1) / 2})}, 2);
  }
  // Scatter the D + D (D - 1) / 2 entries into a zero [D, D]: index_copy is
  // differentiable in its source, and the lower part stays an exact zero.
  m.factors = at::zeros({n, k, d * d}, entries.options())
                  .index_copy(2, factor_index_.to(entries.device()), entries)
                  .view({n, k, d, d});
  return m;
}

MdnMixture MdnImpl::Mixture(const at::Tensor& context) const {
  const at::Tensor c = CheckContext(context, "MDN mixture context");
  return MixtureStandardized((c - context_mean_) / context_std_);
}

namespace {

// log q_y(y) [N] for standardised rows y [N, D] under mixtures with N rows or
// one row (broadcast over the N rows of y).
at::Tensor MixtureLogProb(const at::Tensor& y, const MdnMixture& m) {
  const int64_t d = y.size(1);
  // A_k (y - mu_k): [N, K, D, D] x [N, K, D, 1]; the squared norm is the
  // Mahalanobis term (y - mu)^T A^T A (y - mu) without forming the precision,
  // which would square A's condition number.
  const at::Tensor diff = y.unsqueeze(1) - m.means;  // [N, K, D]
  const at::Tensor whitened = at::matmul(m.factors, diff.unsqueeze(3)).squeeze(3);
  const at::Tensor log_normal = m.log_diagonal - d * kHalfLog2Pi - 0.5 * whitened.pow(2).sum(2);
  // logsumexp subtracts the largest term before exponentiating, so a row far
  // from every component (all log N_k very negative) gets its log density,
  // not log(0) = -inf.
  return at::logsumexp(m.log_weights + log_normal, 1);
}

}  // namespace

at::Tensor MdnImpl::LogProb(const at::Tensor& theta, const at::Tensor& context) const {
  const at::Tensor th = CheckTheta(theta, "MDN log_prob theta");
  const at::Tensor c = CheckContext(context, "MDN log_prob context");
  if (c.size(0) != 1 && c.size(0) != th.size(0)) {
    CheckShape2d(c, th.size(0), options_.context_features(), "MDN log_prob context");
  }
  const auto [y, logdet] = Standardize(th);
  return MixtureLogProb(y, MixtureStandardized((c - context_mean_) / context_std_)) + logdet;
}

at::Tensor MdnImpl::LogProbPairs(const at::Tensor& theta, const at::Tensor& context,
                                 const at::Tensor& theta_index,
                                 const at::Tensor& context_index) const {
  const at::Tensor th = CheckTheta(theta, "MDN log_prob_pairs theta");
  const at::Tensor c = CheckContext(context, "MDN log_prob_pairs context");
  if (theta_index.dim() != 1 || context_index.dim() != 1 ||
      theta_index.size(0) != context_index.size(0)) {
    throw std::invalid_argument(
        "MDN log_prob_pairs: expected two 1-D index tensors of equal length, got " +
        util::ShapeString(theta_index.sizes()) + " and " +
        util::ShapeString(context_index.sizes()));
  }
  const at::Tensor ti = theta_index.to(th.device(), at::kLong);
  const at::Tensor ci = context_index.to(th.device(), at::kLong);
  const auto [y, logdet] = Standardize(th);
  const MdnMixture all = MixtureStandardized((c - context_mean_) / context_std_);
  const MdnMixture m{all.log_weights.index_select(0, ci), all.means.index_select(0, ci),
                     all.factors.index_select(0, ci), all.log_diagonal.index_select(0, ci)};
  return MixtureLogProb(y.index_select(0, ti), m) + logdet.index_select(0, ti);
}

at::Tensor MdnImpl::Sample(int64_t n, const at::Tensor& context, at::Generator generator) const {
  if (n < 0) throw std::invalid_argument("MDN sample: n must be >= 0, got " + std::to_string(n));
  torch::NoGradGuard no_grad;
  const at::Tensor c = CheckContext(context, "MDN sample context");
  CheckShape2d(c, 1, options_.context_features(), "MDN sample context");
  const int64_t d = options_.features();
  if (n == 0) return at::empty({0, d}, theta_mean_.options());
  const MdnMixture m = MixtureStandardized((c - context_mean_) / context_std_);
  // Components by their weights (exp of the normalised log weights, on CPU so
  // that the generator, a CPU one, drives the draw), then the normal draws.
  const at::Tensor weights = m.log_weights[0].exp().to(at::kCPU, at::kDouble);
  const at::Tensor choice = at::multinomial(weights, n, /*replacement=*/true, generator);
  const at::Tensor e = at::randn({n, d}, generator, at::TensorOptions().dtype(at::kFloat));
  const at::Tensor pick = choice.to(theta_mean_.device());
  const at::Tensor factors = m.factors[0].index_select(0, pick);  // [n, D, D]
  // y - mu = A^-1 e by back substitution on the upper-triangular A (never
  // an explicit inverse): its covariance is A^-1 A^-T = (A^T A)^-1 = Sigma.
  const at::Tensor offset =
      at::linalg_solve_triangular(factors, e.to(theta_mean_.device()).unsqueeze(2),
                                  /*upper=*/true)
          .squeeze(2);
  const at::Tensor y = m.means[0].index_select(0, pick) + offset;
  const at::Tensor unbounded = y * theta_std_ + theta_mean_;
  if (!options_.bounded()) return unbounded;
  return BoxFromUnbounded(unbounded, support_low_, support_high_);
}

}  // namespace ivpost::flows
