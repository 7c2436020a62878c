// The batched Simulator contract (docs/architecture.md). The inference code
// sees simulators only through this header.
#pragma once

#include <ATen/ATen.h>

#include <cstdint>
#include <functional>
#include <string>

namespace ivpost::inference {

/// Where a batch sits in an experiment. Simulators derive every random draw
/// from (seed, global row index) so that results do not depend on how rows are
/// split over workers or batches.
struct BatchInfo {
  uint64_t seed = 0;      ///< experiment seed
  int64_t round = 0;      ///< sequential round index (0 = prior)
  int64_t first_row = 0;  ///< global index of row 0 of this batch in the pooled dataset
  /// Optional: simulators that finish rows one by one may report how many of
  /// this batch are done (from any thread; the callee is thread-safe).
  std::function<void(int64_t rows_done)> progress;
};

/// A batched simulator: theta [B, D] (float32, the parameter space's own units)
/// -> x [B, C] (float32; C = 1 for a scalar reward). A rollout that diverges or
/// fails yields NaN in its row; it never throws for one bad row. Simulators
/// throw `SimulatorError` only when the simulator as a whole is broken (a crashed
/// child process, a protocol violation), naming the batch and row.
class Simulator {
 public:
  virtual ~Simulator() = default;
  virtual at::Tensor simulate(const at::Tensor& theta, const BatchInfo& batch) = 0;
  /// C, the number of columns of x.
  virtual int64_t output_dim() const = 0;
  /// Short name for logs ("command", "linear_gaussian", ...).
  virtual std::string name() const = 0;
  /// Whether x is a reward, the paper's r (Sec. 3.1: the instances "that will
  /// yield high reward"; a run asks for r >= r*), rather than an observation to condition
  /// on, as the benchmark tasks' and the linear-Gaussian oracle's x are: no
  /// simulation of those equals x_o, and x >= x_o in every column means
  /// nothing. Only the warning about a fixed r* that no simulation reached
  /// reads it (SequentialInference::Run).
  virtual bool x_is_reward() const { return true; }
};

/// A simulator that cannot continue (not a single failed rollout).
class SimulatorError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

}  // namespace ivpost::inference
