#include "ivpost/flows/made.h"

#include <algorithm>
#include <string>

#include "ivpost/flows/fast_math.h"

namespace ivpost::flows {
namespace {

// nflows MADE degrees (made.py, non-random masks).
at::Tensor InputDegrees(int64_t d) { return at::arange(1, d + 1, at::kLong); }

at::Tensor HiddenDegrees(int64_t hidden, int64_t d) {
  const int64_t mod = std::max<int64_t>(1, d - 1);
  const int64_t offset = std::min<int64_t>(1, d - 1);
  return at::remainder(at::arange(hidden, at::kLong), mod) + offset;
}

// M[k, i] = [deg_out_k >= deg_in_i] for hidden layers, [>] for the output layer.
at::Tensor Mask(const at::Tensor& out_deg, const at::Tensor& in_deg, bool strict) {
  const at::Tensor o = out_deg.unsqueeze(1);
  const at::Tensor i = in_deg.unsqueeze(0);
  return (strict ? o.gt(i) : o.ge(i)).to(at::kFloat);
}

at::Tensor MaskedLinear(const torch::nn::LinearImpl& layer, const at::Tensor& mask,
                        const at::Tensor& input) {
  return at::addmm(layer.bias, input, (layer.weight * mask).t());
}

}  // namespace

MadeImpl::MadeImpl(MafOptions options) : options_(std::move(options)) { reset(); }

void MadeImpl::reset() {
  const int64_t d = options_.features();
  const int64_t h = options_.hidden();
  input_layer_ = register_module("input", torch::nn::Linear(d, h));
  context_layer_ = register_module("context", torch::nn::Linear(options_.context_features(), h));
  hidden_layers_.clear();
  batch_norms_.clear();
  for (int64_t k = 0; k < options_.blocks(); ++k) {
    const std::string index = std::to_string(k);
    hidden_layers_.push_back(register_module("hidden_" + index, torch::nn::Linear(h, h)));
    if (options_.batch_norm()) {
      // nflows: BatchNorm1d(H, eps=1e-3) at the input of each feed-forward block.
      batch_norms_.push_back(
          register_module("batch_norm_" + index,
                          torch::nn::BatchNorm1d(torch::nn::BatchNorm1dOptions(h).eps(1e-3))));
    }
  }
  output_layer_ = register_module("output", torch::nn::Linear(h, 2 * d));

  const at::Tensor in_deg = InputDegrees(d);
  const at::Tensor hid_deg = HiddenDegrees(h, d);
  input_mask_ = register_buffer("input_mask", Mask(hid_deg, in_deg, /*strict=*/false));
  hidden_masks_.clear();
  for (int64_t k = 0; k < options_.blocks(); ++k) {
    hidden_masks_.push_back(register_buffer("hidden_mask_" + std::to_string(k),
                                            Mask(hid_deg, hid_deg, /*strict=*/false)));
  }
  const at::Tensor out_deg = at::cat({in_deg, in_deg});  // scales, then shifts
  output_mask_ = register_buffer("output_mask", Mask(out_deg, hid_deg, /*strict=*/true));
}

at::Tensor MadeImpl::ContextTerm(const at::Tensor& context) const {
  return FastTanh(at::addmm(context_layer_->bias, context, context_layer_->weight.t()));
}

std::pair<at::Tensor, at::Tensor> MadeImpl::ScaleShift(const at::Tensor& theta,
                                                       const at::Tensor& context_term) const {
  at::Tensor h = FastTanh(MaskedLinear(*input_layer_, input_mask_, theta) + context_term);
  for (int64_t k = 0; k < options_.blocks(); ++k) {
    if (options_.batch_norm()) h = batch_norms_[k]->forward(h);
    h = FastTanh(MaskedLinear(*hidden_layers_[k], hidden_masks_[k], h));
  }
  const at::Tensor out = MaskedLinear(*output_layer_, output_mask_, h);
  const int64_t d = options_.features();
  return {out.narrow(1, 0, d), out.narrow(1, d, d)};
}

void MadeImpl::ResetParameters() {
  input_layer_->reset_parameters();
  context_layer_->reset_parameters();
  for (auto& layer : hidden_layers_) layer->reset_parameters();
  for (auto& bn : batch_norms_) bn->reset_parameters();
  output_layer_->reset_parameters();
}

std::vector<at::Tensor> MadeImpl::Masks() const {
  std::vector<at::Tensor> masks{input_mask_};
  masks.insert(masks.end(), hidden_masks_.begin(), hidden_masks_.end());
  masks.push_back(output_mask_);
  return masks;
}

MadeTensors MadeImpl::Tensors() const {
  MadeTensors t;
  t.input_weight = input_layer_->weight;
  t.input_bias = input_layer_->bias;
  for (const auto& layer : hidden_layers_) {
    t.hidden_weights.push_back(layer->weight);
    t.hidden_biases.push_back(layer->bias);
  }
  t.output_weight = output_layer_->weight;
  t.output_bias = output_layer_->bias;
  t.input_mask = input_mask_;
  t.hidden_masks = hidden_masks_;
  t.output_mask = output_mask_;
  return t;
}

}  // namespace ivpost::flows
