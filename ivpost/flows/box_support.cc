#include "ivpost/flows/box_support.h"

#include <ATen/ATen.h>

#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>

namespace ivpost::flows {

std::pair<at::Tensor, at::Tensor> BoxSupportBounds(const char* flow, int64_t d,
                                                   const std::vector<double>& low,
                                                   const std::vector<double>& high) {
  const std::string name = flow;
  if (static_cast<int64_t>(low.size()) != d || static_cast<int64_t>(high.size()) != d) {
    throw std::invalid_argument(name + ": box support needs " + std::to_string(d) +
                                " low and high values, got " + std::to_string(low.size()) +
                                " and " + std::to_string(high.size()));
  }
  for (int64_t i = 0; i < d; ++i) {
    if (!(std::isfinite(low[i]) && std::isfinite(high[i]) && low[i] < high[i])) {
      throw std::invalid_argument(name + ": box support dimension " + std::to_string(i) + " is [" +
                                  std::to_string(low[i]) + ", " + std::to_string(high[i]) +
                                  "]; expected finite low < high");
    }
  }
  return {at::tensor(low, at::kDouble).to(at::kFloat),
          at::tensor(high, at::kDouble).to(at::kFloat)};
}

std::pair<at::Tensor, at::Tensor> BoxToUnbounded(const at::Tensor& theta, const at::Tensor& low,
                                                 const at::Tensor& high) {
  const at::Tensor lo = low.to(at::kDouble), width = high.to(at::kDouble) - lo;
  const at::Tensor u = (theta.to(at::kDouble) - lo) / width;
  const at::Tensor inside = ((u >= 0) & (u <= 1)).all(1);  // NaN rows are outside
  const at::Tensor uc = at::where(inside.unsqueeze(1), u, at::full_like(u, 0.5))
                            .clamp(kSupportEpsilon, 1.0 - kSupportEpsilon);
  const at::Tensor log_u = at::log(uc), log_1mu = at::log1p(-uc);
  const at::Tensor logdet = (-at::log(width) - log_u - log_1mu).sum(1);
  return {(log_u - log_1mu).to(at::kFloat),
          at::where(inside, logdet, at::full_like(logdet, -std::numeric_limits<double>::infinity()))
              .to(at::kFloat)};
}

at::Tensor BoxFromUnbounded(const at::Tensor& unbounded, const at::Tensor& low,
                            const at::Tensor& high) {
  const at::Tensor lo = low.to(at::kDouble);
  return (lo + (high.to(at::kDouble) - lo) * at::sigmoid(unbounded.to(at::kDouble))).to(at::kFloat);
}

}  // namespace ivpost::flows
