#include "ivpost/flows/maf.h"

#include <ATen/CPUGeneratorImpl.h>
#include <c10/util/irange.h>
#include <spdlog/spdlog.h>
#include <torch/autograd.h>

#include <cmath>
#include <limits>
#include <optional>
#include <sstream>
#include <stdexcept>
#include <string>

#include "ivpost/flows/box_support.h"
#include "ivpost/flows/standardize.h"
#include "ivpost/util/shape_string.h"

namespace ivpost::flows {
namespace {

constexpr double kHalfLog2Pi = 0.91893853320467274178;  // 0.5 log(2 pi)

}  // namespace

void CheckShape2d(const at::Tensor& t, int64_t rows, int64_t cols, const char* what) {
  const bool ok =
      t.defined() && t.dim() == 2 && (rows < 0 || t.size(0) == rows) && t.size(1) == cols;
  if (!ok) {
    std::ostringstream os;
    os << what << ": expected shape [" << (rows < 0 ? std::string("N") : std::to_string(rows))
       << ", " << cols << "], got "
       << (t.defined() ? util::ShapeString(t.sizes()) : std::string("undefined"));
    throw std::invalid_argument(os.str());
  }
}

MafImpl::MafImpl(MafOptions options) : options_(std::move(options)) { reset(); }

void MafImpl::reset() {
  if (options_.features() < 1 || options_.context_features() < 1) {
    throw std::invalid_argument("MAF: features and context_features must be >= 1, got " +
                                std::to_string(options_.features()) + " and " +
                                std::to_string(options_.context_features()));
  }
  if (options_.features() == 1) {
    // nflows/sbi (issue #1315): with D = 1 every hidden degree is 0, theta is
    // masked out and each MADE outputs a context-only affine map.
    spdlog::warn("MAF with a 1-dimensional theta is a conditional Gaussian");
  }
  const int64_t d = options_.features();
  mades_.clear();
  permutations_.clear();
  inverse_permutations_.clear();
  // The permutations are drawn once from the options' seed and then live in
  // buffers, so a loaded flow never depends on the seed again.
  at::Generator gen = at::detail::createCPUGenerator(options_.seed());
  for (int64_t k = 0; k < options_.transforms(); ++k) {
    mades_.push_back(register_module("made_" + std::to_string(k), Made(options_)));
    const at::Tensor perm = at::randperm(d, gen, at::kLong);
    permutations_.push_back(register_buffer("permutation_" + std::to_string(k), perm));
    inverse_permutations_.push_back(
        register_buffer("inverse_permutation_" + std::to_string(k), at::argsort(perm)));
  }
  if (options_.bounded() || !options_.support_high().empty()) {
    auto [lo, hi] = BoxSupportBounds("MAF", d, options_.support_low(), options_.support_high());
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

void MafImpl::ResetParameters() {
  for (auto& made : mades_) made->ResetParameters();
}

void MafImpl::FitStandardization(const at::Tensor& theta, const at::Tensor& context) {
  CheckShape2d(theta, -1, options_.features(), "MAF standardization theta");
  CheckShape2d(context, theta.size(0), options_.context_features(), "MAF standardization context");
  if (theta.size(0) < 1) throw std::invalid_argument("MAF standardization: no rows");
  torch::NoGradGuard no_grad;
  // With box support the statistics are those of theta', which the MADEs see.
  auto [tm, ts] =
      MeanStd(ToUnbounded(CheckTheta(theta, "MAF standardization theta")).first, kThetaMinStd);
  auto [cm, cs] = MeanStd(context, kContextMinStd);
  theta_mean_.copy_(tm);
  theta_std_.copy_(ts);
  context_mean_.copy_(cm);
  context_std_.copy_(cs);
}

at::Tensor MafImpl::CheckTheta(const at::Tensor& theta, const char* what) const {
  CheckShape2d(theta, -1, options_.features(), what);
  return theta.to(theta_mean_.device(), at::kFloat);
}

at::Tensor MafImpl::CheckContext(const at::Tensor& context, const char* what) const {
  const at::Tensor c = (context.defined() && context.dim() == 1) ? context.unsqueeze(0) : context;
  CheckShape2d(c, -1, options_.context_features(), what);
  return c.to(theta_mean_.device(), at::kFloat);
}

std::pair<at::Tensor, at::Tensor> MafImpl::ToUnbounded(const at::Tensor& theta) const {
  if (!options_.bounded()) return {theta, at::Tensor()};
  return BoxToUnbounded(theta, support_low_, support_high_);
}

at::Tensor MafImpl::StandardizeContext(const at::Tensor& context) const {
  return (context - context_mean_) / context_std_;
}

std::vector<at::Tensor> MafImpl::ContextTerms(const at::Tensor& standardized_context) const {
  std::vector<at::Tensor> terms;
  terms.reserve(mades_.size());
  for (const auto& made : mades_) terms.push_back(made->ContextTerm(standardized_context));
  return terms;
}

bool MafImpl::UseFused(const at::Tensor& y, const std::vector<at::Tensor>& context_terms,
                       std::vector<MadeTensors>* tensors) const {
  // Batch norm (train-mode batch statistics) stays on the plain path.
  if (options_.batch_norm() || !detail::FusedFlowEnabled()) return false;
  tensors->clear();
  for (const auto& made : mades_) tensors->push_back(made->Tensors());
  return FusedFlowApplicable(y, context_terms, *tensors);
}

std::pair<at::Tensor, at::Tensor> MafImpl::ForwardStandardized(
    at::Tensor y, std::vector<at::Tensor> context_terms, const at::Tensor& context_index) const {
  std::vector<MadeTensors> tensors;
  if (UseFused(y, context_terms, &tensors)) {
    return FusedFlowForward(y, context_terms, context_index, tensors, permutations_);
  }
  if (context_index.defined()) {
    for (auto& term : context_terms) term = term.index_select(0, context_index);
  }
  at::Tensor logdet;
  for (const auto k : c10::irange(mades_.size())) {
    auto [a, t] = mades_[k]->ScaleShift(y, context_terms[k]);
    const at::Tensor s = at::softplus(a) + kScaleEpsilon;
    y = s * y + t;
    const at::Tensor ld = at::log(s).sum(1);
    logdet = logdet.defined() ? logdet + ld : ld;
    y = y.index_select(1, permutations_[k]);
  }
  return {y, logdet};
}

std::pair<at::Tensor, at::Tensor> MafImpl::Forward(const at::Tensor& theta,
                                                   const at::Tensor& context) const {
  const at::Tensor th = CheckTheta(theta, "MAF forward theta");
  const at::Tensor c = CheckContext(context, "MAF forward context");
  if (c.size(0) != 1 && c.size(0) != th.size(0)) {
    CheckShape2d(c, th.size(0), options_.context_features(), "MAF forward context");
  }
  const auto [unbounded, support_logdet] = ToUnbounded(th);
  const at::Tensor y = (unbounded - theta_mean_) / theta_std_;
  auto [z, logdet] = ForwardStandardized(y, ContextTerms(StandardizeContext(c)), at::Tensor());
  logdet = logdet - at::log(theta_std_).sum();
  return {z, support_logdet.defined() ? logdet + support_logdet : logdet};
}

at::Tensor MafImpl::LogProb(const at::Tensor& theta, const at::Tensor& context) const {
  auto [z, logdet] = Forward(theta, context);
  const int64_t d = options_.features();
  return -0.5 * z.pow(2).sum(1) - d * kHalfLog2Pi + logdet;
}

at::Tensor MafImpl::LogProbPairs(const at::Tensor& theta, const at::Tensor& context,
                                 const at::Tensor& theta_index,
                                 const at::Tensor& context_index) const {
  const at::Tensor th = CheckTheta(theta, "MAF log_prob_pairs theta");
  const at::Tensor c = CheckContext(context, "MAF log_prob_pairs context");
  if (theta_index.dim() != 1 || context_index.dim() != 1 ||
      theta_index.size(0) != context_index.size(0)) {
    throw std::invalid_argument(
        "MAF log_prob_pairs: expected two 1-D index tensors of equal "
        "length, got " +
        util::ShapeString(theta_index.sizes()) + " and " +
        util::ShapeString(context_index.sizes()));
  }
  const at::Tensor ti = theta_index.to(th.device(), at::kLong);
  const at::Tensor ci = context_index.to(th.device(), at::kLong);
  const auto [unbounded, support_logdet] = ToUnbounded(th);
  const at::Tensor y = ((unbounded - theta_mean_) / theta_std_).index_select(0, ti);
  auto [z, logdet] = ForwardStandardized(y, ContextTerms(StandardizeContext(c)), ci);
  const int64_t d = options_.features();
  at::Tensor lp = -0.5 * z.pow(2).sum(1) - d * kHalfLog2Pi + logdet - at::log(theta_std_).sum();
  return support_logdet.defined() ? lp + support_logdet.index_select(0, ti) : lp;
}

at::Tensor MafImpl::Inverse(const at::Tensor& z, const at::Tensor& context) const {
  torch::NoGradGuard no_grad;
  CheckShape2d(z, -1, options_.features(), "MAF inverse z");
  const at::Tensor c = CheckContext(context, "MAF inverse context");
  const std::vector<at::Tensor> terms = ContextTerms(StandardizeContext(c));
  at::Tensor y = z.to(theta_mean_.device(), at::kFloat);
  const int64_t d = options_.features();
  std::vector<MadeTensors> tensors;
  const bool fused = UseFused(y, terms, &tensors);
  // Threads only inside the fused MADE passes; the elementwise ops between
  // them stay on this thread (no OpenMP spin-waits, see FusedThreadsScope).
  std::optional<FusedThreadsScope> scope;
  if (fused) scope.emplace();
  for (int64_t k = static_cast<int64_t>(mades_.size()) - 1; k >= 0; --k) {
    const at::Tensor target = y.index_select(1, inverse_permutations_[k]);
    // Output i of a MADE depends on inputs < i only, so after pass i the first
    // i + 1 coordinates are final; D passes invert the layer exactly.
    at::Tensor x = at::zeros_like(target);
    for (int64_t i = 0; i < d; ++i) {
      auto [a, t] =
          fused ? FusedMadeScaleShift(x, terms[k], tensors[k]) : mades_[k]->ScaleShift(x, terms[k]);
      x = (target - t) / (at::softplus(a) + kScaleEpsilon);
    }
    y = x;
  }
  y = y * theta_std_ + theta_mean_;
  if (!options_.bounded()) return y;
  return BoxFromUnbounded(y, support_low_, support_high_);
}

at::Tensor MafImpl::Sample(int64_t n, const at::Tensor& context, at::Generator generator) const {
  if (n < 0) throw std::invalid_argument("MAF sample: n must be >= 0, got " + std::to_string(n));
  const at::Tensor c = CheckContext(context, "MAF sample context");
  if (c.size(0) != 1) CheckShape2d(c, 1, options_.context_features(), "MAF sample context");
  at::Tensor z =
      at::randn({n, options_.features()}, generator, at::TensorOptions().dtype(at::kFloat));
  return Inverse(z.to(theta_mean_.device()), c);
}

}  // namespace ivpost::flows
