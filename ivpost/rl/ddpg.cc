#include "ivpost/rl/ddpg.h"

#include <ATen/CPUGeneratorImpl.h>
#include <torch/autograd.h>
#include <torch/serialize/input-archive.h>
#include <torch/serialize/output-archive.h>

#include <stdexcept>

namespace ivpost::rl {
namespace {

void SetRequiresGrad(Mlp& m, bool on) {
  for (auto& p : m->parameters()) p.set_requires_grad(on);
}

void CopyParameters(Mlp& from, Mlp& to) {
  at::NoGradGuard no_grad;
  auto src = from->parameters();
  auto dst = to->parameters();
  for (size_t i = 0; i < src.size(); ++i) dst[i].copy_(src[i]);
}

}  // namespace

DdpgAgent::DdpgAgent(int64_t obs_dim, int64_t goal_dim, int64_t action_dim,
                     const DdpgOptions& options, uint64_t seed, at::Device device)
    : obs_dim_(obs_dim),
      goal_dim_(goal_dim),
      action_dim_(action_dim),
      options_(options),
      device_(device),
      o_norm_(obs_dim, options.norm_eps, options.clip_range),
      g_norm_(goal_dim, options.norm_eps, options.clip_range),
      actor_(obs_dim + goal_dim, options.hidden, options.layers, action_dim, "action_out"),
      critic_(obs_dim + goal_dim + action_dim, options.hidden, options.layers, 1, "q_out"),
      actor_target_(obs_dim + goal_dim, options.hidden, options.layers, action_dim, "action_out"),
      critic_target_(obs_dim + goal_dim + action_dim, options.hidden, options.layers, 1, "q_out") {
  // One generator for both networks: the seed alone fixes the initial weights.
  at::Generator gen = at::make_generator<at::CPUGeneratorImpl>(seed);
  InitializeLinears(*actor_, gen);
  InitializeLinears(*critic_, gen);
  CopyParameters(actor_, actor_target_);  // TD: targets start as copies
  CopyParameters(critic_, critic_target_);
  SetRequiresGrad(actor_target_, false);
  SetRequiresGrad(critic_target_, false);
  actor_->to(device_);
  critic_->to(device_);
  actor_target_->to(device_);
  critic_target_->to(device_);
  actor_optim_ = std::make_unique<torch::optim::Adam>(actor_->parameters(),
                                                      torch::optim::AdamOptions(options.lr_actor));
  critic_optim_ = std::make_unique<torch::optim::Adam>(
      critic_->parameters(), torch::optim::AdamOptions(options.lr_critic));
}

at::Tensor DdpgAgent::Inputs(const at::Tensor& obs, const at::Tensor& goal) const {
  const double c = options_.clip_obs;
  at::Tensor o = o_norm_.Normalize(obs.to(at::kFloat).clamp(-c, c));
  at::Tensor g = g_norm_.Normalize(goal.to(at::kFloat).clamp(-c, c));
  return at::cat({o, g}, 1).to(device_);
}

at::Tensor DdpgAgent::Act(const at::Tensor& obs, const at::Tensor& goal) {
  at::NoGradGuard no_grad;
  return (options_.max_action * at::tanh(actor_->forward(Inputs(obs, goal)))).to(at::kCPU);
}

void DdpgAgent::UpdateNormalizers(const Transitions& t) {
  const double c = options_.clip_obs;
  at::Tensor o = t.obs.clamp(-c, c).contiguous();
  at::Tensor g = t.g.clamp(-c, c).contiguous();
  o_norm_.Update(o.data_ptr<float>(), o.size(0));
  g_norm_.Update(g.data_ptr<float>(), g.size(0));
}

std::pair<Moments, Moments> DdpgAgent::NormalizerMoments(const Transitions& t) const {
  const double c = options_.clip_obs;
  at::Tensor o = t.obs.clamp(-c, c).contiguous();
  at::Tensor g = t.g.clamp(-c, c).contiguous();
  return {Moments::Of(o.data_ptr<float>(), o.size(0), o.size(1)),
          Moments::Of(g.data_ptr<float>(), g.size(0), g.size(1))};
}

void DdpgAgent::AddNormalizerMoments(const Moments& obs, const Moments& goal) {
  o_norm_.Add(obs);
  g_norm_.Add(goal);
}

UpdateStats DdpgAgent::Update(const Transitions& t) {
  const double max_a = options_.max_action;
  const at::Tensor x = Inputs(t.obs, t.g);
  const at::Tensor x_next =
      Inputs(t.obs_next, t.g);  // TD: the next state keeps the relabelled goal
  const at::Tensor a = t.actions.to(device_);
  const at::Tensor r = t.reward.to(device_);

  at::Tensor y;
  {
    at::NoGradGuard no_grad;
    const at::Tensor a_next = max_a * at::tanh(actor_target_->forward(x_next));
    const at::Tensor q_next = critic_target_->forward(at::cat({x_next, a_next / max_a}, 1));
    // TD ddpg_agent.py::_update_network: clip_return is unused; targets are clamped
    // to [-1/(1-gamma), 0].
    y = (r + options_.gamma * q_next).clamp_(-1.0 / (1.0 - options_.gamma), 0.0);
  }

  UpdateStats stats;
  // Actor step. The critic's weights get no gradient here (it would be zeroed
  // before the critic step anyway), which skips their weight-gradient GEMMs.
  SetRequiresGrad(critic_, false);
  const at::Tensor pi = max_a * at::tanh(actor_->forward(x));
  const at::Tensor q_pi = critic_->forward(at::cat({x, pi / max_a}, 1));
  const at::Tensor actor_loss = -q_pi.mean() + options_.action_l2 * (pi / max_a).pow(2).mean();
  actor_optim_->zero_grad();
  actor_loss.backward();
  if (reducer_) reducer_(actor_);
  actor_optim_->step();
  SetRequiresGrad(critic_, true);

  // Critic step, from the same batch.
  const at::Tensor q = critic_->forward(at::cat({x, a / max_a}, 1));
  const at::Tensor critic_loss = (y - q).pow(2).mean();
  critic_optim_->zero_grad();
  critic_loss.backward();
  if (reducer_) reducer_(critic_);
  critic_optim_->step();

  stats.actor_loss = actor_loss.item<double>();
  stats.critic_loss = critic_loss.item<double>();
  stats.q_mean = q.detach().mean().item<double>();
  return stats;
}

void DdpgAgent::SoftUpdateTargets() {
  at::NoGradGuard no_grad;
  const double p = options_.polyak;
  auto update = [p](Mlp& online, Mlp& target) {
    auto src = online->parameters();
    auto dst = target->parameters();
    for (size_t i = 0; i < src.size(); ++i) dst[i].mul_(p).add_(src[i], 1.0 - p);
  };
  update(actor_, actor_target_);
  update(critic_, critic_target_);
}

policies::ActorWeights DdpgAgent::ExportActor() const {
  policies::ActorWeights w;
  w.o_mean = o_norm_.mean().clone();
  w.o_std = o_norm_.std().clone();
  w.g_mean = g_norm_.mean().clone();
  w.g_std = g_norm_.std().clone();
  for (const auto& linear : actor_->linears()) {
    w.weights.push_back(linear->weight.detach().to(at::kCPU).clone());
    w.biases.push_back(linear->bias.detach().to(at::kCPU).clone());
  }
  w.clip_obs = options_.clip_obs;
  w.clip_range = options_.clip_range;
  w.max_action = options_.max_action;
  return w;
}

void DdpgAgent::Save(torch::serialize::OutputArchive& archive) const {
  auto sub = [&](const std::string& key, auto&& save) {
    torch::serialize::OutputArchive a;
    save(a);
    archive.write(key, a);
  };
  sub("actor", [&](auto& a) { actor_->save(a); });
  sub("critic", [&](auto& a) { critic_->save(a); });
  sub("actor_target", [&](auto& a) { actor_target_->save(a); });
  sub("critic_target", [&](auto& a) { critic_target_->save(a); });
  sub("actor_optim", [&](auto& a) { actor_optim_->save(a); });
  sub("critic_optim", [&](auto& a) { critic_optim_->save(a); });
  o_norm_.Save(archive, "o_norm");
  g_norm_.Save(archive, "g_norm");
}

void DdpgAgent::Load(torch::serialize::InputArchive& archive) {
  // Module::load replaces each parameter's storage with whatever the archive
  // holds, whatever its shape; so compare every shape with the configured one.
  auto shapes = [](Mlp& m) {
    std::vector<std::vector<int64_t>> out;
    for (const auto& p : m->parameters()) out.push_back(p.sizes().vec());
    return out;
  };
  const auto actor_shapes = shapes(actor_), critic_shapes = shapes(critic_);
  auto sub = [&](const std::string& key, auto&& load) {
    torch::serialize::InputArchive a;
    if (!archive.try_read(key, a)) throw std::runtime_error("missing '" + key + "'");
    try {
      load(a);
    } catch (const c10::Error& e) {
      throw std::runtime_error("'" + key + "' does not match the configured networks (hidden " +
                               std::to_string(options_.hidden) + ", layers " +
                               std::to_string(options_.layers) +
                               "): " + e.what_without_backtrace());
    }
  };
  sub("actor", [&](auto& a) { actor_->load(a); });
  sub("critic", [&](auto& a) { critic_->load(a); });
  sub("actor_target", [&](auto& a) { actor_target_->load(a); });
  sub("critic_target", [&](auto& a) { critic_target_->load(a); });
  sub("actor_optim", [&](auto& a) { actor_optim_->load(a); });
  sub("critic_optim", [&](auto& a) { critic_optim_->load(a); });
  const std::string expected = " does not match the configured networks (hidden " +
                               std::to_string(options_.hidden) + ", layers " +
                               std::to_string(options_.layers) + ")";
  if (shapes(actor_) != actor_shapes || shapes(actor_target_) != actor_shapes)
    throw std::runtime_error("the actor" + expected);
  if (shapes(critic_) != critic_shapes || shapes(critic_target_) != critic_shapes) {
    throw std::runtime_error("the critic" + expected);
  }
  // NaN or inf in a weight would make every action NaN: refused, not trained on.
  for (const auto& [name, m] : {std::pair<const char*, Mlp*>{"actor", &actor_},
                                {"critic", &critic_},
                                {"actor_target", &actor_target_},
                                {"critic_target", &critic_target_}}) {
    for (const auto& p : (*m)->named_parameters()) {
      if (!at::isfinite(p.value()).all().item<bool>()) {
        throw std::runtime_error(std::string("corrupt: non-finite values in ") + name +
                                 " parameter '" + p.key() + "'");
      }
    }
  }
  o_norm_.Load(archive, "o_norm");
  g_norm_.Load(archive, "g_norm");
  SetRequiresGrad(actor_target_, false);
  SetRequiresGrad(critic_target_, false);
}

}  // namespace ivpost::rl
