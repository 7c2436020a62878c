// Episode replay buffer with the HER "future" sampler (TD her_modules/her.py,
// rl_modules/replay_buffer.py; baselines her/her_sampler.py). Whole episodes are
// stored: obs and achieved goals have T+1 entries, goals and actions T. When
// full, new episodes overwrite random slots (TD's _get_storage_idx), not FIFO.
// Every random draw is counter-based, keyed by (seed, call index), so sampling
// does not depend on threads and a given buffer + key gives the same batch.
#pragma once

#include <ATen/ATen.h>

#include <cstdint>
#include <vector>

namespace ivpost::rl {

/// n episodes of T steps, row-major float32 buffers.
struct EpisodeBatch {
  int64_t n = 0, T = 0, obs_dim = 0, goal_dim = 0, action_dim = 0;
  std::vector<float> obs;        ///< [n, T+1, obs_dim]
  std::vector<float> ag;         ///< [n, T+1, goal_dim] achieved goals
  std::vector<float> g;          ///< [n, T, goal_dim] desired goals
  std::vector<float> actions;    ///< [n, T, action_dim]
  std::vector<uint8_t> success;  ///< [n] is_success at the last step

  void Resize(int64_t n_, int64_t T_, int64_t obs_dim_, int64_t goal_dim_, int64_t action_dim_);
  double SuccessRate() const;
  /// Episodes [begin, begin + count) as a batch of their own (a stand-in's share).
  EpisodeBatch Slice(int64_t begin, int64_t count) const;
};

/// A sampled minibatch (float32 tensors, un-normalised).
struct Transitions {
  at::Tensor obs, obs_next;  ///< [B, obs_dim]
  at::Tensor g;              ///< [B, goal_dim] (relabelled)
  at::Tensor actions;        ///< [B, action_dim]
  at::Tensor reward;         ///< [B, 1], -(|ag_next - g| > threshold)
};

/// The future-strategy draw for one sample: with probability future_p replace
/// the goal by the achieved goal at t + 1 + floor(u * (T - t)), an index in
/// [t+1, T]. Exposed for tests.
int64_t FutureIndex(int64_t t, int64_t T, double u);

class ReplayBuffer {
 public:
  ReplayBuffer(int64_t capacity_episodes, int64_t T, int64_t obs_dim, int64_t goal_dim,
               int64_t action_dim, double replay_k, double distance_threshold);

  /// Stores every episode of `batch`; `key` seeds the overwrite slots once full.
  void Store(const EpisodeBatch& batch, uint64_t key);
  /// `batch_size` HER transitions from the stored episodes, draws keyed by `key`.
  Transitions Sample(int64_t batch_size, uint64_t key) const;
  /// The same sampler over a batch of episodes that is not (yet) stored: used for
  /// the normaliser update, which sees relabelled goals (TD _update_normalizer).
  static Transitions SampleFrom(const EpisodeBatch& episodes, int64_t batch_size, uint64_t key,
                                double future_p, double distance_threshold);

  int64_t size() const { return size_; }
  int64_t capacity() const { return capacity_; }
  double future_p() const { return future_p_; }
  int64_t stored_total() const { return stored_total_; }

 private:
  int64_t capacity_, T_, obs_dim_, goal_dim_, action_dim_;
  double future_p_, threshold_;
  int64_t size_ = 0;
  int64_t stored_total_ = 0;
  EpisodeBatch data_;  // n = capacity
};

}  // namespace ivpost::rl
