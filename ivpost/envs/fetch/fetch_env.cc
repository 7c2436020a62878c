// Fetch-like tabletop tasks on assets/fetch/tabletop.xml (docs/fetch.md).
// "gym X" below = openai/gym gym/envs/robotics/X and "MuJoCo 2.2.2 X" = that
// tag of google-deepmind/mujoco; docs/fetch.md "Sources" lists the snapshots.
#include "ivpost/envs/fetch/fetch_env.h"

#include <mujoco/mujoco.h>
#include <spdlog/spdlog.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <mutex>
#include <stdexcept>

#include "ivpost/util/paths.h"
#include "ivpost/util/random.h"

namespace ivpost::envs::fetch {
namespace {

// ---- constants (gym fetch/push.py, fetch/pick_and_place.py, fetch_env.py) ----
constexpr double kTableTopZ = 0.4;      // table0 pos z 0.2 + half-size 0.2 (gym push.xml)
constexpr double kMocapStep = 0.05;     // pos_ctrl = a[0:3] * 0.05 (gym fetch_env.py::_set_action)
constexpr double kObjRange = 0.15;      // obj_range (gym fetch/push.py)
constexpr double kTargetRange = 0.15;   // target_range
constexpr double kMinObjectDist = 0.1;  // object xy >= 0.1 from the gripper xy (gym _reset_sim)
constexpr double kAirProb = 0.5;        // PickAndPlace: goal in the air, p = 0.5 (_sample_goal)
constexpr double kAirHeight = 0.45;     // goal.z += U(0, 0.45)
constexpr int kSetupSteps = 10;         // gym _env_setup: 10 env steps of 20 substeps
// gym's fixed gripper quaternion (1,0,1,0), normalised the way mj_kinematics
// would (gym fetch_env.py::_set_action, utils.py::mocap_set_action): local +x
// (approach axis) -> world -z.
constexpr double kInvSqrt2 = 0.70710678118654752440;
constexpr double kDownQuat[4] = {kInvSqrt2, 0.0, kInvSqrt2, 0.0};
// Where _env_setup drives the gripper body (= the weld point; the grip site is
// 0.02 further along the approach axis, i.e. 0.02 lower). The grip z values
// after settling are then gym's values (docs/fetch.md "Tasks") to within 0.5 mm:
// PickAndPlace/Reach (1.342, 0.749, 0.5347), Push (1.348, 0.749, 0.4136).
constexpr double kGripSiteOffset = 0.02;
constexpr double kStartGripLifted[3] = {1.342, 0.749, 0.5347};  // gripper_extra_height 0.2
constexpr double kStartGripPush[3] = {1.348, 0.749, 0.4136};    // gripper_extra_height 0
// initial_qpos object0:joint xy (gym fetch/push.py). gym writes z = 0.4 (the centre
// at the table top) and lets the block pop up; we place it at rest, 0.4 + h.
constexpr double kPuckStartXY[2] = {1.25, 0.53};
// Reach has no object (gym reach.py); our puck is parked on the table plane
// 0.7 m beside the table, far outside what 50 steps of a Reach policy visit.
constexpr double kPuckParkXY[2] = {0.6, 0.75};

// ---- counter-RNG layout of one episode (util/random.h) ----
// Draw k of episode (seed, ep) = CounterUniform(EpisodeKey(seed, ep), k).
// Fixed slots, so the goal draws never depend on how many object tries were used.
constexpr int kMaxObjectTries = 64;                  // P(all rejected) = 0.349^64 ~ 1e-29
constexpr uint64_t kObjectSlot = 0;                  // 2 per try: [0, 128)
constexpr uint64_t kGoalSlot = 2 * kMaxObjectTries;  // 3 for xyz, then air coin, air height

uint64_t EpisodeKey(uint64_t seed, uint64_t episode) {
  return util::Mix64(util::Mix64(seed) ^ util::Mix64(episode));
}
double Uniform(uint64_t key, uint64_t k, double lo, double hi) {
  return lo + (hi - lo) * util::CounterUniform(key, k);
}

int RequireId(const mjModel* m, int type, const char* name, const std::string& path) {
  const int id = mj_name2id(m, type, name);
  if (id < 0) {
    const char* kind = type == mjOBJ_BODY    ? "body"
                       : type == mjOBJ_SITE  ? "site"
                       : type == mjOBJ_JOINT ? "joint"
                                             : "geom";
    throw std::runtime_error(path + ": the Fetch env needs " + kind + " '" + name + "'");
  }
  return id;
}

int ActuatorOnJoint(const mjModel* m, int joint) {
  for (int i = 0; i < m->nu; ++i) {
    if (m->actuator_trntype[i] == mjTRN_JOINT && m->actuator_trnid[2 * i] == joint) return i;
  }
  return -1;
}

int WeldBetween(const mjModel* m, int b1, int b2) {
  for (int i = 0; i < m->neq; ++i) {
    if (m->eq_type[i] != mjEQ_WELD) continue;
    const int o1 = m->eq_obj1id[i], o2 = m->eq_obj2id[i];
    if ((o1 == b1 && o2 == b2) || (o1 == b2 && o2 == b1)) return i;
  }
  return -1;
}

// All the ids the env needs; resolved (and validated) once per model.
struct Ids {
  int mocap_body = -1, mocap = -1;  // body id and mocap slot of robot0:mocap
  int gripper_body = -1;            // robot0:gripper_link
  int gripper_qpos = -1;            // its free joint (7 qpos)
  int grip_site = -1;               // robot0:grip
  int finger_qpos[2] = {-1, -1};    // r, l finger joints
  int finger_dof[2] = {-1, -1};
  int finger_act[2] = {-1, -1};
  int object_body = -1, object_site = -1, object_geom = -1;
  int object_qpos = -1;  // object0:joint (free, 7 qpos)
  int object_dof = -1;   // its 6 dofs: linear (world axes), then angular
  int weld = -1;
};

Ids ResolveIds(const mjModel* m, const std::string& path) {
  Ids ids;
  ids.mocap_body = RequireId(m, mjOBJ_BODY, "robot0:mocap", path);
  ids.mocap = m->body_mocapid[ids.mocap_body];
  if (ids.mocap < 0)
    throw std::runtime_error(path + ": body 'robot0:mocap' must have mocap=\"true\"");
  ids.gripper_body = RequireId(m, mjOBJ_BODY, "robot0:gripper_link", path);
  if (m->body_jntnum[ids.gripper_body] < 1 ||
      m->jnt_type[m->body_jntadr[ids.gripper_body]] != mjJNT_FREE) {
    throw std::runtime_error(
        path + ": body 'robot0:gripper_link' must have a free joint (it is moved by the weld)");
  }
  ids.gripper_qpos = m->jnt_qposadr[m->body_jntadr[ids.gripper_body]];
  ids.grip_site = RequireId(m, mjOBJ_SITE, "robot0:grip", path);
  const char* fingers[2] = {"robot0:r_gripper_finger_joint", "robot0:l_gripper_finger_joint"};
  for (int f = 0; f < 2; ++f) {
    const int j = RequireId(m, mjOBJ_JOINT, fingers[f], path);
    if (m->jnt_type[j] != mjJNT_SLIDE)
      throw std::runtime_error(path + ": joint '" + fingers[f] + "' must be a slide");
    ids.finger_qpos[f] = m->jnt_qposadr[j];
    ids.finger_dof[f] = m->jnt_dofadr[j];
    ids.finger_act[f] = ActuatorOnJoint(m, j);
    if (ids.finger_act[f] < 0)
      throw std::runtime_error(path + ": the Fetch env needs an actuator on joint '" + fingers[f] +
                               "'");
  }
  ids.object_body = RequireId(m, mjOBJ_BODY, "object0", path);
  ids.object_site = RequireId(m, mjOBJ_SITE, "object0", path);
  ids.object_geom = RequireId(m, mjOBJ_GEOM, "object0", path);
  if (m->geom_type[ids.object_geom] != mjGEOM_CYLINDER ||
      m->geom_bodyid[ids.object_geom] != ids.object_body) {
    throw std::runtime_error(path + ": geom 'object0' must be a cylinder of body 'object0'");
  }
  const int oj = RequireId(m, mjOBJ_JOINT, "object0:joint", path);
  if (m->jnt_type[oj] != mjJNT_FREE)
    throw std::runtime_error(path + ": joint 'object0:joint' must be free");
  ids.object_qpos = m->jnt_qposadr[oj];
  ids.object_dof = m->jnt_dofadr[oj];
  ids.weld = WeldBetween(m, ids.mocap_body, ids.gripper_body);
  if (ids.weld < 0)
    throw std::runtime_error(
        path + ": the Fetch env needs a weld between 'robot0:mocap' and 'robot0:gripper_link'");
  return ids;
}

// gym rotations.py mat2euler on a row-major 3x3.
void Mat2Euler(const mjtNum* R, double out[3]) {
  constexpr double kEps4 = 4.0 * 2.220446049250313e-16;  // np.finfo(float).eps * 4
  const double cy = std::sqrt(R[8] * R[8] + R[5] * R[5]);
  if (cy > kEps4) {
    out[0] = -std::atan2(R[5], R[8]);
    out[1] = -std::atan2(-R[2], cy);
    out[2] = -std::atan2(R[1], R[0]);
  } else {
    out[0] = 0.0;
    out[1] = -std::atan2(-R[2], cy);
    out[2] = -std::atan2(-R[3], R[4]);
  }
}

bool AllFinite(const mjtNum* v, int n) {
  for (int i = 0; i < n; ++i) {
    if (!std::isfinite(v[i])) return false;
  }
  return true;
}

// |ag - g| in double (gym fetch_env.py: reward -(d > 0.05), success d < 0.05).
double GoalDistance(const float* ag, const float* g) {
  double s = 0.0;
  for (int i = 0; i < kGoalDim; ++i) {
    const double e = static_cast<double>(ag[i]) - static_cast<double>(g[i]);
    s += e * e;
  }
  return std::sqrt(s);
}

void CheckPositive(double v, const char* field) {
  if (!std::isfinite(v) || v <= 0.0) {
    throw std::invalid_argument(std::string("PuckParams.") + field +
                                " must be positive and finite, got " + std::to_string(v));
  }
}

}  // namespace

// ---------------------------------------------------------------------------
Task ParseTask(const std::string& name) {
  if (name == "reach") return Task::kReach;
  if (name == "push") return Task::kPush;
  if (name == "pickplace" || name == "pick_and_place") return Task::kPickAndPlace;
  throw std::invalid_argument("unknown Fetch task '" + name +
                              "' (expected reach, push, pickplace)");
}

std::string TaskName(Task task) {
  switch (task) {
    case Task::kReach:
      return "reach";
    case Task::kPush:
      return "push";
    case Task::kPickAndPlace:
      return "pickplace";
  }
  return "?";
}

std::string DefaultTabletopPath() { return util::AssetsDir() + "/fetch/tabletop.xml"; }

namespace {
// MuJoCo's default warning handler prints to stdout (which carries command
// output such as CSV) and appends to MUJOCO_LOG.TXT in the working directory.
// Route warnings to the log instead; divergence is also reported through
// FetchEnv::diverged(), so a warning here is information, not the error path.
void LogMujocoWarning(const char* msg) { spdlog::debug("MuJoCo: {}", msg); }
}  // namespace

std::shared_ptr<const FetchModel> FetchModel::Load(const std::string& xml_path) {
  static std::once_flag handler_once;
  std::call_once(handler_once, [] { mju_user_warning = LogMujocoWarning; });
  char error[1000] = "";
  mjModel* m = mj_loadXML(xml_path.c_str(), nullptr, error, sizeof(error));
  if (m == nullptr) throw std::runtime_error(xml_path + ": " + error);
  try {
    ResolveIds(m, xml_path);  // fail here, not in every env
  } catch (...) {
    mj_deleteModel(m);
    throw;
  }
  std::shared_ptr<FetchModel> out(new FetchModel());
  out->model_ = m;
  out->path_ = xml_path;
  return out;
}

FetchModel::~FetchModel() {
  if (model_ != nullptr) mj_deleteModel(model_);
}

// ---------------------------------------------------------------------------
// The snapshot is a second mjData holding gym's initial_state; Restore copies
// the fields the next mj_step reads (MuJoCo 2.2.2 doc/programming.rst, "State and
// control"; Gymnasium-Robotics issues #207, #251),
// which is exact and avoids mj_copyData's arena copy.
struct FetchEnv::Impl {
  Ids ids;
  mjData* snap = nullptr;
  double start_grip[3] = {0, 0, 0};

  ~Impl() {
    if (snap != nullptr) mj_deleteData(snap);
  }

  static void CopyState(const mjModel* m, mjData* dst, const mjData* src) {
    dst->time = src->time;
    mju_copy(dst->qpos, src->qpos, m->nq);
    mju_copy(dst->qvel, src->qvel, m->nv);
    mju_copy(dst->act, src->act, m->na);
    mju_copy(dst->ctrl, src->ctrl, m->nu);
    mju_copy(dst->mocap_pos, src->mocap_pos, 3 * m->nmocap);
    mju_copy(dst->mocap_quat, src->mocap_quat, 4 * m->nmocap);
    mju_copy(dst->qacc_warmstart, src->qacc_warmstart, m->nv);
    mju_copy(dst->qfrc_applied, src->qfrc_applied, m->nv);
    mju_copy(dst->xfrc_applied, src->xfrc_applied, 6 * m->nbody);
    mju_copy(dst->userdata, src->userdata, m->nuserdata);
    std::memcpy(dst->warning, src->warning, sizeof(dst->warning));
  }

  bool Diverged(const mjData* d) const {
    return d->warning[mjWARN_BADQPOS].number > 0 || d->warning[mjWARN_BADQVEL].number > 0 ||
           d->warning[mjWARN_BADQACC].number > 0;
  }
};

FetchEnv::FetchEnv(std::shared_ptr<const FetchModel> model, Task task)
    : impl_(std::make_unique<Impl>()), shared_(std::move(model)), task_(task) {
  if (!shared_) throw std::invalid_argument("FetchEnv: null FetchModel");
  impl_->ids = ResolveIds(shared_->model(), shared_->path());  // before allocating: may throw
  m_ = mj_copyModel(nullptr, shared_->model());
  d_ = mj_makeData(m_);
  impl_->snap = mj_makeData(m_);
  const Ids& ids = impl_->ids;

  // reset_mocap_welds: weld relpose = identity in 2.2.2's 11-slot layout
  // [anchor 3 | relpos 3 | relquat 4 (w first) | torquescale] (MuJoCo 2.2.2
  // include/mujoco/mjmodel.h, eq_data; docs/fetch.md "Setup, reset, parameters").
  mjtNum* eq = m_->eq_data + mjNEQDATA * ids.weld;
  for (int i = 0; i < 6; ++i) eq[i] = 0.0;
  eq[6] = 1.0;
  eq[7] = eq[8] = eq[9] = 0.0;

  // The puck as the XML defines it.
  const int g = ids.object_geom;
  puck_.mass = m_->body_mass[ids.object_body];
  puck_.radius = m_->geom_size[3 * g];
  puck_.half_height = m_->geom_size[3 * g + 1];
  puck_.sliding_friction = m_->geom_friction[3 * g];
  puck_.torsional_friction = m_->geom_friction[3 * g + 1];
  puck_.rolling_friction = m_->geom_friction[3 * g + 2];

  const double* grip = task_ == Task::kPush ? kStartGripPush : kStartGripLifted;
  std::copy(grip, grip + 3, impl_->start_grip);
  RunSetup();
  Impl::CopyState(m_, d_, impl_->snap);
  mj_forward(m_, d_);
}

FetchEnv::~FetchEnv() {
  impl_.reset();
  if (d_ != nullptr) mj_deleteData(d_);
  if (m_ != nullptr) mj_deleteModel(m_);
}

// gym fetch_env.py::_env_setup, run on the snapshot mjData.
void FetchEnv::RunSetup() {
  const Ids& ids = impl_->ids;
  mjData* s = impl_->snap;
  mj_resetData(m_, s);

  // Initial pose: gripper body at the start target, facing down, fingers closed.
  mjtNum* gq = s->qpos + ids.gripper_qpos;
  gq[0] = impl_->start_grip[0];
  gq[1] = impl_->start_grip[1];
  gq[2] = impl_->start_grip[2] + kGripSiteOffset;
  std::copy(kDownQuat, kDownQuat + 4, gq + 3);
  s->qpos[ids.finger_qpos[0]] = 0.0;
  s->qpos[ids.finger_qpos[1]] = 0.0;
  // The puck at rest on the table (parked beside it for Reach).
  const double* xy = task_ == Task::kReach ? kPuckParkXY : kPuckStartXY;
  mjtNum* oq = s->qpos + ids.object_qpos;
  oq[0] = xy[0];
  oq[1] = xy[1];
  oq[2] = kTableTopZ + puck_.half_height;
  oq[3] = 1.0;
  oq[4] = oq[5] = oq[6] = 0.0;
  mj_forward(m_, s);

  // Mocap at the start target, then settle for 10 env steps with it fixed.
  mju_copy3(s->mocap_pos + 3 * ids.mocap, gq);
  mju_copy4(s->mocap_quat + 4 * ids.mocap, kDownQuat);
  s->ctrl[ids.finger_act[0]] = 0.0;  // position actuators hold the fingers closed
  s->ctrl[ids.finger_act[1]] = 0.0;
  for (int i = 0; i < kSetupSteps * kSubsteps; ++i) mj_step(m_, s);
  mj_forward(m_, s);  // fresh kinematics for the recorded positions

  const mjtNum* grip = s->site_xpos + 3 * ids.grip_site;
  initial_gripper_xpos_ = {grip[0], grip[1], grip[2]};
  height_offset_ = s->site_xpos[3 * ids.object_site + 2];
  std::memset(s->warning, 0, sizeof(s->warning));  // episodes start with clean counters
}

void FetchEnv::SetPuck(const PuckParams& p) {
  CheckPositive(p.mass, "mass");
  CheckPositive(p.radius, "radius");
  CheckPositive(p.half_height, "half_height");
  CheckPositive(p.sliding_friction, "sliding_friction");
  CheckPositive(p.torsional_friction, "torsional_friction");
  CheckPositive(p.rolling_friction, "rolling_friction");
  const Ids& ids = impl_->ids;
  const int g = ids.object_geom, b = ids.object_body;

  // Geometry: cylinder size = (radius, half-height); the bounding sphere is not
  // re-derived by mj_setConst (MuJoCo 2.2.2 src/engine/engine_setconst.c).
  m_->geom_size[3 * g] = p.radius;
  m_->geom_size[3 * g + 1] = p.half_height;
  m_->geom_rbound[g] = std::sqrt(p.radius * p.radius + p.half_height * p.half_height);
  m_->geom_friction[3 * g] = p.sliding_friction;
  m_->geom_friction[3 * g + 1] = p.torsional_friction;
  m_->geom_friction[3 * g + 2] = p.rolling_friction;
  // Solid cylinder of full height 2h, principal axes = the geom frame:
  // I_xx = I_yy = m (3 r^2 + (2h)^2) / 12, I_zz = m r^2 / 2.
  const double r2 = p.radius * p.radius, h2 = p.half_height * p.half_height;
  m_->body_mass[b] = p.mass;
  m_->body_inertia[3 * b] = p.mass * (3.0 * r2 + 4.0 * h2) / 12.0;
  m_->body_inertia[3 * b + 1] = m_->body_inertia[3 * b];
  m_->body_inertia[3 * b + 2] = p.mass * r2 / 2.0;
  mju_copy3(m_->body_ipos + 3 * b, m_->geom_pos + 3 * g);
  mju_copy4(m_->body_iquat + 4 * b, m_->geom_quat + 4 * g);
  puck_ = p;

  // subtreemass, invweight0 (constraint regularisation), stat; it overwrites the
  // qpos of the data it is given, so it gets the snapshot, rebuilt just below.
  mj_setConst(m_, impl_->snap);
  RunSetup();  // puck at rest at 0.4 + h; height_offset follows
}

// ---------------------------------------------------------------------------
Observation FetchEnv::Reset(uint64_t seed, uint64_t episode) {
  const uint64_t key = EpisodeKey(seed, episode);
  std::array<double, 2> object_xy{0.0, 0.0};
  if (task_ != Task::kReach) {
    // gym fetch_env.py::_reset_sim: resample until >= 0.1 from the gripper xy.
    const double gx = initial_gripper_xpos_[0], gy = initial_gripper_xpos_[1];
    double dx = 0.0, dy = 0.0;
    bool accepted = false;
    for (int t = 0; t < kMaxObjectTries && !accepted; ++t) {
      dx = Uniform(key, kObjectSlot + 2 * t, -kObjRange, kObjRange);
      dy = Uniform(key, kObjectSlot + 2 * t + 1, -kObjRange, kObjRange);
      accepted = std::hypot(dx, dy) >= kMinObjectDist;
    }
    if (!accepted) {  // deterministic fallback: push the last try out to 0.1
      const double n = std::hypot(dx, dy);
      if (n > 0.0) {
        dx *= kMinObjectDist / n;
        dy *= kMinObjectDist / n;
      } else {
        dx = kMinObjectDist;
      }
    }
    object_xy = {gx + dx, gy + dy};
  }
  // gym fetch_env.py::_sample_goal.
  std::array<double, 3> goal;
  for (int i = 0; i < 3; ++i) {
    goal[i] = initial_gripper_xpos_[i] + Uniform(key, kGoalSlot + i, -kTargetRange, kTargetRange);
  }
  if (task_ != Task::kReach) {
    goal[2] = height_offset_;
    if (task_ == Task::kPickAndPlace && util::CounterUniform(key, kGoalSlot + 3) < kAirProb) {
      goal[2] += Uniform(key, kGoalSlot + 4, 0.0, kAirHeight);
    }
  }
  return ResetTo(object_xy, goal);
}

Observation FetchEnv::ResetGrasped(uint64_t seed, uint64_t episode) {
  if (task_ != Task::kPickAndPlace) {
    throw std::logic_error("FetchEnv::ResetGrasped: only PickAndPlace opens its gripper, task is " +
                           TaskName(task_));
  }
  // The script of tests/test_fetch_env.cc ScriptedGraspLiftsThePuck, with
  // shorter phases: a proportional move of gain 10 (0.5 of the error per step
  // once inside 0.1 m) settles in ~10 steps; closing on the puck takes ~5.
  constexpr float kGain = 10.0f;
  constexpr int kAbove = 12, kDescend = 12, kClose = 6, kLift = 10;
  constexpr double kAboveHeight = 0.08;  // clears the puck's top for every h <= 0.04
  Observation o = Reset(seed, episode);
  const double px = o.obs[3], py = o.obs[4], pz = o.obs[5];
  auto move = [&](double x, double y, double z, float finger, int steps) {
    for (int i = 0; i < steps && !diverged_; ++i) {
      const double target[3] = {x, y, z};
      std::array<float, kActionDim> a{};
      for (int k = 0; k < 3; ++k) a[k] = kGain * static_cast<float>(target[k] - o.obs[k]);
      a[3] = finger;
      o = Step(a);
    }
  };
  move(px, py, pz + kAboveHeight, 1.0f, kAbove);
  move(px, py, pz, 1.0f, kDescend);
  move(px, py, pz, -1.0f, kClose);
  move(px, py, initial_gripper_xpos_[2], -1.0f, kLift);
  steps_ = 0;
  return o;
}

Observation FetchEnv::ResetTo(const std::array<double, 2>& object_xy,
                              const std::array<double, 3>& goal) {
  const Ids& ids = impl_->ids;
  Impl::CopyState(m_, d_, impl_->snap);
  if (task_ != Task::kReach) {
    d_->qpos[ids.object_qpos] = object_xy[0];
    d_->qpos[ids.object_qpos + 1] = object_xy[1];
  }
  mj_forward(m_, d_);
  goal_ = goal;
  steps_ = 0;
  diverged_ = false;
  return Observe();
}

// ---------------------------------------------------------------------------
void FetchEnv::Simulate(const double* pos_delta, double finger_cmd, bool reset_mocap) {
  const Ids& ids = impl_->ids;
  const bool blocked = task_ != Task::kPickAndPlace;
  // gym utils.py::ctrl_set_action: ctrl = qpos_finger + a3, clamped to the
  // ctrlrange; a blocked gripper (Push, Reach) is commanded closed.
  for (int f = 0; f < 2; ++f) {
    const int a = ids.finger_act[f];
    double c = blocked ? 0.0 : d_->qpos[ids.finger_qpos[f]] + finger_cmd;
    if (m_->actuator_ctrllimited[a]) {
      c = std::clamp(c, m_->actuator_ctrlrange[2 * a], m_->actuator_ctrlrange[2 * a + 1]);
    }
    d_->ctrl[a] = c;
  }
  // mocap_set_action: reset_mocap2body_xpos, then add the displacement; the
  // orientation is held at exactly "down" (gym adds (1,0,1,0) to the body quat,
  // which MuJoCo renormalises: a pull back towards the same orientation).
  mjtNum* mpos = d_->mocap_pos + 3 * ids.mocap;
  if (reset_mocap) mju_copy3(mpos, d_->xpos + 3 * ids.gripper_body);
  for (int i = 0; i < 3; ++i) mpos[i] += pos_delta[i];
  mju_copy4(d_->mocap_quat + 4 * ids.mocap, kDownQuat);

  for (int i = 0; i < kSubsteps; ++i) {
    const mjtNum t = d_->time;
    mj_step(m_, d_);
    // A bad qpos/qvel/qacc makes mj_step warn and reset d_ (time jumps back).
    if (impl_->Diverged(d_) || d_->time < t) {
      diverged_ = true;  // MuJoCo has already reset d_; leave it as it is
      return;
    }
  }
  if (blocked) {  // Push/Reach _step_callback: fingers to 0, then mj_forward
    d_->qpos[ids.finger_qpos[0]] = 0.0;
    d_->qpos[ids.finger_qpos[1]] = 0.0;
  }
  // Every task ends with mj_forward, so positions and velocities in the
  // observation belong to the same, final state (gym's PickAndPlace would show
  // the kinematics of the start of the last substep, docs/fetch.md "Observation").
  mj_forward(m_, d_);
  if (!AllFinite(d_->qpos, m_->nq) || !AllFinite(d_->qvel, m_->nv) || impl_->Diverged(d_))
    diverged_ = true;
}

Observation FetchEnv::Step(const std::array<float, kActionDim>& action) {
  ++steps_;
  if (!diverged_) {
    double a[kActionDim];
    for (int i = 0; i < kActionDim; ++i) {
      // robot_env.step clips to [-1,1]; a NaN component counts as 0.
      a[i] = std::isfinite(action[i]) ? std::clamp(static_cast<double>(action[i]), -1.0, 1.0) : 0.0;
    }
    const double delta[3] = {kMocapStep * a[0], kMocapStep * a[1], kMocapStep * a[2]};
    Simulate(delta, a[3], /*reset_mocap=*/true);
  }
  return Observe();
}

Observation FetchEnv::Settle(int steps) {
  // Fingers open (a3 = +1; blocked grippers stay closed); the mocap is put on
  // the gripper once and then held still, so the gripper neither moves nor
  // sinks under gravity (see docs/fetch.md, "Drift").
  const double zero[3] = {0.0, 0.0, 0.0};
  for (int i = 0; i < steps && !diverged_; ++i) {
    ++steps_;
    Simulate(zero, 1.0, /*reset_mocap=*/i == 0);
  }
  return Observe();
}

Observation FetchEnv::SettleUntilRest(int max_steps, int rest_steps, double rest_speed) {
  // The same physics as Settle (mocap put on the gripper once, then held;
  // fingers commanded open), with a stop test after every step.
  constexpr double kFingerOpen = 0.045;  // of the finger joints' range 0 .. 0.05 (gym robot.xml)
  const Ids& ids = impl_->ids;
  const double zero[3] = {0.0, 0.0, 0.0};
  int calm = 0;
  for (int i = 0; i < max_steps && !diverged_; ++i) {
    ++steps_;
    Simulate(zero, 1.0, /*reset_mocap=*/i == 0);
    if (rest_steps <= 0 || diverged_) continue;
    const mjtNum* v = d_->qvel + ids.object_dof;
    const bool still = mju_norm3(v) < rest_speed && mju_norm3(v + 3) < 10.0 * rest_speed;
    const bool released =
        task_ != Task::kPickAndPlace ||
        (d_->qpos[ids.finger_qpos[0]] > kFingerOpen && d_->qpos[ids.finger_qpos[1]] > kFingerOpen);
    calm = still && released ? calm + 1 : 0;
    if (calm >= rest_steps) break;
  }
  return Observe();
}

// ---------------------------------------------------------------------------
// gym fetch_env.py::_get_obs. Velocities come from mj_objectVelocity (world
// orientation, at the site), which reads cvel; every Step/Reset ends with
// mj_forward, so cvel is that of the current qvel and this equals jac_site·qvel
// (tests check it against mj_jacSite).
Observation FetchEnv::Observe() const {
  const Ids& ids = impl_->ids;
  Observation out;
  float* o = out.obs.data();
  mjtNum v_grip[6], v_obj[6];  // [angular 3 | linear 3]
  mj_objectVelocity(m_, d_, mjOBJ_SITE, ids.grip_site, v_grip, 0);
  const mjtNum* grip = d_->site_xpos + 3 * ids.grip_site;
  for (int i = 0; i < 3; ++i) o[i] = static_cast<float>(grip[i]);  // grip_pos
  o[9] = static_cast<float>(d_->qpos[ids.finger_qpos[0]]);         // gripper_state
  o[10] = static_cast<float>(d_->qpos[ids.finger_qpos[1]]);
  for (int i = 0; i < 3; ++i) o[20 + i] = static_cast<float>(v_grip[3 + i] * kDt);  // grip_velp
  o[23] = static_cast<float>(d_->qvel[ids.finger_dof[0]] * kDt);                    // gripper_vel
  o[24] = static_cast<float>(d_->qvel[ids.finger_dof[1]] * kDt);

  if (task_ == Task::kReach) {  // no object: zeros in its 15 slots
    for (int i = 3; i < 9; ++i) o[i] = 0.0f;
    for (int i = 11; i < 20; ++i) o[i] = 0.0f;
    for (int i = 0; i < 3; ++i) out.achieved_goal[i] = o[i];
  } else {
    mj_objectVelocity(m_, d_, mjOBJ_SITE, ids.object_site, v_obj, 0);
    const mjtNum* obj = d_->site_xpos + 3 * ids.object_site;
    double rot[3];
    Mat2Euler(d_->site_xmat + 9 * ids.object_site, rot);
    for (int i = 0; i < 3; ++i) {
      o[3 + i] = static_cast<float>(obj[i]);                                 // object_pos
      o[6 + i] = static_cast<float>(obj[i] - grip[i]);                       // object_rel_pos
      o[11 + i] = static_cast<float>(rot[i]);                                // object_rot
      o[14 + i] = static_cast<float>((v_obj[3 + i] - v_grip[3 + i]) * kDt);  // object_velp
      o[17 + i] = static_cast<float>(v_obj[i] * kDt);                        // object_velr
      out.achieved_goal[i] = static_cast<float>(obj[i]);
    }
  }
  for (int i = 0; i < 3; ++i) out.desired_goal[i] = static_cast<float>(goal_[i]);
  return out;
}

float FetchEnv::ComputeReward(const float* achieved_goal, const float* desired_goal) {
  return GoalDistance(achieved_goal, desired_goal) > kDistanceThreshold ? -1.0f : 0.0f;
}

bool FetchEnv::IsSuccess(const float* achieved_goal, const float* desired_goal) {
  return GoalDistance(achieved_goal, desired_goal) < kDistanceThreshold;
}

}  // namespace ivpost::envs::fetch
