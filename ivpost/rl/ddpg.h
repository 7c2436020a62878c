// DDPG with HER's conventions (TianhongDai/hindsight-experience-replay
// rl_modules/ddpg_agent.py): critic target
// y = clamp(r + gamma Q'(s', pi'(s')), -1/(1-gamma), 0), no
// terminal mask; actor loss -Q(s, pi(s)) + action_l2 * (pi(s)/max)^2; the actor
// step then the critic step from the same batch; polyak target updates.
#pragma once

#include <ATen/ATen.h>
#include <torch/optim/adam.h>

#include <functional>
#include <memory>
#include <string>
#include <utility>

#include "ivpost/policies/torchscript_policy.h"
#include "ivpost/rl/her_config.h"
#include "ivpost/rl/networks.h"
#include "ivpost/rl/normalizer.h"
#include "ivpost/rl/replay_buffer.h"

namespace ivpost::rl {

struct UpdateStats {
  double actor_loss = 0, critic_loss = 0, q_mean = 0;
};

class DdpgAgent {
 public:
  DdpgAgent(int64_t obs_dim, int64_t goal_dim, int64_t action_dim, const DdpgOptions& options,
            uint64_t seed, at::Device device = at::kCPU);

  /// clip(o, +-clip_obs) and clip(g, ...) z-scored by the normalisers and joined: [B, od + gd].
  at::Tensor Inputs(const at::Tensor& obs, const at::Tensor& goal) const;
  /// Deterministic actions pi(o, g) in [-max, max], [B, action_dim] float32 on the cpu.
  at::Tensor Act(const at::Tensor& obs, const at::Tensor& goal);

  /// Adds HER-relabelled transitions to the normalisers (clipped like the inputs).
  void UpdateNormalizers(const Transitions& t);
  /// The clipped inputs' moments (obs, goal) of `t`, for a normaliser update
  /// that is combined over stand-ins and ranks before it is added.
  std::pair<Moments, Moments> NormalizerMoments(const Transitions& t) const;
  /// Adds moments from NormalizerMoments to the normalisers.
  void AddNormalizerMoments(const Moments& obs, const Moments& goal);
  /// One actor step and one critic step on the minibatch.
  UpdateStats Update(const Transitions& t);

  /// Called with the network (actor, then critic) between each backward pass
  /// and its Adam step: the gradients of the network's parameters are the mean
  /// over this process's rows, and the reducer may replace them (over MPI
  /// ranks: their average, her_trainer.cc). None (the default): no call.
  using GradientReducer = std::function<void(Mlp& network)>;
  void set_gradient_reducer(GradientReducer reducer) { reducer_ = std::move(reducer); }
  /// target <- polyak * target + (1 - polyak) * online, both networks.
  void SoftUpdateTargets();

  /// The actor with its normalisers for TorchScript export (cpu tensors).
  policies::ActorWeights ExportActor() const;

  void Save(torch::serialize::OutputArchive& archive) const;
  /// Throws std::runtime_error when the archive's networks do not match the options.
  void Load(torch::serialize::InputArchive& archive);

  const Normalizer& o_norm() const { return o_norm_; }
  const Normalizer& g_norm() const { return g_norm_; }
  Mlp& actor() { return actor_; }
  Mlp& critic() { return critic_; }
  Mlp& actor_target() { return actor_target_; }
  Mlp& critic_target() { return critic_target_; }

 private:
  int64_t obs_dim_, goal_dim_, action_dim_;
  DdpgOptions options_;
  at::Device device_;
  Normalizer o_norm_, g_norm_;
  Mlp actor_, critic_, actor_target_, critic_target_;
  std::unique_ptr<torch::optim::Adam> actor_optim_, critic_optim_;
  GradientReducer reducer_;
};

}  // namespace ivpost::rl
