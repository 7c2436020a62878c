// The pooled simulation dataset of all rounds. Rows whose x is NaN or inf are
// kept (they are data about where the simulator fails) but masked out of training.
#pragma once

#include <ATen/ATen.h>

#include <cstdint>
#include <string>

namespace ivpost::inference {

class Dataset {
 public:
  Dataset() = default;
  Dataset(int64_t theta_dim, int64_t x_dim);

  /// Appends theta [B, D], x [B, C] simulated in `round`; returns the number of
  /// invalid (non-finite x) rows among them.
  int64_t Append(const at::Tensor& theta, const at::Tensor& x, int64_t round);

  int64_t size() const { return theta_.size(0); }
  int64_t theta_dim() const { return theta_.size(1); }
  int64_t x_dim() const { return x_.size(1); }
  int64_t num_valid() const;
  int64_t max_round() const;  ///< -1 when empty

  const at::Tensor& theta() const { return theta_; }  ///< float32 [N, D]
  const at::Tensor& x() const { return x_; }          ///< float32 [N, C]
  const at::Tensor& round() const { return round_; }  ///< int64 [N]
  const at::Tensor& valid() const { return valid_; }  ///< bool [N]: x finite

  /// Indices (int64) of valid rows with round >= first_round.
  at::Tensor ValidIndices(int64_t first_round = 0) const;

  /// Rows [begin, end) as a new dataset (for per-round files).
  Dataset Slice(int64_t begin, int64_t end) const;

  /// Binary round trip (torch archive). Load throws std::runtime_error naming the file.
  void Save(const std::string& path) const;
  static Dataset Load(const std::string& path);

 private:
  at::Tensor theta_, x_, round_, valid_;
};

}  // namespace ivpost::inference
