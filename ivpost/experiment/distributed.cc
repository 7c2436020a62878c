#include "ivpost/experiment/distributed.h"

#include <ATen/Parallel.h>
#include <yaml-cpp/yaml.h>

#include "ivpost/dist/comm.h"
#include "ivpost/envs/registry.h"

namespace ivpost::experiment {
namespace {

inference::DistributedOptions& Options() {
  static inference::DistributedOptions options;
  return options;
}

// The recipe: the resolved spec and what MakeSimulator needs beside it. The
// spec is parsed again on the serving rank as if from its own file, so that
// relative paths (a command's argv, a policy file) resolve as on rank 0; on
// several machines the files must sit at the same paths (docs/distributed.md).
std::string Recipe(const ExperimentSpec& spec, int64_t dim, const std::string& spec_dir,
                   const std::vector<std::string>& parameter_names) {
  YAML::Emitter out;
  out << YAML::BeginMap;
  out << YAML::Key << "source_path" << YAML::Value << spec.source_path;
  out << YAML::Key << "spec_dir" << YAML::Value << spec_dir;
  out << YAML::Key << "dim" << YAML::Value << dim;
  out << YAML::Key << "parameter_names" << YAML::Value << YAML::Flow << parameter_names;
  out << YAML::Key << "spec" << YAML::Value << YAML::Literal << spec.resolved_yaml;
  out << YAML::EndMap;
  return out.c_str();
}

std::unique_ptr<inference::Simulator> FromRecipe(const std::string& recipe) {
  const YAML::Node r = YAML::Load(recipe);
  const ExperimentSpec spec =
      ParseSpec(r["spec"].as<std::string>(), r["source_path"].as<std::string>());
  envs::SimulatorSpec sim = spec.simulator;
  const auto names = r["parameter_names"].as<std::vector<std::string>>();
  if (!names.empty()) sim.parameter_names = names;
  // The spec's torch threads, as rank 0's run sets them (a policy's forward
  // passes inside FetchBox run on them).
  at::set_num_threads(static_cast<int>(spec.threads));
  return envs::MakeSimulator(sim, r["dim"].as<int64_t>(), r["spec_dir"].as<std::string>());
}

}  // namespace

void SetDistributedOptions(const inference::DistributedOptions& options) { Options() = options; }
const inference::DistributedOptions& GetDistributedOptions() { return Options(); }

std::unique_ptr<inference::Simulator> MakeRankedSimulator(
    const ExperimentSpec& spec, int64_t dim, const std::string& spec_dir,
    const std::vector<std::string>& parameter_names) {
  envs::SimulatorSpec sim = spec.simulator;
  if (!parameter_names.empty()) sim.parameter_names = parameter_names;
  std::unique_ptr<inference::Simulator> local = envs::MakeSimulator(sim, dim, spec_dir);
  if (dist::Size() == 1) return local;
  return std::make_unique<inference::DistributedSimulator>(
      std::move(local), Recipe(spec, dim, spec_dir, parameter_names), Options());
}

int ServeExperimentRanks() { return inference::ServeSimulations(FromRecipe); }

}  // namespace ivpost::experiment
