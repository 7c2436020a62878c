#include "ivpost/envs/analytic/linear_gaussian.h"

#include <stdexcept>

#include "ivpost/util/random.h"

namespace ivpost::envs {

LinearGaussianSimulator::LinearGaussianSimulator(const LinearGaussianSpec& spec,
                                                 int64_t parameter_dim)
    : noise_std_(spec.noise_std) {
  if (spec.matrix.empty()) {
    matrix_ = at::eye(parameter_dim, at::kDouble);
  } else {
    const int64_t rows = static_cast<int64_t>(spec.matrix.size());
    matrix_ = at::empty({rows, parameter_dim}, at::kDouble);
    for (int64_t r = 0; r < rows; ++r) {
      if (static_cast<int64_t>(spec.matrix[r].size()) != parameter_dim) {
        throw std::invalid_argument("linear_gaussian: matrix row " + std::to_string(r) + " has " +
                                    std::to_string(spec.matrix[r].size()) + " columns, expected " +
                                    std::to_string(parameter_dim));
      }
      for (int64_t c = 0; c < parameter_dim; ++c) matrix_[r][c] = spec.matrix[r][c];
    }
  }
  const int64_t c = matrix_.size(0);
  if (spec.offset.empty()) {
    offset_ = at::zeros({c}, at::kDouble);
  } else if (static_cast<int64_t>(spec.offset.size()) == c) {
    offset_ = at::tensor(spec.offset, at::kDouble);
  } else {
    throw std::invalid_argument("linear_gaussian: offset has " +
                                std::to_string(spec.offset.size()) + " entries, expected " +
                                std::to_string(c));
  }
  if (!(noise_std_ > 0)) throw std::invalid_argument("linear_gaussian: noise_std must be > 0");
}

at::Tensor LinearGaussianSimulator::simulate(const at::Tensor& theta,
                                             const inference::BatchInfo& batch) {
  if (theta.dim() != 2 || theta.size(1) != matrix_.size(1)) {
    throw std::invalid_argument("linear_gaussian: expected theta [B, " +
                                std::to_string(matrix_.size(1)) + "]");
  }
  const int64_t b = theta.size(0);
  const int64_t c = matrix_.size(0);
  // Noise of global row r, column j is CounterNormal(seed, r * C + j): the same
  // whatever the batch split.
  at::Tensor noise = at::empty({b, c}, at::kDouble);
  auto acc = noise.accessor<double, 2>();
  for (int64_t i = 0; i < b; ++i) {
    for (int64_t j = 0; j < c; ++j) {
      acc[i][j] =
          util::CounterNormal(batch.seed, static_cast<uint64_t>((batch.first_row + i) * c + j));
    }
  }
  const at::Tensor mean = at::matmul(theta.to(at::kCPU, at::kDouble), matrix_.t()) + offset_;
  return (mean + noise_std_ * noise).to(at::kFloat);
}

}  // namespace ivpost::envs
