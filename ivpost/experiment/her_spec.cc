// The HER training spec (her_spec.h): its schema on the located YAML tree.
#include "ivpost/experiment/her_spec.h"

#include <filesystem>
#include <functional>
#include <stdexcept>

#include "ivpost/envs/fetch/fetch_env.h"
#include "ivpost/envs/fetchbox/fetchbox_options.h"
#include "ivpost/experiment/spec_section.h"
#include "ivpost/experiment/spec_tree.h"
#include "ivpost/experiment/spec_values.h"

namespace ivpost::experiment {
namespace {

using namespace spec_detail;  // NOLINT: the tree and its getters, file-local
namespace fs = std::filesystem;

/// The HER training spec (experiment/her_spec.h).
rl::HerConfig ValidateHer(const Doc& root, const std::string& path) {
  if (!root.IsMap() || root.items.empty()) {
    Fail({path, 1}, "", "the spec is empty; expected a map with at least name, task and output");
  }
  CheckMap(root, "",
           {"name", "seed", "device", "threads", "workers", "task", "model", "puck", "ddpg", "her",
            "output"});
  rl::HerConfig c;
  ParseCommonKeys(root, &c.name, &c.seed, &c.device, &c.threads);
  if (const Doc* d = root.Find("workers")) c.workers = GetThreadCount(*d, "workers");
  const std::vector<std::string> tasks = {"reach", "push", "pickplace"};
  const Doc& task = Require(root, "", "task", "one of: " + JoinList(tasks));
  const std::string task_name = GetString(task, "task", "one of: " + JoinList(tasks));
  try {
    c.task = envs::fetch::ParseTask(task_name);
  } catch (const std::invalid_argument&) {
    Fail(task.origin, "task",
         "unknown task " + Quote(task_name) + Suggestion(task_name, tasks) +
             " (known tasks: " + JoinList(tasks) + ")");
  }
  const std::string spec_dir = fs::path(path).parent_path().string();
  if (const Doc* d = root.Find("model")) {
    const std::string model = GetString(*d, "model", "the path of an MJCF file");
    bool found = false;
    const std::string resolved = ResolveExisting(model, spec_dir, &found);
    if (!found)
      Fail(d->origin, "model",
           "file not found: " + Quote(model) + " (looked for " + resolved + ")");
    c.model_path = resolved;
  }
  const auto positive = [](double v) { return v > 0; };
  if (const Doc* p = root.Find("puck")) {
    // The FetchBox section's puck reader, with the units this spec has always named.
    const DocSection puck(p, "puck", root.key_origin, envs::PuckKeys(), spec_dir, true);
    c.puck = envs::ReadPuck(puck, c.puck, true);
  }
  if (const Doc* d = root.Find("ddpg")) {
    rl::DdpgOptions& o = c.ddpg;
    CheckMap(*d, "ddpg",
             {"hidden", "layers", "lr_actor", "lr_critic", "polyak", "gamma", "action_l2",
              "max_action", "clip_obs", "clip_range", "norm_eps"});
    auto num = [&](const char* key, double* out, const std::string& expected,
                   const std::function<bool(double)>& ok) {
      if (const Doc* v = d->Find(key))
        *out = GetNumber(*v, std::string("ddpg.") + key, expected, ok);
    };
    if (const Doc* v = d->Find("hidden")) o.hidden = GetInt(*v, "ddpg.hidden", 1);
    if (const Doc* v = d->Find("layers")) o.layers = GetInt(*v, "ddpg.layers", 1);
    num("lr_actor", &o.lr_actor, "a number > 0", positive);
    num("lr_critic", &o.lr_critic, "a number > 0", positive);
    num("polyak", &o.polyak, "a number in [0, 1)", [](double v) { return v >= 0 && v < 1; });
    num("gamma", &o.gamma, "a number in (0, 1)", [](double v) { return v > 0 && v < 1; });
    num("action_l2", &o.action_l2, "a number >= 0", [](double v) { return v >= 0; });
    num("max_action", &o.max_action, "a number > 0", positive);
    num("clip_obs", &o.clip_obs, "a number > 0", positive);
    num("clip_range", &o.clip_range, "a number > 0", positive);
    num("norm_eps", &o.norm_eps, "a number > 0", positive);
  }
  if (const Doc* d = root.Find("her")) {
    rl::HerOptions& o = c.her;
    CheckMap(*d, "her",
             {"epochs", "cycles", "batches", "rollouts_per_cycle", "batch_size", "buffer_episodes",
              "replay_k", "noise_eps", "random_eps", "test_rollouts", "normalizer_samples",
              "stop_success", "stop_epochs", "resume_refill_episodes", "grasped_start",
              "grasped_start_from_epoch", "stand_ins"});
    auto integer = [&](const char* key, int64_t* out, int64_t min) {
      if (const Doc* v = d->Find(key)) *out = GetInt(*v, std::string("her.") + key, min);
    };
    auto num = [&](const char* key, double* out, const std::string& expected,
                   const std::function<bool(double)>& ok) {
      if (const Doc* v = d->Find(key))
        *out = GetNumber(*v, std::string("her.") + key, expected, ok);
    };
    const auto unit = [](double v) { return v >= 0 && v <= 1; };
    integer("epochs", &o.epochs, 1);
    integer("cycles", &o.cycles, 1);
    integer("batches", &o.batches, 1);
    integer("rollouts_per_cycle", &o.rollouts_per_cycle, 1);
    integer("batch_size", &o.batch_size, 1);
    integer("buffer_episodes", &o.buffer_episodes, 1);
    num("replay_k", &o.replay_k, "a number >= 0", [](double v) { return v >= 0; });
    num("noise_eps", &o.noise_eps, "a number >= 0", [](double v) { return v >= 0; });
    num("random_eps", &o.random_eps, "a number in [0, 1]", unit);
    integer("test_rollouts", &o.test_rollouts, 1);
    if (const Doc* v = d->Find("normalizer_samples"))
      o.normalizer_samples = GetInt(*v, "her.normalizer_samples", -1);
    num("stop_success", &o.stop_success, "a number in [0, 1] (0 disables)", unit);
    integer("stop_epochs", &o.stop_epochs, 1);
    if (const Doc* v = d->Find("resume_refill_episodes")) {
      o.resume_refill_episodes = GetInt(*v, "her.resume_refill_episodes", -1);
    }
    num("grasped_start", &o.grasped_start, "a fraction in [0, 1]", unit);
    integer("grasped_start_from_epoch", &o.grasped_start_from_epoch, 1);
    if (o.grasped_start > 0 && c.task != envs::fetch::Task::kPickAndPlace) {
      Fail(d->Find("grasped_start")->origin, "her.grasped_start",
           "needs task pickplace (only its gripper opens), task is " +
               envs::fetch::TaskName(c.task));
    }
    if (o.buffer_episodes < o.rollouts_per_cycle) {
      Fail(
          d->origin, "her.buffer_episodes",
          "must hold at least one cycle's rollouts (" + std::to_string(o.rollouts_per_cycle) + ")");
    }
    integer("stand_ins", &o.stand_ins, 1);
    if (o.stand_ins > 1) {
      // Every stand-in gets an equal share, so the learner is the same for any
      // spread of the stand-ins over MPI ranks (docs/her.md, "Over MPI ranks").
      const Doc* s = d->Find("stand_ins");
      const std::string n = std::to_string(o.stand_ins);
      auto shared = [&](const char* key, int64_t value) {
        if (value % o.stand_ins != 0) {
          Fail(s->origin, "her.stand_ins",
               n + " stand-ins cannot share her." + key + " = " + std::to_string(value) +
                   " equally (it must be a multiple of stand_ins)");
        }
      };
      shared("rollouts_per_cycle", o.rollouts_per_cycle);
      shared("batch_size", o.batch_size);
      shared("buffer_episodes", o.buffer_episodes);
      if (o.normalizer_samples > 0) shared("normalizer_samples", o.normalizer_samples);
    }
  }
  const Doc& out = Require(root, "", "output", "a map with training_dir (and policy)");
  CheckMap(out, "output", {"training_dir", "policy", "final_eval_episodes"});
  c.training_dir = GetString(Require(out, "output", "training_dir", "a directory path"),
                             "output.training_dir", "a directory path");
  if (const Doc* d = out.Find("policy"))
    c.policy_out = GetString(*d, "output.policy", "a .pt file path");
  if (const Doc* d = out.Find("final_eval_episodes"))
    c.final_eval_episodes = GetInt(*d, "output.final_eval_episodes", 0);
  return c;
}

rl::HerConfig BuildHer(const std::string& text, const std::string& path,
                       const std::vector<std::string>& overrides) {
  const Doc root = MergedTree(text, path, overrides);
  rl::HerConfig c = ValidateHer(root, path);
  c.source_path = path;
  c.resolved_yaml = ResolvedYaml(root, path);
  return c;
}

}  // namespace

rl::HerConfig LoadHerSpec(const std::string& path, const std::vector<std::string>& overrides) {
  std::string text, reason;
  if (!ReadText(path, &text, &reason))
    throw SpecError(OneLine(path + ": cannot read spec file: " + reason));
  return BuildHer(text, path, overrides);
}

rl::HerConfig ParseHerSpec(const std::string& yaml_text, const std::string& path,
                           const std::vector<std::string>& overrides) {
  return BuildHer(yaml_text, path, overrides);
}

}  // namespace ivpost::experiment
