// The Kitchen2D pouring env behind the batched Simulator contract:
// theta [B, 4] = (grasp_ratio, rel_x, rel_y, dangle) -> x [B, 1] = reward.
// Each row is one pour in its own b2World on a fixed worker pool
// (util::WorkerPool); a pour has no randomness, so rewards depend on theta
// only, never on the worker count or the batch split.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "ivpost/envs/env_options.h"
#include "ivpost/envs/kitchen2d/kitchen2d_options.h"
#include "ivpost/envs/kitchen2d/pour.h"
#include "ivpost/inference/simulator.h"
#include "ivpost/util/worker_pool.h"

namespace ivpost::envs {

/// Asks the simulator `spec` describes for a PNG of row `row`'s final state at
/// `png_path` (Kitchen2dSpec::snapshot_png). Throws std::invalid_argument if
/// spec->type is not "kitchen2d_pour", the only env that draws one.
void RequestKitchen2dSnapshot(SimulatorSpec* spec, const std::string& png_path, int64_t row = 0);

class Kitchen2dPourSimulator : public inference::Simulator {
 public:
  /// Throws std::invalid_argument when parameter_dim != 4, workers < 1 or the
  /// cups fail kitchen2d::CheckContext. Starts `workers` threads.
  Kitchen2dPourSimulator(const Kitchen2dSpec& spec, int64_t workers, int64_t parameter_dim);

  /// One pour per row; ~1 ms per infeasible row, ~2.6 s per feasible row on one
  /// core (fast path). A row with a non-finite theta gets NaN. Writes the
  /// snapshot PNG when spec.snapshot_png is set and the batch holds
  /// spec.snapshot_row (a failed write is logged, not thrown).
  at::Tensor simulate(const at::Tensor& theta, const inference::BatchInfo& batch) override;
  int64_t output_dim() const override { return 1; }
  std::string name() const override { return "kitchen2d_pour"; }

  /// Per-row details of the last batch (x, steps, feasibility); rows that got
  /// NaN have feasible == false and reward NaN.
  const std::vector<kitchen2d::PourResult>& last_results() const { return last_; }
  const kitchen2d::CupContext& cups() const { return cups_; }

 private:
  Kitchen2dSpec spec_;
  kitchen2d::CupContext cups_;
  std::unique_ptr<util::WorkerPool> pool_;
  std::vector<kitchen2d::PourResult> last_;
};

}  // namespace ivpost::envs
