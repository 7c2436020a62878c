// TorchScript HER policies: the scripted forward against a hand-written ATen
// computation (normalise, clip, MLP, tanh), save/load, clear errors for bad
// files and shapes, metadata, and the Python side (tools/check_policy.py and
// tools/her_to_torchscript.py run under /usr/bin/python3 when it has torch).
#include <ATen/CPUGeneratorImpl.h>
#include <ATen/core/grad_mode.h>
#include <c10/util/Exception.h>
#include <gtest/gtest.h>
#include <torch/csrc/jit/api/module.h>
#include <torch/csrc/jit/serialization/import.h>

#include <array>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <functional>
#include <limits>
#include <set>
#include <sstream>
#include <thread>

#include "ivpost/policies/torchscript_policy.h"
#include "tests/test_support.h"

namespace ivpost::policies {
namespace {
namespace fs = std::filesystem;

using testing::kPython;
using testing::PythonHasTorch;
using testing::Shell;
using Result = testing::ShellResult;

fs::path TempDir(const std::string& name) { return testing::TempDir("policy", name); }

std::string Tool(const std::string& name) {
  return std::string(IVPOST_SOURCE_DIR) + "/tools/" + name;
}

// A random actor in TianhongDai's layout. Stds are spread over [0.01, 3] and
// means over N(0, 2), so that typical inputs reach the ±clip_range clip.
ActorWeights MakeActor(uint64_t seed, int64_t obs_dim = 25, int64_t goal_dim = 3,
                       std::vector<int64_t> hidden = {256, 256, 256}, int64_t action_dim = 4) {
  at::Generator gen = at::detail::createCPUGenerator(seed);
  ActorWeights a;
  a.o_mean = 2 * at::randn({obs_dim}, gen);
  a.o_std = 0.01 + 3 * at::rand({obs_dim}, gen);
  a.g_mean = 2 * at::randn({goal_dim}, gen);
  a.g_std = 0.01 + 3 * at::rand({goal_dim}, gen);
  int64_t in = obs_dim + goal_dim;
  hidden.push_back(action_dim);
  for (int64_t out : hidden) {
    const double bound = 1.0 / std::sqrt(static_cast<double>(in));  // torch Linear init
    a.weights.push_back((2 * at::rand({out, in}, gen) - 1) * bound);
    a.biases.push_back((2 * at::rand({out}, gen) - 1) * bound);
    in = out;
  }
  return a;
}

// TD's rl_modules/models.py and mpi_utils/normalizer.py, written out with plain ATen ops:
// z = clip((clip(v, ±clip_obs) - mean) / std, ±clip_range); MLP with ReLU; max_action·tanh.
at::Tensor Manual(const ActorWeights& a, const at::Tensor& obs, const at::Tensor& goal) {
  const auto norm = [&](const at::Tensor& v, const at::Tensor& mean, const at::Tensor& std) {
    return at::clamp((at::clamp(v, -a.clip_obs, a.clip_obs) - mean) / std, -a.clip_range,
                     a.clip_range);
  };
  at::Tensor x = at::cat({norm(obs, a.o_mean, a.o_std), norm(goal, a.g_mean, a.g_std)}, 1);
  for (size_t i = 0; i < a.weights.size(); ++i) {
    x = at::matmul(x, a.weights[i].t()) + a.biases[i];
    if (i + 1 < a.weights.size()) x = at::relu(x);
  }
  return a.max_action * at::tanh(x);
}

// Inputs around the normaliser statistics, |z| up to ~4·3 (many beyond ±5),
// plus rows with entries beyond ±clip_obs.
std::pair<at::Tensor, at::Tensor> MakeInputs(const ActorWeights& a, int64_t batch, uint64_t seed) {
  at::Generator gen = at::detail::createCPUGenerator(seed);
  at::Tensor obs = a.o_mean + a.o_std * 4 * at::randn({batch, a.o_mean.size(0)}, gen);
  at::Tensor goal = a.g_mean + a.g_std * 4 * at::randn({batch, a.g_mean.size(0)}, gen);
  if (batch >= 3) {
    obs[0].fill_(350.0);
    obs[1].fill_(-1e4);
    goal[2].fill_(-250.0);
  }
  return {obs, goal};
}

at::Tensor Forward(torch::jit::Module& m, const at::Tensor& obs, const at::Tensor& goal) {
  at::NoGradGuard no_grad;
  return m.forward({obs, goal}).toTensor();
}

double MaxDiff(const at::Tensor& a, const at::Tensor& b) {
  return (a.to(at::kDouble) - b.to(at::kDouble)).abs().max().item<double>();
}

// The message of `f`'s exception, or "" when it does not throw.
template <typename E = std::exception>
std::string ErrorOf(const std::function<void()>& f) {
  try {
    f();
  } catch (const E& e) {
    return e.what();
  }
  return "";
}

void WriteText(const fs::path& p, const std::string& text) {
  std::ofstream out(p, std::ios::binary);
  out << text;
}

std::string ReadText(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

void WriteCsv(const fs::path& p, const at::Tensor& rows) {
  std::ofstream out(p);
  const at::Tensor r = rows.to(at::kDouble).contiguous();
  char buf[40];
  for (int64_t i = 0; i < r.size(0); ++i) {
    for (int64_t j = 0; j < r.size(1); ++j) {
      std::snprintf(buf, sizeof(buf), "%.9g", r[i][j].item<double>());
      out << (j ? "," : "") << buf;
    }
    out << "\n";
  }
}

at::Tensor ReadCsv(const fs::path& p) {
  std::ifstream in(p);
  std::vector<double> values;
  int64_t rows = 0;
  for (std::string line; std::getline(in, line);) {
    if (line.empty()) continue;
    std::stringstream ss(line);
    for (std::string v; std::getline(ss, v, ',');) values.push_back(std::stod(v));
    ++rows;
  }
  if (rows == 0) return at::empty({0, 0}, at::kDouble);
  return at::tensor(values, at::kDouble).reshape({rows, -1});
}

std::set<std::string> Names(const torch::jit::Module& m) {
  std::set<std::string> names;
  for (const auto& p : m.named_parameters(/*recurse=*/false)) names.insert("param:" + p.name);
  for (const auto& b : m.named_buffers(/*recurse=*/false)) names.insert("buffer:" + b.name);
  for (const char* a : {"clip_obs", "clip_range", "max_action"}) {
    if (m.hasattr(a) && m.attr(a).isDouble()) names.insert(std::string("float:") + a);
  }
  for (const char* a : {"obs_dim", "goal_dim", "action_dim", "num_hidden", "format_version"}) {
    if (m.hasattr(a) && m.attr(a).isInt()) names.insert(std::string("int:") + a);
  }
  return names;
}

TEST(PolicyModule, ForwardMatchesManualComputation) {
  const ActorWeights a = MakeActor(1);
  torch::jit::Module m = BuildPolicyModule(a);
  const auto [obs, goal] = MakeInputs(a, 64, 2);
  const at::Tensor got = Forward(m, obs, goal);
  ASSERT_EQ(got.sizes(), (std::vector<int64_t>{64, 4}));
  EXPECT_EQ(got.scalar_type(), at::kFloat);
  EXPECT_LT(MaxDiff(got, Manual(a, obs, goal)), 1e-6);
  // The inputs exercise the z clip on many entries (else the test proves little).
  const at::Tensor z = (obs - a.o_mean) / a.o_std;
  EXPECT_GT((z.abs() > a.clip_range).sum().item<int64_t>(), 100);
}

TEST(PolicyModule, FormatNamesAndAttributes) {
  ActorWeights a = MakeActor(3);
  a.clip_obs = 150.0;
  a.clip_range = 4.0;
  a.max_action = 0.5;
  const torch::jit::Module m = BuildPolicyModule(a);
  EXPECT_EQ(m.type()->name()->name(), "IvpostHerActor");
  const std::set<std::string> want = {
      "buffer:o_mean",    "buffer:o_std",     "buffer:g_mean",           "buffer:g_std",
      "param:fc1_weight", "param:fc1_bias",   "param:fc2_weight",        "param:fc2_bias",
      "param:fc3_weight", "param:fc3_bias",   "param:action_out_weight", "param:action_out_bias",
      "float:clip_obs",   "float:clip_range", "float:max_action",        "int:obs_dim",
      "int:goal_dim",     "int:action_dim",   "int:num_hidden",          "int:format_version"};
  EXPECT_EQ(Names(m), want);
  EXPECT_EQ(m.attr("clip_obs").toDouble(), 150.0);
  EXPECT_EQ(m.attr("clip_range").toDouble(), 4.0);
  EXPECT_EQ(m.attr("max_action").toDouble(), 0.5);
  EXPECT_EQ(m.attr("obs_dim").toInt(), 25);
  EXPECT_EQ(m.attr("goal_dim").toInt(), 3);
  EXPECT_EQ(m.attr("action_dim").toInt(), 4);
  EXPECT_EQ(m.attr("num_hidden").toInt(), 3);
  EXPECT_EQ(m.attr("format_version").toInt(), kPolicyFormatVersion);
  EXPECT_TRUE(at::equal(m.attr("fc2_weight").toTensor(), a.weights[1]));
  EXPECT_TRUE(at::equal(m.attr("g_std").toTensor(), a.g_std));
  EXPECT_FALSE(m.attr("fc1_weight").toTensor().requires_grad());
}

TEST(PolicyModule, ClipsObservationsThenZScores) {
  // Wide stds: |obs| <= 200 stays inside ±5 after the z-score, so only clip_obs acts.
  ActorWeights a = MakeActor(4, 5, 2, {16});
  a.o_mean = at::zeros({5});
  a.o_std = at::full({5}, 100.0);
  a.g_mean = at::zeros({2});
  a.g_std = at::full({2}, 100.0);
  torch::jit::Module m = BuildPolicyModule(a);
  const at::Tensor goal = at::zeros({4, 2});
  const at::Tensor obs =
      at::tensor({200.0f, 300.0f, 1e6f, 150.0f}).unsqueeze(1).expand({4, 5}).contiguous();
  const at::Tensor act = Forward(m, obs, goal);
  EXPECT_TRUE(at::equal(act[0], act[1]));  // 300 -> 200
  EXPECT_TRUE(at::equal(act[0], act[2]));  // 1e6 -> 200
  EXPECT_FALSE(at::equal(act[0], act[3]));
  EXPECT_LT(MaxDiff(act, Manual(a, obs, goal)), 1e-6);
  // Negative side and the goal clip.
  const at::Tensor g2 =
      at::tensor({-200.0f, -250.0f, -1e5f, -100.0f}).unsqueeze(1).expand({4, 2}).contiguous();
  const at::Tensor act2 = Forward(m, obs, g2);
  EXPECT_TRUE(at::equal(act2[1] - act[1], act2[0] - act[0]));
  EXPECT_LT(MaxDiff(act2, Manual(a, obs, g2)), 1e-6);
}

TEST(PolicyModule, ClipsZScoresToClipRange) {
  ActorWeights a = MakeActor(5, 5, 2, {16});
  a.o_mean = at::full({5}, 1.0);
  a.o_std = at::full({5}, 0.5);
  torch::jit::Module m = BuildPolicyModule(a);
  const at::Tensor goal = at::zeros({4, 2});
  // z = (obs - 1) / 0.5: 5, 7, 100, 4 and then -5, -9.
  const at::Tensor obs =
      at::tensor({3.5f, 4.5f, 51.0f, 3.0f}).unsqueeze(1).expand({4, 5}).contiguous();
  const at::Tensor act = Forward(m, obs, goal);
  EXPECT_TRUE(at::equal(act[0], act[1]));
  EXPECT_TRUE(at::equal(act[0], act[2]));
  EXPECT_FALSE(at::equal(act[0], act[3]));
  const at::Tensor neg = at::tensor({-1.5f, -3.5f}).unsqueeze(1).expand({2, 5}).contiguous();
  const at::Tensor act_neg = Forward(m, neg, goal.slice(0, 0, 2));
  EXPECT_TRUE(at::equal(act_neg[0], act_neg[1]));
  EXPECT_LT(MaxDiff(act, Manual(a, obs, goal)), 1e-6);
}

TEST(PolicyModule, AnyNumberOfHiddenLayers) {
  for (const std::vector<int64_t>& hidden :
       {std::vector<int64_t>{}, std::vector<int64_t>{8}, std::vector<int64_t>{16, 7, 16, 9, 12}}) {
    ActorWeights a = MakeActor(6, 10, 3, hidden, 2);
    a.max_action = 2.5;
    torch::jit::Module m = BuildPolicyModule(a);
    EXPECT_EQ(m.attr("num_hidden").toInt(), static_cast<int64_t>(hidden.size()));
    EXPECT_EQ(m.attr("action_dim").toInt(), 2);
    const auto [obs, goal] = MakeInputs(a, 9, 7);
    const at::Tensor got = Forward(m, obs, goal);
    EXPECT_LT(MaxDiff(got, Manual(a, obs, goal)), 1e-6) << hidden.size() << " hidden layers";
    EXPECT_LE(got.abs().max().item<double>(), 2.5);
  }
}

TEST(PolicyModule, CopiesTheWeights) {
  ActorWeights a = MakeActor(8, 4, 2, {8});
  a.weights[0] = a.weights[0].to(at::kDouble).requires_grad_(true);  // like a live trainer tensor
  torch::jit::Module m = BuildPolicyModule(a);
  const auto [obs, goal] = MakeInputs(a, 4, 1);
  const at::Tensor before = Forward(m, obs, goal);
  {
    at::NoGradGuard no_grad;
    a.weights[0].mul_(3.0);
  }
  EXPECT_TRUE(at::equal(before, Forward(m, obs, goal)));
  EXPECT_EQ(m.attr("fc1_weight").toTensor().scalar_type(), at::kFloat);
}

TEST(PolicyModule, RejectsBadShapesAndValues) {
  using Mutate = std::function<void(ActorWeights&)>;
  const std::vector<std::pair<Mutate, std::vector<std::string>>> cases = {
      {[](ActorWeights& a) {
         a.weights[1] = at::zeros({256, 128});
       },
       {"fc2_weight", "[*, 256]", "[256, 128]"}},
      {[](ActorWeights& a) {
         a.weights[0] = at::zeros({256, 27});
       },
       {"fc1_weight", "[*, 28]", "[256, 27]"}},
      {[](ActorWeights& a) { a.biases[3] = at::zeros({5}); }, {"action_out_bias", "[4]", "[5]"}},
      {[](ActorWeights& a) { a.weights[2] = at::zeros({256}); }, {"fc3_weight", "2-d", "[256]"}},
      {[](ActorWeights& a) { a.o_std = at::ones({24}); }, {"o_std", "[25]", "[24]"}},
      {[](ActorWeights& a) {
         a.g_mean = at::zeros({3, 1});
       },
       {"g_mean", "1-d", "[3, 1]"}},
      {[](ActorWeights& a) { a.o_std[3] = 0.0; }, {"o_std", "> 0"}},
      {[](ActorWeights& a) { a.weights[1][0][0] = NAN; }, {"fc2_weight", "non-finite"}},
      {[](ActorWeights& a) { a.g_mean[0] = INFINITY; }, {"g_mean", "non-finite"}},
      {[](ActorWeights& a) { a.biases.pop_back(); }, {"4 weights but 3 biases"}},
      {[](ActorWeights& a) {
         a.weights.clear();
         a.biases.clear();
       },
       {"no layers"}},
      {[](ActorWeights& a) { a.o_mean = at::Tensor(); }, {"o_mean", "undefined"}},
      {[](ActorWeights& a) {
         a.weights[0] = at::zeros({256, 28}, at::kLong);
       },
       {"fc1_weight", "floating"}},
      {[](ActorWeights& a) { a.clip_range = 0.0; }, {"clip_range"}},
      {[](ActorWeights& a) { a.max_action = NAN; }, {"max_action"}},
  };
  for (const auto& [mutate, needles] : cases) {
    ActorWeights a = MakeActor(9);
    mutate(a);
    const std::string err = ErrorOf<std::invalid_argument>([&] { BuildPolicyModule(a); });
    ASSERT_FALSE(err.empty()) << needles[0];
    for (const std::string& n : needles) EXPECT_NE(err.find(n), std::string::npos) << err;
  }
}

TEST(PolicyModule, ScriptedForwardChecksShapes) {
  torch::jit::Module m = BuildPolicyModule(MakeActor(10));
  const std::string e1 = ErrorOf([&] { Forward(m, at::zeros({3, 24}), at::zeros({3, 3})); });
  EXPECT_NE(e1.find("obs: expected [B, 25], got [3, 24]"), std::string::npos) << e1;
  const std::string e2 = ErrorOf([&] { Forward(m, at::zeros({3, 25}), at::zeros({2, 3})); });
  EXPECT_NE(e2.find("goal: expected [3, 3], got [2, 3]"), std::string::npos) << e2;
  const std::string e3 = ErrorOf([&] { Forward(m, at::zeros({25}), at::zeros({3})); });
  EXPECT_NE(e3.find("obs: expected [B, 25], got [25]"), std::string::npos) << e3;
}

TEST(PolicyFile, SaveLoadRoundTrip) {
  const fs::path dir = TempDir("roundtrip");
  const std::string path = (dir / "push.pt").string();
  const ActorWeights a = MakeActor(11);
  PolicyMetadata meta;
  meta.task = "push";
  meta.seed = 17;
  meta.measured_success = 0.85;
  meta.source = "ivpost her train experiments/her_push.yaml";
  SavePolicy(a, meta, path);
  ASSERT_TRUE(fs::exists(path));
  ASSERT_TRUE(fs::exists(MetadataPath(path)));
  for (const auto& e : fs::directory_iterator(dir)) {
    EXPECT_EQ(e.path().string().find(".tmp"), std::string::npos) << e.path();
  }

  const Policy p = Policy::Load(path);
  EXPECT_EQ(p.path(), path);
  EXPECT_EQ(p.obs_dim(), 25);
  EXPECT_EQ(p.goal_dim(), 3);
  EXPECT_EQ(p.action_dim(), 4);
  EXPECT_EQ(p.metadata().task, "push");
  EXPECT_EQ(p.metadata().seed, 17u);
  EXPECT_EQ(p.metadata().measured_success, 0.85);
  EXPECT_EQ(p.metadata().source, meta.source);

  const auto [obs, goal] = MakeInputs(a, 50, 12);
  torch::jit::Module m = BuildPolicyModule(a);
  const at::Tensor act = p.Act(obs, goal);
  EXPECT_TRUE(at::equal(act, Forward(m, obs, goal)));
  EXPECT_LT(MaxDiff(act, Manual(a, obs, goal)), 1e-6);
  EXPECT_FALSE(act.requires_grad());
  act.add_(1.0);  // not an inference tensor: callers may add exploration noise in place

  // Saving again over the same path replaces both files.
  const ActorWeights b = MakeActor(13);
  meta.task = "pickplace";
  SavePolicy(b, meta, path);
  const Policy q = Policy::Load(path);
  EXPECT_EQ(q.metadata().task, "pickplace");
  EXPECT_LT(MaxDiff(q.Act(obs, goal), Manual(b, obs, goal)), 1e-6);
  fs::remove_all(dir);
}

TEST(PolicyFile, SaveChecksMetadataDims) {
  const fs::path dir = TempDir("dims");
  PolicyMetadata meta;
  meta.obs_dim = 10;  // the actor has 25
  const std::string err = ErrorOf<std::invalid_argument>(
      [&] { SavePolicy(MakeActor(14), meta, (dir / "p.pt").string()); });
  EXPECT_NE(err.find("obs 10"), std::string::npos) << err;
  EXPECT_FALSE(fs::exists(dir / "p.pt"));
  const std::string err2 = ErrorOf<std::runtime_error>(
      [&] { SavePolicy(MakeActor(14), PolicyMetadata{}, (dir / "no/p.pt").string()); });
  EXPECT_NE(err2.find((dir / "no/p.pt").string()), std::string::npos) << err2;
  fs::remove_all(dir);
}

TEST(PolicyFile, MetadataRoundTrip) {
  const fs::path dir = TempDir("meta");
  const std::string path = (dir / "p.pt").string();
  PolicyMetadata m;
  m.task = "pickplace";
  m.obs_layout = "a3,b2";
  m.obs_dim = 5;
  m.goal_dim = 2;
  m.action_dim = 1;
  m.training_env_steps = 1234567;
  m.training_epochs = 50;
  m.seed = 18446744073709551615ull;
  m.measured_success = 0.1 + 0.2;  // not short in decimal: must round-trip exactly
  m.eval_episodes = 100;
  m.train_wall_seconds = 3601.25;
  m.source = "converted: saved_models/FetchPush-v1/model.pt # with 'quotes'";
  SaveMetadata(m, path);
  const PolicyMetadata r = LoadMetadata(path);
  EXPECT_EQ(r.task, m.task);
  EXPECT_EQ(r.obs_layout, m.obs_layout);
  EXPECT_EQ(r.obs_dim, 5);
  EXPECT_EQ(r.goal_dim, 2);
  EXPECT_EQ(r.action_dim, 1);
  EXPECT_EQ(r.training_env_steps, m.training_env_steps);
  EXPECT_EQ(r.training_epochs, m.training_epochs);
  EXPECT_EQ(r.seed, m.seed);
  EXPECT_EQ(r.measured_success, m.measured_success);
  EXPECT_EQ(r.eval_episodes, m.eval_episodes);
  EXPECT_EQ(r.train_wall_seconds, m.train_wall_seconds);
  EXPECT_EQ(r.source, m.source);
  EXPECT_NE(ReadText(MetadataPath(path)).find("measured_success: 0.30000000000000004"),
            std::string::npos);

  // A missing file gives the defaults with an empty task.
  const PolicyMetadata d = LoadMetadata((dir / "none.pt").string());
  EXPECT_EQ(d.task, "");
  EXPECT_EQ(d.obs_dim, 25);
  EXPECT_EQ(d.measured_success, -1.0);

  const std::vector<std::pair<std::string, std::string>> bad = {
      {"task: [unclosed\n", ""},
      {"- a\n- b\n", "mapping"},
      {"task: push\ncolour: red\n", "unknown key 'colour'"},
      {"obs_dim: many\n", "'obs_dim' has the wrong type"},
      {"obs_dim: 0\n", "must be > 0"},
  };
  for (const auto& [text, needle] : bad) {
    WriteText(MetadataPath(path), text);
    const std::string err = ErrorOf<std::runtime_error>([&] { LoadMetadata(path); });
    EXPECT_EQ(err.rfind(MetadataPath(path) + ": ", 0), 0u) << err;
    EXPECT_NE(err.find(needle), std::string::npos) << err;
  }
  fs::remove_all(dir);
}

TEST(PolicyFile, LoadErrorsNameThePath) {
  const fs::path dir = TempDir("errors");
  const auto expect_error = [](const std::string& path, const std::string& needle) {
    const std::string err = ErrorOf<std::runtime_error>([&] { Policy::Load(path); });
    EXPECT_EQ(err.rfind(path + ": ", 0), 0u) << err;
    EXPECT_NE(err.find(needle), std::string::npos) << err;
    EXPECT_EQ(err.find('\n'), std::string::npos) << err;
  };
  expect_error((dir / "missing.pt").string(), "no such file");
  expect_error(dir.string(), "is a directory");

  WriteText(dir / "text.pt", "this is not a policy\n");
  expect_error((dir / "text.pt").string(), "not a TorchScript archive");

  const std::string good = (dir / "good.pt").string();
  SavePolicy(MakeActor(15), PolicyMetadata{}, good);
  const std::string bytes = ReadText(good);
  WriteText(dir / "truncated.pt", bytes.substr(0, bytes.size() / 2));
  expect_error((dir / "truncated.pt").string(), "corrupt: unreadable archive");
  WriteText(dir / "empty.pt", "");
  expect_error((dir / "empty.pt").string(), "not a TorchScript archive");

  // Issue 15 item 8: a policy ivpost wrote carries the integrity record of
  // every ivpost archive (io/verified_archive.h): damage in the middle is a
  // checksum mismatch, and non-finite weights are refused.
  std::string flipped = bytes;
  for (size_t i = flipped.size() / 2; i < flipped.size() / 2 + 64; ++i) flipped[i] ^= 0x5a;
  WriteText(dir / "flipped.pt", flipped);
  expect_error((dir / "flipped.pt").string(), "corrupt: checksum mismatch");
  // SavePolicy refuses NaN weights, so the NaN goes into a copy saved by torch
  // (without a record, as a Python-made policy would be).
  torch::jit::Module nan_module = torch::jit::load(good);
  for (const auto& attr : nan_module.named_attributes(/*recurse=*/true)) {
    if (attr.value.isTensor() && attr.value.toTensor().dim() == 2) {
      attr.value.toTensor()[0][0] = std::numeric_limits<float>::quiet_NaN();
      break;
    }
  }
  nan_module.save((dir / "nan.pt").string());
  expect_error((dir / "nan.pt").string(), "corrupt: non-finite values in policy tensor");

  // Archives that load but are not policies.
  torch::jit::Module no_forward("NotAPolicy");
  no_forward.register_buffer("x", at::zeros({2}));
  no_forward.save((dir / "no_forward.pt").string());
  expect_error((dir / "no_forward.pt").string(), "no forward method");

  torch::jit::Module one_arg("OneArg");
  one_arg.define("def forward(self, x: Tensor) -> Tensor:\n    return x\n");
  one_arg.save((dir / "one_arg.pt").string());
  expect_error((dir / "one_arg.pt").string(), "forward takes 1 arguments, expected 2");

  torch::jit::Module wide("Wide");
  wide.define(
      "def forward(self, obs: Tensor, goal: Tensor) -> Tensor:\n    return "
      "torch.zeros([obs.size(0), 5])\n");
  wide.save((dir / "wide.pt").string());
  expect_error((dir / "wide.pt").string(),
               "forward returns [2, 5] on a probe batch [2, 25] + [2, 3], expected [2, 4]");

  torch::jit::Module fails("Fails");
  fails.define(
      "def forward(self, obs: Tensor, goal: Tensor) -> Tensor:\n"
      "    assert False, \"boom\"\n    return obs\n");
  fails.save((dir / "fails.pt").string());
  expect_error((dir / "fails.pt").string(), "forward fails on a probe batch [2, 25] + [2, 3]: ");
  expect_error((dir / "fails.pt").string(), "boom");

  torch::jit::Module nan("Nan");
  nan.define(
      "def forward(self, obs: Tensor, goal: Tensor) -> Tensor:\n"
      "    return torch.full([obs.size(0), 4], float('nan'))\n");
  nan.save((dir / "nan.pt").string());
  expect_error((dir / "nan.pt").string(), "non-finite");

  // A module without dims attributes takes them from the metadata.
  torch::jit::Module small("Small");
  small.define(
      "def forward(self, obs: Tensor, goal: Tensor) -> Tensor:\n"
      "    return torch.cat([obs, goal], 1)[:, :2]\n");
  const std::string small_path = (dir / "small.pt").string();
  small.save(small_path);
  PolicyMetadata meta;
  meta.obs_dim = 3;
  meta.goal_dim = 1;
  meta.action_dim = 2;
  SaveMetadata(meta, small_path);
  EXPECT_EQ(Policy::Load(small_path).obs_dim(), 3);

  // Metadata that contradicts the module.
  meta = PolicyMetadata{};
  meta.goal_dim = 2;
  SaveMetadata(meta, good);
  expect_error(good, "says goal_dim 2 but the module has 3");
  fs::remove_all(dir);
}

TEST(PolicyFile, ActChecksShapes) {
  const fs::path dir = TempDir("act");
  const std::string path = (dir / "p.pt").string();
  SavePolicy(MakeActor(16), PolicyMetadata{}, path);
  const Policy p = Policy::Load(path);
  const auto expect_error = [&](const at::Tensor& obs, const at::Tensor& goal,
                                const std::string& needle) {
    const std::string err = ErrorOf<std::invalid_argument>([&] { p.Act(obs, goal); });
    EXPECT_NE(err.find(needle), std::string::npos) << "got: " << err;
  };
  expect_error(at::zeros({3, 24}), at::zeros({3, 3}), "obs: expected [B, 25], got [3, 24]");
  expect_error(at::zeros({25}), at::zeros({3}), "obs: expected [B, 25], got [25]");
  expect_error(at::zeros({3, 25}), at::zeros({2, 3}), "goal: expected [3, 3], got [2, 3]");
  expect_error(at::zeros({3, 25}), at::zeros({3, 4}), "goal: expected [3, 3], got [3, 4]");
  expect_error(at::zeros({3, 25}, at::kDouble), at::zeros({3, 3}),
               "obs: expected a float32 CPU tensor, got Double");
  expect_error(at::Tensor(), at::zeros({3, 3}), "obs: undefined");
  EXPECT_EQ(p.Act(at::zeros({0, 25}), at::zeros({0, 3})).sizes(), (std::vector<int64_t>{0, 4}));
  fs::remove_all(dir);
}

TEST(PolicyFile, ActFromTwoThreadsOnOnePolicy) {
  const fs::path dir = TempDir("threads");
  const std::string path = (dir / "p.pt").string();
  const ActorWeights a = MakeActor(17);
  SavePolicy(a, PolicyMetadata{}, path);
  const Policy p = Policy::Load(path);
  std::vector<std::pair<at::Tensor, at::Tensor>> inputs;
  std::vector<at::Tensor> want;
  for (int i = 0; i < 8; ++i) {
    inputs.push_back(MakeInputs(a, 1 + 37 * i, 100 + i));
    want.push_back(p.Act(inputs.back().first, inputs.back().second));
  }
  std::array<int, 2> mismatches{};
  std::vector<std::thread> threads;
  for (int t = 0; t < 2; ++t) {
    threads.emplace_back([&, t] {
      for (int rep = 0; rep < 25; ++rep) {
        const size_t i = (rep + 3 * t) % inputs.size();
        if (!at::equal(p.Act(inputs[i].first, inputs[i].second), want[i])) ++mismatches[t];
      }
    });
  }
  for (auto& th : threads) th.join();
  EXPECT_EQ(mismatches[0] + mismatches[1], 0);
  fs::remove_all(dir);
}

TEST(PolicyFile, BatchedActCost) {
  const fs::path dir = TempDir("cost");
  const std::string path = (dir / "p.pt").string();
  const ActorWeights a = MakeActor(18);
  SavePolicy(a, PolicyMetadata{}, path);
  const Policy p = Policy::Load(path);
  const auto [obs, goal] = MakeInputs(a, 500, 19);
  for (int i = 0; i < 3; ++i) p.Act(obs, goal);  // the profiling executor's first runs
  const int reps = 20;
  const auto t0 = std::chrono::steady_clock::now();
  for (int i = 0; i < reps; ++i) p.Act(obs, goal);
  const double ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count() /
      reps;
  std::printf("Act at B=500 (3x256 actor): %.3f ms per call, %d intra-op threads\n", ms,
              at::get_num_threads());
  // ~2 ms on one thread here; with more OpenMP threads than free cores it can be
  // 50x slower (spinning workers), so the bound only catches pathologies.
  EXPECT_LT(ms, 1000.0);
  fs::remove_all(dir);
}

TEST(PolicyPython, CheckPolicyMatchesCpp) {
  if (!PythonHasTorch()) GTEST_SKIP() << kPython << " with torch and numpy not found";
  const fs::path dir = TempDir("python");
  const std::string path = (dir / "p.pt").string();
  const ActorWeights a = MakeActor(20);
  PolicyMetadata meta;
  meta.task = "push";
  SavePolicy(a, meta, path);
  const auto [obs, goal] = MakeInputs(a, 40, 21);
  // The CSV holds %.9g values: round the C++ inputs the same way.
  const fs::path in_csv = dir / "in.csv", out_csv = dir / "out.csv";
  WriteCsv(in_csv, at::cat({obs, goal}, 1));
  const at::Tensor rows = ReadCsv(in_csv).to(at::kFloat);
  const at::Tensor cpp =
      Policy::Load(path).Act(rows.slice(1, 0, 25).contiguous(), rows.slice(1, 25).contiguous());

  const Result r = Shell(std::string(kPython) + " " + Tool("check_policy.py") + " " + path +
                         " --inputs " + in_csv.string() + " --out " + out_csv.string());
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("IvpostHerActor obs 25 goal 3 action 4 hidden 3 batch 40"),
            std::string::npos)
      << r.out;
  const at::Tensor py = ReadCsv(out_csv);
  ASSERT_EQ(py.sizes(), cpp.sizes());
  EXPECT_LT(MaxDiff(py, cpp), 1e-5);

  // --expect compares on the Python side, and fails on a wrong expectation.
  WriteCsv(dir / "cpp.csv", cpp);
  const std::string base = std::string(kPython) + " " + Tool("check_policy.py") + " " + path +
                           " --inputs " + in_csv.string() + " --expect ";
  EXPECT_EQ(Shell(base + (dir / "cpp.csv").string()).code, 0);
  WriteCsv(dir / "off.csv", cpp + 1e-3);
  EXPECT_EQ(Shell(base + (dir / "off.csv").string()).code, 1);
  fs::remove_all(dir);
}

// Writes fake TianhongDai checkpoints from the C++ actor's exact values:
// model.pt = torch.save([o_mean, o_std, g_mean, g_std, state_dict]) with numpy
// float32 statistics; critic.pt with q_out instead of action_out; short.pt
// with only three statistics and no state_dict.
void WriteFakeTdCheckpoints(const ActorWeights& a, const fs::path& dir) {
  const std::vector<std::string> stats = {"o_mean", "o_std", "g_mean", "g_std"};
  const std::vector<at::Tensor> stat_values = {a.o_mean, a.o_std, a.g_mean, a.g_std};
  for (size_t i = 0; i < stats.size(); ++i)
    WriteCsv(dir / (stats[i] + ".csv"), stat_values[i].reshape({1, -1}));
  for (size_t i = 0; i < a.weights.size(); ++i) {
    WriteCsv(dir / ("w" + std::to_string(i) + ".csv"), a.weights[i]);
    WriteCsv(dir / ("b" + std::to_string(i) + ".csv"), a.biases[i].reshape({1, -1}));
  }
  WriteText(dir / "make_td.py",
            "import collections, sys\n"
            "import numpy as np, torch\n"
            "d, n = sys.argv[1], int(sys.argv[2])\n"
            "load = lambda name: np.loadtxt('%s/%s.csv' % (d, name), delimiter=',', "
            "ndmin=2).astype(np.float32)\n"
            "stats = [load(s)[0] for s in ('o_mean', 'o_std', 'g_mean', 'g_std')]\n"
            "sd = collections.OrderedDict()\n"
            "for i in range(n):\n"
            "    p = 'action_out' if i + 1 == n else 'fc%d' % (i + 1)\n"
            "    sd[p + '.weight'] = torch.from_numpy(load('w%d' % i))\n"
            "    sd[p + '.bias'] = torch.from_numpy(load('b%d' % i)[0])\n"
            "torch.save(stats + [sd], '%s/model.pt' % d)\n"
            "sd['q_out.weight'] = sd.pop('action_out.weight'); sd['q_out.bias'] = "
            "sd.pop('action_out.bias')\n"
            "torch.save(stats + [sd], '%s/critic.pt' % d)\n"
            "torch.save(stats[:3], '%s/short.pt' % d)\n");
  const Result r = Shell(std::string(kPython) + " " + (dir / "make_td.py").string() + " " +
                         dir.string() + " " + std::to_string(a.weights.size()));
  ASSERT_EQ(r.code, 0) << r.out;
}

TEST(PolicyPython, ConvertsTianhongDaiCheckpoint) {
  if (!PythonHasTorch()) GTEST_SKIP() << kPython << " with torch and numpy not found";
  const fs::path dir = TempDir("convert");
  ActorWeights a = MakeActor(22);
  // The checkpoint stores the CSV's %.9g values, which are exact for float32.
  WriteFakeTdCheckpoints(a, dir);
  const std::string model = (dir / "model.pt").string(), out = (dir / "push_td.pt").string();
  const Result r = Shell(std::string(kPython) + " " + Tool("her_to_torchscript.py") + " " + model +
                         " " + out + " --task push");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("self-check"), std::string::npos) << r.out;

  const Policy p = Policy::Load(out);
  EXPECT_EQ(p.metadata().task, "push");
  EXPECT_EQ(p.metadata().source, model);
  EXPECT_EQ(p.metadata().obs_dim, 25);
  const auto [obs, goal] = MakeInputs(a, 64, 23);
  EXPECT_LT(MaxDiff(p.Act(obs, goal), Manual(a, obs, goal)), 1e-6);

  // Same format as the C++ writer: names, attributes and class.
  const torch::jit::Module converted = torch::jit::load(out);
  EXPECT_EQ(Names(converted), Names(BuildPolicyModule(a)));
  EXPECT_EQ(converted.type()->name()->name(), "IvpostHerActor");
  // The same forward: both sides compile the same TorchScript text, so the
  // reloaded graphs are identical.
  const std::string cpp_path = (dir / "cpp.pt").string();
  SavePolicy(a, PolicyMetadata{}, cpp_path);
  EXPECT_EQ(converted.get_method("forward").graph()->toString(false),
            torch::jit::load(cpp_path).get_method("forward").graph()->toString(false));
  EXPECT_EQ(converted.attr("clip_obs").toDouble(), 200.0);
  EXPECT_EQ(converted.attr("clip_range").toDouble(), 5.0);

  // Non-default clips reach the module.
  const Result r2 = Shell(std::string(kPython) + " " + Tool("her_to_torchscript.py") + " " + model +
                          " " + out + " --task push --clip-obs 50 --clip-range 3");
  ASSERT_EQ(r2.code, 0) << r2.out;
  a.clip_obs = 50.0;
  a.clip_range = 3.0;
  EXPECT_LT(MaxDiff(Policy::Load(out).Act(obs, goal), Manual(a, obs, goal)), 1e-6);
  fs::remove_all(dir);
}

TEST(PolicyPython, ConverterRejectsWrongLayouts) {
  if (!PythonHasTorch()) GTEST_SKIP() << kPython << " with torch and numpy not found";
  const fs::path dir = TempDir("convert_bad");
  const std::string tool = std::string(kPython) + " " + Tool("her_to_torchscript.py") + " ";
  const std::string out = (dir / "o.pt").string();
  WriteFakeTdCheckpoints(MakeActor(24, 25, 3, {16}), dir);

  std::string model = (dir / "critic.pt").string();
  Result r = Shell(tool + model + " " + out + " --task push");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(
      r.out.find(model + ": state_dict keys: missing ['action_out.bias', 'action_out.weight']"),
      std::string::npos)
      << r.out;
  EXPECT_NE(r.out.find("critic"), std::string::npos) << r.out;

  model = (dir / "short.pt").string();
  r = Shell(tool + model + " " + out + " --task push");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find(model + ": expected [o_mean, o_std, g_mean, g_std, actor_state_dict]"),
            std::string::npos)
      << r.out;

  r = Shell(tool + (dir / "none.pt").string() + " " + out + " --task push");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find("none.pt: no such file"), std::string::npos) << r.out;
  EXPECT_FALSE(fs::exists(out));
  fs::remove_all(dir);
}

}  // namespace
}  // namespace ivpost::policies
