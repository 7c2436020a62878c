#include "ivpost/envs/fetchbox/fetchbox_options.h"

#include <stdexcept>
#include <string>

#include "ivpost/envs/env_type.h"
#include "ivpost/envs/fetchbox/fetchbox.h"
#include "ivpost/envs/fetchbox/fetchbox_simulator.h"

namespace ivpost::envs {

const std::vector<std::string>& PuckKeys() {
  static const std::vector<std::string> keys = {"mass",
                                                "radius",
                                                "half_height",
                                                "sliding_friction",
                                                "torsional_friction",
                                                "rolling_friction"};
  return keys;
}

fetch::PuckParams ReadPuck(const SpecSection& section, fetch::PuckParams puck, bool with_units) {
  const auto positive = [](double v) { return v > 0; };
  const std::string number = "a number > 0";
  const std::string kg = with_units ? number + " (kg)" : number;
  const std::string m = with_units ? number + " (m)" : number;
  puck.mass = section.Number("mass", puck.mass, kg, positive);
  puck.radius = section.Number("radius", puck.radius, m, positive);
  puck.half_height = section.Number("half_height", puck.half_height, m, positive);
  puck.sliding_friction =
      section.Number("sliding_friction", puck.sliding_friction, number, positive);
  puck.torsional_friction =
      section.Number("torsional_friction", puck.torsional_friction, number, positive);
  puck.rolling_friction =
      section.Number("rolling_friction", puck.rolling_friction, number, positive);
  return puck;
}

EnvType FetchBoxEnvType() {
  const std::string puck_valid = "`> 0`; the value when theta does not name it";
  return MakeEnvType<FetchBoxSpec>(
      "fetchbox", "fetchbox",
      {{"model", "string", "`assets/fetchbox/fetchbox.xml` of the source tree",
        "the file must exist (looked up like `policy`); an MJCF with the Fetch names and the site "
        "`fetchbox:inner`"},
       {"task", "string", "the policy's metadata `task`",
        "`push` or `pickplace`; must agree with the policy's metadata when both are given (checked "
        "when the run starts)"},
       {"start", "sequence of 2 numbers", "`[1.345, 0.64]`",
        "the puck's start when theta has no `x` / `y`; on the table top (x 1.05..1.55, y "
        "0.40..1.10)"},
       {"puck.mass", "number", "`2`", puck_valid + " (kg; the policies' training puck)"},
       {"puck.radius", "number", "`0.025`", puck_valid + " (m, the paper's w)"},
       {"puck.half_height", "number", "`0.025`", puck_valid + " (m, the paper's h)"},
       {"puck.sliding_friction", "number", "`1`", puck_valid + " (MuJoCo geom_friction[0])"},
       {"puck.torsional_friction", "number", "`0.005`", puck_valid + " (geom_friction[1])"},
       {"puck.rolling_friction", "number", "`0.0001`", puck_valid + " (geom_friction[2])"},
       {"settle_steps", "integer", "`20`",
        "`>= 0`; env steps (0.04 s) with the gripper opened and held still after the 50 policy "
        "steps"},
       {"settle_rest_steps", "integer", "`3`",
        "`>= 0`; the settle phase stops after this many consecutive steps with the puck at rest "
        "(and, for pick-and-place, the fingers open); `0` always runs `settle_steps`"},
       {"pickplace_goal_height", "number", "`0.18`",
        "`> 0`; the pick-and-place goal's height above the table top (z = 0.58)"},
       {"envs_per_worker", "integer", "`32`",
        "`>= 1`; lockstep envs per worker (~2.5 MB each); does not change any result"}},
      [](const SpecSection& s, const EnvContext&) {
        FetchBoxSpec o;
        o.model = s.File("model", "the path of a FetchBox MJCF file");
        o.task = s.Choice("task", o.task, {"push", "pickplace"}, "task", "tasks");
        const std::string expected =
            "[x, y]: the puck's start on the table when theta has no x / y";
        if (s.Has("start")) {
          o.start = s.Numbers("start", o.start, expected);
          if (o.start.size() != 2) {
            s.Fail("start",
                   "expected " + expected + ", got " + std::to_string(o.start.size()) + " numbers");
          }
          for (int i = 0; i < 2; ++i) {
            const std::string why =
                fetchbox::CheckParameter(i == 0 ? "x" : "y", o.start[i], o.start[i]);
            if (!why.empty()) s.Fail("start", why);
          }
        }
        if (s.Has("puck")) o.puck = ReadPuck(*s.Section("puck"), o.puck, false);
        o.settle_steps = s.Integer("settle_steps", o.settle_steps, 0);
        o.settle_rest_steps = s.Integer("settle_rest_steps", o.settle_rest_steps, 0);
        o.pickplace_goal_height =
            s.Number("pickplace_goal_height", o.pickplace_goal_height,
                     "a number > 0 (metres above the table top)", [](double v) { return v > 0; });
        o.envs_per_worker = s.Integer("envs_per_worker", o.envs_per_worker, 1);
        return o;
      },
      [](const SimulatorSpec& sim, const FetchBoxSpec&, const SpecSection&, const EnvContext& ctx) {
        if (sim.policy.empty()) {
          ctx.simulator.Fail("policy",
                             "required key is missing when simulator.type is fetchbox; expected "
                             "the path of a TorchScript policy file");
        }
        // Columns are matched by name: every name must be one FetchBox knows, with a usable range.
        for (size_t i = 0; i < ctx.parameters.size(); ++i) {
          const ParameterRange& q = ctx.parameters[i];
          const std::string why = fetchbox::CheckParameter(q.name, q.low, q.high);
          if (why.empty()) continue;
          const std::string item = "parameters[" + std::to_string(i) + "]";
          if (why.rfind("unknown", 0) == 0) {
            ctx.root.Fail(item + ".name",
                          why + ctx.root.Suggestion(q.name, fetchbox::ParameterNames()));
          }
          ctx.root.Fail(item, why);
        }
      },
      // FetchBox push / pick-and-place, docs/fetchbox.md: x = [reward in {0, 1}]
      [](const SimulatorSpec&, int64_t) -> int64_t { return 1; },
      [](const SimulatorSpec& s, int64_t d,
         const std::string&) -> std::unique_ptr<inference::Simulator> {
        if (static_cast<int64_t>(s.parameter_names.size()) != d) {
          // FetchBox maps theta columns by name; the spec parser fills the names.
          throw std::invalid_argument(
              "fetchbox: theta has " + std::to_string(d) + " columns but " +
              std::to_string(s.parameter_names.size()) +
              " parameter names are known; run it from a spec (its parameters name the columns)");
        }
        return std::make_unique<FetchBoxSimulator>(s.options<FetchBoxSpec>(), s.workers,
                                                   s.parameter_names, s.policy);
      });
}

}  // namespace ivpost::envs
