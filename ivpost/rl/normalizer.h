// Running mean/std normaliser of HER (TD mpi_utils/normalizer.py, baselines
// her/normalizer.py): sums, sums of squares and a
// count that starts at 1; std = sqrt(max(eps^2, E[x^2] - E[x]^2)) with eps 0.01;
// normalize(v) = clip((v - mean) / std, -clip_range, clip_range).
// Sums are kept in float64 (the reference uses float32) so that statistics over
// millions of transitions do not lose digits; mean/std are float32 tensors.
#pragma once

#include <ATen/ATen.h>

#include <cstdint>
#include <string>
#include <vector>

namespace torch::serialize {
class InputArchive;
class OutputArchive;
}  // namespace torch::serialize

namespace ivpost::rl {

/// The sufficient statistics of some rows: per-column sums and sums of squares
/// (float64) and the row count. A stand-in's contribution to the normaliser
/// (her_trainer.cc): gathered from every rank and added in stand-in order, so
/// the statistics do not depend on how the stand-ins are spread over ranks.
struct Moments {
  std::vector<double> sum, sumsq;
  double count = 0;

  /// The moments of n rows of `size` values (row-major), summed from zero in row order.
  static Moments Of(const float* rows, int64_t n, int64_t size);
};

class Normalizer {
 public:
  Normalizer(int64_t size, double eps = 0.01, double clip_range = 5.0);

  /// Adds n rows of `size` values (row-major) to the running sums, then
  /// recomputes mean and std.
  void Update(const float* rows, int64_t n);
  /// Adds moments (Moments::Of) to the running sums, then recomputes mean and std.
  /// Throws std::invalid_argument for moments of another size.
  void Add(const Moments& m);
  /// [B, size] float32 -> normalised and clipped, same shape.
  at::Tensor Normalize(const at::Tensor& v) const;

  int64_t size() const { return size_; }
  double count() const { return count_; }
  const at::Tensor& mean() const { return mean_; }  ///< float32 [size]
  const at::Tensor& std() const { return std_; }
  double eps() const { return eps_; }
  double clip_range() const { return clip_range_; }

  void Save(torch::serialize::OutputArchive& archive, const std::string& prefix) const;
  /// Throws std::runtime_error when the archive's statistics have another size.
  void Load(torch::serialize::InputArchive& archive, const std::string& prefix);

 private:
  void Recompute();

  int64_t size_;
  double eps_, clip_range_;
  std::vector<double> sum_, sumsq_;
  double count_ = 1.0;  // TD: total_count = np.ones(1)
  at::Tensor mean_, std_;
};

}  // namespace ivpost::rl
