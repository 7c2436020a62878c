// torch::optim::Adam + torch::nn::utils::clip_grad_norm_ (total 2-norm) as a
// few plain loops over the parameters' memory, for the small flows of APT:
// torch's Adam issues ~8 ATen ops per parameter tensor and clip_grad_norm_ ~3
// more (about 550 ops per step for a 5-MADE MAF), which cost more than the
// arithmetic. Same math in the same float order as LibTorch 1.13:
//   total = || (||g_p||_2)_p ||_2,  c = min(1, max_norm / (total + 1e-6)),  g <- c g
//   m <- b1 m + (1 - b1) g,  v <- b2 v + (1 - b2) g^2,
//   p <- p - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)
// Only float32 contiguous CPU parameters, amsgrad off and weight_decay 0 take
// the fused loops; anything else runs torch's own Adam::step and
// clip_grad_norm_ (this is a torch::optim::Adam, usable wherever one is).
#pragma once

#include <torch/optim/adam.h>

#include <vector>

namespace ivpost::flows {

class FusedAdam : public torch::optim::Adam {
 public:
  FusedAdam(std::vector<at::Tensor> params, torch::optim::AdamOptions options);

  /// True when ClipAndStep runs the fused loops (else torch's ops).
  bool fused() const { return fused_; }

  /// Before backward: drops the gradients (cheaper than zeroing them; a
  /// parameter that had a gradient and gets none from backward is stepped
  /// with a zero gradient, as torch's zero_grad + step would).
  void ZeroGrad();

  /// clip_grad_norm_(params, max_norm) when max_norm > 0, then step().
  /// Returns the total gradient norm before clipping (0 when not clipping).
  double ClipAndStep(double max_norm);

  /// Adam step without clipping (torch::optim::Optimizer interface).
  at::Tensor step(LossClosure closure = nullptr) override;

 private:
  double FusedStep(double max_norm);

  bool fused_ = false;
  std::vector<at::Tensor> params_;
  std::vector<int64_t> offsets_;  // into m_, v_
  std::vector<float> m_, v_;
  std::vector<char> had_grad_;
  int64_t t_ = 0;
};

}  // namespace ivpost::flows
