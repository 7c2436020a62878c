// FetchBox behind the batched Simulator contract (docs/fetchbox.md):
// theta [B, D] with named columns (x, y, mass, radius, half_height,
// sliding_friction, torsional_friction, rolling_friction; any subset, any
// order) -> x [B, 1] = 1 if the puck rests inside the box after the policy's
// 50 steps and the settle phase, else 0; NaN for a row whose puck or start is
// refused or whose physics diverged. Rollouts run on a fetch::FetchRolloutPool
// (lockstep, one batched policy call per env step and chunk), so x depends on
// (theta row, global row) only, never on workers or batch splits.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "ivpost/envs/fetch/rollout_pool.h"
#include "ivpost/envs/fetchbox/fetchbox.h"
#include "ivpost/envs/fetchbox/fetchbox_options.h"
#include "ivpost/inference/simulator.h"

namespace ivpost::envs {

/// Per-row details of the last batch.
struct FetchBoxRow {
  float reward = 0.0f;  ///< 0, 1 or NaN
  bool ok = false, diverged = false;
  std::array<double, 3> goal{};
  std::array<double, 3> puck_policy_end{};  ///< puck centre after the 50 policy steps
  std::array<double, 3> puck_end{};         ///< after settling: what InsideBox judged
};

class FetchBoxSimulator : public inference::Simulator {
 public:
  /// From a spec: loads spec.model (or assets/fetchbox/fetchbox.xml) and the
  /// TorchScript policy. The task is spec.task, else the policy's metadata task.
  /// Throws SimulatorError naming the file when the model or policy cannot be
  /// loaded, when the task is unknown or contradicts the policy's metadata;
  /// std::invalid_argument for bad parameter names or options.
  FetchBoxSimulator(const FetchBoxSpec& spec, int64_t workers,
                    const std::vector<std::string>& parameter_names,
                    const std::string& policy_path);

  /// With any batched controller (tests, scripted checks, benchmarks).
  FetchBoxSimulator(const FetchBoxSpec& spec, int64_t workers,
                    const std::vector<std::string>& parameter_names, fetch::Task task,
                    fetch::BatchPolicyFn policy);

  /// One rollout per row; about 20-30 ms of one core per row (70 env steps plus
  /// a SetPuck when the puck changes). Rows beyond a failed one still run.
  at::Tensor simulate(const at::Tensor& theta, const inference::BatchInfo& batch) override;
  int64_t output_dim() const override { return 1; }
  std::string name() const override { return "fetchbox"; }

  fetch::Task task() const { return task_; }
  const fetchbox::BoxGeometry& box() const { return box_; }
  const std::vector<FetchBoxRow>& last_rows() const { return rows_; }
  /// The rollouts behind last_rows() (final observation and all).
  const std::vector<fetch::FetchRolloutResult>& last_results() const { return results_; }
  const fetch::FetchRolloutStats& last_stats() const { return pool_->last_stats(); }

 private:
  void Init(const FetchBoxSpec& spec, int64_t workers,
            const std::vector<std::string>& parameter_names);

  fetch::Task task_ = fetch::Task::kPush;
  fetch::BatchPolicyFn policy_;
  std::shared_ptr<const fetch::FetchModel> model_;
  fetchbox::BoxGeometry box_;
  std::unique_ptr<fetchbox::ThetaMapper> mapper_;
  std::unique_ptr<fetch::FetchRolloutPool> pool_;
  std::vector<fetch::FetchRolloutJob> jobs_;
  std::vector<fetch::FetchRolloutResult> results_;
  std::vector<FetchBoxRow> rows_;
};

}  // namespace ivpost::envs
