#include "ivpost/envs/command/command_options.h"

#include "ivpost/envs/command/command_simulator.h"
#include "ivpost/envs/env_type.h"

namespace ivpost::envs {

EnvType CommandEnvType() {
  return MakeEnvType<CommandSimulatorSpec>(
      "command", "command",
      {{"argv", "sequence of strings", "`[]`",
        "non-empty, and required when `type` is `command`. Relative paths are resolved by the "
        "simulator against the spec's folder"},
       {"timeout_s", "number", "`60`", "`> 0` (seconds per batch)"},
       {"outputs", "integer", "`1`", "`>= 1`: C, the numbers per answer line"}},
      [](const SpecSection& s, const EnvContext&) {
        CommandSimulatorSpec o;
        o.argv =
            s.Strings("argv", o.argv, "a non-empty sequence of strings (program and arguments)");
        o.timeout_s = s.Number("timeout_s", o.timeout_s, "a number > 0 (seconds)",
                               [](double v) { return v > 0; });
        o.outputs = s.Integer("outputs", o.outputs, 1);
        return o;
      },
      [](const SimulatorSpec&, const CommandSimulatorSpec& o, const SpecSection& s,
         const EnvContext&) {
        if (o.argv.empty()) {
          s.Fail("argv",
                 "required key is missing when simulator.type is command; expected a non-empty "
                 "sequence of strings");
        }
      },
      [](const SimulatorSpec& s, int64_t) { return s.options<CommandSimulatorSpec>().outputs; },
      [](const SimulatorSpec& s, int64_t,
         const std::string& dir) -> std::unique_ptr<inference::Simulator> {
        return std::make_unique<CommandSimulator>(s.options<CommandSimulatorSpec>(), dir);
      });
}

}  // namespace ivpost::envs
