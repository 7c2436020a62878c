// `simulator.kitchen2d`'s options (docs/specs.md, docs/kitchen2d.md).
#pragma once

#include <cstdint>
#include <string>

namespace ivpost::envs {

/// `simulator.kitchen2d`: Kitchen2D pouring (docs/kitchen2d.md). theta =
/// (grasp_ratio, rel_x, rel_y, dangle); x = [reward]. The cup sizes (metres) are
/// a fixed context; the defaults are Kitchen2D's stored gp_lse run.
struct Kitchen2dSpec {
  double target_width = 4.174;   ///< cw1, the cup poured into
  double target_height = 4.060;  ///< ch1
  double source_width = 3.614;   ///< cw2, the grasped cup (> 3: Kitchen2D's liquid fit check)
  double source_height = 4.511;  ///< ch2
  bool literal = false;      ///< the literal port instead of the fast path (same x, ~1.7x the cost)
  std::string snapshot_png;  ///< if set, a PNG of one pour's final state is written here
  int64_t snapshot_row = 0;  ///< the global row index whose final state is drawn
};

struct EnvType;
/// The registry entry of type `kitchen2d_pour` (keys, reader, checks, factory).
EnvType Kitchen2dPourEnvType();

}  // namespace ivpost::envs
