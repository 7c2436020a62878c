// Small statistics helpers shared by the command line and the reports.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>

namespace ivpost::util {

/// A closed interval [low, high] of a proportion.
struct Interval {
  double low = 0;
  double high = 0;
};

/// The Wilson score interval of a binomial proportion: `rate` = successes / n
/// observed over n >= 1 trials, z the normal quantile (1.959964 for 95%). Unlike
/// the normal (Wald) interval it stays inside [0, 1] and keeps its coverage at
/// rates near 0 or 1 (Wilson, "Probable inference, the law of succession, and
/// statistical inference", JASA 22(158), 1927; Brown, Cai and DasGupta,
/// "Interval estimation for a binomial proportion", Statistical Science 16(2), 2001, §4.1.1).
/// The bounds are clamped to [0, 1]: at rate 1 rounding puts the upper one at
/// 1 + 2.2e-16. n = 0 (no information) gives [0, 1].
inline Interval WilsonInterval(double rate, int64_t n, double z = 1.959964) {
  const double nd = static_cast<double>(n);
  const double centre = (rate + z * z / (2 * nd)) / (1 + z * z / nd);
  const double half =
      z * std::sqrt(rate * (1 - rate) / nd + z * z / (4 * nd * nd)) / (1 + z * z / nd);
  return {std::max(0.0, centre - half), std::min(1.0, centre + half)};
}

}  // namespace ivpost::util
