#include "ivpost/inference/dataset.h"

#include <torch/serialize.h>

#include <stdexcept>

#include "ivpost/io/verified_archive.h"

namespace ivpost::inference {

Dataset::Dataset(int64_t theta_dim, int64_t x_dim)
    : theta_(at::empty({0, theta_dim}, at::kFloat)),
      x_(at::empty({0, x_dim}, at::kFloat)),
      round_(at::empty({0}, at::kLong)),
      valid_(at::empty({0}, at::kBool)) {}

int64_t Dataset::Append(const at::Tensor& theta, const at::Tensor& x, int64_t round) {
  if (theta.dim() != 2 || theta.size(1) != theta_dim() || x.dim() != 2 || x.size(1) != x_dim() ||
      x.size(0) != theta.size(0)) {
    throw std::invalid_argument(
        "dataset: expected theta [B, " + std::to_string(theta_dim()) + "] and x [B, " +
        std::to_string(x_dim()) + "], got [" + std::to_string(theta.size(0)) + ", " +
        std::to_string(theta.dim() > 1 ? theta.size(1) : -1) + "] and [" +
        std::to_string(x.size(0)) + ", " + std::to_string(x.dim() > 1 ? x.size(1) : -1) + "]");
  }
  const at::Tensor t = theta.detach().to(at::kCPU, at::kFloat);
  const at::Tensor xx = x.detach().to(at::kCPU, at::kFloat);
  const at::Tensor ok = at::isfinite(xx).all(1) & at::isfinite(t).all(1);
  theta_ = at::cat({theta_, t});
  x_ = at::cat({x_, xx});
  round_ = at::cat({round_, at::full({t.size(0)}, round, at::kLong)});
  valid_ = at::cat({valid_, ok});
  return t.size(0) - ok.sum().item<int64_t>();
}

int64_t Dataset::num_valid() const { return valid_.sum().item<int64_t>(); }

int64_t Dataset::max_round() const { return size() == 0 ? -1 : round_.max().item<int64_t>(); }

at::Tensor Dataset::ValidIndices(int64_t first_round) const {
  return at::nonzero(valid_ & round_.ge(first_round)).flatten();
}

Dataset Dataset::Slice(int64_t begin, int64_t end) const {
  Dataset out;
  out.theta_ = theta_.slice(0, begin, end).clone();
  out.x_ = x_.slice(0, begin, end).clone();
  out.round_ = round_.slice(0, begin, end).clone();
  out.valid_ = valid_.slice(0, begin, end).clone();
  return out;
}

void Dataset::Save(const std::string& path) const {
  torch::serialize::OutputArchive archive;
  archive.write("theta", theta_);
  archive.write("x", x_);
  archive.write("round", round_);
  archive.write("valid", valid_);
  io::SaveVerifiedArchive(archive, path);
}

Dataset Dataset::Load(const std::string& path) {
  Dataset d;
  // Checks the integrity record (io/verified_archive.h) before anything is parsed.
  torch::serialize::InputArchive archive =
      io::LoadVerifiedArchive(path, "not a readable dataset file").archive;
  try {
    archive.read("theta", d.theta_);
    archive.read("x", d.x_);
    archive.read("round", d.round_);
    archive.read("valid", d.valid_);
  } catch (const std::exception&) {  // c10::Error, or jit errors for missing attributes
    throw std::runtime_error(path + ": not a readable dataset file");
  }
  const int64_t n = d.theta_.size(0);
  if (d.theta_.dim() != 2 || d.x_.dim() != 2 || d.x_.size(0) != n || d.round_.size(0) != n ||
      d.valid_.size(0) != n) {
    throw std::runtime_error(path + ": dataset tensors have inconsistent shapes");
  }
  return d;
}

}  // namespace ivpost::inference
