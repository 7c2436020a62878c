#include "ivpost/envs/registry.h"

#include "ivpost/envs/analytic/linear_gaussian.h"
#include "ivpost/envs/command/command_simulator.h"
#include "ivpost/envs/fetchbox/fetchbox_simulator.h"
#include "ivpost/envs/kitchen2d/kitchen2d_simulator.h"

#include <functional>
#include <stdexcept>

namespace ivpost::envs {
namespace {

struct Entry {
  const char* type;
  std::function<int64_t(const SimulatorSpec&, int64_t)> output_dim;
  std::function<std::unique_ptr<Simulator>(const SimulatorSpec&, int64_t, const std::string&)> make;
};

// The registry: one entry per simulator type (style habit 1).
const std::vector<Entry>& Registry() {
  static const std::vector<Entry> entries = {
      {"command",
       [](const SimulatorSpec& s, int64_t) { return s.command.outputs; },
       [](const SimulatorSpec& s, int64_t, const std::string& dir) -> std::unique_ptr<Simulator> {
         return std::make_unique<CommandSimulator>(s.command, dir);
       }},
      {"linear_gaussian",
       [](const SimulatorSpec& s, int64_t d) {
         return s.linear_gaussian.matrix.empty() ? d
                                                 : static_cast<int64_t>(s.linear_gaussian.matrix.size());
       },
       [](const SimulatorSpec& s, int64_t d, const std::string&) -> std::unique_ptr<Simulator> {
         return std::make_unique<LinearGaussianSimulator>(s.linear_gaussian, d);
       }},
      {"kitchen2d_pour",  // Kitchen2D pouring, docs/kitchen2d.md: x = [reward]
       [](const SimulatorSpec&, int64_t) -> int64_t { return 1; },
       [](const SimulatorSpec& s, int64_t d, const std::string&) -> std::unique_ptr<Simulator> {
         return std::make_unique<Kitchen2dPourSimulator>(s.kitchen2d, s.workers, d);
       }},
      {"fetchbox",  // FetchBox push / pick-and-place, docs/fetchbox.md: x = [reward in {0, 1}]
       [](const SimulatorSpec&, int64_t) -> int64_t { return 1; },
       [](const SimulatorSpec& s, int64_t d, const std::string&) -> std::unique_ptr<Simulator> {
         if (static_cast<int64_t>(s.parameter_names.size()) != d) {
           // FetchBox maps theta columns by name; the spec parser fills the names.
           throw std::invalid_argument("fetchbox: theta has " + std::to_string(d) + " columns but " +
                                       std::to_string(s.parameter_names.size()) +
                                       " parameter names are known; run it from a spec (its parameters name the columns)");
         }
         return std::make_unique<FetchBoxSimulator>(s.fetchbox, s.workers, s.parameter_names, s.policy);
       }},
  };
  return entries;
}

const Entry& Find(const std::string& type) {
  for (const auto& e : Registry()) {
    if (type == e.type) return e;
  }
  std::string known;
  for (const auto& e : Registry()) known += (known.empty() ? "" : ", ") + std::string(e.type);
  throw std::invalid_argument("unknown simulator type '" + type + "' (known: " + known + ")");
}

}  // namespace

std::vector<std::string> SimulatorTypes() {
  std::vector<std::string> out;
  for (const auto& e : Registry()) out.emplace_back(e.type);
  return out;
}

int64_t SimulatorOutputDim(const SimulatorSpec& spec, int64_t parameter_dim) {
  return Find(spec.type).output_dim(spec, parameter_dim);
}

std::unique_ptr<Simulator> MakeSimulator(const SimulatorSpec& spec, int64_t parameter_dim,
                                         const std::string& spec_dir) {
  return Find(spec.type).make(spec, parameter_dim, spec_dir);
}

}  // namespace ivpost::envs
