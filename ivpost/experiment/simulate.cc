#include "ivpost/experiment/simulate.h"

#include <ATen/ATen.h>
#include <spdlog/spdlog.h>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <vector>

#include "ivpost/envs/registry.h"
#include "ivpost/experiment/spec.h"

namespace ivpost::experiment {

SimulateJob ResolveSimulateTarget(const std::string& target, const io::CsvTable& table,
                                  const std::string& theta_path) {
  SimulateJob job;
  if (std::filesystem::is_regular_file(target)) {
    const auto spec = LoadSpec(target);
    job.simulator = spec.simulator;
    job.spec_dir = std::filesystem::absolute(target).parent_path().string();
    std::vector<std::string> names;
    for (const auto& q : spec.parameters) names.push_back(q.name);
    job.theta = io::SelectColumns(table, names, theta_path);
    job.seed = spec.seed;
    job.prior = spec.parameters;
    job.prior_source = target;
    return job;
  }
  job.simulator.type = target;  // an env type with its default options
  const std::vector<std::string> types = envs::SimulatorTypes();
  if (std::find(types.begin(), types.end(), target) == types.end()) {
    std::vector<std::string> family;
    for (const auto& t : types) {
      if (t.rfind(target + "_", 0) == 0) family.push_back(t);
    }
    if (family.size() == 1) job.simulator.type = family[0];
  }
  job.theta = table.values;
  job.simulator.parameter_names = table.header;
  return job;
}

OutsidePrior FindOutsidePrior(const SimulateJob& job) {
  OutsidePrior out;
  if (job.prior.empty()) return out;
  const at::Tensor theta = job.theta.to(at::kCPU, at::kFloat).contiguous();
  const int64_t rows = theta.size(0), cols = theta.size(1);
  const float* v = theta.data_ptr<float>();
  for (int64_t r = 0; r < rows; ++r) {
    for (int64_t c = 0; c < cols && c < static_cast<int64_t>(job.prior.size()); ++c) {
      const float x = v[r * cols + c];
      const ParameterSpec& q = job.prior[static_cast<size_t>(c)];
      if (!(x >= static_cast<float>(q.low) && x <= static_cast<float>(q.high))) {
        if (out.rows == 0) {
          out.first_row = r;
          out.first_column = c;
          out.first_value = x;
        }
        ++out.rows;
        break;
      }
    }
  }
  return out;
}

at::Tensor RunSimulateJob(const SimulateJob& job) {
  const OutsidePrior outside = FindOutsidePrior(job);
  if (outside.rows > 0) {
    const ParameterSpec& q = job.prior[static_cast<size_t>(outside.first_column)];
    spdlog::warn(
        "simulate: {} of {} theta rows lie outside the prior box of {}; the first is data row {}, "
        "column '{}' = {} (box [{}, {}])",
        outside.rows, job.theta.size(0), job.prior_source, outside.first_row + 1, q.name,
        outside.first_value, q.low, q.high);
  }
  auto sim = envs::MakeSimulator(job.simulator, job.theta.size(1), job.spec_dir);
  inference::BatchInfo batch;
  batch.seed = job.seed;
  return sim->simulate(job.theta.to(at::kFloat), batch);
}

}  // namespace ivpost::experiment
