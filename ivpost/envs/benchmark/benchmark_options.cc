#include "ivpost/envs/benchmark/benchmark_options.h"

#include <cmath>
#include <string>

#include "ivpost/envs/analytic/linear_gaussian.h"
#include "ivpost/envs/benchmark/benchmark_tasks.h"
#include "ivpost/envs/env_type.h"

namespace ivpost::envs {
namespace {

/// The check of a task with a fixed parameter dimension.
void RequireDimension(const EnvContext& ctx, const std::string& type, size_t d) {
  if (ctx.parameters.size() == d) return;
  ctx.simulator.Fail("type", type + " takes " + std::to_string(d) + " parameters, the spec has " +
                                 std::to_string(ctx.parameters.size()));
}

}  // namespace

EnvType TwoMoonsEnvType() {
  return MakeEnvType<TwoMoonsSpec>(
      "two_moons", "two_moons", {},
      [](const SpecSection&, const EnvContext&) { return TwoMoonsSpec{}; },
      [](const SimulatorSpec&, const TwoMoonsSpec&, const SpecSection&, const EnvContext& ctx) {
        RequireDimension(ctx, "two_moons", 2);
      },
      [](const SimulatorSpec&, int64_t) -> int64_t { return 2; },
      [](const SimulatorSpec&, int64_t,
         const std::string&) -> std::unique_ptr<inference::Simulator> {
        return std::make_unique<TwoMoonsSimulator>();
      });
}

EnvType SlcpEnvType() {
  return MakeEnvType<SlcpSpec>(
      "slcp", "slcp", {}, [](const SpecSection&, const EnvContext&) { return SlcpSpec{}; },
      [](const SimulatorSpec&, const SlcpSpec&, const SpecSection&, const EnvContext& ctx) {
        RequireDimension(ctx, "slcp", 5);
      },
      [](const SimulatorSpec&, int64_t) -> int64_t { return 2 * SlcpSimulator::kDraws; },
      [](const SimulatorSpec&, int64_t, const std::string&)
          -> std::unique_ptr<inference::Simulator> { return std::make_unique<SlcpSimulator>(); });
}

EnvType GaussianLinearUniformEnvType() {
  return MakeEnvType<GaussianLinearUniformSpec>(
      "gaussian_linear_uniform", "gaussian_linear_uniform", {},
      [](const SpecSection&, const EnvContext&) { return GaussianLinearUniformSpec{}; }, nullptr,
      [](const SimulatorSpec&, int64_t d) -> int64_t { return d; },
      [](const SimulatorSpec&, int64_t d,
         const std::string&) -> std::unique_ptr<inference::Simulator> {
        // linear_gaussian with A = I, b = 0 and noise_std = sqrt(0.1): the
        // same counter-based noise, so the same x as that spec would give.
        LinearGaussianSpec o;
        o.noise_std = std::sqrt(kGaussianLinearUniformVariance);
        return std::make_unique<LinearGaussianSimulator>(o, d);
      });
}

}  // namespace ivpost::envs
