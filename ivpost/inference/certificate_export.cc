#include "ivpost/inference/certificate_export.h"

#include <ATen/ATen.h>
#include <c10/util/Exception.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <sstream>
#include <stdexcept>
#include <vector>

#include "ivpost/flows/box_support.h"
#include "ivpost/inference/certificate_export_parts.h"
#include "ivpost/io/verified_archive.h"
#include "ivpost/util/atomic_file.h"
#include "ivpost/util/shape_string.h"

namespace ivpost::inference {
namespace export_detail {

// A TorchScript float literal that reads back to exactly `v` (a literal
// without '.' or an exponent would be an int).
std::string FloatLiteral(double v) {
  char buf[40];
  std::snprintf(buf, sizeof(buf), "%.17g", v);
  std::string s = buf;
  if (s.find_first_of(".e") == std::string::npos) s += ".0";
  return s;
}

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

at::Tensor CheckedPermutation(const at::Tensor& p, int64_t d, const std::string& name) {
  if (!p.defined() || p.dim() != 1 || p.size(0) != d) {
    throw std::invalid_argument("ExportCertificateModule: " + name + ": expected [" +
                                std::to_string(d) + "], got " +
                                (p.defined() ? util::ShapeString(p.sizes()) : "undefined"));
  }
  const at::Tensor copy = p.detach().to(at::kCPU, at::kLong).contiguous().clone();
  if (!at::equal(std::get<0>(copy.sort()), at::arange(d, at::kLong))) {
    throw std::invalid_argument("ExportCertificateModule: " + name +
                                " is not a permutation of 0.." + std::to_string(d - 1));
  }
  return copy;
}

void EmitToTheta(std::ostringstream& s, const Layout& l) {
  s << "    y = y * self.theta_std + self.theta_mean\n";
  if (l.box_support) {
    s << "    lo = self.box_low.double()\n"
         "    y = (lo + (self.box_high.double() - lo) * torch.sigmoid(y.double())).float()\n";
  }
}

void RegisterZScoring(const at::Tensor& theta_mean, const at::Tensor& theta_std,
                      const at::Tensor& context_mean, const at::Tensor& context_std,
                      torch::jit::Module* m) {
  m->register_buffer("theta_mean", FloatCopy(theta_mean, "theta_mean"));
  m->register_buffer("theta_std", FloatCopy(theta_std, "theta_std"));
  m->register_buffer("context_mean", FloatCopy(context_mean, "context_mean"));
  m->register_buffer("context_std", FloatCopy(context_std, "context_std"));
}

}  // namespace export_detail

namespace {

using export_detail::CheckedPermutation;
using export_detail::FloatCopy;
using export_detail::FloatLiteral;
using export_detail::kMask32;
using export_detail::Layout;
using export_detail::Named;
using export_detail::RegisterMaf;
using export_detail::RegisterMdn;
using export_detail::RegisterNsf;

constexpr const char* kClassName = "IvpostCertificate";
/// Posterior::LogProb's default normaliser sample count (and sbi's).
constexpr int64_t kAcceptanceSamples = 10000;

// Philox4x32-10 (Salmon et al., SC'11): multipliers and Weyl key increments.
constexpr uint64_t kPhiloxM0 = 0xD2511F53ULL;
constexpr uint64_t kPhiloxM1 = 0xCD9E8D57ULL;
constexpr uint64_t kPhiloxW0 = 0x9E3779B9ULL;
constexpr uint64_t kPhiloxW1 = 0xBB67AE85ULL;
constexpr int kPhiloxRounds = 10;

using util::ShapeString;

std::string ModuleSource(const Layout& l) {
  const std::string d = std::to_string(l.d), c = std::to_string(l.c);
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
