// What the export tests share (test_certificate_export.cc,
// test_certificate_export_nsf.cc, test_certificate_export_mdn.cc): the theta
// rows they evaluate, the relative difference they bound, and the module's
// log_prob.
#pragma once

#include <gtest/gtest.h>
#include <torch/csrc/jit/api/module.h>

#include <cmath>
#include <limits>
#include <vector>

#include "ivpost/inference/certificate.h"

namespace ivpost::inference::export_test {

constexpr float kInf = std::numeric_limits<float>::infinity();
// The tolerance the export asks for: 1e-4 relative (absolute below |log q| = 1).
constexpr double kLogProbTolerance = 1e-4;
// TestTheta's first rows on and beside the bounds: per dimension i, rows
// kBoundRows + 4 i .. + 3 are on low, on high, a float step below low and
// a float step above high.
constexpr int64_t kBoundRows = 260;

/// 200 rows inside the box, 60 over the box widened by 50% per side (some
/// outside), then for every dimension a row on each bound and one float step
/// beyond (see kBoundRows).
inline at::Tensor TestTheta(const Certificate& cert, at::Generator& gen) {
  const at::Tensor lo = cert.space.low_tensor(), hi = cert.space.high_tensor();
  const int64_t d = cert.space.dim();
  std::vector<at::Tensor> rows = {lo + at::rand({200, d}, gen) * (hi - lo),
                                  lo - 0.5 * (hi - lo) + 2.0 * at::rand({60, d}, gen) * (hi - lo)};
  const at::Tensor mid = (0.5 * (lo + hi)).unsqueeze(0);
  for (int64_t i = 0; i < d; ++i) {
    at::Tensor at_low = mid.clone(), at_high = mid.clone(), below = mid.clone(),
               above = mid.clone();
    at_low[0][i] = lo[i];
    at_high[0][i] = hi[i];
    below[0][i] = std::nextafter(lo[i].item<float>(), -kInf);
    above[0][i] = std::nextafter(hi[i].item<float>(), kInf);
    rows.insert(rows.end(), {at_low, at_high, below, above});
  }
  return at::cat(rows);
}

/// The largest |a - b| / max(1, |b|) over entries finite in both; infinities must match.
inline double RelDiff(const at::Tensor& got, const at::Tensor& want) {
  const at::Tensor g = got.to(at::kDouble), w = want.to(at::kDouble);
  EXPECT_TRUE(at::equal(at::isfinite(g), at::isfinite(w)));
  const at::Tensor both = at::isfinite(g) & at::isfinite(w);
  if (both.sum().item<int64_t>() == 0) return 0.0;
  return ((g - w).abs() / w.abs().clamp_min(1.0)).masked_select(both).max().item<double>();
}

/// The module's log_prob(theta, r).
inline at::Tensor LogProb(torch::jit::Module& m, const at::Tensor& theta, const at::Tensor& r) {
  return m.get_method("log_prob")({theta, r}).toTensor();
}

}  // namespace ivpost::inference::export_test
