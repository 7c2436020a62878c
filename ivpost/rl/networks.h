// The HER actor and critic (TianhongDai/hindsight-experience-replay rl_modules/models.py):
// `layers` hidden ReLU layers of `hidden` units. Actor: (o, g) -> max_action *
// tanh(.); critic: (o, g, a / max_action) -> Q. Layer names follow TD's
// state_dict (fc1.., action_out / q_out) so weights map one to one.
#pragma once

#include <ATen/ATen.h>
#include <torch/nn/module.h>
#include <torch/nn/modules/linear.h>
#include <torch/nn/pimpl.h>

#include <cstdint>
#include <vector>

namespace ivpost::rl {

class MlpImpl : public torch::nn::Module {
 public:
  /// in -> hidden x layers (ReLU) -> out; `out_name` names the last layer.
  MlpImpl(int64_t in, int64_t hidden, int64_t layers, int64_t out, const std::string& out_name);
  /// The pre-activation output of the last layer.
  at::Tensor forward(const at::Tensor& x);
  const std::vector<torch::nn::Linear>& linears() const { return linears_; }

 private:
  std::vector<torch::nn::Linear> linears_;
};
TORCH_MODULE(Mlp);

/// PyTorch's default Linear init (kaiming_uniform with a = sqrt(5), i.e.
/// U(+-1/sqrt(fan_in)) for weights and biases), from an explicit generator so
/// that the same seed gives the same networks (no global RNG).
void InitializeLinears(MlpImpl& mlp, at::Generator generator);

}  // namespace ivpost::rl
