#include "ivpost/inference/certificate_export.h"

#include <ATen/ATen.h>
#include <c10/util/Exception.h>
#include <torch/nn/modules/batchnorm.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <sstream>
#include <stdexcept>
#include <vector>

#include "ivpost/flows/mdn.h"
#include "ivpost/flows/spline.h"
#include "ivpost/io/verified_archive.h"
#include "ivpost/util/atomic_file.h"
#include "ivpost/util/shape_string.h"

namespace ivpost::inference {
namespace {

constexpr const char* kClassName = "IvpostCertificate";
/// Posterior::LogProb's default normaliser sample count (and sbi's).
constexpr int64_t kAcceptanceSamples = 10000;

// Philox4x32-10 (Salmon et al., SC'11): multipliers and Weyl key increments.
constexpr uint64_t kPhiloxM0 = 0xD2511F53ULL;
constexpr uint64_t kPhiloxM1 = 0xCD9E8D57ULL;
constexpr uint64_t kPhiloxW0 = 0x9E3779B9ULL;
constexpr uint64_t kPhiloxW1 = 0xBB67AE85ULL;
constexpr int kPhiloxRounds = 10;
// nflows LULinear: U_ii = softplus(u_i) + eps (the constant of flows/nsf.cc).
constexpr double kNsfLuEpsilon = 1e-3;

using util::ShapeString;

// A TorchScript float literal that reads back to exactly `v` (a literal
// without '.' or an exponent would be an int).
std::string FloatLiteral(double v) {
  char buf[40];
  std::snprintf(buf, sizeof(buf), "%.17g", v);
  std::string s = buf;
  if (s.find_first_of(".e") == std::string::npos) s += ".0";
  return s;
}

// What the module stores from the flow, per MADE; weights already masked.
struct MadeBuffers {
  at::Tensor input_weight, input_bias;                    // [H, D], [H]
  at::Tensor context_weight, context_bias;                // [H, C], [H]
  std::vector<at::Tensor> hidden_weights, hidden_biases;  // blocks x [H, H], [H]
  std::vector<at::Tensor> bn_scales, bn_shifts;           // blocks x [H] (batch norm only)
  at::Tensor output_weight, output_bias;                  // [2D, H], [2D]
};

// A detached, contiguous float32 CPU copy, checked finite.
at::Tensor FloatCopy(const at::Tensor& t, const std::string& name) {
  if (!t.defined())
    throw std::invalid_argument("ExportCertificateModule: " + name + " is undefined");
  at::Tensor copy = t.detach().to(at::kCPU, at::kFloat).contiguous().clone();
  if (!at::isfinite(copy).all().item<bool>()) {
    throw std::invalid_argument("ExportCertificateModule: " + name + " has non-finite values");
  }
  return copy;
}

at::Tensor Named(const torch::OrderedDict<std::string, at::Tensor>& dict, const std::string& key,
                 const std::string& owner) {
  const at::Tensor* t = dict.find(key);
  if (!t)
    throw std::invalid_argument("ExportCertificateModule: " + owner + " has no tensor '" + key +
                                "'");
  return *t;
}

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

at::Tensor CheckedPermutation(const at::Tensor& p, int64_t d, const std::string& name) {
  if (!p.defined() || p.dim() != 1 || p.size(0) != d) {
    throw std::invalid_argument("ExportCertificateModule: " + name + ": expected [" +
                                std::to_string(d) + "], got " +
                                (p.defined() ? ShapeString(p.sizes()) : "undefined"));
  }
  const at::Tensor copy = p.detach().to(at::kCPU, at::kLong).contiguous().clone();
  if (!at::equal(std::get<0>(copy.sort()), at::arange(d, at::kLong))) {
    throw std::invalid_argument("ExportCertificateModule: " + name +
                                " is not a permutation of 0.." + std::to_string(d - 1));
  }
  return copy;
}

// ---------------------------------------------------------------------------
// The TorchScript source. Shapes: D = features, C = context features,
// H = hidden, K = transforms, B = blocks. Everything mirrors flows/maf.cc and
// flows/made.cc term by term (see the comments there for the maths):
//   y = (theta - theta_mean) / theta_std
//   per MADE k: h = tanh(W0' y + b0 + tanh(Wc c' + bc)),
//               [h = h * bn_scale + bn_shift], h = tanh(Wj' h + bj) (j < B),
//               [a, t] = Wf' h + bf;  s = softplus(a) + 1e-3;  y = s y + t;
//               logdet += sum log s;  y = y[:, perm_k]
//   log q = -0.5 |z|^2 - D/2 log(2 pi) + logdet - sum log theta_std
// with W' = W * mask and c' = (r - context_mean) / context_std.
struct Layout {
  int64_t d, c, k, blocks;
  bool batch_norm;
  bool box_support;  // the flow's first map is the box logit (flows/maf.h)
  flows::FlowType type = flows::FlowType::kMaf;
  // NSF only (flows/nsf_options.h).
  int64_t hidden = 0, bins = 0, context_layers = 0;
  double tail_bound = 0.0;
  bool lu = false;  // an LU layer after each coupling layer (lu_linear and D >= 2)
  // MDN only (flows/mdn_options.h): mixture components.
  int64_t components = 0;
};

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
  s << "    y = y * self.theta_std + self.theta_mean\n";
  if (l.box_support) {
    s << "    lo = self.box_low.double()\n"
         "    y = (lo + (self.box_high.double() - lo) * torch.sigmoid(y.double())).float()\n";
  }
  s << "    return y\n\n";

  return s.str();
}

// NSF's flow methods, the same three as MAF's, mirroring flows/nsf.cc and
// flows/spline.cc (RationalQuadraticSplinePlain) op for op; see the comments
// there for the maths (Durkan et al. 2019, Sec. 3.1 and Appendix A):
//   _context_terms: [c'] (the z-scored context, shared by every layer);
//   _conditioner_k: nflows ResidualNet on [y_identity, c'] (D >= 2) or sbi's
//     context-only net on c' (D = 1), giving 3K - 1 values per transformed
//     dimension;
//   _spline: the rational-quadratic spline with identity tails outside +-B;
//   _forward: per layer k, the coupling spline, then the LU layer
//     y = L U y + bias (log|det| = the buffer lu_logdet_k);
//   _inverse: per layer backwards, two triangular solves, the inverse spline.
std::string NsfFlowSource(const Layout& l) {
  const std::string d = std::to_string(l.d), c = std::to_string(l.c);
  const std::string kb = std::to_string(l.bins), km1 = std::to_string(l.bins - 1);
  const std::string b = FloatLiteral(l.tail_bound), nb = FloatLiteral(-l.tail_bound);
  // nflows divides the width and height logits by sqrt(hidden) (nsf.cc Coupling).
  const std::string scale = FloatLiteral(1.0 / std::sqrt(static_cast<double>(l.hidden)));
  std::ostringstream s;
  s << "def _context_terms(self, c: Tensor) -> List[Tensor]:\n"
       "    return [(c - self.context_mean) / self.context_std]\n\n";
  // Knots() of spline.cc: -B, 2B cumsum(m + (1 - m K) softmax(u)) - B, B.
  s << "def _knots(self, u: Tensor, min_size: float) -> Tensor:\n"
       "    sizes = torch.softmax(u, -1) * (1.0 - min_size * "
    << kb
    << ") + min_size\n"
       "    interior = torch.cumsum(sizes, -1).narrow(-1, 0, "
    << km1 << ") * (2.0 * " << b << ") - " << b
    << "\n"
       "    shape = list(sizes.shape)\n"
       "    shape[-1] = 1\n"
       "    return torch.cat([torch.full(shape, "
    << nb << ", dtype=sizes.dtype, device=sizes.device), interior, torch.full(shape, " << b
    << ", dtype=sizes.dtype, device=sizes.device)], -1)\n\n";
  // `reverse`, not `inverse`: TorchScript's lexer reads "not inverse" as the operator "not in".
  s << "def _spline(self, inputs: Tensor, uw: Tensor, uh: Tensor, ud: Tensor, reverse: bool) -> "
       "Tuple[Tensor, Tensor]:\n"
       "    inside = (inputs >= "
    << nb << ") & (inputs <= " << b
    << ")\n"
       "    v = torch.where(inside, inputs, torch.zeros_like(inputs))\n"
       "    x_knots = self._knots(uw, "
    << FloatLiteral(flows::kMinBinWidth)
    << ")\n"
       "    y_knots = self._knots(uh, "
    << FloatLiteral(flows::kMinBinHeight)
    << ")\n"
       "    widths = x_knots.narrow(-1, 1, "
    << kb << ") - x_knots.narrow(-1, 0, " << kb
    << ")\n"
       "    heights = y_knots.narrow(-1, 1, "
    << kb << ") - y_knots.narrow(-1, 0, " << kb
    << ")\n"
       "    shape = list(ud.shape)\n"
       "    shape[-1] = 1\n"
       "    one = torch.ones(shape, dtype=ud.dtype, device=ud.device)\n"
       "    derivatives = torch.cat([one, torch.softplus(ud) + "
    << FloatLiteral(flows::kMinDerivative)
    << ", one], -1)\n"
       "    knots = x_knots\n"
       "    if reverse:\n"
       "        knots = y_knots\n"
       "    bin = (v.unsqueeze(-1) >= knots.narrow(-1, 1, "
    << km1 << ")).sum(-1).clamp(0, " << km1
    << ").unsqueeze(-1)\n"
       "    x_k = x_knots.gather(-1, bin).squeeze(-1)\n"
       "    w_k = widths.gather(-1, bin).squeeze(-1)\n"
       "    y_k = y_knots.gather(-1, bin).squeeze(-1)\n"
       "    h_k = heights.gather(-1, bin).squeeze(-1)\n"
       "    d_k = derivatives.gather(-1, bin).squeeze(-1)\n"
       "    d_k1 = derivatives.gather(-1, bin + 1).squeeze(-1)\n"
       "    s_k = h_k / w_k\n"
       "    curvature = d_k1 + d_k - 2.0 * s_k\n"
       "    if not reverse:\n"
       "        xi = ((v - x_k) / w_k).clamp(0.0, 1.0)\n"
       "        xi_1m = xi * (1.0 - xi)\n"
       "        outputs = y_k + h_k * (s_k * xi.pow(2) + d_k * xi_1m) / (s_k + curvature * "
       "xi_1m)\n"
       "    else:\n"
       "        dy = v - y_k\n"
       "        qa = h_k * (s_k - d_k) + dy * curvature\n"
       "        qb = h_k * d_k - dy * curvature\n"
       "        qc = -s_k * dy\n"
       "        root = torch.sqrt((qb.pow(2) - 4.0 * qa * qc).clamp_min(0.0))\n"
       "        nonnegative = qb >= 0.0\n"
       "        small_den = torch.where(nonnegative, -qb - root, -torch.ones_like(qb))\n"
       "        large_den = torch.where(nonnegative, torch.ones_like(qa), 2.0 * qa)\n"
       "        xi = torch.where(nonnegative, 2.0 * qc / small_den, (-qb + root) / "
       "large_den).clamp(0.0, 1.0)\n"
       "        outputs = x_k + xi * w_k\n"
       "    xi_1m = xi * (1.0 - xi)\n"
       "    numerator = s_k.pow(2) * (d_k1 * xi.pow(2) + 2.0 * s_k * xi_1m + d_k * (1.0 - "
       "xi).pow(2))\n"
       "    denominator = s_k + curvature * xi_1m\n"
       "    logdet = torch.log(numerator) - 2.0 * torch.log(denominator)\n"
       "    if reverse:\n"
       "        logdet = -logdet\n"
       "    return torch.where(inside, outputs, inputs), torch.where(inside, logdet, "
       "torch.zeros_like(logdet))\n\n";
  const bool context_only = l.d == 1;
  for (int64_t k = 0; k < l.k; ++k) {
    const std::string n = "self.nsf_" + std::to_string(k) + "_";
    s << "def _conditioner_" << k << "(self, y: Tensor, cs: Tensor) -> Tensor:\n";
    if (context_only) {
      s << "    h = torch.relu(torch.addmm(" << n << "input_bias, cs, " << n
        << "input_weight.t()))\n";
      for (int64_t j = 0; j < l.context_layers; ++j) {
        const std::string hj = n + "hidden_" + std::to_string(j) + "_";
        s << "    h = torch.relu(torch.addmm(" << hj << "bias, h, " << hj << "weight.t()))\n";
      }
    } else {
      s << "    h = torch.addmm(" << n << "input_bias, torch.cat([y.index_select(1, " << n
        << "identity), cs], 1), " << n << "input_weight.t())\n";
      for (int64_t j = 0; j < l.blocks; ++j) {
        const std::string bj = n + "block_" + std::to_string(j) + "_";
        s << "    t = torch.addmm(" << bj << "second_bias, torch.relu(torch.addmm(" << bj
          << "first_bias, torch.relu(h), " << bj << "first_weight.t())), " << bj
          << "second_weight.t())\n"
          << "    h = h + t * torch.sigmoid(torch.addmm(" << bj << "gate_bias, cs, " << bj
          << "gate_weight.t()))\n";
      }
    }
    s << "    return torch.addmm(" << n << "output_bias, h, " << n << "output_weight.t())\n\n";
    s << "def _coupling_" << k
      << "(self, y: Tensor, cs: Tensor, reverse: bool) -> Tuple[Tensor, Tensor]:\n"
         "    transformed = "
      << n
      << "transform\n"
         "    p = self._conditioner_"
      << k << "(y, cs).view([y.size(0), transformed.size(0), " << 3 * l.bins - 1
      << "])\n"
         "    out, logdet = self._spline(y.index_select(1, transformed), p.narrow(2, 0, "
      << kb << ") * " << scale << ", p.narrow(2, " << kb << ", " << kb << ") * " << scale
      << ", p.narrow(2, " << 2 * l.bins << ", " << km1
      << "), reverse)\n"
         "    return y.index_copy(1, transformed, out), logdet.sum(1)\n\n";
  }
  s << "def _forward(self, y: Tensor, terms: List[Tensor]) -> Tuple[Tensor, Tensor]:\n"
       "    cs = terms[0].expand([y.size(0), "
    << c
    << "])\n"
       "    logdet = torch.zeros([y.size(0)], dtype=y.dtype, device=y.device)\n";
  for (int64_t k = 0; k < l.k; ++k) {
    const std::string n = "self.nsf_" + std::to_string(k) + "_";
    s << "    y, ld = self._coupling_" << k
      << "(y, cs, False)\n"
         "    logdet = logdet + ld\n";
    if (l.lu) {
      s << "    y = torch.addmm(" << n << "lu_bias, torch.matmul(y, " << n << "lu_upper.t()), " << n
        << "lu_lower.t())\n"
        << "    logdet = logdet + " << n << "lu_logdet\n";
    }
  }
  s << "    return y, logdet\n\n";
  s << "def _inverse(self, z: Tensor, terms: List[Tensor]) -> Tensor:\n"
       "    cs = terms[0].expand([z.size(0), "
    << c
    << "])\n"
       "    y = z\n";
  for (int64_t k = l.k - 1; k >= 0; --k) {
    const std::string n = "self.nsf_" + std::to_string(k) + "_";
    if (l.lu) {
      // y - bias = x U^T L^T: two triangular solves from the right (NsfImpl::Inverse).
      s << "    w = torch.linalg_solve_triangular(" << n << "lu_lower.t(), y - " << n
        << "lu_bias, upper=True, left=False, unitriangular=True)\n"
        << "    y = torch.linalg_solve_triangular(" << n
        << "lu_upper.t(), w, upper=False, left=False, unitriangular=False)\n";
    }
    s << "    y = self._coupling_" << k << "(y, cs, True)[0]\n";
  }
  s << "    y = y * self.theta_std + self.theta_mean\n";
  if (l.box_support) {
    s << "    lo = self.box_low.double()\n"
         "    y = (lo + (self.box_high.double() - lo) * torch.sigmoid(y.double())).float()\n";
  }
  s << "    return y\n\n";
  return s.str();
}

// The MDN's methods (flows/mdn.cc, MixtureStandardized and MixtureLogProb,
// op for op; see mdn.h for the maths). A mixture is no bijection, so instead
// of _forward / _inverse it has:
//   _context_terms: the mixture of each context row, [log weights [R, K],
//     means [R, K, D], precision factors A [R, K, D, D] (upper triangular),
//     sum_i log A_ii [R, K]];
//   _log_density: log q_y(y) of standardised rows y, the logsumexp over the
//     components of log w_k + log N(y; mu_k, (A_k^T A_k)^-1);
//   _draw: the component k from a uniform (the inverse of the weights' CDF),
//     then y = mu_k + A_k^-1 e by a triangular solve, e the normals, and the
//     z-scoring and the box undone.
std::string MdnSource(const Layout& l) {
  const std::string d = std::to_string(l.d), k = std::to_string(l.components);
  auto linear = [](const std::string& layer, const std::string& x) {
    return "torch.addmm(self.mdn_" + layer + "_bias, " + x + ", self.mdn_" + layer + "_weight.t())";
  };
  std::ostringstream s;
  s << "def _context_terms(self, c: Tensor) -> List[Tensor]:\n"
       "    x = (c - self.context_mean) / self.context_std\n"
       "    h = torch.relu("
    << linear("hidden_first", "x") << ")\n"
    << "    h = torch.relu(" << linear("hidden_second", "h") << ")\n"
    << "    n = h.size(0)\n"
    << "    log_weights = torch.log_softmax(" << linear("logits", "h") << ", 1)\n"
    << "    means = " << linear("means", "h") << ".view([n, " << k << ", " << d << "])\n"
    << "    diagonal = torch.softplus(" << linear("diagonal", "h") << ").view([n, " << k << ", "
    << d << "]) + " << FloatLiteral(flows::kMdnMinDiagonal) << "\n"
    << "    log_diagonal = torch.log(diagonal).sum(2)\n"
    << "    entries = diagonal\n";
  if (l.d > 1) {
    s << "    entries = torch.cat([diagonal, " << linear("upper", "h") << ".view([n, " << k << ", "
      << l.d * (l.d - 1) / 2 << "])], 2)\n";
  }
  s << "    factors = torch.zeros([n, " << k << ", " << l.d * l.d
    << "], dtype=entries.dtype, device=entries.device).index_copy(2, self.mdn_factor_index, "
       "entries).view([n, "
    << k << ", " << d << ", " << d << "])\n"
    << "    return [log_weights, means, factors, log_diagonal]\n\n";
  constexpr double kHalfLog2Pi = 0.91893853320467274178;
  s << "def _log_density(self, y: Tensor, terms: List[Tensor]) -> Tensor:\n"
       "    diff = y.unsqueeze(1) - terms[1]\n"
       "    whitened = torch.matmul(terms[2], diff.unsqueeze(3)).squeeze(3)\n"
       "    log_normal = terms[3] - "
    << FloatLiteral(static_cast<double>(l.d) * kHalfLog2Pi)
    << " - 0.5 * whitened.pow(2).sum(2)\n"
       "    return torch.logsumexp(terms[0] + log_normal, 1)\n\n";
  // Seeded: one 53-bit uniform per row from Philox stream `stream + 2` (the
  // normals use `stream`; the counters of the two streams never meet).
  s << "def _uniform(self, rows: int, seed: int, block: int, stream: int) -> Tensor:\n"
       "    if seed < 0:\n"
       "        return torch.rand([rows]).double()\n"
       "    b = torch.arange(block, block + rows)\n"
       "    x0, x1, x2, x3 = self._philox(b & 4294967295, b >> 32, torch.full_like(b, stream), "
       "torch.zeros_like(b), seed & 4294967295, (seed >> 32) & 4294967295)\n"
       "    return ((x0 >> 5) * 67108864 + (x1 >> 6)).double() * 1.1102230246251565e-16\n\n";
  s << "def _draw(self, rows: int, seed: int, block: int, stream: int, terms: List[Tensor]) -> "
       "Tuple[Tensor, int]:\n"
       "    u = self._uniform(rows, seed, block, stream + 2)\n"
       "    e, next_block = self._normal(rows, seed, block, stream)\n"
       "    cumulative = torch.cumsum(torch.exp(terms[0][0].double()), 0)\n"
       "    target = (u.to(cumulative.device) * cumulative[-1]).contiguous()\n"
       "    pick = torch.searchsorted(cumulative, target, right=True).clamp(0, "
    << l.components - 1 << ")\n"
    << "    factors = terms[2][0].index_select(0, pick)\n"
       "    offset = torch.linalg_solve_triangular(factors, e.unsqueeze(2), upper=True)"
       ".squeeze(2)\n"
       "    y = terms[1][0].index_select(0, pick) + offset\n"
       "    y = y * self.theta_std + self.theta_mean\n";
  if (l.box_support) {
    s << "    lo = self.box_low.double()\n"
         "    y = (lo + (self.box_high.double() - lo) * torch.sigmoid(y.double())).float()\n";
  }
  s << "    return y, max(next_block, block + rows)\n\n";
  return s.str();
}

std::string ModuleSource(const Layout& l) {
  const std::string d = std::to_string(l.d), c = std::to_string(l.c);
  constexpr const char* kMask32 = "4294967295";
  std::ostringstream s;

  // --- input checks -------------------------------------------------------
  s << "def _theta(self, theta: Tensor) -> Tensor:\n"
       "    t = theta\n"
       "    if t.dim() == 1:\n"
       "        t = t.unsqueeze(0)\n"
       "    assert t.dim() == 2 and t.size(1) == "
    << d
    << ", "
       "\"theta: expected [N, "
    << d << "] or [" << d
    << "], got {}\".format(theta.shape)\n"
       "    return t.to(self.theta_mean.device).float()\n\n";
  s << "def _context(self, r: Tensor, rows: int) -> Tensor:\n"
       "    c = r\n"
       "    if c.dim() == 1:\n"
       "        c = c.unsqueeze(0)\n"
       "    ok = c.dim() == 2 and c.size(1) == "
    << c
    << " and (c.size(0) == 1 or c.size(0) == rows)\n"
       "    if rows == 1:\n"
       "        assert ok, \"r: expected ["
    << c << "] or [1, " << c
    << "] (one context), got {}\".format(r.shape)\n"
       "    else:\n"
       "        assert ok, \"r: expected ["
    << c << "], [1, " << c << "] or [{}, " << c
    << "] "
       "(one row per theta row), got {}\".format(rows, r.shape)\n"
       "    return c.to(self.theta_mean.device).float()\n\n";
  s << "def _inside(self, theta: Tensor) -> Tensor:\n"
       "    return ((theta >= self.box_low) & (theta <= self.box_high)).all(1)\n\n";

  // --- the flow -------------------------------------------------------------
  // Box support (MafImpl::ToUnbounded): theta -> theta' = logit(u), in double,
  // with its log-determinant; rows outside the box get u = 1/2 here and -inf
  // from log_prob's _inside.
  if (l.box_support) {
    s << "def _to_unbounded(self, th: Tensor) -> Tuple[Tensor, Tensor]:\n"
         "    lo = self.box_low.double()\n"
         "    width = self.box_high.double() - lo\n"
         "    u = (th.double() - lo) / width\n"
         "    inside = ((u >= 0.0) & (u <= 1.0)).all(1)\n"
         "    u = torch.where(inside.unsqueeze(1), u, torch.full_like(u, 0.5)).clamp("
      << FloatLiteral(flows::kSupportEpsilon) << ", " << FloatLiteral(1.0 - flows::kSupportEpsilon)
      << ")\n"
         "    log_u = torch.log(u)\n"
         "    log_1mu = torch.log1p(-u)\n"
         "    logdet = (-torch.log(width) - log_u - log_1mu).sum(1)\n"
         "    return (log_u - log_1mu).float(), logdet.float()\n\n";
  }
  if (l.type == flows::FlowType::kMdn) {
    s << MdnSource(l);
  } else {
    s << (l.type == flows::FlowType::kNsf ? NsfFlowSource(l) : MafFlowSource(l));
    // A flow's draw: its normals, through the inverse.
    s << "def _draw(self, rows: int, seed: int, block: int, stream: int, terms: List[Tensor]) -> "
         "Tuple[Tensor, int]:\n"
         "    z, next_block = self._normal(rows, seed, block, stream)\n"
         "    return self._inverse(z, terms), next_block\n\n";
  }

  // --- densities ------------------------------------------------------------
  constexpr double kHalfLog2Pi = 0.91893853320467274178;
  s << "def log_prob(self, theta: Tensor, r: Tensor) -> Tensor:\n"
       "    th = self._theta(theta)\n"
       "    c = self._context(r, th.size(0))\n"
    << (l.box_support ? "    y, support_logdet = self._to_unbounded(th)\n" : "    y = th\n")
    << (l.type == flows::FlowType::kMdn
            ? "    lp = self._log_density((y - self.theta_mean) / self.theta_std, "
              "self._context_terms(c)) - torch.log(self.theta_std).sum()\n" +
                  std::string(l.box_support ? "    lp = lp + support_logdet\n" : "")
            : "    z, logdet = self._forward((y - self.theta_mean) / self.theta_std, "
              "self._context_terms(c))\n"
              "    logdet = logdet - torch.log(self.theta_std).sum()\n" +
                  std::string(l.box_support ? "    logdet = logdet + support_logdet\n" : "") +
                  "    lp = -0.5 * z.pow(2).sum(1) - " +
                  FloatLiteral(static_cast<double>(l.d) * kHalfLog2Pi) + " + logdet\n")
    << ""
       "    return torch.where(self._inside(th), lp, torch.full_like(lp, -float(\"inf\")))\n\n";
  s << "def forward(self, theta: Tensor, r: Tensor) -> Tensor:\n"
       "    return self.log_prob(theta, r)\n\n";

  // --- random numbers -------------------------------------------------------
  // Philox4x32-10 on int64 tensors holding uint32 words. mulhilo(a, b) = the
  // high and low words of a * b without int64 overflow: with b = bh 2^16 + bl,
  // a * b = p2 2^16 + p1 (p1 = a bl, p2 = a bh < 2^48) = (p2 >> 16) 2^32 + s,
  // s = (p2 & 0xffff) 2^16 + p1 < 2^49.
  s << "def _mulhilo(self, a: int, b: Tensor) -> Tuple[Tensor, Tensor]:\n"
       "    p1 = (b & 65535) * a\n"
       "    p2 = (b >> 16) * a\n"
       "    s = ((p2 & 65535) << 16) + p1\n"
       "    return (p2 >> 16) + (s >> 32), s & "
    << kMask32 << "\n\n";
  s << "def _philox(self, c0: Tensor, c1: Tensor, c2: Tensor, c3: Tensor, k0: int, k1: int) -> "
       "Tuple[Tensor, Tensor, Tensor, Tensor]:\n"
       "    for i in range("
    << kPhiloxRounds
    << "):\n"
       "        if i > 0:\n"
       "            k0 = (k0 + "
    << kPhiloxW0 << ") & " << kMask32
    << "\n"
       "            k1 = (k1 + "
    << kPhiloxW1 << ") & " << kMask32
    << "\n"
       "        hi0, lo0 = self._mulhilo("
    << kPhiloxM0
    << ", c0)\n"
       "        hi1, lo1 = self._mulhilo("
    << kPhiloxM1
    << ", c2)\n"
       "        c0, c1, c2, c3 = hi1 ^ c1 ^ k0, lo1, hi0 ^ c3 ^ k1, lo0\n"
       "    return c0, c1, c2, c3\n\n";
  // rows x D standard normals. seed >= 0: Philox block b (counter words
  // b_lo, b_hi, stream, 0; key = the seed's two words) gives two doubles of
  // 53 bits, u1 in (0, 1] and u2 in [0, 1), and Box-Muller turns them into
  // normal 2b and 2b + 1 (row-major over [rows, D]). Returns the next block.
  s << "def _normal(self, rows: int, seed: int, block: int, stream: int) -> Tuple[Tensor, int]:\n"
       "    if seed < 0:\n"
       "        return torch.randn([rows, "
    << d
    << "], device=self.theta_mean.device), block\n"
       "    count = rows * "
    << d
    << "\n"
       "    blocks = (count + 1) // 2\n"
       "    b = torch.arange(block, block + blocks)\n"  // int arguments: int64
       "    x0, x1, x2, x3 = self._philox(b & "
    << kMask32
    << ", b >> 32, torch.full_like(b, stream), "
       "torch.zeros_like(b), seed & "
    << kMask32 << ", (seed >> 32) & " << kMask32
    << ")\n"
       "    u1 = 1.0 - ((x0 >> 5) * 67108864 + (x1 >> 6)).double() * 1.1102230246251565e-16\n"
       "    u2 = ((x2 >> 5) * 67108864 + (x3 >> 6)).double() * 1.1102230246251565e-16\n"
       "    radius = torch.sqrt(-2.0 * torch.log(u1))\n"
       "    angle = 6.283185307179586 * u2\n"
       "    normals = torch.stack([radius * torch.cos(angle), radius * torch.sin(angle)], "
       "1).reshape([-1])\n"
       "    z = normals.narrow(0, 0, count).reshape([rows, "
    << d
    << "]).float()\n"
       "    return z.to(self.theta_mean.device), block + blocks\n\n";

  // --- sampling -------------------------------------------------------------
  // Posterior::Sample: flow draws in batches, keep those inside the box; the
  // first batch is min(n, max_batch), later ones min(max_batch,
  // max(1.5 remaining / acceptance, 100)) (sbi's accept_reject_sample).
  s << "def sample(self, n: int, r: Tensor, seed: int = -1, max_proposals: int = -1) -> Tensor:\n"
       "    assert n >= 0, \"sample: n must be >= 0, got {}\".format(n)\n"
       "    limit = self.max_proposals\n"
       "    if max_proposals > 0:\n"
       "        limit = max_proposals\n"
       "    c = self._context(r.detach(), 1)\n"
       "    terms = self._context_terms(c)\n"
       "    accepted: List[Tensor] = []\n"
       "    have = 0\n"
       "    proposed = 0\n"
       "    kept = 0\n"
       "    block = 0\n"
       "    warned = False\n"
       "    batch = min(n, self.max_batch)\n"
       "    while have < n:\n"
       "        draws, block = self._draw(batch, seed, block, 0, terms)\n"
       "        good = draws[self._inside(draws)]\n"
       "        proposed += batch\n"
       "        kept += good.size(0)\n"
       "        take = min(good.size(0), n - have)\n"
       "        if take > 0:\n"
       "            accepted.append(good.narrow(0, 0, take))\n"
       "            have += take\n"
       "        acceptance = float(kept) / float(proposed)\n"
       "        if not warned and acceptance < self.warn_acceptance and proposed >= 1000:\n"
       "            torch.warn(\"IvpostCertificate.sample: only {} of {} flow samples lie inside "
       "the prior "
       "box (leakage); sampling may be slow\".format(kept, proposed))\n"
       "            warned = True\n"
       "        if have < n:\n"
       "            if proposed >= limit:\n"
       "                values: List[float] = c.flatten().tolist()\n"
       "                assert False, \"sample: gave up for r = {}: {} of {} samples after {} flow "
       "draws "
       "({} inside the prior box); the posterior has leaked out of the prior support\""
       ".format(values, have, n, proposed, kept)\n"
       "            remaining = float(n - have)\n"
       "            batch = int(min(float(self.max_batch), max(1.5 * remaining / max(acceptance, "
       "1e-12), 100.0)))\n"
       "    if have == 0:\n"
       "        return torch.empty([0, "
    << d
    << "], device=self.theta_mean.device)\n"
       "    return torch.cat(accepted)\n\n";

  // Fraction of flow draws inside the box (the leakage normaliser Z of
  // Posterior::Acceptance), from num_samples draws of stream 1.
  s << "def acceptance(self, r: Tensor, num_samples: int = " << kAcceptanceSamples
    << ", seed: int = 0) -> float:\n"
       "    assert num_samples > 0, \"acceptance: num_samples must be > 0, got "
       "{}\".format(num_samples)\n"
       "    terms = self._context_terms(self._context(r.detach(), 1))\n"
       "    inside = 0\n"
       "    done = 0\n"
       "    block = 0\n"
       "    while done < num_samples:\n"
       "        rows = min(self.max_batch, num_samples - done)\n"
       "        draws, block = self._draw(rows, seed, block, 1, terms)\n"
       "        inside += int(self._inside(draws).sum())\n"
       "        done += rows\n"
       "    return float(inside) / float(num_samples)\n\n";
  s << "def log_prob_normalized(self, theta: Tensor, r: Tensor, num_samples: int = "
    << kAcceptanceSamples
    << ", seed: int = 0) -> Tensor:\n"
       "    acc = self.acceptance(r, num_samples, seed)\n"
       "    values: List[float] = r.detach().float().flatten().tolist()\n"
       "    assert acc > 0.0, \"log_prob_normalized: no flow sample of {} lies inside the prior "
       "box for r = {}; "
       "the normaliser is undefined\".format(num_samples, values)\n"
       "    return self.log_prob(theta, r) - float(torch.log(torch.zeros([1]).double() + acc))\n\n";

  // --- metadata getters -----------------------------------------------------
  s << "def parameter_names(self) -> List[str]:\n"
       "    return list(self.names)\n\n"
       "def bounds(self) -> Tuple[Tensor, Tensor]:\n"
       "    return self.box_low.clone(), self.box_high.clone()\n\n"
       "def condition(self) -> Tensor:\n"
       "    return self.r_star_tensor.clone()\n";
  return s.str();
}

// One line from a torch exception (the raised message of a TorchScript error).
std::string OneLine(const std::exception& e) {
  const auto* c10_error = dynamic_cast<const c10::Error*>(&e);
  std::istringstream in(c10_error ? c10_error->what_without_backtrace() : e.what());
  std::string first, line;
  while (std::getline(in, line)) {
    if (first.empty() && line.find_first_not_of(" \t") != std::string::npos) first = line;
  }
  return first.empty() ? "unknown error" : first;
}

c10::List<double> DoubleList(const std::vector<double>& v) { return c10::List<double>(v); }

c10::List<std::string> StringList(const std::vector<std::string>& v) {
  return c10::List<std::string>(v);
}

// MAF's buffers: the z-scoring, per MADE the masked weights, biases and permutations.
void RegisterMaf(const flows::MafImpl& flow, const Layout& l, torch::jit::Module* m) {
  m->register_buffer("theta_mean", FloatCopy(flow.theta_mean(), "theta_mean"));
  m->register_buffer("theta_std", FloatCopy(flow.theta_std(), "theta_std"));
  m->register_buffer("context_mean", FloatCopy(flow.context_mean(), "context_mean"));
  m->register_buffer("context_std", FloatCopy(flow.context_std(), "context_std"));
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

// NSF's buffers: the z-scoring; per layer k the dimensions it transforms and
// conditions on, the conditioner's weights and biases as NsfImpl names them,
// and for the LU layer L and U formed as NsfImpl::LowerUpper forms them, the
// bias and the constant log|det| = sum log U_ii.
void RegisterNsf(const flows::NsfImpl& flow, const Layout& l, torch::jit::Module* m) {
  m->register_buffer("theta_mean", FloatCopy(flow.theta_mean(), "theta_mean"));
  m->register_buffer("theta_std", FloatCopy(flow.theta_std(), "theta_std"));
  m->register_buffer("context_mean", FloatCopy(flow.context_mean(), "context_mean"));
  m->register_buffer("context_std", FloatCopy(flow.context_std(), "context_std"));
  const auto flow_buffers = flow.named_buffers(/*recurse=*/false);
  const auto flow_params = flow.named_parameters(/*recurse=*/false);
  for (int64_t k = 0; k < l.k; ++k) {
    const std::string index = std::to_string(k), p = "nsf_" + index + "_";
    const std::string owner = "conditioner_" + index;
    m->register_buffer(p + "transform",
                       Named(flow_buffers, "transform_features_" + index, "the flow")
                           .detach()
                           .to(at::kCPU, at::kLong)
                           .contiguous()
                           .clone());
    if (l.d > 1) {
      m->register_buffer(p + "identity",
                         Named(flow_buffers, "identity_features_" + index, "the flow")
                             .detach()
                             .to(at::kCPU, at::kLong)
                             .contiguous()
                             .clone());
    }
    const auto params = flow.conditioner(k)->named_parameters(/*recurse=*/true);
    auto linear = [&](const std::string& name, const std::string& buffer) {
      for (const char* part : {"weight", "bias"}) {
        m->register_buffer(
            p + buffer + "_" + part,
            FloatCopy(Named(params, name + "." + part, owner), owner + " " + name + " " + part));
      }
    };
    linear("input", "input");
    if (l.d > 1) {
      for (int64_t j = 0; j < l.blocks; ++j) {
        const std::string bj = "block_" + std::to_string(j);
        linear(bj + "_first", bj + "_first");
        linear(bj + "_second", bj + "_second");
        linear(bj + "_gate", bj + "_gate");
      }
    } else {
      for (int64_t j = 0; j < l.context_layers; ++j) {
        linear("hidden_" + std::to_string(j), "hidden_" + std::to_string(j));
      }
    }
    linear("output", "output");
    if (l.lu) {
      torch::NoGradGuard no_grad;
      const at::Tensor lower = Named(flow_params, "lu_lower_" + index, "the flow");
      const at::Tensor upper = Named(flow_params, "lu_upper_" + index, "the flow");
      const at::Tensor diag = Named(flow_params, "lu_diag_" + index, "the flow");
      const at::Tensor u_diag = at::softplus(diag) + kNsfLuEpsilon;
      m->register_buffer(
          p + "lu_lower",
          FloatCopy(at::tril(lower, -1) + at::eye(l.d, lower.options()), "lu_lower_" + index));
      m->register_buffer(p + "lu_upper",
                         FloatCopy(at::triu(upper, 1) + at::diag(u_diag), "lu_upper_" + index));
      m->register_buffer(
          p + "lu_bias",
          FloatCopy(Named(flow_params, "lu_bias_" + index, "the flow"), "lu_bias_" + index));
      m->register_buffer(p + "lu_logdet", FloatCopy(at::log(u_diag).sum(), "lu_diag_" + index));
    }
  }
}

// The MDN's buffers: the z-scoring, the six Linear layers as MdnImpl names
// them ("mdn_<layer>_weight" / "_bias"; no "upper" for D = 1), and the flat
// positions of A's diagonal and strictly upper entries (MdnImpl::reset).
void RegisterMdn(const flows::MdnImpl& mdn, const Layout& l, torch::jit::Module* m) {
  m->register_buffer("theta_mean", FloatCopy(mdn.theta_mean(), "theta_mean"));
  m->register_buffer("theta_std", FloatCopy(mdn.theta_std(), "theta_std"));
  m->register_buffer("context_mean", FloatCopy(mdn.context_mean(), "context_mean"));
  m->register_buffer("context_std", FloatCopy(mdn.context_std(), "context_std"));
  const auto params = mdn.named_parameters(/*recurse=*/true);
  std::vector<std::string> layers = {"hidden_first", "hidden_second", "logits", "means",
                                     "diagonal"};
  if (l.d > 1) layers.push_back("upper");
  for (const std::string& layer : layers) {
    for (const char* part : {"weight", "bias"}) {
      const std::string key = layer + "." + part;
      m->register_buffer("mdn_" + layer + "_" + part,
                         FloatCopy(Named(params, key, "the MDN"), key));
    }
  }
  std::vector<int64_t> index;
  for (int64_t i = 0; i < l.d; ++i) index.push_back(i * l.d + i);
  for (int64_t i = 0; i < l.d; ++i) {
    for (int64_t j = i + 1; j < l.d; ++j) index.push_back(i * l.d + j);
  }
  m->register_buffer("mdn_factor_index", at::tensor(index, at::kLong));
}

}  // namespace

torch::jit::Module ExportCertificateModule(const Certificate& cert) {
  const flows::Flow estimator = cert.estimator();
  if (!estimator)
    throw std::invalid_argument("ExportCertificateModule: the certificate has no flow");
  const flows::FlowType type = estimator->type();
  Layout l{};
  std::vector<double> support_low, support_high;
  switch (type) {
    case flows::FlowType::kMaf: {
      const flows::MafOptions& o = cert.flow->options();
      l = Layout{o.features(), o.context_features(), o.transforms(),
                 o.blocks(),   o.batch_norm(),       o.bounded()};
      l.hidden = o.hidden();
      support_low = o.support_low();
      support_high = o.support_high();
      break;
    }
    case flows::FlowType::kNsf: {
      const flows::NsfOptions& o = cert.nsf->options();
      l = Layout{o.features(), o.context_features(), o.transforms(), o.blocks(),
                 false,        o.bounded()};
      l.hidden = o.hidden();
      l.bins = o.bins();
      l.context_layers = o.context_layers();
      l.tail_bound = o.tail_bound();
      l.lu = o.lu_linear() && o.features() > 1;
      support_low = o.support_low();
      support_high = o.support_high();
      break;
    }
    case flows::FlowType::kMdn: {
      const flows::MdnOptions& o = cert.mdn->options();
      // A mixture: no transforms, no blocks.
      l = Layout{o.features(), o.context_features(), 0, 0, false, o.bounded()};
      l.hidden = o.hidden();
      l.components = o.components();
      support_low = o.support_low();
      support_high = o.support_high();
      break;
    }
  }
  l.type = type;
  if (l.d != cert.space.dim()) {
    throw std::invalid_argument("ExportCertificateModule: the flow has " + std::to_string(l.d) +
                                " features but the certificate " +
                                std::to_string(cert.space.dim()) + " parameters");
  }
  if (l.c != static_cast<int64_t>(cert.condition.size())) {
    throw std::invalid_argument("ExportCertificateModule: the flow takes " + std::to_string(l.c) +
                                " context values but r* has " +
                                std::to_string(cert.condition.size()));
  }
  if (!cert.context_names.empty() && static_cast<int64_t>(cert.context_names.size()) != l.c) {
    throw std::invalid_argument(
        "ExportCertificateModule: " + std::to_string(cert.context_names.size()) +
        " context names for " + std::to_string(l.c) + " context values");
  }
  if (l.k < 1 && type != flows::FlowType::kMdn)
    throw std::invalid_argument("ExportCertificateModule: the flow has no transforms");
  if (l.box_support && (support_low != cert.space.low() || support_high != cert.space.high())) {
    // The module's logit uses box_low / box_high, the certificate's parameter box.
    throw std::invalid_argument(
        "ExportCertificateModule: the flow's box support is not the certificate's parameter box");
  }
  for (double v : cert.condition) {
    if (!std::isfinite(v))
      throw std::invalid_argument("ExportCertificateModule: r* has non-finite values");
  }

  torch::jit::Module m(kClassName);
  switch (type) {
    case flows::FlowType::kMaf:
      RegisterMaf(*cert.flow, l, &m);
      break;
    case flows::FlowType::kNsf:
      RegisterNsf(*cert.nsf, l, &m);
      break;
    case flows::FlowType::kMdn:
      RegisterMdn(*cert.mdn, l, &m);
      break;
  }
  m.register_buffer("box_low", cert.space.low_tensor().contiguous());
  m.register_buffer("box_high", cert.space.high_tensor().contiguous());
  m.register_buffer("r_star_tensor", cert.condition_tensor().contiguous());

  // Metadata: plain attributes, readable as module.<name> in Python and
  // module.attr("<name>") in C++.
  const auto str = c10::StringType::get();
  const auto integer = c10::IntType::get();
  const auto real = c10::FloatType::get();
  m.register_attribute("format_version", integer, kCertificateModuleFormatVersion);
  m.register_attribute("names", c10::ListType::ofStrings(), StringList(cert.space.names()));
  m.register_attribute("context_names", c10::ListType::ofStrings(), StringList(cert.context_names));
  m.register_attribute("low", c10::ListType::ofFloats(), DoubleList(cert.space.low()));
  m.register_attribute("high", c10::ListType::ofFloats(), DoubleList(cert.space.high()));
  m.register_attribute("r_star", c10::ListType::ofFloats(), DoubleList(cert.condition));
  m.register_attribute("features", integer, l.d);
  m.register_attribute("context_features", integer, l.c);
  m.register_attribute("flow_type", str, std::string(flows::FlowTypeName(l.type)));
  m.register_attribute("hidden", integer, l.hidden);
  m.register_attribute("transforms", integer, l.k);
  m.register_attribute("blocks", integer, l.blocks);
  m.register_attribute("batch_norm", c10::BoolType::get(), l.batch_norm);
  m.register_attribute("support", str, std::string(l.box_support ? "box" : "unbounded"));
  if (type == flows::FlowType::kMdn) m.register_attribute("components", integer, l.components);
  if (type == flows::FlowType::kNsf) {
    m.register_attribute("bins", integer, l.bins);
    m.register_attribute("tail_bound", real, l.tail_bound);
    m.register_attribute("context_layers", integer, l.context_layers);
    m.register_attribute("lu_linear", c10::BoolType::get(), l.lu);
  }
  m.register_attribute("max_batch", integer, std::max<int64_t>(1, cert.sampling.max_batch));
  m.register_attribute("max_proposals", integer, std::max<int64_t>(1, cert.sampling.max_proposals));
  m.register_attribute("warn_acceptance", real, cert.sampling.warn_acceptance);
  const CertificateProvenance& p = cert.provenance;
  m.register_attribute("provenance_name", str, p.name);
  m.register_attribute("provenance_spec_hash", str, p.spec_hash);
  m.register_attribute("provenance_seed", str, std::to_string(p.seed));  // uint64: exact as text
  m.register_attribute("provenance_rounds", integer, p.rounds);
  m.register_attribute("provenance_simulations", integer, p.simulations);
  m.register_attribute("provenance_simulator", str, p.simulator);
  m.register_attribute("provenance_created", str, p.created);
  m.register_attribute("provenance_ivpost_version", str, p.ivpost_version);
  // The normaliser ivpost itself uses at r* (log-prob --normalize), exactly.
  // A Posterior puts the flow in eval mode; a flow in training is put back.
  const flows::Flow shared = cert.estimator();
  const bool was_training = shared->is_training();
  const double acceptance =
      cert.MakePosterior().Acceptance(cert.condition_tensor(), kAcceptanceSamples);
  shared->train(was_training);
  m.register_attribute("r_star_acceptance", real, acceptance);

  m.define(ModuleSource(l));
  m.eval();
  return m;
}

void ExportCertificate(const Certificate& certificate, const std::string& out_path) {
  const torch::jit::Module m = ExportCertificateModule(certificate);
  // With the integrity record of every ivpost archive (io/verified_archive.h);
  // torch.jit.load and torch::jit::load ignore the extra record.
  io::SaveVerifiedZip(out_path, [&](std::ostream& out) {
    try {
      m.save(out);
    } catch (const std::exception& e) {
      throw std::runtime_error(out_path + ": cannot write the certificate module: " + OneLine(e));
    }
  });
}

}  // namespace ivpost::inference
