// HER actors as self-contained TorchScript modules: the observation/goal
// normalisers (clip to ±clip_obs, z-score, clip to ±clip_range) and the actor
// MLP (ReLU hidden layers, max_action * tanh output) baked into one module with
//   forward(obs: Tensor[B,25], goal: Tensor[B,3]) -> Tensor[B,4]
// so that torch::jit::load in C++ and torch.jit.load in Python run the same
// policy. Built from C++ with torch::jit::Module::define (no Python needed);
// tools/her_to_torchscript.py builds the same format from a TianhongDai HER
// checkpoint (TD rl_modules/ddpg_agent.py saves model.pt; docs/policies.md).
#pragma once

#include <ATen/ATen.h>

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

namespace torch::jit {
struct Module;
}

namespace ivpost::policies {

/// The module's `format_version` attribute (docs/policies.md describes format 1:
/// buffers o_mean, o_std, g_mean, g_std; parameters fc<i>_weight/_bias for the
/// hidden layers and action_out_weight/_bias; float attributes clip_obs,
/// clip_range, max_action; int attributes obs_dim, goal_dim, action_dim,
/// num_hidden, format_version).
inline constexpr int64_t kPolicyFormatVersion = 1;

/// Everything that defines a HER actor, in TianhongDai's layout
/// (TD rl_modules/models.py, mpi_utils/normalizer.py): weights[i] is [out, in] like torch Linear.
struct ActorWeights {
  at::Tensor o_mean, o_std;         ///< [obs_dim] float32
  at::Tensor g_mean, g_std;         ///< [goal_dim]
  std::vector<at::Tensor> weights;  ///< fc1, fc2, fc3, action_out
  std::vector<at::Tensor> biases;
  double clip_obs = 200.0;  ///< TD arguments.py clip_obs
  double clip_range = 5.0;  ///< TD arguments.py clip_range
  double max_action = 1.0;  ///< action_space.high[0]
};

/// The small metadata file written beside a policy (`<policy>.yaml`).
struct PolicyMetadata {
  std::string task;  ///< reach | push | pickplace
  std::string obs_layout =
      "grip_pos3,object_pos3,object_rel_pos3,gripper_state2,object_rot3,object_velp3,object_velr3,"
      "grip_velp3,gripper_vel2";
  int64_t obs_dim = 25, goal_dim = 3, action_dim = 4;
  int64_t training_env_steps = 0;
  int64_t training_epochs = 0;
  uint64_t seed = 0;
  double measured_success = -1.0;  ///< fraction over `eval_episodes`; < 0 = not measured
  int64_t eval_episodes = 0;
  double train_wall_seconds = 0.0;
  std::string source;  ///< e.g. "ivpost her train experiments/her_push.yaml" or the converted file
};

/// Builds the scripted module. Throws std::invalid_argument naming the bad tensor
/// when shapes do not chain (obs+goal -> ... -> action) or values are not finite
/// (also when a std is <= 0 or clip_obs/clip_range/max_action is not > 0).
/// The tensors are copied (detached, float32, CPU): the module never shares
/// storage with the caller's networks. Any number of hidden layers (>= 0).
torch::jit::Module BuildPolicyModule(const ActorWeights& actor);

/// Writes `path` (TorchScript archive) and `path` + ".yaml" (metadata), each
/// atomically. Throws std::runtime_error naming the file on I/O errors, and
/// std::invalid_argument when BuildPolicyModule does or when meta's
/// obs_dim/goal_dim/action_dim differ from the actor's.
void SavePolicy(const ActorWeights& actor, const PolicyMetadata& meta, const std::string& path);

std::string MetadataPath(const std::string& policy_path);
/// Reads `<policy>.yaml`; a missing file gives defaults with task ""; a malformed one
/// throws std::runtime_error "<file>: <problem>".
PolicyMetadata LoadMetadata(const std::string& policy_path);
void SaveMetadata(const PolicyMetadata& meta, const std::string& policy_path);

/// A loaded policy, for batched inference. Act may be called from several threads
/// at once on one Policy (the TorchScript interpreter does not mutate the module;
/// tests/test_policy.cc runs two threads); copies share the module. About 2 ms per
/// Act at B = 500 for the 3x256 actor on one intra-op thread; keep intra-op threads
/// <= free cores (at::set_num_threads), oversubscribed OpenMP is ~50x slower.
class Policy {
 public:
  /// torch::jit::load plus checks: a forward method, a probe batch giving [B, action_dim]
  /// finite values. Throws std::runtime_error "<path>: <problem>" (missing file, not a
  /// TorchScript archive, wrong signature, wrong output shape).
  static Policy Load(const std::string& path);

  /// obs [B, obs_dim], goal [B, goal_dim] float32 CPU -> actions [B, action_dim] float32.
  /// Shapes checked with messages that name expected and actual (std::invalid_argument,
  /// e.g. "obs: expected [B, 25], got [3, 24]"). Runs under no-grad (not InferenceMode,
  /// so the result may be modified in place by the caller).
  at::Tensor Act(const at::Tensor& obs, const at::Tensor& goal) const;

  const PolicyMetadata& metadata() const { return meta_; }
  const std::string& path() const { return path_; }
  int64_t obs_dim() const { return meta_.obs_dim; }
  int64_t goal_dim() const { return meta_.goal_dim; }
  int64_t action_dim() const { return meta_.action_dim; }

 private:
  std::shared_ptr<torch::jit::Module> module_;
  PolicyMetadata meta_;
  std::string path_;
};

}  // namespace ivpost::policies
