#include "ivpost/policies/torchscript_policy.h"

#include <ATen/core/grad_mode.h>
#include <c10/util/Exception.h>
#include <torch/csrc/jit/api/module.h>
#include <torch/csrc/jit/serialization/import.h>
#include <yaml-cpp/yaml.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <sstream>
#include <stdexcept>

#include "ivpost/io/csv.h"
#include "ivpost/io/verified_archive.h"
#include "ivpost/util/atomic_file.h"
#include "ivpost/util/shape_string.h"

namespace ivpost::policies {
namespace {

constexpr const char* kClassName = "IvpostHerActor";
constexpr int64_t kProbeBatch = 2;

using util::ShapeString;

// Hidden layer i (0-based) is "fc<i+1>", the last layer "action_out": the
// TianhongDai state_dict keys with '.' replaced by '_'.
std::string LayerName(size_t i, size_t num_layers) {
  return i + 1 == num_layers ? "action_out" : "fc" + std::to_string(i + 1);
}

// A detached, contiguous float32 CPU copy, so that the module never shares
// storage (or autograd history) with the trainer's live networks.
at::Tensor CheckedCopy(const at::Tensor& t, const std::string& name, int64_t dim) {
  if (!t.defined()) throw std::invalid_argument("BuildPolicyModule: " + name + " is undefined");
  if (!at::isFloatingType(t.scalar_type())) {
    throw std::invalid_argument("BuildPolicyModule: " + name + " must be floating point, got " +
                                std::string(c10::toString(t.scalar_type())));
  }
  if (t.dim() != dim) {
    throw std::invalid_argument("BuildPolicyModule: " + name + ": expected a " +
                                std::to_string(dim) + "-d tensor, got " + ShapeString(t.sizes()));
  }
  at::Tensor copy = t.detach().to(at::kCPU, at::kFloat).contiguous().clone();
  if (!at::isfinite(copy).all().item<bool>()) {
    throw std::invalid_argument("BuildPolicyModule: " + name + " has non-finite values");
  }
  return copy;
}

void CheckSize(const at::Tensor& t, const std::string& name, int64_t axis, int64_t expected,
               const std::string& expected_shape) {
  if (t.size(axis) != expected) {
    throw std::invalid_argument("BuildPolicyModule: " + name + ": expected " + expected_shape +
                                ", got " + ShapeString(t.sizes()));
  }
}

void CheckPositive(double v, const char* name) {
  if (!std::isfinite(v) || v <= 0.0) {
    throw std::invalid_argument(std::string("BuildPolicyModule: ") + name +
                                " must be finite and > 0, got " + std::to_string(v));
  }
}

// The TorchScript source of forward for `num_layers` Linear layers (the last one
// is action_out). tools/her_to_torchscript.py generates the same text.
//   o = clip((clip(obs, ±clip_obs) - o_mean) / o_std, ±clip_range), g likewise
//   x = cat([o, g], 1); x = relu(x W_i^T + b_i) per hidden layer
//   a = max_action * tanh(x W_out^T + b_out)
// (addmm(b, x, W^T) is what torch Linear runs for 2-d input.)
std::string ForwardSource(size_t num_layers) {
  std::ostringstream s;
  s << "def forward(self, obs: Tensor, goal: Tensor) -> Tensor:\n"
       "    assert obs.dim() == 2 and obs.size(1) == self.obs_dim, "
       "\"obs: expected [B, {}], got {}\".format(self.obs_dim, obs.shape)\n"
       "    assert goal.dim() == 2 and goal.size(1) == self.goal_dim and goal.size(0) == "
       "obs.size(0), "
       "\"goal: expected [{}, {}], got {}\".format(obs.size(0), self.goal_dim, goal.shape)\n"
       "    o = torch.clamp(obs, -self.clip_obs, self.clip_obs)\n"
       "    o = torch.clamp((o - self.o_mean) / self.o_std, -self.clip_range, self.clip_range)\n"
       "    g = torch.clamp(goal, -self.clip_obs, self.clip_obs)\n"
       "    g = torch.clamp((g - self.g_mean) / self.g_std, -self.clip_range, self.clip_range)\n"
       "    x = torch.cat([o, g], 1)\n";
  for (size_t i = 0; i + 1 < num_layers; ++i) {
    const std::string n = LayerName(i, num_layers);
    s << "    x = torch.relu(torch.addmm(self." << n << "_bias, x, self." << n << "_weight.t()))\n";
  }
  s << "    return self.max_action * torch.tanh(torch.addmm(self.action_out_bias, x, "
       "self.action_out_weight.t()))\n";
  return s.str();
}

// One line from a torch exception: TorchScript tracebacks end with the raised
// message, loader errors start with it.
std::string OneLine(const std::exception& e) {
  const auto* c10_error = dynamic_cast<const c10::Error*>(&e);
  const std::string text = c10_error ? c10_error->what_without_backtrace() : e.what();
  std::vector<std::string> lines;
  std::istringstream in(text);
  for (std::string line; std::getline(in, line);) {
    const size_t b = line.find_first_not_of(" \t");
    if (b != std::string::npos) lines.push_back(line.substr(b));
  }
  if (lines.empty()) return "unknown error";
  if (text.find("Traceback of TorchScript") != std::string::npos) return lines.back();
  return lines.front();
}

std::string MetadataYaml(const PolicyMetadata& m) {
  YAML::Emitter out;
  out << YAML::BeginMap;
  out << YAML::Key << "task" << YAML::Value << m.task;
  out << YAML::Key << "obs_layout" << YAML::Value << m.obs_layout;
  out << YAML::Key << "obs_dim" << YAML::Value << m.obs_dim;
  out << YAML::Key << "goal_dim" << YAML::Value << m.goal_dim;
  out << YAML::Key << "action_dim" << YAML::Value << m.action_dim;
  out << YAML::Key << "training_env_steps" << YAML::Value << m.training_env_steps;
  out << YAML::Key << "training_epochs" << YAML::Value << m.training_epochs;
  out << YAML::Key << "seed" << YAML::Value << m.seed;
  out << YAML::Key << "measured_success" << YAML::Value << io::FormatNumber(m.measured_success);
  out << YAML::Key << "eval_episodes" << YAML::Value << m.eval_episodes;
  out << YAML::Key << "train_wall_seconds" << YAML::Value << io::FormatNumber(m.train_wall_seconds);
  out << YAML::Key << "source" << YAML::Value << m.source;
  out << YAML::EndMap;
  return std::string(out.c_str()) + "\n";
}

template <typename T>
void Read(const YAML::Node& v, const std::string& key, const std::string& file, T& dst) {
  try {
    dst = v.as<T>();
  } catch (const YAML::Exception&) {
    throw std::runtime_error(file + ": '" + key + "' has the wrong type");
  }
}

int64_t IntAttr(const torch::jit::Module& m, const char* name, int64_t fallback) {
  if (!m.hasattr(name)) return fallback;
  const c10::IValue v = m.attr(name);
  return v.isInt() ? v.toInt() : fallback;
}

}  // namespace

torch::jit::Module BuildPolicyModule(const ActorWeights& actor) {
  const at::Tensor o_mean = CheckedCopy(actor.o_mean, "o_mean", 1);
  const int64_t obs_dim = o_mean.size(0);
  const at::Tensor o_std = CheckedCopy(actor.o_std, "o_std", 1);
  CheckSize(o_std, "o_std", 0, obs_dim, "[" + std::to_string(obs_dim) + "] like o_mean");
  const at::Tensor g_mean = CheckedCopy(actor.g_mean, "g_mean", 1);
  const int64_t goal_dim = g_mean.size(0);
  const at::Tensor g_std = CheckedCopy(actor.g_std, "g_std", 1);
  CheckSize(g_std, "g_std", 0, goal_dim, "[" + std::to_string(goal_dim) + "] like g_mean");
  if (obs_dim == 0 || goal_dim == 0) {
    throw std::invalid_argument("BuildPolicyModule: o_mean and g_mean must not be empty");
  }
  if (!(o_std > 0).all().item<bool>())
    throw std::invalid_argument("BuildPolicyModule: o_std must be > 0");
  if (!(g_std > 0).all().item<bool>())
    throw std::invalid_argument("BuildPolicyModule: g_std must be > 0");
  CheckPositive(actor.clip_obs, "clip_obs");
  CheckPositive(actor.clip_range, "clip_range");
  CheckPositive(actor.max_action, "max_action");

  const size_t n = actor.weights.size();
  if (n == 0) throw std::invalid_argument("BuildPolicyModule: no layers (weights is empty)");
  if (actor.biases.size() != n) {
    throw std::invalid_argument("BuildPolicyModule: " + std::to_string(n) + " weights but " +
                                std::to_string(actor.biases.size()) + " biases");
  }
  std::vector<at::Tensor> weights, biases;
  int64_t in = obs_dim + goal_dim;
  for (size_t i = 0; i < n; ++i) {
    const std::string name = LayerName(i, n);
    at::Tensor w = CheckedCopy(actor.weights[i], name + "_weight", 2);
    CheckSize(w, name + "_weight", 1, in, "[*, " + std::to_string(in) + "]");
    const int64_t out = w.size(0);
    if (out == 0)
      throw std::invalid_argument("BuildPolicyModule: " + name + "_weight has 0 outputs");
    at::Tensor b = CheckedCopy(actor.biases[i], name + "_bias", 1);
    CheckSize(b, name + "_bias", 0, out, "[" + std::to_string(out) + "]");
    weights.push_back(std::move(w));
    biases.push_back(std::move(b));
    in = out;
  }

  torch::jit::Module m(kClassName);
  m.register_buffer("o_mean", o_mean);
  m.register_buffer("o_std", o_std);
  m.register_buffer("g_mean", g_mean);
  m.register_buffer("g_std", g_std);
  for (size_t i = 0; i < n; ++i) {
    const std::string name = LayerName(i, n);
    m.register_parameter(name + "_weight", weights[i], /*is_buffer=*/false);
    m.register_parameter(name + "_bias", biases[i], /*is_buffer=*/false);
  }
  m.register_attribute("clip_obs", c10::FloatType::get(), actor.clip_obs);
  m.register_attribute("clip_range", c10::FloatType::get(), actor.clip_range);
  m.register_attribute("max_action", c10::FloatType::get(), actor.max_action);
  m.register_attribute("obs_dim", c10::IntType::get(), obs_dim);
  m.register_attribute("goal_dim", c10::IntType::get(), goal_dim);
  m.register_attribute("action_dim", c10::IntType::get(), in);
  m.register_attribute("num_hidden", c10::IntType::get(), static_cast<int64_t>(n - 1));
  m.register_attribute("format_version", c10::IntType::get(), kPolicyFormatVersion);
  m.define(ForwardSource(n));
  m.eval();
  return m;
}

void SavePolicy(const ActorWeights& actor, const PolicyMetadata& meta, const std::string& path) {
  const torch::jit::Module m = BuildPolicyModule(actor);
  const int64_t action_dim = m.attr("action_dim").toInt();
  if (meta.obs_dim != actor.o_mean.size(0) || meta.goal_dim != actor.g_mean.size(0) ||
      meta.action_dim != action_dim) {
    throw std::invalid_argument(
        "SavePolicy: metadata dims (obs " + std::to_string(meta.obs_dim) + ", goal " +
        std::to_string(meta.goal_dim) + ", action " + std::to_string(meta.action_dim) +
        ") differ from the actor's (obs " + std::to_string(actor.o_mean.size(0)) + ", goal " +
        std::to_string(actor.g_mean.size(0)) + ", action " + std::to_string(action_dim) + ")");
  }
  // With the integrity record of every ivpost archive (io/verified_archive.h).
  io::SaveVerifiedZip(path, [&](std::ostream& out) {
    try {
      m.save(out);
    } catch (const std::exception& e) {
      throw std::runtime_error(path + ": cannot write the policy: " + OneLine(e));
    }
  });
  SaveMetadata(meta, path);
}

std::string MetadataPath(const std::string& policy_path) { return policy_path + ".yaml"; }

PolicyMetadata LoadMetadata(const std::string& policy_path) {
  const std::string file = MetadataPath(policy_path);
  PolicyMetadata m;
  m.task.clear();
  if (!std::filesystem::exists(file)) return m;
  YAML::Node root;
  try {
    root = YAML::LoadFile(file);
  } catch (const YAML::Exception& e) {
    throw std::runtime_error(file + ": " + e.what());
  }
  if (!root.IsMap()) throw std::runtime_error(file + ": expected a mapping of metadata keys");
  for (const auto& kv : root) {
    const std::string key = kv.first.as<std::string>();
    const YAML::Node& v = kv.second;
    if (key == "task")
      Read(v, key, file, m.task);
    else if (key == "obs_layout")
      Read(v, key, file, m.obs_layout);
    else if (key == "obs_dim")
      Read(v, key, file, m.obs_dim);
    else if (key == "goal_dim")
      Read(v, key, file, m.goal_dim);
    else if (key == "action_dim")
      Read(v, key, file, m.action_dim);
    else if (key == "training_env_steps")
      Read(v, key, file, m.training_env_steps);
    else if (key == "training_epochs")
      Read(v, key, file, m.training_epochs);
    else if (key == "seed")
      Read(v, key, file, m.seed);
    else if (key == "measured_success")
      Read(v, key, file, m.measured_success);
    else if (key == "eval_episodes")
      Read(v, key, file, m.eval_episodes);
    else if (key == "train_wall_seconds")
      Read(v, key, file, m.train_wall_seconds);
    else if (key == "source")
      Read(v, key, file, m.source);
    else
      throw std::runtime_error(file + ": unknown key '" + key + "'");
  }
  if (m.obs_dim <= 0 || m.goal_dim <= 0 || m.action_dim <= 0) {
    throw std::runtime_error(file + ": obs_dim, goal_dim and action_dim must be > 0");
  }
  return m;
}

void SaveMetadata(const PolicyMetadata& meta, const std::string& policy_path) {
  util::AtomicWriteText(MetadataPath(policy_path), MetadataYaml(meta));
}

Policy Policy::Load(const std::string& path) {
  std::error_code ec;
  if (!std::filesystem::exists(path, ec)) throw std::runtime_error(path + ": no such file");
  if (std::filesystem::is_directory(path, ec)) throw std::runtime_error(path + ": is a directory");
  Policy p;
  p.path_ = path;
  // A policy ivpost wrote carries an integrity record, checked here; one from
  // Python (tools/her_to_torchscript.py, torch.jit.save) has none and loads
  // without a warning, since TorchScript is the interchange format.
  const std::string bytes = io::ReadVerifiedZip(path, "not a TorchScript archive");
  try {
    std::istringstream in(bytes);
    p.module_ = std::make_shared<torch::jit::Module>(torch::jit::load(in, at::Device(at::kCPU)));
  } catch (const std::exception& e) {
    const std::string detail = OneLine(e);
    std::string hint;
    if (detail.find("constants.pkl") != std::string::npos ||
        detail.find("code/") != std::string::npos) {
      hint =
          " (a Python torch.save checkpoint? convert TianhongDai model.pt files with "
          "tools/her_to_torchscript.py)";
    }
    throw std::runtime_error(path + ": not a TorchScript archive: " + detail + hint);
  }
  p.module_->eval();
  // NaN or inf weights would give NaN actions on every step, silently.
  for (const auto& attr : p.module_->named_attributes(/*recurse=*/true)) {
    if (!attr.value.isTensor()) continue;
    const at::Tensor& t = attr.value.toTensor();
    if (t.is_floating_point() && !at::isfinite(t).all().item<bool>()) {
      throw std::runtime_error(path + ": corrupt: non-finite values in policy tensor '" +
                               attr.name + "'");
    }
  }
  const auto forward = p.module_->find_method("forward");
  if (!forward) throw std::runtime_error(path + ": the module has no forward method");
  const size_t num_args = forward->function().getSchema().arguments().size();
  if (num_args != 3) {
    throw std::runtime_error(path + ": forward takes " + std::to_string(num_args - 1) +
                             " arguments, expected 2 (obs, goal)");
  }

  // The module's own dims win; the sidecar metadata must agree with them.
  p.meta_ = LoadMetadata(path);
  const std::string file = MetadataPath(path);
  const std::pair<const char*, int64_t*> dims[] = {{"obs_dim", &p.meta_.obs_dim},
                                                   {"goal_dim", &p.meta_.goal_dim},
                                                   {"action_dim", &p.meta_.action_dim}};
  const bool have_yaml = std::filesystem::exists(file, ec);
  for (const auto& [name, dst] : dims) {
    const int64_t from_module = IntAttr(*p.module_, name, *dst);
    if (have_yaml && from_module != *dst) {
      throw std::runtime_error(path + ": " + file + " says " + name + " " + std::to_string(*dst) +
                               " but the module has " + std::to_string(from_module));
    }
    *dst = from_module;
  }

  const std::string probe = "[" + std::to_string(kProbeBatch) + ", " + std::to_string(p.obs_dim()) +
                            "] + [" + std::to_string(kProbeBatch) + ", " +
                            std::to_string(p.goal_dim()) + "]";
  c10::IValue out;
  try {
    at::NoGradGuard no_grad;
    out = p.module_->forward(
        {at::zeros({kProbeBatch, p.obs_dim()}), at::zeros({kProbeBatch, p.goal_dim()})});
  } catch (const std::exception& e) {
    throw std::runtime_error(path + ": forward fails on a probe batch " + probe + ": " +
                             OneLine(e));
  }
  if (!out.isTensor()) {
    throw std::runtime_error(path + ": forward returns " + out.tagKind() + ", expected a Tensor");
  }
  const at::Tensor a = out.toTensor();
  if (a.dim() != 2 || a.size(0) != kProbeBatch || a.size(1) != p.action_dim()) {
    throw std::runtime_error(
        path + ": forward returns " + ShapeString(a.sizes()) + " on a probe batch " + probe +
        ", expected [" + std::to_string(kProbeBatch) + ", " + std::to_string(p.action_dim()) + "]");
  }
  if (a.scalar_type() != at::kFloat) {
    throw std::runtime_error(path + ": forward returns " +
                             std::string(c10::toString(a.scalar_type())) + ", expected Float");
  }
  if (!at::isfinite(a).all().item<bool>()) {
    throw std::runtime_error(path + ": forward returns non-finite values on a zero probe batch");
  }
  return p;
}

at::Tensor Policy::Act(const at::Tensor& obs, const at::Tensor& goal) const {
  const auto check = [](const at::Tensor& t, const char* name, int64_t batch, int64_t dim) {
    if (!t.defined()) throw std::invalid_argument(std::string(name) + ": undefined tensor");
    if (t.dim() != 2 || t.size(1) != dim || (batch >= 0 && t.size(0) != batch)) {
      throw std::invalid_argument(std::string(name) + ": expected [" +
                                  (batch >= 0 ? std::to_string(batch) : std::string("B")) + ", " +
                                  std::to_string(dim) + "], got " + ShapeString(t.sizes()));
    }
    if (t.scalar_type() != at::kFloat || !t.device().is_cpu()) {
      throw std::invalid_argument(std::string(name) + ": expected a float32 CPU tensor, got " +
                                  std::string(c10::toString(t.scalar_type())) + " on " +
                                  t.device().str());
    }
  };
  if (!module_) throw std::logic_error("Policy::Act on a policy that was not loaded");
  check(obs, "obs", -1, obs_dim());
  check(goal, "goal", obs.size(0), goal_dim());
  at::NoGradGuard no_grad;
  c10::IValue out;
  try {
    out = module_->forward({obs, goal});
  } catch (const std::exception& e) {
    throw std::runtime_error(path_ + ": forward failed: " + OneLine(e));
  }
  return out.toTensor();
}

}  // namespace ivpost::policies
