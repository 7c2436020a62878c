// `simulator.fetchbox`'s options (docs/specs.md, docs/fetchbox.md).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "ivpost/envs/fetch/fetch_env.h"

namespace ivpost::envs {

/// `simulator.fetchbox`: the paper's FetchBox (docs/fetchbox.md). theta columns
/// are matched by name (SimulatorSpec::parameter_names) against x, y,
/// mass, radius, half_height, sliding_friction, torsional_friction,
/// rolling_friction; x = [reward] in {0, 1}, NaN for a failed rollout.
struct FetchBoxSpec {
  std::string model;  ///< MJCF; empty = assets/fetchbox/fetchbox.xml (resolved by the simulator)
  std::string task;   ///< push | pickplace; empty = the policy's metadata task
  std::vector<double> start = {
      1.345, 0.64};  ///< puck (x, y) when theta has no x / y: the start region's centre
  /// The puck's values for every parameter that theta does not name. Defaults:
  /// the puck the HER policies were trained on (docs/her.md `puck.*`), gym's
  /// `object0` (openai/gym, gym/envs/robotics/assets/fetch/push.xml).
  fetch::PuckParams puck;
  int64_t settle_steps =
      20;  ///< at most this many env steps (0.04 s each) after the 50 policy steps: 0.8 s
  int64_t settle_rest_steps =
      3;  ///< stop settling after this many steps at rest (0: always settle_steps)
  double pickplace_goal_height = 0.18;  ///< pick-and-place goal z above the table top (0.4): 0.58
  int64_t envs_per_worker =
      32;  ///< lockstep envs per worker (memory ~2.5 MB each; results do not depend on it)
};

struct EnvType;
/// The registry entry of type `fetchbox` (keys, reader, checks, factory).
EnvType FetchBoxEnvType();

class SpecSection;
/// The keys of a puck map, in order: mass, radius, half_height,
/// sliding_friction, torsional_friction, rolling_friction.
const std::vector<std::string>& PuckKeys();
/// Reads a puck map (`simulator.fetchbox.puck`, the HER spec's `puck`) over
/// `puck`; every value must be > 0. `with_units` names kg / m in the expected
/// text (the HER spec's wording; the FetchBox section's has none).
fetch::PuckParams ReadPuck(const SpecSection& section, fetch::PuckParams puck, bool with_units);

}  // namespace ivpost::envs
