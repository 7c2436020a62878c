#include "ivpost/flows/nsf.h"

#include <ATen/ATen.h>
#include <c10/util/irange.h>
#include <torch/autograd.h>
#include <torch/nn/init.h>

#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>

#include "ivpost/flows/box_support.h"
#include "ivpost/flows/maf.h"  // kThetaMinStd, kContextMinStd, CheckShape2d
#include "ivpost/flows/spline.h"
#include "ivpost/flows/standardize.h"
#include "ivpost/util/shape_string.h"

namespace ivpost::flows {
namespace {

constexpr double kHalfLog2Pi = 0.91893853320467274178;  // 0.5 log(2 pi)
// nflows LULinear: U_ii = softplus(u_i) + eps, eps = 1e-3.
constexpr double kLuEpsilon = 1e-3;

// softplus^-1(1 - eps): the unconstrained diagonal whose U_ii is exactly 1.
double IdentityDiagonal() { return std::log(std::expm1(1.0 - kLuEpsilon)); }

at::Tensor Apply(const torch::nn::Linear& layer, const at::Tensor& x) {
  return at::linear(x, layer->weight, layer->bias);
}

}  // namespace

// --- SplineConditioner ---------------------------------------------------

SplineConditionerImpl::SplineConditionerImpl(NsfOptions options, int64_t in_features,
                                             int64_t out_features)
    : options_(std::move(options)), in_features_(in_features), out_features_(out_features) {
  reset();
}

void SplineConditionerImpl::reset() {
  const int64_t h = options_.hidden(), c = options_.context_features();
  first_layers_.clear();
  second_layers_.clear();
  gate_layers_.clear();
  hidden_layers_.clear();
  input_layer_ = register_module("input", torch::nn::Linear(in_features_ + c, h));
  if (in_features_ > 0) {
    for (int64_t b = 0; b < options_.blocks(); ++b) {
      const std::string index = std::to_string(b);
      first_layers_.push_back(
          register_module("block_" + index + "_first", torch::nn::Linear(h, h)));
      second_layers_.push_back(
          register_module("block_" + index + "_second", torch::nn::Linear(h, h)));
      gate_layers_.push_back(register_module("block_" + index + "_gate", torch::nn::Linear(c, h)));
    }
  } else {
    for (int64_t l = 0; l < options_.context_layers(); ++l) {
      hidden_layers_.push_back(
          register_module("hidden_" + std::to_string(l), torch::nn::Linear(h, h)));
    }
  }
  output_layer_ = register_module("output", torch::nn::Linear(h, out_features_));
  torch::NoGradGuard no_grad;
  // nflows ResidualBlock(zero_initialization=True).
  for (auto& layer : second_layers_) {
    torch::nn::init::uniform_(layer->weight, -1e-3, 1e-3);
    torch::nn::init::uniform_(layer->bias, -1e-3, 1e-3);
  }
}

void SplineConditionerImpl::ResetParameters() {
  input_layer_->reset_parameters();
  for (auto& layer : first_layers_) layer->reset_parameters();
  for (auto& layer : second_layers_) layer->reset_parameters();
  for (auto& layer : gate_layers_) layer->reset_parameters();
  for (auto& layer : hidden_layers_) layer->reset_parameters();
  output_layer_->reset_parameters();
  torch::NoGradGuard no_grad;
  for (auto& layer : second_layers_) {
    torch::nn::init::uniform_(layer->weight, -1e-3, 1e-3);
    torch::nn::init::uniform_(layer->bias, -1e-3, 1e-3);
  }
}

void SplineConditionerImpl::ResetParameters(at::Generator generator) {
  torch::NoGradGuard no_grad;
  auto draw = [&generator](torch::nn::Linear& layer, double bound) {
    layer->weight.uniform_(-bound, bound, generator);
    layer->bias.uniform_(-bound, bound, generator);
  };
  auto fan_in = [](const torch::nn::Linear& layer) {
    return 1.0 / std::sqrt(static_cast<double>(layer->weight.size(1)));
  };
  // Registration order, the order modules() visits (so the draws are those a
  // loop over the module tree would make).
  draw(input_layer_, fan_in(input_layer_));
  for (const auto b : c10::irange(first_layers_.size())) {
    draw(first_layers_[b], fan_in(first_layers_[b]));
    draw(second_layers_[b], 1e-3);  // nflows ResidualBlock(zero_initialization=True)
    draw(gate_layers_[b], fan_in(gate_layers_[b]));
  }
  for (auto& layer : hidden_layers_) draw(layer, fan_in(layer));
  draw(output_layer_, fan_in(output_layer_));
}

at::Tensor SplineConditionerImpl::Forward(const at::Tensor& identity,
                                          const at::Tensor& context) const {
  if (in_features_ == 0) {
    at::Tensor h = at::relu(Apply(input_layer_, context));
    for (const auto& layer : hidden_layers_) h = at::relu(Apply(layer, h));
    return Apply(output_layer_, h);
  }
  at::Tensor h = Apply(input_layer_, at::cat({identity, context}, 1));
  for (const auto b : c10::irange(first_layers_.size())) {
    at::Tensor t = Apply(second_layers_[b], at::relu(Apply(first_layers_[b], at::relu(h))));
    // F.glu(cat(t, gate)) = t * sigmoid(gate).
    h = h + t * at::sigmoid(Apply(gate_layers_[b], context));
  }
  return Apply(output_layer_, h);
}

// --- Nsf -----------------------------------------------------------------

NsfImpl::NsfImpl(NsfOptions options) : options_(std::move(options)) { reset(); }

void NsfImpl::reset() {
  const int64_t d = options_.features();
  if (d < 1 || options_.context_features() < 1) {
    throw std::invalid_argument("NSF: features and context_features must be >= 1, got " +
                                std::to_string(d) + " and " +
                                std::to_string(options_.context_features()));
  }
  if (options_.hidden() < 1 || options_.transforms() < 1 || options_.blocks() < 0 ||
      options_.context_layers() < 0) {
    throw std::invalid_argument(
        "NSF: need hidden >= 1, transforms >= 1, blocks >= 0 and context_layers >= 0, got " +
        std::to_string(options_.hidden()) + ", " + std::to_string(options_.transforms()) + ", " +
        std::to_string(options_.blocks()) + " and " + std::to_string(options_.context_layers()));
  }
  if (options_.bins() < 1 || kMinBinWidth * options_.bins() >= 1.0 ||
      !(options_.tail_bound() > 0.0) || !std::isfinite(options_.tail_bound())) {
    throw std::invalid_argument("NSF: need 1 <= bins < 1000 and a finite tail_bound > 0, got " +
                                std::to_string(options_.bins()) + " and " +
                                std::to_string(options_.tail_bound()));
  }
  const int64_t params_per_dim = 3 * options_.bins() - 1;
  conditioners_.clear();
  identity_features_.clear();
  transform_features_.clear();
  lu_lower_.clear();
  lu_upper_.clear();
  lu_diag_.clear();
  lu_bias_.clear();
  for (int64_t k = 0; k < options_.transforms(); ++k) {
    const std::string index = std::to_string(k);
    // nflows create_alternating_binary_mask(D, even = (k % 2 == 0)): the
    // transformed dimensions start at 0 for even k, at 1 for odd k. D = 1:
    // sbi's mask [1], the one dimension transformed, nothing to condition on.
    at::Tensor transformed, identity;
    if (d == 1) {
      transformed = at::zeros({1}, at::kLong);
      identity = at::empty({0}, at::kLong);
    } else {
      transformed = at::arange(k % 2, d, 2, at::kLong);
      identity = at::arange(1 - k % 2, d, 2, at::kLong);
    }
    transform_features_.push_back(register_buffer("transform_features_" + index, transformed));
    identity_features_.push_back(register_buffer("identity_features_" + index, identity));
    conditioners_.push_back(register_module(
        "conditioner_" + index,
        SplineConditioner(options_, identity.size(0), transformed.size(0) * params_per_dim)));
    if (HasLu()) {
      lu_lower_.push_back(register_parameter("lu_lower_" + index, at::zeros({d, d})));
      lu_upper_.push_back(register_parameter("lu_upper_" + index, at::zeros({d, d})));
      lu_diag_.push_back(register_parameter("lu_diag_" + index, at::full({d}, IdentityDiagonal())));
      lu_bias_.push_back(register_parameter("lu_bias_" + index, at::zeros({d})));
    }
  }
  if (options_.bounded() || !options_.support_high().empty()) {
    auto [lo, hi] = BoxSupportBounds("NSF", d, options_.support_low(), options_.support_high());
    support_low_ = register_buffer("support_low", lo);
    support_high_ = register_buffer("support_high", hi);
  } else {
    support_low_ = support_high_ = at::Tensor();
  }
  theta_mean_ = register_buffer("theta_mean", at::zeros({d}));
  theta_std_ = register_buffer("theta_std", at::ones({d}));
  context_mean_ = register_buffer("context_mean", at::zeros({options_.context_features()}));
  context_std_ = register_buffer("context_std", at::ones({options_.context_features()}));
}

void NsfImpl::ResetParameters() {
  for (auto& conditioner : conditioners_) conditioner->ResetParameters();
  ResetLuLayers();
}

void NsfImpl::ResetParameters(at::Generator generator) {
  for (auto& conditioner : conditioners_) conditioner->ResetParameters(generator);
  ResetLuLayers();
}

void NsfImpl::ResetLuLayers() {
  torch::NoGradGuard no_grad;
  for (const auto k : c10::irange(lu_diag_.size())) {
    lu_lower_[k].zero_();
    lu_upper_[k].zero_();
    lu_diag_[k].fill_(IdentityDiagonal());
    lu_bias_[k].zero_();
  }
}

void NsfImpl::FitStandardization(const at::Tensor& theta, const at::Tensor& context) {
  CheckShape2d(theta, -1, options_.features(), "NSF standardization theta");
  CheckShape2d(context, theta.size(0), options_.context_features(), "NSF standardization context");
  if (theta.size(0) < 1) throw std::invalid_argument("NSF standardization: no rows");
  torch::NoGradGuard no_grad;
  auto [tm, ts] =
      MeanStd(ToUnbounded(CheckTheta(theta, "NSF standardization theta")).first, kThetaMinStd);
  auto [cm, cs] = MeanStd(context, kContextMinStd);
  theta_mean_.copy_(tm);
  theta_std_.copy_(ts);
  context_mean_.copy_(cm);
  context_std_.copy_(cs);
}

at::Tensor NsfImpl::CheckTheta(const at::Tensor& theta, const char* what) const {
  CheckShape2d(theta, -1, options_.features(), what);
  return theta.to(theta_mean_.device(), at::kFloat);
}

at::Tensor NsfImpl::CheckContext(const at::Tensor& context, int64_t rows, const char* what) const {
  const at::Tensor c = (context.defined() && context.dim() == 1) ? context.unsqueeze(0) : context;
  CheckShape2d(c, -1, options_.context_features(), what);
  if (c.size(0) != 1 && c.size(0) != rows) CheckShape2d(c, rows, options_.context_features(), what);
  return c.to(theta_mean_.device(), at::kFloat).expand({rows, options_.context_features()});
}

std::pair<at::Tensor, at::Tensor> NsfImpl::ToUnbounded(const at::Tensor& theta) const {
  if (!options_.bounded()) return {theta, at::Tensor()};
  return BoxToUnbounded(theta, support_low_, support_high_);
}

std::pair<at::Tensor, at::Tensor> NsfImpl::Coupling(int64_t k, const at::Tensor& y,
                                                    const at::Tensor& context, bool inverse) const {
  const at::Tensor& transformed = transform_features_[k];
  const at::Tensor& identity = identity_features_[k];
  const int64_t bins = options_.bins();
  const at::Tensor params =
      conditioners_[k]
          ->Forward(identity.size(0) > 0 ? y.index_select(1, identity) : at::Tensor(), context)
          .view({y.size(0), transformed.size(0), 3 * bins - 1});
  // nflows PiecewiseRationalQuadraticCouplingTransform divides the width and
  // height logits by sqrt(hidden) so that the initial bins are near uniform.
  const double scale = 1.0 / std::sqrt(static_cast<double>(options_.hidden()));
  auto [out, logdet] =
      RationalQuadraticSpline(y.index_select(1, transformed), params.narrow(2, 0, bins) * scale,
                              params.narrow(2, bins, bins) * scale,
                              params.narrow(2, 2 * bins, bins - 1), options_.tail_bound(), inverse);
  return {y.index_copy(1, transformed, out), logdet.sum(1)};
}

std::pair<at::Tensor, at::Tensor> NsfImpl::LowerUpper(int64_t k) const {
  const int64_t d = options_.features();
  const at::Tensor lower = at::tril(lu_lower_[k], -1) + at::eye(d, lu_lower_[k].options());
  const at::Tensor upper =
      at::triu(lu_upper_[k], 1) + at::diag(at::softplus(lu_diag_[k]) + kLuEpsilon);
  return {lower, upper};
}

at::Tensor NsfImpl::LuLogDet(int64_t k) const {
  return at::log(at::softplus(lu_diag_[k]) + kLuEpsilon).sum();
}

std::pair<at::Tensor, at::Tensor> NsfImpl::Forward(const at::Tensor& theta,
                                                   const at::Tensor& context) const {
  const at::Tensor th = CheckTheta(theta, "NSF forward theta");
  const at::Tensor c = CheckContext(context, th.size(0), "NSF forward context");
  const auto [unbounded, support_logdet] = ToUnbounded(th);
  at::Tensor y = (unbounded - theta_mean_) / theta_std_;
  const at::Tensor cs = (c - context_mean_) / context_std_;
  at::Tensor logdet = at::zeros({th.size(0)}, y.options()) - at::log(theta_std_).sum();
  for (int64_t k = 0; k < options_.transforms(); ++k) {
    auto [out, ld] = Coupling(k, y, cs, /*inverse=*/false);
    y = out;
    logdet = logdet + ld;
    if (HasLu()) {
      const auto [lower, upper] = LowerUpper(k);
      // z = L U y + bias, rows as vectors.
      y = at::linear(at::linear(y, upper), lower, lu_bias_[k]);
      logdet = logdet + LuLogDet(k);
    }
  }
  return {y, support_logdet.defined() ? logdet + support_logdet : logdet};
}

at::Tensor NsfImpl::LogProb(const at::Tensor& theta, const at::Tensor& context) const {
  auto [z, logdet] = Forward(theta, context);
  return -0.5 * z.pow(2).sum(1) - options_.features() * kHalfLog2Pi + logdet;
}

at::Tensor NsfImpl::LogProbPairs(const at::Tensor& theta, const at::Tensor& context,
                                 const at::Tensor& theta_index,
                                 const at::Tensor& context_index) const {
  const at::Tensor th = CheckTheta(theta, "NSF log_prob_pairs theta");
  const at::Tensor c = (context.defined() && context.dim() == 1) ? context.unsqueeze(0) : context;
  CheckShape2d(c, -1, options_.context_features(), "NSF log_prob_pairs context");
  if (theta_index.dim() != 1 || context_index.dim() != 1 ||
      theta_index.size(0) != context_index.size(0)) {
    throw std::invalid_argument(
        "NSF log_prob_pairs: expected two 1-D index tensors of equal length, got " +
        util::ShapeString(theta_index.sizes()) + " and " +
        util::ShapeString(context_index.sizes()));
  }
  return LogProb(
      th.index_select(0, theta_index.to(th.device(), at::kLong)),
      c.to(th.device(), at::kFloat).index_select(0, context_index.to(th.device(), at::kLong)));
}

at::Tensor NsfImpl::Inverse(const at::Tensor& z, const at::Tensor& context) const {
  torch::NoGradGuard no_grad;
  CheckShape2d(z, -1, options_.features(), "NSF inverse z");
  at::Tensor y = z.to(theta_mean_.device(), at::kFloat);
  const at::Tensor c = CheckContext(context, y.size(0), "NSF inverse context");
  const at::Tensor cs = (c - context_mean_) / context_std_;
  for (int64_t k = options_.transforms() - 1; k >= 0; --k) {
    if (HasLu()) {
      const auto [lower, upper] = LowerUpper(k);
      // y - bias = x U^T L^T: two triangular solves from the right.
      const at::Tensor w = at::linalg_solve_triangular(lower.t(), y - lu_bias_[k], /*upper=*/true,
                                                       /*left=*/false, /*unitriangular=*/true);
      y = at::linalg_solve_triangular(upper.t(), w, /*upper=*/false, /*left=*/false,
                                      /*unitriangular=*/false);
    }
    y = Coupling(k, y, cs, /*inverse=*/true).first;
  }
  y = y * theta_std_ + theta_mean_;
  if (!options_.bounded()) return y;
  return BoxFromUnbounded(y, support_low_, support_high_);
}

at::Tensor NsfImpl::Sample(int64_t n, const at::Tensor& context, at::Generator generator) const {
  if (n < 0) throw std::invalid_argument("NSF sample: n must be >= 0, got " + std::to_string(n));
  const at::Tensor c = (context.defined() && context.dim() == 1) ? context.unsqueeze(0) : context;
  CheckShape2d(c, 1, options_.context_features(), "NSF sample context");
  const at::Tensor z =
      at::randn({n, options_.features()}, generator, at::TensorOptions().dtype(at::kFloat));
  return Inverse(z.to(theta_mean_.device()), c);
}

}  // namespace ivpost::flows
