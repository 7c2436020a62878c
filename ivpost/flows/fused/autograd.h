// Internal: the autograd node of the fused MAF pass: one node for the whole
// flow (instead of ~300), forward and backward by the row passes (passes.h)
// over chunks of rows (chunks.h).
#pragma once

#include <ATen/ATen.h>

#include <cstdint>
#include <utility>
#include <vector>

#include "ivpost/flows/fused/kernels.h"
#include "ivpost/flows/fused_flow.h"

namespace ivpost::flows::fused {

/// Where the node finds each MADE's tensors. torch::autograd::Function takes
/// tensors only as arguments or lists, so the MADEs travel flattened in two
/// lists:
///  * params (differentiable; backward returns their gradients in this
///    order): per MADE k the input weight and bias, per hidden layer j its
///    weight and bias, then the output weight and bias;
///  * aux (constants): the context index (an empty tensor unless
///    ContextRows::kIndexed), one permutation per MADE, then per MADE its
///    input mask, one mask per hidden layer and the output mask.
/// All MADEs have the same number of hidden layers.
struct NodeLayout {
  int64_t layers = 0;  // MADEs
  int64_t blocks = 0;  // hidden layers after the first, per MADE

  /// The layout of `n_params` params over `layers` MADEs.
  static NodeLayout Of(int64_t n_params, int64_t layers) {
    return {layers, layers > 0 ? n_params / layers / 2 - 2 : 0};
  }

  int64_t ParamsPerMade() const { return 2 * blocks + 4; }
  int64_t InputWeight(int64_t k) const { return k * ParamsPerMade(); }
  int64_t InputBias(int64_t k) const { return InputWeight(k) + 1; }
  int64_t HiddenWeight(int64_t k, int64_t j) const { return InputWeight(k) + 2 + 2 * j; }
  int64_t HiddenBias(int64_t k, int64_t j) const { return HiddenWeight(k, j) + 1; }
  int64_t OutputWeight(int64_t k) const { return HiddenWeight(k, blocks); }
  int64_t OutputBias(int64_t k) const { return OutputWeight(k) + 1; }

  static constexpr int64_t kContextIndex = 0;
  int64_t Permutation(int64_t k) const { return 1 + k; }
  int64_t InputMask(int64_t k) const { return 1 + layers + k * (blocks + 2); }
  int64_t HiddenMask(int64_t k, int64_t j) const { return InputMask(k) + 1 + j; }
  int64_t OutputMask(int64_t k) const { return InputMask(k) + 1 + blocks; }

  /// MADE k's tensors, taken back out of the lists.
  MadeTensors Made(at::TensorList params, at::TensorList aux, int64_t k) const;
};

/// The lists of NodeLayout for these MADEs; context_index: defined only for
/// ContextRows::kIndexed (int64 [N]).
void FlattenMades(const std::vector<MadeTensors>& mades,
                  const std::vector<at::Tensor>& permutations, const at::Tensor& context_index,
                  std::vector<at::Tensor>* params, std::vector<at::Tensor>* aux);

/// Runs the node: {z [N, D], sum of log scales [N]} for y [N, D] and the
/// sorted-unit plan given by diag_blocks and wide_kernels (settings.h).
std::pair<at::Tensor, at::Tensor> ApplyFusedFlow(const at::Tensor& y,
                                                 const std::vector<at::Tensor>& terms,
                                                 const std::vector<at::Tensor>& params,
                                                 const std::vector<at::Tensor>& aux,
                                                 ContextRows context_rows, int diag_blocks,
                                                 bool wide_kernels);

}  // namespace ivpost::flows::fused
