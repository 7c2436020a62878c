#include "ivpost/rl/networks.h"

#include <torch/nn/functional/activation.h>

#include <cmath>
#include <stdexcept>
#include <string>

namespace ivpost::rl {

MlpImpl::MlpImpl(int64_t in, int64_t hidden, int64_t layers, int64_t out,
                 const std::string& out_name) {
  if (in < 1 || hidden < 1 || layers < 1 || out < 1) {
    throw std::invalid_argument("Mlp: sizes must be >= 1");
  }
  int64_t width = in;
  for (int64_t i = 0; i < layers; ++i) {
    linears_.push_back(
        register_module("fc" + std::to_string(i + 1), torch::nn::Linear(width, hidden)));
    width = hidden;
  }
  linears_.push_back(register_module(out_name, torch::nn::Linear(width, out)));
}

at::Tensor MlpImpl::forward(const at::Tensor& x) {
  at::Tensor h = x;
  for (size_t i = 0; i + 1 < linears_.size(); ++i) h = at::relu(linears_[i]->forward(h));
  return linears_.back()->forward(h);
}

void InitializeLinears(MlpImpl& mlp, at::Generator generator) {
  at::NoGradGuard no_grad;
  for (const auto& linear : mlp.linears()) {
    const double bound = 1.0 / std::sqrt(static_cast<double>(linear->weight.size(1)));
    linear->weight.uniform_(-bound, bound, generator);
    linear->bias.uniform_(-bound, bound, generator);
  }
}

}  // namespace ivpost::rl
