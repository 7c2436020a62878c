// Fetch-like tabletop tasks (Reach, Push, PickAndPlace) on our own MJCF
// (assets/fetch/tabletop.xml): a table, a cylindrical puck and a parallel
// gripper welded to a mocap body. Conventions follow gym's Fetch envs so that
// policies and tooling carry over (gym gym/envs/robotics, docs/fetch.md): timestep 0.002,
// 20 substeps per action, action [-1,1]^4 (0.05 m of mocap displacement per
// step, finger command), the 25-d observation with dt-scaled velocities, 3-d
// goals, sparse reward -(|ag - g| > 0.05), 50-step episodes.
//
// Threading: one FetchModel is loaded once on the main thread (mj_loadXML is
// guarded by a global lock, MuJoCo 2.2.2 src/xml/xml_api.cc); every FetchEnv owns a
// private mjModel copy (puck parameters differ per env) and its mjData, so envs
// can be stepped on different threads at once.
#pragma once

#include <array>
#include <cstdint>
#include <memory>
#include <string>

struct mjModel_;
struct mjData_;

namespace ivpost::envs::fetch {

enum class Task { kReach, kPush, kPickAndPlace };

/// "reach", "push", "pickplace" (also "pick_and_place"); std::invalid_argument otherwise.
Task ParseTask(const std::string& name);
/// "reach", "push", "pickplace".
std::string TaskName(Task task);

inline constexpr int kObsDim = 25;
inline constexpr int kGoalDim = 3;
inline constexpr int kActionDim = 4;
inline constexpr int kEpisodeSteps = 50;              // gym envs/__init__.py max_episode_steps
inline constexpr int kSubsteps = 20;                  // n_substeps
inline constexpr double kTimestep = 0.002;            // push.xml <option timestep>
inline constexpr double kDt = kSubsteps * kTimestep;  // 0.04 s per env step
inline constexpr double kDistanceThreshold = 0.05;

/// The puck's physical parameters (cylinder, radius w, half-height h).
/// Defaults: a gym-sized object (5 cm across, 2 kg) with MuJoCo's default frictions.
struct PuckParams {
  double mass = 2.0;                  ///< kg
  double radius = 0.025;              ///< m (w)
  double half_height = 0.025;         ///< m (h)
  double sliding_friction = 1.0;      ///< MuJoCo geom friction[0]
  double torsional_friction = 0.005;  ///< friction[1]
  double rolling_friction = 0.0001;   ///< friction[2]
};

/// The compiled model, shared read-only by every env made from it.
class FetchModel {
 public:
  /// Loads an MJCF file. Throws std::runtime_error "<path>: <MuJoCo's message>",
  /// or naming the missing body/site/joint/actuator the env needs.
  static std::shared_ptr<const FetchModel> Load(const std::string& xml_path);
  ~FetchModel();
  FetchModel(const FetchModel&) = delete;
  FetchModel& operator=(const FetchModel&) = delete;

  const mjModel_* model() const { return model_; }
  const std::string& path() const { return path_; }

 private:
  FetchModel() = default;
  mjModel_* model_ = nullptr;
  std::string path_;
};

/// assets/fetch/tabletop.xml of the source tree, or $IVPOST_ASSETS_DIR/fetch/tabletop.xml.
std::string DefaultTabletopPath();

/// One episode's observation in gym's layout (gym fetch_env.py::_get_obs):
/// [grip_pos 3 | object_pos 3 | object_rel_pos 3 | gripper_state 2 | object_rot 3 |
///  object_velp 3 | object_velr 3 | grip_velp 3 | gripper_vel 2]. For Reach the
/// object entries are zeros (gym's reach: no object) but the layout stays 25-d.
struct Observation {
  std::array<float, kObsDim> obs{};
  std::array<float, kGoalDim> achieved_goal{};  ///< object position (Reach: grip position)
  std::array<float, kGoalDim> desired_goal{};
};

class FetchEnv {
 public:
  /// Copies the model, runs gym's _env_setup (initial pose, 10 env steps to settle
  /// the gripper) and snapshots the full state for Reset.
  FetchEnv(std::shared_ptr<const FetchModel> model, Task task);
  ~FetchEnv();
  FetchEnv(const FetchEnv&) = delete;
  FetchEnv& operator=(const FetchEnv&) = delete;

  Task task() const { return task_; }

  /// Changes the puck on this env's model copy, keeping MuJoCo consistent
  /// (geom_size, geom_rbound, mass and inertia of a solid cylinder, mj_setConst on
  /// scratch data, the puck's resting height in the snapshot). Takes effect at
  /// the next Reset. std::invalid_argument for non-positive or non-finite values.
  void SetPuck(const PuckParams& params);
  const PuckParams& puck() const { return puck_; }

  /// gym's _reset_sim + _sample_goal: restores the snapshot bit for bit, draws the
  /// object xy (>= 0.1 from the gripper) and the goal from counter-based random
  /// numbers keyed by (seed, episode), so an episode is reproducible on any thread.
  Observation Reset(uint64_t seed, uint64_t episode);
  /// Reset, then a scripted grasp (PickAndPlace only): the gripper goes above
  /// the puck, descends round it, closes and lifts it back to the gripper's
  /// start height, and the episode starts from there (steps() = 0). The HER
  /// paper's exploration aid for pick-and-place (Andrychowicz et al. 2017, §4:
  /// half of the training episodes start with the box grasped); deterministic
  /// like Reset. std::logic_error for the other tasks, whose gripper is blocked.
  Observation ResetGrasped(uint64_t seed, uint64_t episode);
  /// Restores the snapshot and places the object and goal exactly (object_xy is
  /// ignored for Reach). For FetchBox, tests and scripted checks.
  Observation ResetTo(const std::array<double, 2>& object_xy, const std::array<double, 3>& goal);

  /// Clips the action to [-1,1]^4, applies it (mocap displacement 0.05*a[0:3],
  /// finger command a[3]; Push/Reach keep the gripper blocked), runs 20 mj_step.
  /// Returns the new observation. Non-finite physics (mjWARN_BADQACC etc.) sets
  /// diverged() and leaves the state as MuJoCo left it.
  Observation Step(const std::array<float, kActionDim>& action);

  /// Runs `steps` more env steps with the fingers opened and no mocap motion
  /// (FetchBox's settle phase after the 50 policy steps).
  Observation Settle(int steps);

  /// Settle, stopping early once the scene is at rest: after `rest_steps`
  /// consecutive env steps with the puck's linear speed below `rest_speed` (m/s),
  /// its angular speed below 10 x rest_speed (rad/s) and, for PickAndPlace, both
  /// fingers opened past 0.045 (so a held puck has been let go). At most
  /// `max_steps` steps; rest_steps <= 0 runs all of them (= Settle(max_steps)).
  /// The steps run are counted in steps(). Added for FetchBox's settle phase.
  Observation SettleUntilRest(int max_steps, int rest_steps = 3, double rest_speed = 0.01);

  Observation Observe() const;
  int steps() const { return steps_; }
  bool diverged() const { return diverged_; }

  /// -(|ag - g| > 0.05) (sparse, gym fetch_env.py::compute_reward); vectorised by callers.
  static float ComputeReward(const float* achieved_goal, const float* desired_goal);
  static bool IsSuccess(const float* achieved_goal, const float* desired_goal);

  /// gym's initial_gripper_xpos and height_offset after setup (gym's values: docs/fetch.md).
  std::array<double, 3> initial_gripper_xpos() const { return initial_gripper_xpos_; }
  double height_offset() const { return height_offset_; }
  /// The current episode's goal (what desired_goal holds, in double).
  const std::array<double, kGoalDim>& goal() const { return goal_; }

  /// Raw access for tests and FetchBox (read-only unless you know MuJoCo).
  const mjModel_* model() const { return m_; }
  mjData_* data() { return d_; }
  const mjData_* data() const { return d_; }

 private:
  // implementation details are the env's own (ids, snapshot buffers, ...)
  struct Impl;
  // gym's _env_setup on the snapshot data (records initial_gripper_xpos_, height_offset_).
  void RunSetup();
  // One env step of physics: finger command, mocap += pos_delta (after putting
  // it on the gripper body if reset_mocap), 20 mj_step, step callback, mj_forward.
  void Simulate(const double* pos_delta, double finger_cmd, bool reset_mocap);
  std::unique_ptr<Impl> impl_;
  std::shared_ptr<const FetchModel> shared_;
  Task task_;
  mjModel_* m_ = nullptr;
  mjData_* d_ = nullptr;
  PuckParams puck_;
  std::array<double, 3> initial_gripper_xpos_{};
  double height_offset_ = 0.0;
  std::array<double, kGoalDim> goal_{};
  int steps_ = 0;
  bool diverged_ = false;
};

}  // namespace ivpost::envs::fetch
