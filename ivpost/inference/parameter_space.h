// Named parameter boxes and the uniform prior over them.
#pragma once

#include <ATen/ATen.h>
#include <ATen/core/Generator.h>

#include <string>
#include <vector>

namespace ivpost::inference {

/// The parameters theta = (s0, xi) by name, each with a closed range [low, high]
/// in simulator units (metres, kilograms, radians, ...).
class ParameterSpace {
 public:
  ParameterSpace() = default;
  /// Throws std::invalid_argument for empty, duplicate names or low >= high.
  ParameterSpace(std::vector<std::string> names, std::vector<double> low, std::vector<double> high);

  int64_t dim() const { return static_cast<int64_t>(names_.size()); }
  const std::vector<std::string>& names() const { return names_; }
  const std::vector<double>& low() const { return low_; }
  const std::vector<double>& high() const { return high_; }
  at::Tensor low_tensor() const;   ///< float32 [D]
  at::Tensor high_tensor() const;  ///< float32 [D]

  /// [N] bool: every coordinate of the row within [low, high] (NaN rows are outside).
  at::Tensor Contains(const at::Tensor& theta) const;

 private:
  std::vector<std::string> names_;
  std::vector<double> low_, high_;
};

/// p(theta) uniform on the box: log p = -sum log(high - low) inside, -inf outside.
class BoxUniform {
 public:
  explicit BoxUniform(ParameterSpace space);
  const ParameterSpace& space() const { return space_; }
  /// [N] log densities of theta [N, D].
  at::Tensor LogProb(const at::Tensor& theta) const;
  /// n draws [n, D] float32.
  at::Tensor Sample(int64_t n, at::Generator generator) const;
  double log_volume() const { return log_volume_; }

 private:
  ParameterSpace space_;
  double log_volume_ = 0.0;
};

}  // namespace ivpost::inference
