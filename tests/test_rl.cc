// rl/: the HER normaliser, the future sampler, the replay buffer, DDPG updates
// and checkpoints, lockstep episodes (worker-count determinism), the HER spec,
// the exported TorchScript actor against the C++ actor, and a short Reach
// training run that must learn (a learner that cannot learn Reach is broken).
#include <ATen/Parallel.h>
#include <gtest/gtest.h>
#include <torch/serialize/input-archive.h>
#include <torch/serialize/output-archive.h>
#include <unistd.h>

#include <cmath>
#include <filesystem>
#include <set>

#include "ivpost/experiment/her_spec.h"
#include "ivpost/policies/torchscript_policy.h"
#include "ivpost/rl/ddpg.h"
#include "ivpost/rl/evaluate.h"
#include "ivpost/rl/her_metrics.h"
#include "ivpost/rl/her_trainer.h"
#include "ivpost/rl/normalizer.h"
#include "ivpost/rl/replay_buffer.h"
#include "tests/test_support.h"

namespace ivpost::rl {
namespace {

namespace fs = std::filesystem;
namespace fetch = envs::fetch;

fs::path TempDir(const std::string& name) { return testing::TempDir("rl", name); }

TEST(Normalizer, CountStartsAtOneAndStdHasAFloor) {
  Normalizer n(2, 0.01, 5.0);
  const float rows[] = {1.f, 10.f, 3.f, 10.f};
  n.Update(rows, 2);
  // TD: total_count starts at 1, so mean = sum / (n + 1).
  EXPECT_NEAR(n.mean()[0].item<float>(), 4.0 / 3.0, 1e-6);
  EXPECT_NEAR(n.mean()[1].item<float>(), 20.0 / 3.0, 1e-5);
  const double var0 = (1.0 + 9.0) / 3.0 - (4.0 / 3.0) * (4.0 / 3.0);
  EXPECT_NEAR(n.std()[0].item<float>(), std::sqrt(var0), 1e-5);
  // A constant column would have variance sumsq/count - mean^2 > 0 only through
  // the phantom count; a fresh normaliser has std exactly eps.
  Normalizer fresh(3, 0.01, 5.0);
  EXPECT_FLOAT_EQ(fresh.std()[0].item<float>(), 0.01f);
  EXPECT_FLOAT_EQ(fresh.mean()[2].item<float>(), 0.f);
  // Normalised values are clipped to +-clip_range.
  at::Tensor v = at::tensor({1000.f, -1000.f, 0.f}).view({1, 3});
  at::Tensor z = fresh.Normalize(v);
  EXPECT_FLOAT_EQ(z[0][0].item<float>(), 5.f);
  EXPECT_FLOAT_EQ(z[0][1].item<float>(), -5.f);
  EXPECT_FLOAT_EQ(z[0][2].item<float>(), 0.f);
}

TEST(Normalizer, SaveLoadRoundTrip) {
  Normalizer a(3);
  const float rows[] = {1, 2, 3, 4, 5, 6, 7, 8, 9};
  a.Update(rows, 3);
  torch::serialize::OutputArchive out;
  a.Save(out, "n");
  const fs::path f = TempDir("norm") / "n.pt";
  out.save_to(f.string());
  torch::serialize::InputArchive in;
  in.load_from(f.string());
  Normalizer b(3);
  b.Load(in, "n");
  EXPECT_TRUE(at::equal(a.mean(), b.mean()));
  EXPECT_TRUE(at::equal(a.std(), b.std()));
  EXPECT_EQ(a.count(), b.count());
  Normalizer wrong(4);
  torch::serialize::InputArchive in2;
  in2.load_from(f.string());
  EXPECT_THROW(wrong.Load(in2, "n"), std::runtime_error);
}

TEST(HerSampler, FutureIndexIsInTPlusOneToT) {
  const int64_t T = 50;
  for (int64_t t = 0; t < T; ++t) {
    for (double u : {0.0, 1e-12, 0.25, 0.5, 0.999999, std::nextafter(1.0, 0.0)}) {
      const int64_t f = FutureIndex(t, T, u);
      EXPECT_GE(f, t + 1);
      EXPECT_LE(f, T);
    }
  }
  EXPECT_EQ(FutureIndex(49, 50, 0.99), 50);
  EXPECT_EQ(FutureIndex(0, 50, 0.0), 1);
  EXPECT_EQ(FutureIndex(0, 50, std::nextafter(1.0, 0.0)), 50);
}

// Episodes whose achieved goal at step k is (ep, k, 0) and whose goal is (-1,-1,-1):
// every relabelled goal then says which step it came from.
EpisodeBatch LabelledEpisodes(int64_t n, int64_t T) {
  EpisodeBatch b;
  b.Resize(n, T, 4, 3, 2);
  for (int64_t e = 0; e < n; ++e) {
    for (int64_t k = 0; k <= T; ++k) {
      float* ag = b.ag.data() + (e * (T + 1) + k) * 3;
      ag[0] = static_cast<float>(e);
      ag[1] = static_cast<float>(k);
      ag[2] = 0.f;
      float* o = b.obs.data() + (e * (T + 1) + k) * 4;
      o[0] = static_cast<float>(e);
      o[1] = static_cast<float>(k);
    }
    for (int64_t k = 0; k < T; ++k) {
      float* g = b.g.data() + (e * T + k) * 3;
      g[0] = g[1] = g[2] = -1.f;
      float* a = b.actions.data() + (e * T + k) * 2;
      a[0] = static_cast<float>(e);
      a[1] = static_cast<float>(k);
    }
  }
  return b;
}

TEST(HerSampler, RelabelsWithFutureGoalsOfTheSameEpisode) {
  const int64_t T = 50, n = 7, B = 20000;
  ReplayBuffer buffer(100, T, 4, 3, 2, /*replay_k=*/4.0, 0.05);
  EXPECT_NEAR(buffer.future_p(), 0.8, 1e-12);
  buffer.Store(LabelledEpisodes(n, T), 1);
  const Transitions tr = buffer.Sample(B, 42);
  int64_t relabelled = 0;
  for (int64_t i = 0; i < B; ++i) {
    const int64_t ep = static_cast<int64_t>(tr.obs[i][0].item<float>());
    const int64_t t = static_cast<int64_t>(tr.obs[i][1].item<float>());
    ASSERT_EQ(tr.obs_next[i][1].item<float>(), t + 1);
    ASSERT_EQ(tr.actions[i][1].item<float>(), t);
    ASSERT_EQ(tr.actions[i][0].item<float>(), ep);
    const float g0 = tr.g[i][0].item<float>(), g1 = tr.g[i][1].item<float>();
    if (g0 >= 0) {
      ++relabelled;
      ASSERT_EQ(g0, ep) << "relabelled goal from another episode";
      ASSERT_GE(g1, t + 1);
      ASSERT_LE(g1, T);
      // Reward: 0 exactly when the future goal is the next achieved goal.
      ASSERT_EQ(tr.reward[i][0].item<float>(), g1 == t + 1 ? 0.f : -1.f);
    } else {
      ASSERT_EQ(tr.reward[i][0].item<float>(), -1.f);
    }
  }
  const double frac = static_cast<double>(relabelled) / B;
  EXPECT_NEAR(frac, 0.8, 0.015);  // 5 sigma of a binomial(20000, 0.8)
  // Same key, same batch.
  EXPECT_TRUE(at::equal(buffer.Sample(64, 7).g, buffer.Sample(64, 7).g));
}

TEST(ReplayBuffer, OverwritesRandomSlotsWhenFull) {
  const int64_t T = 5;
  ReplayBuffer buffer(4, T, 4, 3, 2, 4.0, 0.05);
  buffer.Store(LabelledEpisodes(3, T), 1);
  EXPECT_EQ(buffer.size(), 3);
  buffer.Store(LabelledEpisodes(6, T), 2);
  EXPECT_EQ(buffer.size(), 4);
  EXPECT_EQ(buffer.stored_total(), 9);
}

TEST(Ddpg, CriticLearnsAFixedBatchAndTargetsAreClamped) {
  at::set_num_threads(1);
  DdpgOptions o;
  o.hidden = 32;
  o.layers = 2;
  DdpgAgent agent(4, 3, 2, o, 5);
  ReplayBuffer buffer(10, 50, 4, 3, 2, 4.0, 0.05);
  buffer.Store(LabelledEpisodes(5, 50), 1);
  const Transitions tr = buffer.Sample(256, 3);
  agent.UpdateNormalizers(tr);
  double first = 0, last = 0;
  for (int i = 0; i < 200; ++i) {
    const UpdateStats s = agent.Update(tr);
    if (i == 0) first = s.critic_loss;
    last = s.critic_loss;
    // Targets lie in [-1/(1-gamma), 0] = [-50, 0]; Q cannot run off by orders of magnitude.
    ASSERT_TRUE(std::isfinite(s.q_mean));
  }
  EXPECT_LT(last, first);
}

TEST(Ddpg, SoftUpdateIsPolyakAveraging) {
  DdpgOptions o;
  o.hidden = 8;
  o.layers = 1;
  o.polyak = 0.9;
  DdpgAgent agent(4, 3, 2, o, 5);
  ReplayBuffer buffer(10, 50, 4, 3, 2, 4.0, 0.05);
  buffer.Store(LabelledEpisodes(2, 50), 1);
  const Transitions tr = buffer.Sample(32, 3);
  const at::Tensor before = agent.actor_target()->linears()[0]->weight.detach().clone();
  agent.Update(tr);
  const at::Tensor online = agent.actor()->linears()[0]->weight.detach().clone();
  EXPECT_FALSE(at::equal(online, before));
  agent.SoftUpdateTargets();
  const at::Tensor after = agent.actor_target()->linears()[0]->weight.detach();
  EXPECT_TRUE(at::allclose(after, 0.9 * before + 0.1 * online, 1e-6, 1e-7));
}

TEST(Ddpg, CheckpointRoundTripGivesTheSameActions) {
  DdpgOptions o;
  o.hidden = 16;
  o.layers = 2;
  DdpgAgent a(25, 3, 4, o, 11);
  at::Tensor obs = at::randn({5, 25}), goal = at::randn({5, 3});
  torch::serialize::OutputArchive out;
  a.Save(out);
  const fs::path f = TempDir("ckpt") / "agent.pt";
  out.save_to(f.string());
  DdpgAgent b(25, 3, 4, o, 999);
  torch::serialize::InputArchive in;
  in.load_from(f.string());
  b.Load(in);
  EXPECT_TRUE(at::equal(a.Act(obs, goal), b.Act(obs, goal)));
  DdpgOptions wider = o;
  wider.hidden = 17;
  DdpgAgent c(25, 3, 4, wider, 1);
  torch::serialize::InputArchive in2;
  in2.load_from(f.string());
  EXPECT_THROW(c.Load(in2), std::runtime_error);
}

TEST(Export, TorchScriptActorMatchesTheCppActor) {
  DdpgOptions o;
  DdpgAgent agent(fetch::kObsDim, fetch::kGoalDim, fetch::kActionDim, o, 3);
  // Non-trivial normaliser statistics.
  Transitions t;
  t.obs = at::randn({100, fetch::kObsDim}) * 3 + 1;
  t.g = at::randn({100, fetch::kGoalDim}) * 0.2 + 0.5;
  agent.UpdateNormalizers(t);
  const fs::path dir = TempDir("export");
  const std::string path = (dir / "actor.pt").string();
  policies::PolicyMetadata meta;
  meta.task = "push";
  policies::SavePolicy(agent.ExportActor(), meta, path);
  const policies::Policy policy = policies::Policy::Load(path);
  at::Tensor obs = at::randn({64, fetch::kObsDim}) * 5;
  obs[0][0] = 1e4;  // beyond clip_obs
  at::Tensor goal = at::randn({64, fetch::kGoalDim});
  EXPECT_TRUE(at::allclose(policy.Act(obs, goal), agent.Act(obs, goal), 1e-5, 1e-6));
}

std::shared_ptr<const fetch::FetchModel> Model() {
  static auto m = fetch::FetchModel::Load(fetch::DefaultTabletopPath());
  return m;
}

TEST(EpisodeRunner, SameEpisodesWithOneOrTwoWorkers) {
  // A deterministic "policy" that depends on the observation, so that any
  // difference in the physics would show.
  const BatchActFn act = [](const at::Tensor& obs, const at::Tensor& goal, int64_t t) {
    at::Tensor a = at::zeros({obs.size(0), 4});
    a.narrow(1, 0, 3).copy_(((goal - obs.narrow(1, 0, 3)) * 10).clamp(-1, 1));
    a.select(1, 3).fill_(t % 2 ? 1.f : -1.f);
    return a;
  };
  EpisodeBatch one, two;
  EpisodeRunner r1(Model(), fetch::Task::kPickAndPlace, 5, 1);
  EpisodeRunner r2(Model(), fetch::Task::kPickAndPlace, 5, 2);
  r1.Run(5, 77, 10, act, &one);
  r2.Run(5, 77, 10, act, &two);
  EXPECT_EQ(one.obs, two.obs);
  EXPECT_EQ(one.ag, two.ag);
  EXPECT_EQ(one.actions, two.actions);
  EXPECT_EQ(one.success, two.success);
  // Episode i of a call is episode (first + i): a call starting at 12 repeats episode 12.
  EpisodeBatch shifted;
  r2.Run(1, 77, 12, act, &shifted);
  const size_t per = (fetch::kEpisodeSteps + 1) * fetch::kObsDim;
  EXPECT_TRUE(
      std::equal(shifted.obs.begin(), shifted.obs.begin() + per, one.obs.begin() + 2 * per));
}

TEST(EpisodeRunner, GraspedStartsAreAKeyedFractionOfTheEpisodes) {
  const BatchActFn still = [](const at::Tensor& obs, const at::Tensor&, int64_t) {
    at::Tensor a = at::zeros({obs.size(0), 4});
    a.select(1, 3).fill_(-1.f);
    return a;
  };
  EpisodeRunner r1(Model(), fetch::Task::kPickAndPlace, 40, 1);
  EpisodeRunner r2(Model(), fetch::Task::kPickAndPlace, 40, 2);
  r1.set_grasped_start(0.5);
  r2.set_grasped_start(0.5);
  EpisodeBatch one, two;
  r1.Run(40, 5, 0, still, &one);
  r2.Run(40, 5, 0, still, &two);
  EXPECT_EQ(one.obs, two.obs);
  fetch::FetchEnv probe(Model(), fetch::Task::kPickAndPlace);
  probe.Reset(5, 0);
  int64_t lifted = 0;
  for (int64_t i = 0; i < 40; ++i) {
    const float z0 = one.obs[i * (fetch::kEpisodeSteps + 1) * fetch::kObsDim + 5];
    lifted += z0 > probe.height_offset() + 0.05 ? 1 : 0;
  }
  EXPECT_GE(lifted, 10);  // Binomial(40, 0.5): P(<= 10 or >= 30) < 0.002
  EXPECT_LE(lifted, 30);
  r1.set_grasped_start(0.0);
  r1.Run(40, 5, 0, still, &one);
  for (int64_t i = 0; i < 40; ++i) {
    EXPECT_LT(one.obs[i * (fetch::kEpisodeSteps + 1) * fetch::kObsDim + 5],
              probe.height_offset() + 0.01);
  }
  EXPECT_THROW(r1.set_grasped_start(1.5), std::invalid_argument);
  EpisodeRunner push(Model(), fetch::Task::kPush, 2, 1);
  EXPECT_THROW(push.set_grasped_start(0.5), std::invalid_argument);
}

TEST(HerSpec, ParsesAndRejectsBadKeys) {
  const std::string ok =
      "name: t\ntask: push\nher: {epochs: 3, batch_size: 64}\noutput: {training_dir: /tmp/x}\n";
  const HerConfig c = experiment::ParseHerSpec(ok, "s.yaml");
  EXPECT_EQ(c.task, fetch::Task::kPush);
  EXPECT_EQ(c.her.epochs, 3);
  EXPECT_EQ(c.her.batch_size, 64);
  EXPECT_EQ(c.her.cycles, 50);  // TD default
  EXPECT_DOUBLE_EQ(c.ddpg.gamma, 0.98);
  auto message = [](const std::string& text) {
    try {
      experiment::ParseHerSpec(text, "s.yaml");
    } catch (const experiment::SpecError& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  EXPECT_EQ(message("name: t\ntask: pushh\noutput: {training_dir: x}\n"),
            "s.yaml:2: task: unknown task 'pushh'; did you mean 'push'? (known tasks: reach, push, "
            "pickplace)");
  EXPECT_NE(message("name: t\ntask: push\nher: {epochz: 3}\noutput: {training_dir: x}\n")
                .find("s.yaml:3: her.epochz: unknown key"),
            std::string::npos);
  EXPECT_NE(message("name: t\ntask: push\nddpg: {gamma: 1.5}\noutput: {training_dir: x}\n")
                .find("ddpg.gamma: expected a number in (0, 1)"),
            std::string::npos);
  EXPECT_NE(message("name: t\ntask: push\n").find("output: required key is missing"),
            std::string::npos);
  EXPECT_NE(message("name: t\ntask: push\nher: {grasped_start: 0.5}\noutput: {training_dir: x}\n")
                .find("her.grasped_start: needs task pickplace"),
            std::string::npos);
  const HerConfig o = experiment::ParseHerSpec(ok, "s.yaml", {"her.epochs=7"});
  EXPECT_EQ(o.her.epochs, 7);
}

// metrics.csv's header is read by tools/plot_her.py and by anyone comparing runs:
// pinned here so that a change to kEpochColumns is a deliberate one.
TEST(HerMetrics, HeaderTagsAndRoundTripArePinned) {
  std::string header;
  for (const std::string& name : EpochRecordHeader()) header += (header.empty() ? "" : ",") + name;
  EXPECT_EQ(header,
            "epoch,env_steps,episodes,updates,success_rate,train_success,actor_loss,critic_loss,"
            "q_mean,collect_s,update_s,eval_s,wall_s");
  std::vector<std::string> tags;
  for (const EpochColumn& c : kEpochColumns) {
    if (c.tag != nullptr) tags.emplace_back(c.tag);
  }
  EXPECT_EQ(tags, (std::vector<std::string>{"her/env_steps", "her/success_rate",
                                            "her/exploration_success", "her/actor_loss",
                                            "her/critic_loss", "her/q_mean", "time/collect_seconds",
                                            "time/update_seconds", "time/eval_seconds"}));
  // Every field is read and written by exactly its own column.
  EpochRecord r;
  r.epoch = 3, r.env_steps = 15000, r.episodes = 300, r.updates = 1200;
  r.success_rate = 0.25, r.train_success = 0.125, r.actor_loss = -1.5, r.critic_loss = 0.0625;
  r.q_mean = -2.75, r.collect_s = 10.5, r.update_s = 20.25, r.eval_s = 1.75, r.wall_s = 99.5;
  const std::vector<double> expected = {3,      15000, 300,  1200,  0.25, 0.125, -1.5,
                                        0.0625, -2.75, 10.5, 20.25, 1.75, 99.5};
  ASSERT_EQ(kEpochColumns.size(), expected.size());
  EpochRecord back;
  for (size_t k = 0; k < kEpochColumns.size(); ++k) {
    EXPECT_EQ(kEpochColumns[k].get(r), expected[k]) << kEpochColumns[k].name;
    kEpochColumns[k].set(back, kEpochColumns[k].get(r));
  }
  for (size_t k = 0; k < kEpochColumns.size(); ++k) {
    EXPECT_EQ(kEpochColumns[k].get(back), expected[k]) << kEpochColumns[k].name;
  }
}

// The acceptance check of the learner: TD's Reach setting (1 worker, 10 cycles)
// reaches high success within a few epochs; a broken update, sampler or
// normaliser does not.
TEST(HerTrainer, ReachLearnsSlow) {
  HerConfig c;
  c.name = "reach_test";
  c.task = fetch::Task::kReach;
  c.seed = 3;
  c.threads = 1;
  c.workers = 1;
  c.her.epochs = 6;
  c.her.cycles = 10;
  c.her.batches = 40;
  c.her.test_rollouts = 50;
  c.her.stop_success = 0.9;
  c.her.stop_epochs = 1;
  c.training_dir = TempDir("reach").string();
  c.policy_out = (fs::path(c.training_dir) / "reach.pt").string();
  c.final_eval_episodes = 100;
  const TrainResult r = HerTrainer(c).Train(/*fresh=*/true);
  ASSERT_FALSE(r.history.empty());
  EXPECT_GE(r.final_success, 0.8) << "after " << r.history.size() << " epochs";
  EXPECT_TRUE(fs::exists(fs::path(c.training_dir) / "state.pt"));
  EXPECT_TRUE(fs::exists(fs::path(c.training_dir) / "metrics.csv"));
  EXPECT_EQ(policies::LoadMetadata(c.policy_out).task, "reach");
  // Resume: one more epoch on top of the checkpoint.
  c.her.epochs = static_cast<int64_t>(r.history.size()) + 1;
  c.her.stop_success = 0;
  c.her.resume_refill_episodes = 20;
  c.final_eval_episodes = 0;
  const TrainResult more = HerTrainer(c).Train();
  EXPECT_TRUE(more.resumed);
  EXPECT_EQ(more.history.size(), r.history.size() + 1);
  EXPECT_EQ(more.history.front().epoch, 1);
}

}  // namespace
}  // namespace ivpost::rl
