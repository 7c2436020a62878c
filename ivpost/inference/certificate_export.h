// Certificates outside ivpost: a Certificate as one self-contained TorchScript
// module (docs/certificates.md), so that
//   torch.jit.load("push.pt").log_prob(theta, r)          (Python)
//   torch::jit::load("push.pt").get_method("log_prob")    (any LibTorch program)
// evaluate the same density as Posterior::LogProb(theta, r), without ivpost.
//
// The module (class IvpostCertificate, format 1) holds the flow as buffers —
// z-score statistics; per MADE the masked weights (weight * mask, multiplied
// once here), biases, context and output layers; the permutations and their
// inverses — plus the prior box and r*, and the metadata as attributes.
// Its methods are TorchScript compiled from source generated here
// (torch::jit::Module::define, as policies/torchscript_policy.cc does):
//   log_prob(theta, r) -> [N]   forward(theta, r) = log_prob
//   sample(n, r, seed=-1, max_proposals=-1) -> [n, D]   rejection to the box
//   acceptance(r, num_samples=10000, seed=0) -> float
//   log_prob_normalized(theta, r, num_samples=10000, seed=0) -> [N]
//   parameter_names() -> List[str], bounds() -> (low, high), condition() -> r*
// Seeded sampling (seed >= 0) uses Philox4x32-10 written in TorchScript
// integer ops: a pure function of (seed, draw index), the same numbers in
// Python and C++, and the global torch generator is not touched. seed < 0 draws
// from torch's global generator (torch.manual_seed decides).
#pragma once

#include <torch/csrc/jit/api/module.h>

#include <string>

#include "ivpost/inference/certificate.h"

namespace ivpost::inference {

/// Bumped whenever the exported module's buffers, attributes or methods change
/// incompatibly; the module carries it as `format_version`.
constexpr int64_t kCertificateModuleFormatVersion = 1;

/// The certificate as a TorchScript module in eval mode (CPU, float32 buffers).
/// Batch norm (flow_options.batch_norm) is exported as its eval-mode affine map
/// from the running statistics, which is what Posterior evaluates. Computes
/// Posterior::Acceptance(r*) once (10000 flow draws) for the `r_star_acceptance`
/// attribute. Throws std::invalid_argument for a certificate without a flow,
/// dimensions that disagree (flow vs parameters, r*, context names), or
/// non-finite flow tensors, naming what is wrong, and for an NSF certificate
/// (only MAF's TorchScript is written): "export-cert supports MAF certificates
/// only; this one is nsf".
torch::jit::Module ExportCertificateModule(const Certificate& certificate);

/// ExportCertificateModule, then saves it to `out_path` atomically (write,
/// fsync, rename: an old file stays intact on failure). Throws
/// std::invalid_argument as above, std::runtime_error naming the path on I/O
/// errors.
void ExportCertificate(const Certificate& certificate, const std::string& out_path);

}  // namespace ivpost::inference
