#include "ivpost/envs/fetchbox/fetchbox_simulator.h"

#include <spdlog/spdlog.h>

#include <cmath>
#include <limits>
#include <stdexcept>

#include "ivpost/io/log.h"
#include "ivpost/policies/torchscript_policy.h"

namespace ivpost::envs {
namespace {

// The spec's task, else the policy's; they must agree when both are given.
fetch::Task ResolveTask(const std::string& spec_task, const std::string& policy_task,
                        const std::string& policy_path) {
  std::string name = spec_task.empty() ? policy_task : spec_task;
  if (name.empty()) {
    throw inference::SimulatorError(
        "fetchbox: cannot tell the task: " + policy_path +
        " has no metadata task; set simulator.fetchbox.task (push or pickplace)");
  }
  fetch::Task task;
  try {
    task = fetch::ParseTask(name);
  } catch (const std::invalid_argument& e) {
    throw inference::SimulatorError(std::string("fetchbox: ") + e.what());
  }
  if (task == fetch::Task::kReach)
    throw inference::SimulatorError("fetchbox: the task must be push or pickplace, not reach");
  if (!spec_task.empty() && !policy_task.empty() && fetch::ParseTask(policy_task) != task) {
    throw inference::SimulatorError("fetchbox: simulator.fetchbox.task is " + spec_task +
                                    " but the policy " + policy_path + " was trained for " +
                                    policy_task);
  }
  return task;
}

}  // namespace

FetchBoxSimulator::FetchBoxSimulator(const FetchBoxSpec& spec, int64_t workers,
                                     const std::vector<std::string>& parameter_names,
                                     const std::string& policy_path) {
  if (policy_path.empty())
    throw inference::SimulatorError(
        "fetchbox: simulator.policy is required (a TorchScript policy file)");
  std::shared_ptr<policies::Policy> policy;
  try {
    policy = std::make_shared<policies::Policy>(policies::Policy::Load(policy_path));
  } catch (const std::exception& e) {
    throw inference::SimulatorError(std::string("fetchbox: ") + e.what());
  }
  task_ = ResolveTask(spec.task, policy->metadata().task, policy_path);
  policy_ = [policy](const at::Tensor& obs, const at::Tensor& goal) {
    return policy->Act(obs, goal);
  };
  Init(spec, workers, parameter_names);
  io::Logger()->info(
      "fetchbox: task {}, policy {} (metadata: task '{}', measured success {}), model {}",
      fetch::TaskName(task_), policy_path, policy->metadata().task,
      policy->metadata().measured_success, model_->path());
}

FetchBoxSimulator::FetchBoxSimulator(const FetchBoxSpec& spec, int64_t workers,
                                     const std::vector<std::string>& parameter_names,
                                     fetch::Task task, fetch::BatchPolicyFn policy)
    : task_(task), policy_(std::move(policy)) {
  if (task_ == fetch::Task::kReach)
    throw std::invalid_argument("fetchbox: the task must be push or pickplace");
  if (!policy_) throw std::invalid_argument("fetchbox: no policy function");
  Init(spec, workers, parameter_names);
}

void FetchBoxSimulator::Init(const FetchBoxSpec& spec, int64_t workers,
                             const std::vector<std::string>& names) {
  if (spec.start.size() != 2) throw std::invalid_argument("fetchbox: start must be [x, y]");
  if (!(spec.pickplace_goal_height > 0.0))
    throw std::invalid_argument("fetchbox: pickplace_goal_height must be > 0");
  mapper_ = std::make_unique<fetchbox::ThetaMapper>(
      names, spec.puck, std::array<double, 2>{spec.start[0], spec.start[1]});
  const std::string path = spec.model.empty() ? fetchbox::DefaultFetchBoxPath() : spec.model;
  try {
    model_ = fetch::FetchModel::Load(path);
    box_ = fetchbox::ReadBox(model_->model(), path);
  } catch (const std::runtime_error& e) {
    throw inference::SimulatorError(std::string("fetchbox: ") + e.what());
  }
  fetch::FetchRolloutOptions opt;
  opt.workers = workers;
  opt.envs_per_worker = spec.envs_per_worker;
  opt.settle_steps = spec.settle_steps;
  opt.settle_rest_steps = spec.settle_rest_steps;
  const fetchbox::BoxGeometry box = box_;
  const fetch::Task task = task_;
  const double air = spec.pickplace_goal_height;
  fetch::GoalFn goal = [box, task, air](const fetch::FetchEnv& env) {
    return fetchbox::GoalFor(task, box, env.height_offset(), air);
  };
  pool_ = std::make_unique<fetch::FetchRolloutPool>(model_, task_, opt, std::move(goal));
}

at::Tensor FetchBoxSimulator::simulate(const at::Tensor& theta, const inference::BatchInfo& batch) {
  const int64_t d = static_cast<int64_t>(mapper_->names().size());
  if (theta.dim() != 2 || theta.size(1) != d) {
    throw std::invalid_argument("fetchbox: expected theta [B, " + std::to_string(d) + "], got " +
                                std::to_string(theta.dim()) + "-d with " +
                                std::to_string(theta.dim() == 2 ? theta.size(1) : 0) + " columns");
  }
  const at::Tensor t = theta.to(at::kCPU, at::kDouble).contiguous();
  const int64_t n = t.size(0);
  const double* th = t.data_ptr<double>();
  jobs_.resize(static_cast<size_t>(n));
  for (int64_t i = 0; i < n; ++i) {
    mapper_->Map(th + i * d, &jobs_[i].puck, &jobs_[i].object_xy);
    jobs_[i].row = batch.first_row + i;
  }
  pool_->Run(jobs_, policy_, &results_, batch.progress);

  at::Tensor x = at::empty({n, 1}, at::kFloat);
  float* out = x.data_ptr<float>();
  rows_.assign(static_cast<size_t>(n), FetchBoxRow{});
  int64_t inside = 0, refused = 0, diverged = 0;
  for (int64_t i = 0; i < n; ++i) {
    const fetch::FetchRolloutResult& r = results_[i];
    FetchBoxRow& row = rows_[i];
    row.ok = r.ok;
    row.diverged = r.diverged;
    row.goal = r.goal;
    row.puck_policy_end = r.object_policy_end;
    row.puck_end = r.object_end;
    if (!r.ok || r.diverged) {
      row.reward = std::numeric_limits<float>::quiet_NaN();
      refused += r.ok ? 0 : 1;
      diverged += r.diverged ? 1 : 0;
      if (!r.ok && refused <= 3)
        io::Logger()->warn("fetchbox: row {} refused: {}", batch.first_row + i, r.error);
    } else {
      row.reward = fetchbox::InsideBox(box_, r.object_end) ? 1.0f : 0.0f;
      inside += row.reward > 0 ? 1 : 0;
    }
    out[i] = row.reward;
  }
  const fetch::FetchRolloutStats& s = pool_->last_stats();
  io::Logger()->info(
      "fetchbox: round {} rows {}..{}: {} inside the box, {} refused, {} diverged; {:.1f} s on {} "
      "workers "
      "({:.0f} env steps/s; setup {:.1f} s, {} SetPuck, policy {:.1f} s)",
      batch.round, batch.first_row, batch.first_row + n - 1, inside, refused, diverged,
      s.total_seconds, pool_->workers(),
      s.total_seconds > 0 ? static_cast<double>(s.env_steps) / s.total_seconds : 0.0,
      s.setup_seconds, s.puck_changes, s.policy_seconds);
  return x;
}

}  // namespace ivpost::envs
