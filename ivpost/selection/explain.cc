#include "ivpost/selection/explain.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <sstream>
#include <stdexcept>

#include "ivpost/inference/random_streams.h"
#include "ivpost/io/csv.h"

namespace ivpost::selection {

std::vector<ParameterRegions> ExplainCertificate(const inference::Certificate& c, int64_t samples,
                                                 int64_t bins, uint64_t seed) {
  if (samples < 1 || bins < 2)
    throw std::invalid_argument("explain: need samples >= 1 and bins >= 2");
  const inference::Posterior post = c.MakePosterior();
  const at::Tensor theta =
      post.Sample(samples, c.condition_tensor(),
                  inference::MakeGenerator(seed, 0, inference::Stream::kSampling))
          .to(at::kDouble)
          .contiguous();
  auto a = theta.accessor<double, 2>();
  std::vector<ParameterRegions> out;
  const double prior_mass = 1.0 / static_cast<double>(bins);
  for (int64_t k = 0; k < c.space.dim(); ++k) {
    ParameterRegions r;
    r.name = c.space.names()[k];
    const double low = c.space.low()[k], high = c.space.high()[k];
    for (int64_t b = 0; b <= bins; ++b)
      r.edges.push_back(low + (high - low) * static_cast<double>(b) / bins);
    std::vector<int64_t> counts(bins, 0);
    for (int64_t i = 0; i < samples; ++i) {
      const int64_t b = std::clamp<int64_t>(
          static_cast<int64_t>((a[i][k] - low) / (high - low) * bins), 0, bins - 1);
      ++counts[b];
    }
    for (int64_t b = 0; b < bins; ++b) {
      r.posterior_mass.push_back(static_cast<double>(counts[b]) / samples);
      r.ratio.push_back(r.posterior_mass.back() / prior_mass);
      if (c.calibration.prior_success_rate >= 0) {
        r.success.push_back(std::min(1.0, r.ratio.back() * c.calibration.prior_success_rate));
      }
    }
    r.most = std::max_element(r.ratio.begin(), r.ratio.end()) - r.ratio.begin();
    r.least = std::min_element(r.ratio.begin(), r.ratio.end()) - r.ratio.begin();
    out.push_back(r);
  }
  return out;
}

std::string FormatRegions(const std::vector<ParameterRegions>& regions, double prior_success) {
  std::ostringstream o;
  char line[320];
  for (const auto& r : regions) {
    auto region = [&](int64_t b) {
      char s[160];
      if (r.success.empty()) {
        std::snprintf(s, sizeof(s), "[%.4g, %.4g] (%.2fx the prior)", r.edges[b], r.edges[b + 1],
                      r.ratio[b]);
      } else {
        std::snprintf(s, sizeof(s), "[%.4g, %.4g] (%.2fx the prior, P(success) ~ %.2f)", r.edges[b],
                      r.edges[b + 1], r.ratio[b], r.success[b]);
      }
      return std::string(s);
    };
    std::snprintf(line, sizeof(line), "%-20s most favourable %s; least %s\n", r.name.c_str(),
                  region(r.most).c_str(), region(r.least).c_str());
    o << line;
  }
  if (prior_success >= 0) {
    std::snprintf(line, sizeof(line), "(P(success) under the prior: %.3f)\n", prior_success);
    o << line;
  }
  return o.str();
}

std::string RegionsCsv(const std::vector<ParameterRegions>& regions) {
  std::ostringstream o;
  o << "parameter,bin,low,high,posterior_mass,ratio,success\n";
  for (const auto& r : regions) {
    for (size_t b = 0; b < r.ratio.size(); ++b) {
      // Shortest round-trip text (io::FormatNumber), as every CSV ivpost writes.
      o << r.name << ',' << b << ',' << io::FormatNumber(r.edges[b]) << ','
        << io::FormatNumber(r.edges[b + 1]) << ',' << io::FormatNumber(r.posterior_mass[b]) << ','
        << io::FormatNumber(r.ratio[b]) << ','
        << io::FormatNumber(r.success.empty() ? std::nan("") : r.success[b]) << '\n';
    }
  }
  return o.str();
}

}  // namespace ivpost::selection
