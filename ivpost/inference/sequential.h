// The sequential loop of the paper's Algorithm 1 over the Simulator contract:
//   for k = 0..N-1:
//     theta ~ proposal (the prior at k = 0, else q(theta | r*) inside the prior)
//     x = simulate(theta); append (theta, x, k) to the pooled dataset
//     train q on all rounds (APT: NLL at k = 0, atomic loss after)
//     r* = rule(dataset); proposal = q(. | r*)
// Every random draw comes from a stream keyed by (seed, round, purpose), and
// the whole state after a round is (dataset, flow weights, r*), so a run
// resumed from any round's checkpoint continues exactly as an uninterrupted one.
#pragma once

#include <c10/core/Device.h>

#include <string>
#include <vector>

#include "ivpost/flows/conditional_flow.h"
#include "ivpost/inference/apt_trainer.h"
#include "ivpost/inference/dataset.h"
#include "ivpost/inference/options.h"
#include "ivpost/inference/parameter_space.h"
#include "ivpost/inference/posterior.h"
#include "ivpost/inference/simulator.h"

namespace ivpost::inference {

struct RoundSummary {
  int64_t round = 0;
  int64_t simulations = 0;   ///< rows simulated this round
  int64_t invalid = 0;       ///< of which NaN/inf
  double reward_mean = 0.0;  ///< x column 0 over this round's valid rows
  double reward_min = 0.0;
  double reward_max = 0.0;
  double reward_std = 0.0;
  std::vector<double> condition;  ///< r* chosen after this round
  double acceptance = 1.0;        ///< fraction of q(. | r*) inside the prior (next proposal)
  TrainResult training;
  double simulate_seconds = 0.0;
  double train_seconds = 0.0;
  double round_seconds = 0.0;
};

/// Hooks for the experiment layer (run directory, TensorBoard, progress). The
/// inference code itself writes nothing.
class SequentialObserver {
 public:
  virtual ~SequentialObserver() = default;
  virtual void OnRoundStart(int64_t round, int64_t simulations) {}
  /// Forwarded from simulators that report rows done (BatchInfo::progress); any thread.
  virtual void OnSimulationProgress(int64_t round, int64_t rows_done, int64_t rows) {}
  virtual void OnSimulated(int64_t round, const at::Tensor& theta, const at::Tensor& x) {}
  virtual void OnEpoch(int64_t round, const EpochRecord& record) {}
  /// After round `summary.round` is complete; `state` is everything a resume needs.
  virtual void OnRoundEnd(const RoundSummary& summary, const class SequentialInference& state) {}
};

/// r* from the pooled valid rows (C columns). Throws std::runtime_error when no
/// row is valid (nothing to condition on).
std::vector<double> ChooseCondition(const ConditionRule& rule, const Dataset& data);

class SequentialInference {
 public:
  /// `flow_options` picks the estimator (MafOptions or NsfOptions convert to it).
  SequentialInference(ParameterSpace space, Simulator& simulator, flows::FlowOptions flow_options,
                      SequentialOptions options, c10::Device device = c10::Device(c10::kCPU));

  /// Runs rounds next_round()..options.rounds-1. A SimulatorError or training
  /// error propagates; rounds already completed (and reported through
  /// OnRoundEnd) are untouched, so the run can be resumed.
  std::vector<RoundSummary> Run(SequentialObserver* observer = nullptr);

  /// Saves / restores the state after the last completed round (one file,
  /// written atomically). Restore checks that dimensions match.
  void SaveCheckpoint(const std::string& path) const;
  void LoadCheckpoint(const std::string& path);
  /// The rounds a checkpoint file holds (its next_round), read without
  /// restoring anything: whether a run directory's run is complete.
  static int64_t SavedRounds(const std::string& path);

  int64_t next_round() const { return next_round_; }
  const Dataset& data() const { return data_; }
  const std::vector<double>& condition() const { return condition_; }
  const flows::Flow& flow() const { return flow_; }
  const ParameterSpace& space() const { return prior_.space(); }
  const SequentialOptions& options() const { return options_; }
  const flows::FlowOptions& flow_options() const { return flow_options_; }
  /// q(. | r*) inside the prior; valid once a round has completed.
  Posterior posterior() const;

 private:
  at::Tensor DrawProposal(int64_t round) const;

  BoxUniform prior_;
  Simulator& simulator_;
  flows::FlowOptions flow_options_;
  SequentialOptions options_;
  c10::Device device_;
  flows::Flow flow_;
  AptTrainer trainer_;
  Dataset data_;
  std::vector<double> condition_;
  int64_t next_round_ = 0;
};

}  // namespace ivpost::inference
