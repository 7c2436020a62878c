// NSF's part of the exported certificate module (certificate_export_parts.h).
#include <ATen/ATen.h>
#include <torch/csrc/autograd/grad_mode.h>

#include <sstream>
#include <string>

#include "ivpost/flows/nsf.h"
#include "ivpost/flows/spline.h"
#include "ivpost/inference/certificate_export_parts.h"

namespace ivpost::inference::export_detail {
namespace {

// nflows LULinear: U_ii = softplus(u_i) + eps (the constant of flows/nsf.cc).
constexpr double kNsfLuEpsilon = 1e-3;

}  // namespace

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
  EmitToTheta(s, l);
  s << "    return y\n\n";
  return s.str();
}

// NSF's buffers: the z-scoring; per layer k the dimensions it transforms and
// conditions on, the conditioner's weights and biases as NsfImpl names them,
// and for the LU layer L and U formed as NsfImpl::LowerUpper forms them, the
// bias and the constant log|det| = sum log U_ii.
void RegisterNsf(const flows::NsfImpl& flow, const Layout& l, torch::jit::Module* m) {
  RegisterZScoring(flow.theta_mean(), flow.theta_std(), flow.context_mean(), flow.context_std(), m);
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

}  // namespace ivpost::inference::export_detail
