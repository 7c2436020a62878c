#include "ivpost/inference/parameter_space.h"

#include <cmath>
#include <limits>
#include <set>
#include <stdexcept>

namespace ivpost::inference {

ParameterSpace::ParameterSpace(std::vector<std::string> names, std::vector<double> low,
                               std::vector<double> high)
    : names_(std::move(names)), low_(std::move(low)), high_(std::move(high)) {
  if (names_.empty()) throw std::invalid_argument("parameter space: no parameters");
  if (low_.size() != names_.size() || high_.size() != names_.size()) {
    throw std::invalid_argument("parameter space: names, low and high differ in length");
  }
  std::set<std::string> seen;
  for (size_t i = 0; i < names_.size(); ++i) {
    if (!seen.insert(names_[i]).second) {
      throw std::invalid_argument("parameter space: duplicate parameter '" + names_[i] + "'");
    }
    if (!(std::isfinite(low_[i]) && std::isfinite(high_[i]) && low_[i] < high_[i])) {
      throw std::invalid_argument("parameter space: '" + names_[i] +
                                  "' needs finite low < high, got [" + std::to_string(low_[i]) +
                                  ", " + std::to_string(high_[i]) + "]");
    }
  }
}

at::Tensor ParameterSpace::low_tensor() const {
  return at::tensor(low_, at::kDouble).to(at::kFloat);
}

at::Tensor ParameterSpace::high_tensor() const {
  return at::tensor(high_, at::kDouble).to(at::kFloat);
}

at::Tensor ParameterSpace::Contains(const at::Tensor& theta) const {
  if (theta.dim() != 2 || theta.size(1) != dim()) {
    throw std::invalid_argument("parameter space: expected theta [N, " + std::to_string(dim()) +
                                "], got " + std::to_string(theta.dim()) + "-D");
  }
  // theta lives in float32, so the box is [float(low), float(high)]: a bound
  // like 1.45 rounds up in float, and a draw equal to it must count as inside.
  const at::Tensor t = theta.to(at::kFloat);
  return (t.ge(low_tensor().to(t.device())) & t.le(high_tensor().to(t.device()))).all(1);
}

BoxUniform::BoxUniform(ParameterSpace space) : space_(std::move(space)) {
  for (int64_t i = 0; i < space_.dim(); ++i)
    log_volume_ += std::log(space_.high()[i] - space_.low()[i]);
}

at::Tensor BoxUniform::LogProb(const at::Tensor& theta) const {
  const at::Tensor inside = space_.Contains(theta);
  return at::where(
      inside, at::full({}, -log_volume_, theta.options().dtype(at::kFloat)),
      at::full({}, -std::numeric_limits<float>::infinity(), theta.options().dtype(at::kFloat)));
}

at::Tensor BoxUniform::Sample(int64_t n, at::Generator generator) const {
  const at::Tensor lo = at::tensor(space_.low(), at::kDouble);
  const at::Tensor hi = at::tensor(space_.high(), at::kDouble);
  const at::Tensor u =
      at::rand({n, space_.dim()}, generator, at::TensorOptions().dtype(at::kDouble));
  const at::Tensor draw = (lo + u * (hi - lo)).to(at::kFloat);
  return at::max(at::min(draw, space_.high_tensor()), space_.low_tensor());
}

}  // namespace ivpost::inference
