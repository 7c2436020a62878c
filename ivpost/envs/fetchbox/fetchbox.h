// FetchBox (the paper's second environment, docs/fetchbox.md): the Fetch-like
// tabletop of envs/fetch plus a box fixed on the table, with an opening at
// table level in the wall that faces the puck's start region. A push policy
// can slide short pucks through the opening; a pick-and-place policy has to
// lift the puck over a wall. After the 50 policy steps the gripper opens and
// the scene settles; the reward is 1 if the puck then rests inside the box.
//
// This header holds what is FetchBox-specific and pure: the box geometry (read
// from the MJCF, assets/fetchbox/fetchbox.xml), the goal each policy gets, the
// inside-the-box test, and the mapping of theta columns (by name) onto the
// puck and its start. The batched rollouts live in envs/fetch/rollout_pool.h and
// the Simulator in fetchbox_simulator.h.
#pragma once

#include <array>
#include <string>
#include <vector>

#include "ivpost/envs/fetch/fetch_env.h"

namespace ivpost::envs::fetchbox {

/// assets/fetchbox/fetchbox.xml of the source tree, or $IVPOST_ASSETS_DIR/fetchbox/fetchbox.xml.
std::string DefaultFetchBoxPath();

/// Column names theta may use, in this order: the start s0 = (x, y) on the
/// table (m, world frame) and the puck xi = mass (kg), radius (m, the paper's
/// w), half_height (m, the paper's h), and MuJoCo's friction triple
/// sliding_friction, torsional_friction, rolling_friction (the paper's
/// tangential, torsional, rolling; geom_friction[0..2]).
const std::vector<std::string>& ParameterNames();

/// Why a prior range [low, high] for `name` cannot be used ("" when it can):
/// unknown names (with the list), puck values <= 0 (SetPuck refuses them),
/// x / y off the table top (x 1.05 .. 1.55, y 0.40 .. 1.10; gym assets/fetch/push.xml).
std::string CheckParameter(const std::string& name, double low, double high);

/// The paper's prior ranges (its parameter table: mass 1..20, w 0.02..0.045,
/// h 0.02..0.03, frictions 0.1..1 each) and our documented start region
/// (x 1.245..1.445, y 0.60..0.68, in front of the hole); {low, high}.
std::array<double, 2> PaperRange(const std::string& name);

/// The box as the model defines it: the site `fetchbox:inner` (a box site whose
/// centre and half-extents are the inner volume between the walls).
struct BoxGeometry {
  std::array<double, 3> centre{};  ///< m; z = half the wall height above the table
  std::array<double, 3> half{};    ///< inner half-extents; half[2] = half the wall height
  double wall_top() const { return centre[2] + half[2]; }  ///< z of the wall tops (0.48)
  double floor() const { return centre[2] - half[2]; }     ///< z of the table top (0.40)
};
/// Reads `fetchbox:inner`. Throws std::runtime_error "<path>: ..." when the site
/// is missing or not a box.
BoxGeometry ReadBox(const mjModel_* model, const std::string& path);

/// The goal each policy is given (docs/fetchbox.md, "Goals"): push: the inner
/// centre on the table, z = the puck's resting height (`height_offset`, as in
/// training); pick-and-place: above the inner centre at z = floor +
/// pickplace_goal_height (0.58 by default: a puck held there clears the wall
/// tops by >= 0.07). Both lie in the +-0.15 square around the initial grip xy.
std::array<double, 3> GoalFor(fetch::Task task, const BoxGeometry& box, double height_offset,
                              double pickplace_goal_height);

/// The reward test on the settled state: the puck centre strictly between the
/// inner wall faces in x and y, and below the wall tops (so not lying on a wall,
/// not still held above the box). Non-finite positions are outside.
bool InsideBox(const BoxGeometry& box, const std::array<double, 3>& puck_centre);

/// theta row -> (puck, start) by column name; columns theta does not name keep
/// the defaults. Built once per simulator, used from any thread (const).
class ThetaMapper {
 public:
  /// Throws std::invalid_argument for an unknown or duplicated name (listing the known ones).
  ThetaMapper(const std::vector<std::string>& names, const fetch::PuckParams& defaults,
              const std::array<double, 2>& default_start);

  /// row: names().size() values. Does not validate (SetPuck and the caller do).
  void Map(const double* row, fetch::PuckParams* puck, std::array<double, 2>* start) const;

  const std::vector<std::string>& names() const { return names_; }

 private:
  std::vector<std::string> names_;
  std::vector<int> field_;  // index into ParameterNames() per column
  fetch::PuckParams defaults_;
  std::array<double, 2> default_start_;
};

}  // namespace ivpost::envs::fetchbox
