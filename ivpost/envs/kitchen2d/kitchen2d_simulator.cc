#include "ivpost/envs/kitchen2d/kitchen2d_simulator.h"

#include <spdlog/spdlog.h>

#include <atomic>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>

#include "ivpost/envs/kitchen2d/snapshot.h"
#include "ivpost/io/log.h"
#include "ivpost/util/timer.h"

namespace ivpost::envs {
void RequestKitchen2dSnapshot(SimulatorSpec* spec, const std::string& png_path, int64_t row) {
  if (spec->type != "kitchen2d_pour")
    throw std::invalid_argument("only kitchen2d_pour draws a snapshot");
  spec->mutable_options<Kitchen2dSpec>().snapshot_png = png_path;
  spec->mutable_options<Kitchen2dSpec>().snapshot_row = row;
}

Kitchen2dPourSimulator::Kitchen2dPourSimulator(const Kitchen2dSpec& spec, int64_t workers,
                                               int64_t parameter_dim)
    : spec_(spec) {
  if (parameter_dim != 4) {
    throw std::invalid_argument(
        "kitchen2d_pour: expected 4 parameters (grasp_ratio, rel_x, rel_y, dangle), got " +
        std::to_string(parameter_dim));
  }
  cups_.target_width = spec.target_width;
  cups_.target_height = spec.target_height;
  cups_.source_width = spec.source_width;
  cups_.source_height = spec.source_height;
  if (const std::string why = kitchen2d::CheckContext(cups_); !why.empty()) {
    throw std::invalid_argument("kitchen2d_pour: " + why);
  }
  pool_ = std::make_unique<util::WorkerPool>(workers);
}

at::Tensor Kitchen2dPourSimulator::simulate(const at::Tensor& theta,
                                            const inference::BatchInfo& batch) {
  if (theta.dim() != 2 || theta.size(1) != 4) {
    throw std::invalid_argument("kitchen2d_pour: expected theta [B, 4], got " +
                                std::to_string(theta.dim()) + "-d with " +
                                std::to_string(theta.dim() == 2 ? theta.size(1) : 0) + " columns");
  }
  const at::Tensor t = theta.to(at::kCPU, at::kDouble).contiguous();
  const int64_t rows = t.size(0);
  const double* th = t.data_ptr<double>();
  const int64_t snapshot_local = spec_.snapshot_row - batch.first_row;
  const bool want_snapshot =
      !spec_.snapshot_png.empty() && snapshot_local >= 0 && snapshot_local < rows;

  last_.assign(static_cast<size_t>(rows), kitchen2d::PourResult{});
  const auto start = util::Clock::now();
  // Each item owns its PourResult slot; SimulatePour builds its own world, so
  // the workers share nothing but read-only inputs (and the progress count).
  std::atomic<int64_t> done{0};
  pool_->ParallelFor(rows, [&](int64_t i, int64_t /*worker*/) {
    kitchen2d::PourOptions opt;
    opt.literal = spec_.literal;
    opt.keep_scene = want_snapshot && i == snapshot_local;
    const kitchen2d::PourAction act{th[i * 4], th[i * 4 + 1], th[i * 4 + 2], th[i * 4 + 3]};
    kitchen2d::PourResult& r = last_[static_cast<size_t>(i)];
    try {
      r = kitchen2d::SimulatePour(act, cups_, opt);
    } catch (const std::exception&) {
      // A non-finite theta: this row fails (NaN), the batch goes on.
      r = kitchen2d::PourResult{};
      r.reward = std::numeric_limits<double>::quiet_NaN();
    }
    const int64_t finished = ++done;
    if (batch.progress) batch.progress(finished);
  });
  const double seconds = util::SecondsSince(start);

  at::Tensor x = at::empty({rows, 1}, at::kFloat);
  float* out = x.data_ptr<float>();
  int64_t feasible = 0, failed = 0, good = 0;
  for (int64_t i = 0; i < rows; ++i) {
    const auto& r = last_[static_cast<size_t>(i)];
    out[i] = static_cast<float>(r.reward);
    feasible += r.feasible ? 1 : 0;
    failed += std::isnan(r.reward) ? 1 : 0;
    good += r.reward > 0 ? 1 : 0;
  }
  io::Logger()->info(
      "kitchen2d_pour: round {} rows {}..{}: {} feasible, {} with x > 0.95, {} failed; {:.1f} s on "
      "{} workers",
      batch.round, batch.first_row, batch.first_row + rows - 1, feasible, good, failed, seconds,
      pool_->size());
  if (want_snapshot) {
    try {
      kitchen2d::WriteScenePng(last_[static_cast<size_t>(snapshot_local)].scene,
                               spec_.snapshot_png);
      io::Logger()->info("kitchen2d_pour: wrote the final state of row {} to {}",
                         spec_.snapshot_row, spec_.snapshot_png);
    } catch (const std::exception& e) {
      io::Logger()->warn("kitchen2d_pour: cannot write snapshot {}: {}", spec_.snapshot_png,
                         e.what());
    }
    last_[static_cast<size_t>(snapshot_local)].scene.clear();
  }
  return x;
}

}  // namespace ivpost::envs
