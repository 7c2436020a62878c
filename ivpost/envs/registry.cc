#include "ivpost/envs/registry.h"

#include <algorithm>
#include <stdexcept>

#include "ivpost/envs/analytic/linear_gaussian_options.h"
#include "ivpost/envs/benchmark/benchmark_options.h"
#include "ivpost/envs/command/command_options.h"
#include "ivpost/envs/fetchbox/fetchbox_options.h"
#include "ivpost/envs/kitchen2d/kitchen2d_options.h"

namespace ivpost::envs {
namespace {

// The registry: one line per built-in env (style habit 1), then whatever
// RegisterEnvType added.
std::vector<EnvType>& Registry() {
  static std::vector<EnvType> entries = {
      CommandEnvType(),  LinearGaussianEnvType(), Kitchen2dPourEnvType(),         FetchBoxEnvType(),
      TwoMoonsEnvType(), SlcpEnvType(),           GaussianLinearUniformEnvType(),
  };
  return entries;
}

}  // namespace

const std::vector<EnvType>& EnvTypes() { return Registry(); }

void RegisterEnvType(EnvType env) {
  const auto bad = [&](const std::string& why) {
    throw std::invalid_argument("RegisterEnvType('" + env.type + "'): " + why);
  };
  if (env.type.empty() || env.section_key.empty())
    bad("the type and the section key must be names");
  if (!env.read || !env.output_dim || !env.make) bad("read, output_dim and make are required");
  for (const char* reserved : {"type", "workers", "policy"}) {
    if (env.section_key == reserved)
      bad("section key '" + env.section_key + "' is a simulator key");
  }
  for (const auto& e : Registry()) {
    if (e.type == env.type) bad("the type is registered already");
    if (e.section_key == env.section_key)
      bad("section key '" + env.section_key + "' is taken by " + e.type);
  }
  for (size_t i = 0; i < env.keys.size(); ++i) {
    for (size_t j = 0; j < i; ++j) {
      if (env.keys[i].name == env.keys[j].name)
        bad("key '" + env.keys[i].name + "' is documented twice");
    }
  }
  Registry().push_back(std::move(env));
}

const EnvType& FindEnvType(const std::string& type) {
  for (const auto& e : Registry()) {
    if (type == e.type) return e;
  }
  std::string known;
  for (const auto& e : Registry()) known += (known.empty() ? "" : ", ") + e.type;
  throw std::invalid_argument("unknown simulator type '" + type + "' (known: " + known + ")");
}

std::vector<std::string> SimulatorTypes() {
  std::vector<std::string> out;
  for (const auto& e : Registry()) out.push_back(e.type);
  return out;
}

int64_t SimulatorOutputDim(const SimulatorSpec& spec, int64_t parameter_dim) {
  return FindEnvType(spec.type).output_dim(spec, parameter_dim);
}

std::unique_ptr<inference::Simulator> MakeSimulator(const SimulatorSpec& spec,
                                                    int64_t parameter_dim,
                                                    const std::string& spec_dir) {
  return FindEnvType(spec.type).make(spec, parameter_dim, spec_dir);
}

}  // namespace ivpost::envs
