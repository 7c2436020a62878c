// DDPG + HER training configuration (`ivpost her train SPEC`). Defaults are
// TianhongDai's arguments.py / baselines' her/experiment/config.py DEFAULT_PARAMS
// (docs/her.md); the spec parser (experiment/her_spec.cc) fills and validates it, so
// rl/ does not depend on experiment/.
#pragma once

#include <cstdint>
#include <string>

#include "ivpost/envs/fetch/fetch_env.h"

namespace ivpost::rl {

struct DdpgOptions {
  int64_t hidden = 256;  ///< TD models.py: 3 x 256 ReLU layers, actor and critic
  int64_t layers = 3;
  double lr_actor = 1e-3;  ///< Adam
  double lr_critic = 1e-3;
  double polyak = 0.95;  ///< target <- polyak * target + (1 - polyak) * online
  double gamma = 0.98;
  double action_l2 = 1.0;
  double max_action = 1.0;
  double clip_obs = 200.0;  ///< o, g clipped before normalising
  double clip_range = 5.0;  ///< normalised values clipped to +-5
  double norm_eps = 0.01;   ///< normaliser std floor
};

struct HerOptions {
  int64_t epochs = 50;
  int64_t cycles = 50;   ///< per epoch
  int64_t batches = 40;  ///< gradient steps per cycle
  /// Episodes collected per cycle. TD: 2 per MPI worker; one process with 2N
  /// rollouts and batch 256N reproduces an N-worker run (docs/her.md, TD issue #19).
  int64_t rollouts_per_cycle = 2;
  int64_t batch_size = 256;
  /// Stand-ins S: the learner of S workers (TD / baselines MPI workers), each
  /// with rollouts_per_cycle / S episodes per cycle, its own replay buffer of
  /// buffer_episodes / S episodes, minibatches of batch_size / S rows and
  /// normaliser samples of its own episodes. Spread over the MPI ranks of
  /// `mpirun -np K` (K must divide S); 1 keeps one buffer (docs/her.md).
  int64_t stand_ins = 1;
  int64_t buffer_episodes = 20000;  ///< 1e6 transitions / 50 steps
  double replay_k = 4.0;            ///< future_p = 1 - 1 / (1 + k) = 0.8
  double noise_eps = 0.2;           ///< Gaussian exploration noise * max_action
  double random_eps = 0.3;          ///< probability of a uniform random action
  int64_t test_rollouts = 10;       ///< evaluation episodes per epoch
  /// Normaliser transitions per cycle, drawn by the HER sampler from the new
  /// episodes. TD: T = 50 per worker; baselines: T * rollouts (our default: -1).
  int64_t normalizer_samples = -1;
  /// Stop early once `stop_success` is reached in `stop_epochs` consecutive
  /// evaluations (<= 0 disables).
  double stop_success = 0.0;
  int64_t stop_epochs = 3;
  /// Episodes collected with the current policy before training resumes from a
  /// checkpoint (the replay buffer is not checkpointed). -1: one epoch's worth.
  int64_t resume_refill_episodes = -1;
  /// PickAndPlace only: the fraction of exploration episodes that start with the
  /// puck grasped and lifted (FetchEnv::ResetGrasped), from epoch
  /// `grasped_start_from_epoch` on. The HER paper's aid (Andrychowicz et al.
  /// 2017, §4: half of the training episodes start grasped); TD and baselines
  /// use none (0). Evaluation episodes never start grasped.
  double grasped_start = 0.0;
  int64_t grasped_start_from_epoch = 1;
};

struct HerConfig {
  std::string name = "her";
  uint64_t seed = 1;
  std::string device = "cpu";
  int64_t threads = 1;  ///< torch intra-op threads for the updates
  int64_t workers = 1;  ///< env-stepping threads
  envs::fetch::Task task = envs::fetch::Task::kPush;
  std::string model_path;  ///< MJCF; empty = DefaultTabletopPath()
  envs::fetch::PuckParams puck;
  DdpgOptions ddpg;
  HerOptions her;
  /// The training directory, kept in the repository (e.g. policies/training/push):
  /// state.pt (the small resumable checkpoint), metrics.csv, log.txt, events, policy_latest.pt.
  std::string training_dir;
  /// The exported TorchScript policy (e.g. policies/fetch_push.pt).
  std::string policy_out;
  int64_t final_eval_episodes = 1000;  ///< measured into the policy's metadata
  std::string output_dir = "runs";     ///< run directories: <output_dir>/<name>/<timestamp>
  std::string source_path;             ///< the spec file (for messages, provenance)
  std::string resolved_yaml;
};

}  // namespace ivpost::rl
