#include "ivpost/envs/kitchen2d/kitchen2d_options.h"

#include <string>

#include "ivpost/envs/env_type.h"
#include "ivpost/envs/kitchen2d/kitchen2d_simulator.h"
#include "ivpost/envs/kitchen2d/pour.h"

namespace ivpost::envs {

EnvType Kitchen2dPourEnvType() {
  return MakeEnvType<Kitchen2dSpec>(
      "kitchen2d_pour", "kitchen2d",
      {{"target_width", "number", "`4.174`",
        "`> 0`, metres; with the other three: walls fit (width > 1, height > 0.5)"},
       {"target_height", "number", "`4.060`", "`> 0`"},
       {"source_width", "number", "`3.614`",
        "`> 0`, `<= 5` (the open gripper), and Kitchen2D's liquid fit check "
        "`(10(w-1))(10(w-0.5)) > 500` (so `> 3`)"},
       {"source_height", "number", "`4.511`", "`> 0`"},
       {"literal", "bool", "`false`",
        "`true` runs the literal port (same x, ~1.7x the cost; docs/kitchen2d.md)"},
       {"snapshot_png", "string", "none",
        "a PNG of the final state of row `snapshot_row` is written there (each batch that holds "
        "it)"},
       {"snapshot_row", "integer", "`0`", "`>= 0`, a global row index"}},
      [](const SpecSection& s, const EnvContext&) {
        Kitchen2dSpec o;
        const auto positive = [](double v) { return v > 0; };
        const std::string metres = "a number > 0 (metres)";
        o.target_width = s.Number("target_width", o.target_width, metres, positive);
        o.target_height = s.Number("target_height", o.target_height, metres, positive);
        o.source_width = s.Number("source_width", o.source_width, metres, positive);
        o.source_height = s.Number("source_height", o.source_height, metres, positive);
        o.literal = s.Bool("literal", o.literal);
        o.snapshot_png = s.String("snapshot_png", o.snapshot_png, "a PNG file path");
        o.snapshot_row = s.Integer("snapshot_row", o.snapshot_row, 0);
        // The cups together: the walls, the gripper's opening, Kitchen2D's liquid fit check.
        const kitchen2d::CupContext cups{o.target_width, o.target_height, o.source_width,
                                         o.source_height};
        if (const std::string why = kitchen2d::CheckContext(cups); !why.empty()) s.Fail("", why);
        return o;
      },
      [](const SimulatorSpec&, const Kitchen2dSpec&, const SpecSection&, const EnvContext& ctx) {
        if (ctx.parameters.size() != 4) {
          ctx.simulator.Fail("type",
                             "kitchen2d_pour takes 4 parameters (grasp_ratio, rel_x, rel_y, "
                             "dangle), the spec has " +
                                 std::to_string(ctx.parameters.size()));
        }
      },
      // Kitchen2D pouring, docs/kitchen2d.md: x = [reward]
      [](const SimulatorSpec&, int64_t) -> int64_t { return 1; },
      [](const SimulatorSpec& s, int64_t d,
         const std::string&) -> std::unique_ptr<inference::Simulator> {
        return std::make_unique<Kitchen2dPourSimulator>(s.options<Kitchen2dSpec>(), s.workers, d);
      });
}

}  // namespace ivpost::envs
