#include "ivpost/flows/fused_adam.h"

#include <ATen/core/grad_mode.h>
#include <torch/nn/utils/clip_grad.h>

#include <cmath>
#include <utility>

namespace ivpost::flows {

FusedAdam::FusedAdam(std::vector<at::Tensor> params, torch::optim::AdamOptions options)
    : torch::optim::Adam(params, options), params_(std::move(params)) {
  fused_ = !options.amsgrad() && options.weight_decay() == 0.0;
  int64_t total = 0;
  for (const auto& p : params_) {
    if (!p.defined() || !p.device().is_cpu() || p.scalar_type() != at::kFloat ||
        !p.is_contiguous()) {
      fused_ = false;
    }
    offsets_.push_back(total);
    total += p.defined() ? p.numel() : 0;
  }
  if (fused_) {
    m_.assign(static_cast<size_t>(total), 0.0f);
    v_.assign(static_cast<size_t>(total), 0.0f);
    had_grad_.assign(params_.size(), 0);
  }
}

void FusedAdam::ZeroGrad() {
  if (!fused_) {
    zero_grad();
    return;
  }
  for (auto& p : params_) p.mutable_grad().reset();
}

at::Tensor FusedAdam::step(LossClosure closure) {
  if (!fused_ || closure != nullptr) return torch::optim::Adam::step(std::move(closure));
  FusedStep(0.0);
  return {};
}

double FusedAdam::ClipAndStep(double max_norm) {
  if (!fused_) {
    double norm = 0.0;
    if (max_norm > 0) norm = torch::nn::utils::clip_grad_norm_(params_, max_norm);
    torch::optim::Adam::step();
    return norm;
  }
  return FusedStep(max_norm);
}

double FusedAdam::FusedStep(double max_norm) {
  at::NoGradGuard no_grad;
  const size_t np = params_.size();
  std::vector<at::Tensor> grads(np);
  bool any = false;
  for (size_t i = 0; i < np; ++i) {
    const at::Tensor& g = params_[i].grad();
    if (g.defined()) {
      TORCH_CHECK(!g.is_sparse(), "FusedAdam: sparse gradients are not supported");
      grads[i] = (g.scalar_type() == at::kFloat && g.is_contiguous() && g.device().is_cpu())
                     ? g
                     : g.to(at::kCPU, at::kFloat).contiguous();
      had_grad_[i] = 1;
      any = true;
    } else if (had_grad_[i]) {
      // torch's zero_grad keeps a zero gradient, which Adam still steps.
      grads[i] = at::zeros_like(params_[i]);
      any = true;
    }
  }
  if (!any) return 0.0;

  // clip_grad_norm_: per-tensor norms, the norm of those, one coefficient.
  float coef = 1.0f;
  double total_norm = 0.0;
  if (max_norm > 0) {
    double sum = 0.0;
    for (size_t i = 0; i < np; ++i) {
      if (!grads[i].defined() || !params_[i].grad().defined()) continue;  // torch skips undefined
      const float* g = grads[i].data_ptr<float>();
      const int64_t n = grads[i].numel();
      // Eight partial sums (in double): no dependency chain, vectorisable.
      double part[8] = {0, 0, 0, 0, 0, 0, 0, 0};
      int64_t k = 0;
      for (; k + 8 <= n; k += 8) {
        for (int j = 0; j < 8; ++j) part[j] += static_cast<double>(g[k + j]) * g[k + j];
      }
      for (; k < n; ++k) part[0] += static_cast<double>(g[k]) * g[k];
      const double s =
          ((part[0] + part[1]) + (part[2] + part[3])) + ((part[4] + part[5]) + (part[6] + part[7]));
      const float norm_p = static_cast<float>(std::sqrt(s));  // torch: a float tensor
      sum += static_cast<double>(norm_p) * norm_p;
    }
    const float total = static_cast<float>(std::sqrt(sum));
    total_norm = total;
    const float c = static_cast<float>(max_norm) / (total + 1e-6f);
    coef = c < 1.0f ? c : 1.0f;  // torch::clamp(max = 1); NaN stays NaN
    if (std::isnan(c)) coef = c;
  }

  ++t_;
  const auto& opt = static_cast<const torch::optim::AdamOptions&>(param_groups()[0].options());
  const double beta1 = std::get<0>(opt.betas());
  const double beta2 = std::get<1>(opt.betas());
  const double bc1 = 1 - std::pow(beta1, static_cast<double>(t_));
  const double bc2 = 1 - std::pow(beta2, static_cast<double>(t_));
  const float b1 = static_cast<float>(beta1), b2 = static_cast<float>(beta2);
  const float a1 = static_cast<float>(1 - beta1), a2 = static_cast<float>(1 - beta2);
  const float sqrt_bc2 = static_cast<float>(std::sqrt(bc2));
  const float eps = static_cast<float>(opt.eps());
  const float neg_step = static_cast<float>(-(opt.lr() / bc1));
  const bool scale = max_norm > 0;
  for (size_t i = 0; i < np; ++i) {
    if (!grads[i].defined()) continue;
    const bool clip_this = scale && params_[i].grad().defined();
    float* p = params_[i].data_ptr<float>();
    float* m = m_.data() + offsets_[i];
    float* v = v_.data() + offsets_[i];
    const int64_t n = params_[i].numel();
    if (clip_this) {
      // clip_grad_norm_ scales the gradients in place (grads[i] is the
      // gradient itself, or a float copy written back).
      float* gw = grads[i].data_ptr<float>();
      for (int64_t k = 0; k < n; ++k) gw[k] = gw[k] * coef;
      if (!grads[i].is_same(params_[i].grad())) params_[i].mutable_grad().copy_(grads[i]);
    }
    const float* g = grads[i].data_ptr<float>();
    for (int64_t k = 0; k < n; ++k) {
      const float gk = g[k];
      const float mk = m[k] * b1 + a1 * gk;
      const float vk = v[k] * b2 + a2 * gk * gk;
      m[k] = mk;
      v[k] = vk;
      p[k] = p[k] + neg_step * (mk / (std::sqrt(vk) / sqrt_bc2 + eps));
    }
  }
  return total_norm;
}

}  // namespace ivpost::flows
