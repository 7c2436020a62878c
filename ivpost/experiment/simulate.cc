#include "ivpost/experiment/simulate.h"

#include <algorithm>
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

at::Tensor RunSimulateJob(const SimulateJob& job) {
  auto sim = envs::MakeSimulator(job.simulator, job.theta.size(1), job.spec_dir);
  inference::BatchInfo batch;
  batch.seed = job.seed;
  return sim->simulate(job.theta.to(at::kFloat), batch);
}

}  // namespace ivpost::experiment
