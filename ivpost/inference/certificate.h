// A policy certificate: the posterior q(theta | r*) with everything needed to
// use it alone — the estimator's type, options and weights (z-score statistics and
// permutations are buffers of the flow), parameter names and ranges, r*, and
// provenance. One file, a torch archive: format tag, a YAML metadata text, and
// the flow's parameters and buffers.
#pragma once

#include <string>
#include <vector>

#include "ivpost/flows/conditional_flow.h"
#include "ivpost/inference/options.h"
#include "ivpost/inference/parameter_space.h"
#include "ivpost/inference/posterior.h"

namespace ivpost::inference {

/// Bumped whenever the on-disk layout changes; loaders refuse newer files.
/// 2: the flow may have box support (metadata flow.support: box). A
/// certificate with an unbounded flow is still written as version 1, so that
/// older readers keep reading it; one with box support is version 2, which
/// they refuse rather than misread as an unbounded flow.
/// 3: the estimator may be a neural spline flow (metadata flow.type: nsf, with
/// NSF's options). Only NSF certificates are written as version 3; a reader
/// of versions <= 2 refuses them ("format version 3 is newer than this ivpost
/// reads") instead of building a MAF from NSF weights. MAF certificates keep
/// versions 1 and 2 and name no type (type absent = maf). A mixture density
/// network (flow.type: mdn, with MDN's options) is version 3 too: readers of
/// versions <= 2 refuse it as above, and a version-3 reader from before MDN
/// refuses its type ("flow.type is 'mdn'; expected maf or nsf").
constexpr int64_t kCertificateFormatVersion = 3;

struct CertificateProvenance {
  std::string name;       ///< experiment name
  std::string spec_hash;  ///< hash of the resolved spec
  uint64_t seed = 0;
  int64_t rounds = 0;       ///< rounds of training behind it
  int64_t simulations = 0;  ///< pooled simulations
  std::string simulator;    ///< simulator type
  std::string created;      ///< UTC time, ISO 8601
  std::string ivpost_version;
};

/// What the calibrated selection criterion needs (selection/selection.h): the
/// success rate under the prior. APT targets the posterior under the prior, so
/// q(theta | r*) / p(theta) * P(success) = P(success | theta) (Bayes' rule).
struct CertificateCalibration {
  double prior_success_rate =
      -1.0;  ///< fraction of round-0 (prior) simulations with x >= r*; < 0: unknown
  int64_t prior_simulations = 0;  ///< how many valid round-0 simulations it is measured on
};

struct Certificate {
  ParameterSpace space;
  /// The estimator: a MAF certificate (every file that names no flow.type) sets
  /// flow_options and flow; an NSF certificate sets nsf_options and nsf, an
  /// MDN certificate mdn_options and mdn, and leaves flow null. Exactly one of
  /// flow, nsf and mdn is set; estimator() and set_estimator() read and write
  /// whichever it is.
  flows::MafOptions flow_options;
  flows::Maf flow{nullptr};
  flows::NsfOptions nsf_options;
  flows::Nsf nsf{nullptr};
  flows::MdnOptions mdn_options;
  flows::Mdn mdn{nullptr};
  std::vector<double> condition;           ///< r*, one entry per context column
  std::vector<std::string> context_names;  ///< e.g. {"reward"}
  PosteriorSamplingOptions sampling;
  CertificateProvenance provenance;
  CertificateCalibration calibration;

  /// The estimator, whichever type (a handle sharing flow, nsf or mdn; null if none is set).
  flows::Flow estimator() const;
  /// The estimator's type and options (flow_options, nsf_options or mdn_options).
  flows::FlowOptions estimator_options() const;
  /// Sets flow and flow_options (MAF), nsf and nsf_options (NSF) or mdn and
  /// mdn_options (MDN) from `flow`, sharing it, and clears the other estimators.
  void set_estimator(const flows::Flow& flow);

  /// The support-aware posterior over this certificate's flow.
  Posterior MakePosterior() const;
  /// r* as a float32 tensor [C].
  at::Tensor condition_tensor() const;
};

/// Writes atomically. Throws std::runtime_error naming the path.
void SaveCertificate(const Certificate& certificate, const std::string& path);

/// Throws std::runtime_error "<path>: <what is wrong>" for a missing file, a
/// file that is not a certificate, a newer format, or inconsistent contents.
Certificate LoadCertificate(const std::string& path);

}  // namespace ivpost::inference
