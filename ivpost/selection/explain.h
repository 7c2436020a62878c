// Where a policy works and where it does not, from its certificate (issue 6,
// "counterfactual queries"): per parameter, the marginal of q(theta | r*)
// against the uniform prior over equal-width bins. The ratio posterior mass /
// prior mass of a bin is P(success | theta_k in bin) / P(success) (Bayes'
// rule, as for the calibrated selector), so with the certificate's prior
// success rate each bin also gets an estimated success probability. The bins
// with the highest and lowest ratio are the most and least favourable regions.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "ivpost/inference/certificate.h"

namespace ivpost::selection {

struct ParameterRegions {
  std::string name;
  std::vector<double> edges;           ///< bins + 1 edges over [low, high]
  std::vector<double> posterior_mass;  ///< fraction of q(. | r*) samples per bin
  std::vector<double> ratio;           ///< posterior_mass / prior_mass (1 = uninformative)
  std::vector<double>
      success;  ///< P(success | bin) = ratio * P(success), capped at 1; empty if uncalibrated
  int64_t most = 0, least = 0;  ///< bin indices
};

/// `samples` draws of q(. | r*) (seeded), `bins` bins per parameter.
std::vector<ParameterRegions> ExplainCertificate(const inference::Certificate& certificate,
                                                 int64_t samples, int64_t bins, uint64_t seed);

/// One line per parameter: most and least favourable region with their ratio
/// (and success estimate when calibrated).
std::string FormatRegions(const std::vector<ParameterRegions>& regions, double prior_success);

/// Long CSV: parameter, bin, low, high, posterior_mass, ratio, success.
std::string RegionsCsv(const std::vector<ParameterRegions>& regions);

}  // namespace ivpost::selection
