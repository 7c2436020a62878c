#include "ivpost/rl/normalizer.h"

#include <torch/serialize/input-archive.h>
#include <torch/serialize/output-archive.h>

#include <cmath>
#include <stdexcept>

namespace ivpost::rl {

Normalizer::Normalizer(int64_t size, double eps, double clip_range)
    : size_(size), eps_(eps), clip_range_(clip_range), sum_(size, 0.0), sumsq_(size, 0.0) {
  if (size < 1)
    throw std::invalid_argument("Normalizer: size must be >= 1, got " + std::to_string(size));
  Recompute();
}

void Normalizer::Update(const float* rows, int64_t n) {
  for (int64_t r = 0; r < n; ++r) {
    const float* row = rows + r * size_;
    for (int64_t j = 0; j < size_; ++j) {
      const double v = row[j];
      sum_[j] += v;
      sumsq_[j] += v * v;
    }
  }
  count_ += static_cast<double>(n);
  Recompute();
}

Moments Moments::Of(const float* rows, int64_t n, int64_t size) {
  Moments m;
  m.sum.assign(size, 0.0);
  m.sumsq.assign(size, 0.0);
  for (int64_t r = 0; r < n; ++r) {
    const float* row = rows + r * size;
    for (int64_t j = 0; j < size; ++j) {
      const double v = row[j];
      m.sum[j] += v;
      m.sumsq[j] += v * v;
    }
  }
  m.count = static_cast<double>(n);
  return m;
}

void Normalizer::Add(const Moments& m) {
  if (static_cast<int64_t>(m.sum.size()) != size_ ||
      static_cast<int64_t>(m.sumsq.size()) != size_) {
    throw std::invalid_argument("Normalizer::Add: moments of size " + std::to_string(m.sum.size()) +
                                ", expected " + std::to_string(size_));
  }
  for (int64_t j = 0; j < size_; ++j) {
    sum_[j] += m.sum[j];
    sumsq_[j] += m.sumsq[j];
  }
  count_ += m.count;
  Recompute();
}

void Normalizer::Recompute() {
  mean_ = at::empty({size_}, at::kFloat);
  std_ = at::empty({size_}, at::kFloat);
  float* m = mean_.data_ptr<float>();
  float* s = std_.data_ptr<float>();
  for (int64_t j = 0; j < size_; ++j) {
    const double mean = sum_[j] / count_;
    const double var = sumsq_[j] / count_ - mean * mean;
    m[j] = static_cast<float>(mean);
    s[j] = static_cast<float>(std::sqrt(std::max(eps_ * eps_, var)));
  }
}

at::Tensor Normalizer::Normalize(const at::Tensor& v) const {
  return ((v - mean_) / std_).clamp_(-clip_range_, clip_range_);
}

void Normalizer::Save(torch::serialize::OutputArchive& archive, const std::string& prefix) const {
  archive.write(prefix + ".sum", at::tensor(sum_, at::kDouble));
  archive.write(prefix + ".sumsq", at::tensor(sumsq_, at::kDouble));
  archive.write(prefix + ".count", at::tensor({count_}, at::kDouble));
}

void Normalizer::Load(torch::serialize::InputArchive& archive, const std::string& prefix) {
  at::Tensor sum, sumsq, count;
  archive.read(prefix + ".sum", sum);
  archive.read(prefix + ".sumsq", sumsq);
  archive.read(prefix + ".count", count);
  if (sum.numel() != size_ || sumsq.numel() != size_ || count.numel() != 1) {
    throw std::runtime_error("normaliser " + prefix + ": expected statistics of size " +
                             std::to_string(size_) + ", got " + std::to_string(sum.numel()));
  }
  if (!(at::isfinite(sum).all().item<bool>() && at::isfinite(sumsq).all().item<bool>() &&
        at::isfinite(count).all().item<bool>())) {
    throw std::runtime_error("corrupt: non-finite values in normaliser " + prefix + " statistics");
  }
  sum = sum.to(at::kDouble).contiguous();
  sumsq = sumsq.to(at::kDouble).contiguous();
  sum_.assign(sum.data_ptr<double>(), sum.data_ptr<double>() + size_);
  sumsq_.assign(sumsq.data_ptr<double>(), sumsq.data_ptr<double>() + size_);
  count_ = count.to(at::kDouble).item<double>();
  Recompute();
}

}  // namespace ivpost::rl
