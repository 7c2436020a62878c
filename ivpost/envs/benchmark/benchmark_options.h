// The registry entries of the benchmark tasks (benchmark_tasks.h): types
// `two_moons`, `slcp` and `gaussian_linear_uniform`, each with a section that
// takes no keys (the tasks are fixed by their published definitions).
#pragma once

namespace ivpost::envs {

/// `simulator.two_moons`: no options.
struct TwoMoonsSpec {};
/// `simulator.slcp`: no options.
struct SlcpSpec {};
/// `simulator.gaussian_linear_uniform`: no options.
struct GaussianLinearUniformSpec {};

struct EnvType;
/// Type `two_moons` (D = 2, C = 2).
EnvType TwoMoonsEnvType();
/// Type `slcp` (D = 5, C = 8).
EnvType SlcpEnvType();
/// Type `gaussian_linear_uniform` (any D, C = D): x ~ N(theta, 0.1 I), sbibm's
/// task of that name; with the box U(-1, 1)^10 it is sbibm's 10-d task.
EnvType GaussianLinearUniformEnvType();

}  // namespace ivpost::envs
