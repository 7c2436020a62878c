// MAF's part of the exported certificate module (certificate_export_parts.h).
// Everything mirrors flows/maf.cc and flows/made.cc term by term (see the
// comments there for the maths):
//   y = (theta - theta_mean) / theta_std
//   per MADE k: h = tanh(W0' y + b0 + tanh(Wc c' + bc)),
//               [h = h * bn_scale + bn_shift], h = tanh(Wj' h + bj) (j < B),
//               [a, t] = Wf' h + bf;  s = softplus(a) + 1e-3;  y = s y + t;
//               logdet += sum log s;  y = y[:, perm_k]
//   log q = -0.5 |z|^2 - D/2 log(2 pi) + logdet - sum log theta_std
// with W' = W * mask and c' = (r - context_mean) / context_std.
#include <ATen/ATen.h>
#include <torch/nn/modules/batchnorm.h>

#include <sstream>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "ivpost/flows/maf.h"
#include "ivpost/inference/certificate_export_parts.h"

namespace ivpost::inference::export_detail {
namespace {

// What the module stores from the flow, per MADE; weights already masked.
struct MadeBuffers {
  at::Tensor input_weight, input_bias;                    // [H, D], [H]
  at::Tensor context_weight, context_bias;                // [H, C], [H]
  std::vector<at::Tensor> hidden_weights, hidden_biases;  // blocks x [H, H], [H]
  std::vector<at::Tensor> bn_scales, bn_shifts;           // blocks x [H] (batch norm only)
  at::Tensor output_weight, output_bias;                  // [2D, H], [2D]
};

// nflows' BatchNorm1d at the input of each block, in eval mode:
//   y = (h - running_mean) / sqrt(running_var + eps) * gamma + beta = h * scale + shift,
//   scale = gamma / sqrt(running_var + eps), shift = beta - running_mean * scale
// (the same two terms ATen's CPU batch_norm inference kernel forms).
std::pair<at::Tensor, at::Tensor> BatchNormAffine(const flows::MadeImpl& made, int64_t block,
                                                  const std::string& owner) {
  const std::string name = "batch_norm_" + std::to_string(block);
  for (const auto& child : made.named_children()) {
    if (child.key() != name) continue;
    const auto* bn = child.value()->as<torch::nn::BatchNorm1dImpl>();
    if (!bn) break;
    if (!bn->running_mean.defined() || !bn->running_var.defined()) {
      throw std::invalid_argument("ExportCertificateModule: " + owner + "." + name +
                                  " has no running statistics (track_running_stats off), so it has "
                                  "no eval-mode form to export");
    }
    const at::Tensor mean = bn->running_mean.detach().to(at::kCPU, at::kDouble);
    const at::Tensor var = bn->running_var.detach().to(at::kCPU, at::kDouble);
    const at::Tensor gamma =
        bn->weight.defined() ? bn->weight.detach().to(at::kCPU, at::kDouble) : at::ones_like(mean);
    const at::Tensor beta =
        bn->bias.defined() ? bn->bias.detach().to(at::kCPU, at::kDouble) : at::zeros_like(mean);
    const at::Tensor scale = gamma / at::sqrt(var + bn->options.eps());
    return {FloatCopy(scale, owner + "." + name + " scale"),
            FloatCopy(beta - mean * scale, owner + "." + name + " shift")};
  }
  throw std::invalid_argument("ExportCertificateModule: " + owner + " has no BatchNorm1d '" + name +
                              "'");
}

MadeBuffers ExtractMade(const flows::MadeImpl& made, int64_t blocks, bool batch_norm, int64_t k) {
  const std::string owner = "made_" + std::to_string(k);
  const flows::MadeTensors t = made.Tensors();
  const auto params = made.named_parameters(/*recurse=*/true);
  MadeBuffers b;
  b.input_weight = FloatCopy(t.input_weight * t.input_mask, owner + " input weight");
  b.input_bias = FloatCopy(t.input_bias, owner + " input bias");
  b.context_weight = FloatCopy(Named(params, "context.weight", owner), owner + " context weight");
  b.context_bias = FloatCopy(Named(params, "context.bias", owner), owner + " context bias");
  if (static_cast<int64_t>(t.hidden_weights.size()) != blocks) {
    throw std::invalid_argument("ExportCertificateModule: " + owner + " has " +
                                std::to_string(t.hidden_weights.size()) +
                                " hidden layers, the options say " + std::to_string(blocks));
  }
  for (int64_t j = 0; j < blocks; ++j) {
    const std::string layer = owner + " hidden_" + std::to_string(j);
    b.hidden_weights.push_back(
        FloatCopy(t.hidden_weights[j] * t.hidden_masks[j], layer + " weight"));
    b.hidden_biases.push_back(FloatCopy(t.hidden_biases[j], layer + " bias"));
    if (batch_norm) {
      auto [scale, shift] = BatchNormAffine(made, j, owner);
      b.bn_scales.push_back(scale);
      b.bn_shifts.push_back(shift);
    }
  }
  b.output_weight = FloatCopy(t.output_weight * t.output_mask, owner + " output weight");
  b.output_bias = FloatCopy(t.output_bias, owner + " output bias");
  return b;
}

void EmitMade(std::ostringstream& s, const Layout& l, int64_t k) {
  const std::string m = "self.made_" + std::to_string(k) + "_";
  s << "def _made_" << k << "(self, y: Tensor, context_term: Tensor) -> Tuple[Tensor, Tensor]:\n"
    << "    h = torch.tanh(torch.addmm(" << m << "input_bias, y, " << m
    << "input_weight.t()) + context_term)\n";
  for (int64_t j = 0; j < l.blocks; ++j) {
    const std::string hj = m + "hidden_" + std::to_string(j) + "_";
    if (l.batch_norm) {
      const std::string bj = m + "bn_" + std::to_string(j) + "_";
      s << "    h = h * " << bj << "scale + " << bj << "shift\n";
    }
    s << "    h = torch.tanh(torch.addmm(" << hj << "bias, h, " << hj << "weight.t()))\n";
  }
  s << "    out = torch.addmm(" << m << "output_bias, h, " << m << "output_weight.t())\n"
    << "    return out.narrow(1, 0, " << l.d << "), out.narrow(1, " << l.d << ", " << l.d
    << ")\n\n";
}

}  // namespace

// MAF's flow methods: _context_terms (one tanh context term per MADE),
// _forward (standardised theta -> z, with the log-determinant of the MADEs)
// and _inverse (z -> theta, the z-scoring and the box undone).
std::string MafFlowSource(const Layout& l) {
  const std::string d = std::to_string(l.d);
  std::ostringstream s;
  s << "def _context_terms(self, c: Tensor) -> List[Tensor]:\n"
       "    x = (c - self.context_mean) / self.context_std\n"
       "    return [";
  for (int64_t k = 0; k < l.k; ++k) {
    const std::string m = "self.made_" + std::to_string(k) + "_";
    s << (k ? ",\n            " : "") << "torch.tanh(torch.addmm(" << m << "context_bias, x, " << m
      << "context_weight.t()))";
  }
  s << "]\n\n";
  for (int64_t k = 0; k < l.k; ++k) EmitMade(s, l, k);

  s << "def _forward(self, y: Tensor, terms: List[Tensor]) -> Tuple[Tensor, Tensor]:\n"
       "    logdet = torch.zeros([y.size(0)], dtype=y.dtype, device=y.device)\n";
  for (int64_t k = 0; k < l.k; ++k) {
    s << "    a, t = self._made_" << k << "(y, terms[" << k
      << "])\n"
         "    s = torch.softplus(a) + "
      << FloatLiteral(flows::kScaleEpsilon)
      << "\n"
         "    y = s * y + t\n"
         "    logdet = logdet + torch.log(s).sum(1)\n"
         "    y = y.index_select(1, self.permutation_"
      << k << ")\n";
  }
  s << "    return y, logdet\n\n";

  // Noise -> data: output i of a MADE depends on inputs < i only, so D passes
  // invert one affine layer exactly (MafImpl::Inverse).
  s << "def _inverse(self, z: Tensor, terms: List[Tensor]) -> Tensor:\n"
       "    y = z\n";
  for (int64_t k = l.k - 1; k >= 0; --k) {
    s << "    target = y.index_select(1, self.inverse_permutation_" << k
      << ")\n"
         "    x = torch.zeros_like(target)\n"
         "    for i in range("
      << d
      << "):\n"
         "        a, t = self._made_"
      << k << "(x, terms[" << k
      << "])\n"
         "        x = (target - t) / (torch.softplus(a) + "
      << FloatLiteral(flows::kScaleEpsilon)
      << ")\n"
         "    y = x\n";
  }
  EmitToTheta(s, l);
  s << "    return y\n\n";

  return s.str();
}

// MAF's buffers: the z-scoring, per MADE the masked weights, biases and permutations.
void RegisterMaf(const flows::MafImpl& flow, const Layout& l, torch::jit::Module* m) {
  RegisterZScoring(flow.theta_mean(), flow.theta_std(), flow.context_mean(), flow.context_std(), m);
  const auto flow_buffers = flow.named_buffers(/*recurse=*/false);
  for (int64_t k = 0; k < l.k; ++k) {
    const std::string p = "made_" + std::to_string(k) + "_";
    const MadeBuffers b = ExtractMade(*flow.made(k), l.blocks, l.batch_norm, k);
    m->register_buffer(p + "input_weight", b.input_weight);
    m->register_buffer(p + "input_bias", b.input_bias);
    m->register_buffer(p + "context_weight", b.context_weight);
    m->register_buffer(p + "context_bias", b.context_bias);
    for (int64_t j = 0; j < l.blocks; ++j) {
      const std::string h = p + "hidden_" + std::to_string(j) + "_";
      m->register_buffer(h + "weight", b.hidden_weights[j]);
      m->register_buffer(h + "bias", b.hidden_biases[j]);
      if (l.batch_norm) {
        m->register_buffer(p + "bn_" + std::to_string(j) + "_scale", b.bn_scales[j]);
        m->register_buffer(p + "bn_" + std::to_string(j) + "_shift", b.bn_shifts[j]);
      }
    }
    m->register_buffer(p + "output_weight", b.output_weight);
    m->register_buffer(p + "output_bias", b.output_bias);
    const std::string perm = "permutation_" + std::to_string(k);
    const std::string inv = "inverse_permutation_" + std::to_string(k);
    const at::Tensor pk = CheckedPermutation(flow.permutation(k), l.d, perm);
    const at::Tensor ik = CheckedPermutation(Named(flow_buffers, inv, "the flow"), l.d, inv);
    if (!at::equal(pk.index_select(0, ik), at::arange(l.d, at::kLong))) {
      throw std::invalid_argument("ExportCertificateModule: " + inv + " does not invert " + perm);
    }
    m->register_buffer(perm, pk);
    m->register_buffer(inv, ik);
  }
}

}  // namespace ivpost::inference::export_detail
