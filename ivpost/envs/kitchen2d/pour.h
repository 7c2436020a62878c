// Kitchen2D-Pouring (Wang et al. 2018) on Box2D 2.4.1: one pour is a pure
// function of the action (grasp_ratio, rel_x, rel_y, dangle), the cup sizes
// and the options. It builds its own b2World (no shared or global state, no
// threads), so any number of pours may run at once on different threads.
//
// Every physical constant and the order of events follow zi-w/Kitchen2D
// (files of its kitchen2d/ folder cited below; docs/kitchen2d.md "Sources"); the
// geometry and each speed shortcut are described in docs/kitchen2d.md.
// This header does not include Box2D or torch.
#pragma once

#include <cstdint>
#include <string>
#include <utility>
#include <vector>

namespace ivpost::envs::kitchen2d {

/// The cups: a fixed context (pour.py Pour.__init__: cw1, ch1 = target, cw2, ch2 =
/// source, the grasped one). Metres; wall thickness 0.5 for both. The defaults
/// are the context of Kitchen2D's stored gp_lse run (`data/pour_gp_lse_0.pk`).
struct CupContext {
  double target_width = 4.174;   ///< cw1, prior range 4..5 in Kitchen2D
  double target_height = 4.060;  ///< ch1, 4..5
  double source_width = 3.614;   ///< cw2, 3..4.5 (3 itself fails the liquid fit check)
  double source_height = 4.511;  ///< ch2, 3..5
};

/// One pour's action, theta = s0 (pour.py Pour.__init__ param_idx). dangle is unsigned: the code
/// applies sign(rel_x), so rel_x = 0 means no tilt.
struct PourAction {
  double grasp_ratio = 0.5;  ///< 0..1: grip height along the source cup
  double rel_x = 0.0;        ///< -10..10 m: gripper centre minus target cup origin (bottom centre)
  double rel_y = 5.0;        ///< 1..10 m
  double dangle = 2.0;       ///< pi/2..pi rad: final tilt magnitude
};

struct PourOptions {
  /// The literal port: liquid simulated to the end of the pour, then the
  /// return rotation, as Kitchen2D does. false = the fast path (docs/kitchen2d.md,
  /// "Speed"): same x, less work.
  bool literal = false;
  int64_t particles = 500;  ///< N, pour.py: gen_liquid_in_cup(cup2, 500)
  bool keep_scene = false;  ///< fill PourResult::scene with the final state (for snapshots)
};

/// A drawable shape of the final state, world coordinates (metres).
struct SceneShape {
  enum class Kind { kStatic, kTargetCup, kSourceCup, kFinger, kParticle };
  Kind kind = Kind::kStatic;
  std::vector<float> xy;             ///< polygon vertices x0,y0,x1,y1,... (empty for circles)
  float cx = 0, cy = 0, radius = 0;  ///< circles (particles)
  bool in_target = false;            ///< particles: counted in x
};

struct PourResult {
  bool feasible = false;    ///< false: the start pose or the rotation sweep collides -> reward -1
  double fraction = 0.0;    ///< x: share of the source cup's particles that end inside the target
  double reward = -1.0;     ///< PourReward(x), or exactly -1 when infeasible
  int64_t n_particles = 0;  ///< particles inside the source cup at the start (usually N)
  int64_t check_steps = 0;  ///< steps of the feasibility sweep (collision-check world)
  int64_t pour_steps = 0;   ///< steps of the pour loop (rotation + holds), main world
  int64_t rotation_steps = 0;     ///< of which the first (rotation) call
  int64_t return_steps = 0;       ///< steps of the return rotation (literal path only)
  int64_t retired = 0;            ///< particles taken out of the solver (fast path only)
  bool stopped_early = false;     ///< fast path: ended because every particle's fate was settled
  double final_angle = 0.0;       ///< gripper angle (rad, CCW) when x was scored
  std::vector<SceneShape> scene;  ///< final state when PourOptions::keep_scene
};

/// exp(2 (10 x - 9.5)) - 1 (pour.py Pour.__call__): 0 at x = 0.95, e - 1 at x = 1,
/// just above -1 at x = 0.
double PourReward(double fraction);

/// Checks the context against what Kitchen2D accepts; returns "" when usable,
/// else a one-line reason (e.g. kitchen_stuff.py gen_liquid_in_cup's fit check).
std::string CheckContext(const CupContext& cups, int64_t particles = 500);

/// The signed tilt the pour rotates to: dangle * sign(rel_x) (rad; 0 when rel_x = 0).
double SignedTilt(const PourAction& action);

/// gen_liquid_in_cup's spawn lattice (kitchen_stuff.py): particle centres relative
/// to the source cup's bottom-left outer corner, upright cup (metres).
std::vector<std::pair<double, double>> LiquidSpawn(const CupContext& cups, int64_t particles = 500);

/// Only the feasibility sweep of SimulatePour (pour.py check_legal):
/// false when the start pose or the rotation to the tilt touches the table,
/// the faucet or the target cup. ~0.2-2 ms. `check_steps` (optional) gets the
/// sweep's step count.
bool PourFeasible(const PourAction& action, const CupContext& cups, int64_t* check_steps = nullptr);

/// Simulates one pour. Deterministic: the same inputs give bit-identical
/// results on any thread. Typical cost: ~1 ms when infeasible, 1-5 s when
/// feasible on one core (docs/kitchen2d.md). Throws std::invalid_argument for a
/// context that CheckContext rejects or a non-finite action.
PourResult SimulatePour(const PourAction& action, const CupContext& cups,
                        const PourOptions& options = {});

}  // namespace ivpost::envs::kitchen2d
