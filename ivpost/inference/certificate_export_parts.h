// The pieces of ExportCertificateModule (certificate_export.h) that each
// estimator supplies, and the helpers they share: certificate_export.cc
// assembles the module (input checks, box support, seeded sampling, the
// metadata); certificate_export_{maf,nsf,mdn}.cc write each estimator's
// TorchScript methods and register its buffers. Not installed.
#pragma once

#include <ATen/Tensor.h>
#include <torch/csrc/jit/api/module.h>
#include <torch/ordered_dict.h>

#include <cstdint>
#include <sstream>
#include <string>

#include "ivpost/flows/flow_options.h"

namespace ivpost::flows {
class MafImpl;
class NsfImpl;
class MdnImpl;
}  // namespace ivpost::flows

namespace ivpost::inference::export_detail {

// What the TorchScript source is generated from. Shapes: D = features,
// C = context features, H = hidden, K = transforms, B = blocks.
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

// 2^32 - 1 in the generated source: the low word of a 64-bit counter or seed.
constexpr const char* kMask32 = "4294967295";

// A TorchScript float literal that reads back to exactly `v`.
std::string FloatLiteral(double v);
// A detached, contiguous float32 CPU copy, checked finite.
at::Tensor FloatCopy(const at::Tensor& t, const std::string& name);
// dict[key], or std::invalid_argument naming `owner` and the key.
at::Tensor Named(const torch::OrderedDict<std::string, at::Tensor>& dict, const std::string& key,
                 const std::string& owner);
// p as a long CPU copy, checked to be a permutation of 0..d-1.
at::Tensor CheckedPermutation(const at::Tensor& p, int64_t d, const std::string& name);

// Emits the lines that take standardised rows `y` back to theta: the
// z-scoring undone, then the box's sigmoid (box support).
void EmitToTheta(std::ostringstream& s, const Layout& l);
// Registers the z-scoring buffers every estimator's source reads.
void RegisterZScoring(const at::Tensor& theta_mean, const at::Tensor& theta_std,
                      const at::Tensor& context_mean, const at::Tensor& context_std,
                      torch::jit::Module* m);

// Each estimator's flow methods, which the shared log_prob and sample call:
// MAF and NSF define _context_terms, _forward and _inverse; the MDN
// _context_terms, _log_density and _draw.
std::string MafFlowSource(const Layout& l);
std::string NsfFlowSource(const Layout& l);
std::string MdnSource(const Layout& l);

// Each estimator's buffers, with the names its source reads.
void RegisterMaf(const flows::MafImpl& flow, const Layout& l, torch::jit::Module* m);
void RegisterNsf(const flows::NsfImpl& flow, const Layout& l, torch::jit::Module* m);
void RegisterMdn(const flows::MdnImpl& mdn, const Layout& l, torch::jit::Module* m);

}  // namespace ivpost::inference::export_detail
