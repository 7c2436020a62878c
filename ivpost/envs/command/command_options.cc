#include "ivpost/envs/command/command_options.h"

#include <charconv>
#include <string>

#include "ivpost/envs/command/command_simulator.h"
#include "ivpost/envs/env_type.h"

namespace ivpost::envs {

EnvType CommandEnvType() {
  return MakeEnvType<CommandSimulatorSpec>(
      "command", "command",
      {{"argv", "sequence of strings", "`[]`",
        "non-empty, and required when `type` is `command`. Relative paths are resolved by the "
        "simulator against the spec's folder"},
       {"timeout_s", "number", "`60`", "`> 0` and `<= 1e6` (seconds per batch)"},
       {"outputs", "integer", "`1`", "`>= 1`: C, the numbers per answer line"}},
      [](const SpecSection& s, const EnvContext&) {
        CommandSimulatorSpec o;
        o.argv =
            s.Strings("argv", o.argv, "a non-empty sequence of strings (program and arguments)");
        o.timeout_s = s.Number("timeout_s", o.timeout_s, "a number > 0 (seconds)",
                               [](double v) { return v > 0; });
        // A deadline this far out converts to an overflowing clock time (and
        // times out at once); 1e6 s is eleven days per batch.
        constexpr double kMaxTimeout = 1e6;
        if (o.timeout_s > kMaxTimeout) {
          char buf[32];
          const auto end = std::to_chars(buf, buf + sizeof(buf), o.timeout_s).ptr;
          s.Fail("timeout_s",
                 "at most 1e6 seconds (the limit for one batch), got " + std::string(buf, end));
        }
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
