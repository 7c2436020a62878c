// Task selection with policy certificates (the paper's §"Task selection" and
// issue 6): given a belief beta(theta) over an object the robot is unsure
// about and one certificate q_i(theta | r*) per policy, choose the policy.
//
// Two criteria, both Monte Carlo over belief samples theta_j ~ beta:
//  - log-prob (the paper): i* = argmax_i mean_j log q_i(theta_j | r*), with
//    each q_i leakage-normalised over its prior box so that two certificates
//    are compared as densities over the same support;
//  - expected success (calibrated): APT targets the posterior under the prior,
//    so P_i(success | theta) = P_i(success) q_i(theta | r*) / p(theta), with
//    P_i(success) the success rate under the prior (the certificate's
//    calibration, round 0). i* = argmax_i mean_j min(1, P_i(success | theta_j)),
//    and that mean is an estimate of the chosen policy's success probability.
#pragma once

#include <ATen/ATen.h>

#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "ivpost/inference/certificate.h"

namespace ivpost::selection {

enum class Criterion { kLogProb, kExpectedSuccess };
/// "logprob" | "success"; std::invalid_argument otherwise.
Criterion ParseCriterion(const std::string& name);
std::string CriterionName(Criterion c);

/// One policy's certificate.
struct Candidate {
  Candidate(std::string name_, inference::Certificate certificate_)
      : name(std::move(name_)), certificate(std::move(certificate_)) {}

  std::string name;  ///< shown in tables (file stem or provenance name)
  inference::Certificate
      certificate;  ///< do not change its flow or box after the first posterior() call

  /// The support-aware posterior, made once and shared by copies, so that its
  /// cached leakage normaliser at r* is estimated once per candidate, not per
  /// selection. The first call is not thread-safe.
  const inference::Posterior& posterior() const;

 private:
  mutable std::shared_ptr<const inference::Posterior> posterior_;
};

/// A diagonal Gaussian belief in simulator units, truncated to a box.
struct Belief {
  std::vector<std::string> names;
  std::vector<double> mean, std;  ///< std >= 0 (0: a point)
  /// n draws [n, names.size()] float32 inside [low, high] (per name), by
  /// rejection per dimension (a dimension's mean may lie outside the box).
  /// Throws std::runtime_error if a dimension's box holds no mass.
  at::Tensor Sample(int64_t n, const std::vector<double>& low, const std::vector<double>& high,
                    uint64_t seed) const;
  /// Sample truncated to a parameter box, each belief name looked up in `box`
  /// (what `ivpost select` does with its first certificate's box). Throws
  /// std::invalid_argument "belief parameter '<name>' is not a parameter of
  /// <box_source>" for a name the box lacks; otherwise as Sample.
  at::Tensor SampleInBox(int64_t n, const inference::ParameterSpace& box, uint64_t seed,
                         const std::string& box_source) const;
};

/// Reads a belief file:
///   parameters: [{name: x, mean: 1.3, std: 0.02}, ...]
///   samples: 1000          (optional, default 1000)
/// Throws std::runtime_error "<file>: <problem>".
Belief LoadBelief(const std::string& path, int64_t* samples = nullptr);

struct PolicyScore {
  std::string name;
  double mean_log_prob =
      0;  ///< mean_j log q_i(theta_j | r*) (normalised); -inf if any sample is outside its box
  double expected_success =
      -1;  ///< mean_j min(1, P_i(success | theta_j)); < 0 if the certificate has no calibration
  double prior_success = -1;  ///< P_i(success) under the prior
  double acceptance = 0;      ///< fraction of q_i(. | r*) inside its box (the leakage normaliser)
};

struct Selection {
  std::vector<PolicyScore> scores;  ///< in candidate order
  int64_t chosen = -1;              ///< by the requested criterion
  Criterion criterion = Criterion::kLogProb;
};

/// Scores every candidate on belief samples [M, D] whose columns are `names`
/// (each certificate's parameters are looked up by name; a missing name throws
/// std::invalid_argument naming it). The expected-success criterion needs every
/// candidate's calibration; without it std::invalid_argument names the file.
Selection Select(const std::vector<Candidate>& candidates, const at::Tensor& belief_samples,
                 const std::vector<std::string>& names, Criterion criterion);

/// The candidate Select picks from `scores` by `criterion` (ties keep the
/// first): Select scores both criteria in one density pass, so a caller that
/// needs both choices selects once and asks this for the other.
int64_t Choose(const std::vector<PolicyScore>& scores, Criterion criterion);

/// P_i(success | theta) [M] of one candidate for samples [M, D] with columns `names`.
at::Tensor SuccessProbability(const Candidate& candidate, const at::Tensor& belief_samples,
                              const std::vector<std::string>& names);

/// The table printed by `ivpost select` and its JSON form.
std::string FormatSelectionTable(const Selection& s);
std::string FormatSelectionJson(const Selection& s);

}  // namespace ivpost::selection
