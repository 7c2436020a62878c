// The MDN's part of the exported certificate module (certificate_export_parts.h).
#include <ATen/ATen.h>

#include <sstream>
#include <string>
#include <vector>

#include "ivpost/flows/mdn.h"
#include "ivpost/inference/certificate_export_parts.h"

namespace ivpost::inference::export_detail {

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
       "    x0, x1, x2, x3 = self._philox(b & "
    << kMask32 << ", b >> 32, torch.full_like(b, stream), torch.zeros_like(b), seed & " << kMask32
    << ", (seed >> 32) & " << kMask32
    << ")\n"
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
       "    y = terms[1][0].index_select(0, pick) + offset\n";
  EmitToTheta(s, l);
  s << "    return y, max(next_block, block + rows)\n\n";
  return s.str();
}

// The MDN's buffers: the z-scoring, the six Linear layers as MdnImpl names
// them ("mdn_<layer>_weight" / "_bias"; no "upper" for D = 1), and the flat
// positions of A's diagonal and strictly upper entries (MdnImpl::reset).
void RegisterMdn(const flows::MdnImpl& mdn, const Layout& l, torch::jit::Module* m) {
  RegisterZScoring(mdn.theta_mean(), mdn.theta_std(), mdn.context_mean(), mdn.context_std(), m);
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

}  // namespace ivpost::inference::export_detail
