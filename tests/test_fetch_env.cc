// Fetch tabletop env (ivpost/envs/fetch, docs/fetch.md): observation layout,
// action mapping, rewards, bit-exact resets, sampling ranges, puck parameters,
// divergence, and scripted grasp/push checks that the physics can do the tasks.
#include <gtest/gtest.h>
#include <mujoco/mujoco.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <vector>

#include "ivpost/envs/fetch/fetch_env.h"

namespace ivpost::envs::fetch {
namespace {

using Action = std::array<float, kActionDim>;

std::shared_ptr<const FetchModel> Model() {
  static std::shared_ptr<const FetchModel> model = FetchModel::Load(DefaultTabletopPath());
  return model;
}

int Id(const mjModel* m, int type, const char* name) {
  const int id = mj_name2id(m, type, name);
  EXPECT_GE(id, 0) << name;
  return id;
}

const mjtNum* SitePos(const FetchEnv& env, const char* name) {
  return env.data()->site_xpos + 3 * Id(env.model(), mjOBJ_SITE, name);
}

int QposOf(const FetchEnv& env, const char* joint) {
  return env.model()->jnt_qposadr[Id(env.model(), mjOBJ_JOINT, joint)];
}
int DofOf(const FetchEnv& env, const char* joint) {
  return env.model()->jnt_dofadr[Id(env.model(), mjOBJ_JOINT, joint)];
}

// Deterministic pseudo-random actions for the tests (not the env's RNG).
Action TestAction(int i) {
  Action a;
  for (int k = 0; k < kActionDim; ++k)
    a[k] = static_cast<float>(std::sin(1.7 * i + 2.3 * k + 0.1 * i * k));
  return a;
}

// Proportional controller onto a grip-site target: a = 10 (target - grip), clipped by the env.
Observation MoveGrip(FetchEnv& env, const std::array<double, 3>& target, float finger, int steps) {
  Observation o = env.Observe();
  for (int i = 0; i < steps; ++i) {
    Action a{};
    for (int k = 0; k < 3; ++k) a[k] = static_cast<float>(10.0 * (target[k] - o.obs[k]));
    a[3] = finger;
    o = env.Step(a);
  }
  return o;
}

bool SameState(const FetchEnv& a, const FetchEnv& b) {
  const mjModel* m = a.model();
  return std::memcmp(a.data()->qpos, b.data()->qpos, sizeof(mjtNum) * m->nq) == 0 &&
         std::memcmp(a.data()->qvel, b.data()->qvel, sizeof(mjtNum) * m->nv) == 0 &&
         std::memcmp(a.data()->qacc_warmstart, b.data()->qacc_warmstart, sizeof(mjtNum) * m->nv) ==
             0 &&
         std::memcmp(a.data()->mocap_pos, b.data()->mocap_pos, sizeof(mjtNum) * 3 * m->nmocap) ==
             0 &&
         a.data()->time == b.data()->time;
}

// ---------------------------------------------------------------------------
TEST(FetchModel, LoadsAndNamesErrors) {
  ASSERT_NE(Model(), nullptr);
  EXPECT_EQ(Model()->model()->opt.timestep, kTimestep);
  EXPECT_FALSE(Model()->model()->opt.disableflags & mjDSBL_WARMSTART);
  try {
    FetchModel::Load("/nonexistent/tabletop.xml");
    FAIL() << "expected a throw";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("/nonexistent/tabletop.xml"), std::string::npos)
        << e.what();
  }
  EXPECT_EQ(ParseTask("reach"), Task::kReach);
  EXPECT_EQ(ParseTask("push"), Task::kPush);
  EXPECT_EQ(ParseTask("pick_and_place"), Task::kPickAndPlace);
  EXPECT_EQ(ParseTask(TaskName(Task::kPickAndPlace)), Task::kPickAndPlace);
  EXPECT_THROW(ParseTask("slide"), std::invalid_argument);
}

TEST(FetchModel, MissingNamesAreReported) {
  const std::string path = testing::TempDir() + "fetch_no_puck.xml";
  {
    FILE* f = std::fopen(path.c_str(), "w");
    ASSERT_NE(f, nullptr);
    std::fputs("<mujoco><worldbody><body name='robot0:mocap' mocap='true'/></worldbody></mujoco>",
               f);
    std::fclose(f);
  }
  try {
    FetchModel::Load(path);
    FAIL() << "expected a throw";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("robot0:gripper_link"), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find(path), std::string::npos) << e.what();
  }
  std::remove(path.c_str());
  setenv("IVPOST_ASSETS_DIR", "/opt/assets", 1);
  EXPECT_EQ(DefaultTabletopPath(), "/opt/assets/fetch/tabletop.xml");
  unsetenv("IVPOST_ASSETS_DIR");
  EXPECT_EQ(DefaultTabletopPath(), std::string(IVPOST_SOURCE_DIR) + "/assets/fetch/tabletop.xml");
}

TEST(FetchModel, GymStructure) {
  const mjModel* m = Model()->model();
  // MuJoCo 2.2.2 doc/changelog.rst: every ranged joint limited; weld eq_data has 11
  // slots in 2.2.2 (include/mujoco/mjmodel.h).
  for (int j = 0; j < m->njnt; ++j) {
    if (m->jnt_type[j] == mjJNT_SLIDE) {
      EXPECT_TRUE(m->jnt_limited[j]);
      EXPECT_DOUBLE_EQ(m->jnt_range[2 * j], 0.0);
      EXPECT_DOUBLE_EQ(m->jnt_range[2 * j + 1], 0.05);
    }
  }
  ASSERT_EQ(mjNEQDATA, 11);
  ASSERT_EQ(m->neq, 1);
  EXPECT_EQ(m->eq_type[0], mjEQ_WELD);
  EXPECT_DOUBLE_EQ(m->eq_solref[0], 0.02);
  EXPECT_DOUBLE_EQ(m->eq_solref[1], 1.0);
  for (int a = 0; a < m->nu; ++a) {
    EXPECT_DOUBLE_EQ(m->actuator_gainprm[a * mjNGAIN], 30000.0);
    EXPECT_DOUBLE_EQ(m->actuator_ctrlrange[2 * a + 1], 0.2);
  }
  const int fg = Id(m, mjOBJ_GEOM, "robot0:r_gripper_finger_link");
  EXPECT_EQ(m->geom_condim[fg], 4);
  EXPECT_DOUBLE_EQ(m->geom_friction[3 * fg + 1], 0.05);
}

TEST(FetchEnv, SetupMatchesGymInitialState) {
  // gym's values on MuJoCo 2.2.2 (docs/fetch.md "Tasks"): PickAndPlace
  // (1.3420, 0.7491, 0.5347), Push (1.348, 0.7489, 0.4136).
  FetchEnv pick(Model(), Task::kPickAndPlace), push(Model(), Task::kPush),
      reach(Model(), Task::kReach);
  const auto p = pick.initial_gripper_xpos(), q = push.initial_gripper_xpos(),
             r = reach.initial_gripper_xpos();
  EXPECT_NEAR(p[0], 1.342, 1e-3);
  EXPECT_NEAR(p[1], 0.749, 1e-3);
  EXPECT_NEAR(p[2], 0.535, 1.5e-3);
  EXPECT_NEAR(q[0], 1.348, 1e-3);
  EXPECT_NEAR(q[1], 0.749, 1e-3);
  EXPECT_NEAR(q[2], 0.4136, 1e-3);
  EXPECT_NEAR(r[2], p[2], 1e-9);  // Reach uses gripper_extra_height 0.2 like PickAndPlace
  EXPECT_NEAR(pick.height_offset(), 0.425, 5e-4);
  // Push: fingertips clear the table (tip = grip - 0.012, docs/fetch.md).
  EXPECT_GT(q[2] - 0.012, 0.4);
}

// ---------------------------------------------------------------------------
TEST(FetchEnv, ObservationLayout) {
  FetchEnv env(Model(), Task::kPickAndPlace);
  env.Reset(3, 1);
  Observation o;
  for (int i = 0; i < 12; ++i) o = env.Step(TestAction(i));
  const mjModel* m = env.model();
  const mjData* d = env.data();
  const mjtNum* grip = SitePos(env, "robot0:grip");
  const mjtNum* obj = SitePos(env, "object0");
  for (int i = 0; i < 3; ++i) {
    EXPECT_EQ(o.obs[i], static_cast<float>(grip[i]));
    EXPECT_EQ(o.obs[3 + i], static_cast<float>(obj[i]));
    EXPECT_FLOAT_EQ(o.obs[6 + i], static_cast<float>(obj[i] - grip[i]));
    EXPECT_EQ(o.achieved_goal[i], static_cast<float>(obj[i]));
    EXPECT_EQ(o.desired_goal[i], static_cast<float>(env.goal()[i]));
  }
  const int rq = QposOf(env, "robot0:r_gripper_finger_joint"),
            lq = QposOf(env, "robot0:l_gripper_finger_joint");
  EXPECT_EQ(o.obs[9], static_cast<float>(d->qpos[rq]));
  EXPECT_EQ(o.obs[10], static_cast<float>(d->qpos[lq]));
  EXPECT_GT(o.obs[9], 0.0f);  // TestAction opened the fingers at some point

  // Velocities: jacobian · qvel on the current qvel, times dt (gym fetch_env.py::_get_obs).
  std::vector<mjtNum> jp(3 * m->nv), jr(3 * m->nv);
  auto site_vel = [&](const char* site, double lin[3], double ang[3]) {
    mj_jacSite(m, d, jp.data(), jr.data(), Id(m, mjOBJ_SITE, site));
    for (int r = 0; r < 3; ++r) {
      lin[r] = ang[r] = 0.0;
      for (int c = 0; c < m->nv; ++c) {
        lin[r] += jp[r * m->nv + c] * d->qvel[c];
        ang[r] += jr[r * m->nv + c] * d->qvel[c];
      }
    }
  };
  double gl[3], ga[3], ol[3], oa[3];
  site_vel("robot0:grip", gl, ga);
  site_vel("object0", ol, oa);
  double speed = 0.0;
  for (int i = 0; i < 3; ++i) {
    EXPECT_NEAR(o.obs[14 + i], (ol[i] - gl[i]) * kDt, 1e-6);
    EXPECT_NEAR(o.obs[17 + i], oa[i] * kDt, 1e-6);
    EXPECT_NEAR(o.obs[20 + i], gl[i] * kDt, 1e-6);
    speed += gl[i] * gl[i];
  }
  EXPECT_GT(speed, 1e-4);  // the check above is not vacuous
  EXPECT_NEAR(o.obs[23], d->qvel[DofOf(env, "robot0:r_gripper_finger_joint")] * kDt, 1e-7);
  EXPECT_NEAR(o.obs[24], d->qvel[DofOf(env, "robot0:l_gripper_finger_joint")] * kDt, 1e-7);
}

TEST(FetchEnv, ObjectRotIsGymMat2Euler) {
  // For R = Rx(a) Ry(b) Rz(c), gym's mat2euler returns (a, b, c): with
  // m12 = -sin a cos b, m22 = cos a cos b, m02 = sin b, m01 = -cos b sin c, m00 = cos b cos c.
  FetchEnv env(Model(), Task::kPush);
  env.Reset(0, 0);
  const int oq = QposOf(env, "object0:joint");
  const double cases[][3] = {
      {0.3, 0.0, 0.0}, {0.0, 0.2, 0.0}, {0.0, 0.0, 0.4}, {0.3, -0.2, 0.5}, {-1.0, 0.7, -2.5}};
  for (const auto& e : cases) {
    mjtNum qx[4] = {std::cos(e[0] / 2), std::sin(e[0] / 2), 0, 0};
    mjtNum qy[4] = {std::cos(e[1] / 2), 0, std::sin(e[1] / 2), 0};
    mjtNum qz[4] = {std::cos(e[2] / 2), 0, 0, std::sin(e[2] / 2)};
    mjtNum qxy[4], q[4];
    mju_mulQuat(qxy, qx, qy);
    mju_mulQuat(q, qxy, qz);
    mju_copy4(env.data()->qpos + oq + 3, q);
    mj_forward(env.model(), env.data());
    const Observation o = env.Observe();
    for (int i = 0; i < 3; ++i) EXPECT_NEAR(o.obs[11 + i], e[i], 1e-5) << "axis " << i;
  }
}

TEST(FetchEnv, ReachHasNoObject) {
  FetchEnv env(Model(), Task::kReach);
  Observation o = env.Reset(2, 5);
  for (int i = 0; i < 5; ++i) o = env.Step(TestAction(i));
  const mjtNum* grip = SitePos(env, "robot0:grip");
  for (int i = 0; i < 3; ++i) EXPECT_EQ(o.achieved_goal[i], static_cast<float>(grip[i]));
  for (int i = 3; i < 9; ++i) EXPECT_EQ(o.obs[i], 0.0f);
  for (int i = 11; i < 20; ++i) EXPECT_EQ(o.obs[i], 0.0f);
  // the parked puck is far from the gripper
  EXPECT_GT(std::abs(SitePos(env, "object0")[0] - grip[0]), 0.5);
}

// ---------------------------------------------------------------------------
TEST(FetchEnv, ActionScalingAndClipping) {
  FetchEnv env(Model(), Task::kPickAndPlace);
  env.Reset(1, 1);
  const mjModel* m = env.model();
  mjData* d = env.data();
  const int gb = Id(m, mjOBJ_BODY, "robot0:gripper_link");
  const int mocap = m->body_mocapid[Id(m, mjOBJ_BODY, "robot0:mocap")];
  const int rq = QposOf(env, "robot0:r_gripper_finger_joint");

  double before[3];
  mju_copy3(before, d->xpos + 3 * gb);
  double q_before = d->qpos[rq];
  env.Step({1, 0, 0, 0.01f});
  EXPECT_DOUBLE_EQ(d->mocap_pos[3 * mocap], before[0] + 0.05);
  EXPECT_DOUBLE_EQ(d->mocap_pos[3 * mocap + 1], before[1]);
  EXPECT_DOUBLE_EQ(d->mocap_pos[3 * mocap + 2], before[2]);
  // the weld (solref 0.02) pulls the gripper most of the way within one step
  EXPECT_GT(d->xpos[3 * gb] - before[0], 0.025);
  EXPECT_LT(d->xpos[3 * gb] - before[0], 0.05);
  EXPECT_DOUBLE_EQ(d->ctrl[0], q_before + static_cast<double>(0.01f));  // ctrl = qpos + a3
  EXPECT_NEAR(d->mocap_quat[4 * mocap], std::sqrt(0.5), 1e-12);
  EXPECT_NEAR(d->mocap_quat[4 * mocap + 2], std::sqrt(0.5), 1e-12);

  mju_copy3(before, d->xpos + 3 * gb);
  env.Step({3, -7, 0.5f, 5});  // clipped to (1, -1, 0.5, 1)
  EXPECT_DOUBLE_EQ(d->mocap_pos[3 * mocap], before[0] + 0.05);
  EXPECT_DOUBLE_EQ(d->mocap_pos[3 * mocap + 1], before[1] - 0.05);
  EXPECT_DOUBLE_EQ(d->mocap_pos[3 * mocap + 2], before[2] + 0.025);
  EXPECT_DOUBLE_EQ(d->ctrl[0], 0.2);  // qpos + 1 clamped to the ctrlrange
  env.Step({0, 0, 0, -1});
  EXPECT_DOUBLE_EQ(d->ctrl[0], 0.0);  // qpos - 1 clamped to 0: close
  for (int i = 0; i < 5; ++i) env.Step({0, 0, 0, -1});
  EXPECT_LT(d->qpos[rq], 0.005);

  // NaN components count as 0.
  mju_copy3(before, d->xpos + 3 * gb);
  env.Step({std::numeric_limits<float>::quiet_NaN(), 0, 0, 0});
  EXPECT_DOUBLE_EQ(d->mocap_pos[3 * mocap], before[0]);
  EXPECT_FALSE(env.diverged());
}

TEST(FetchEnv, PushKeepsFingersClosed) {
  FetchEnv env(Model(), Task::kPush);
  env.Reset(4, 2);
  Observation o;
  for (int i = 0; i < 10; ++i) o = env.Step({0, 0, 0, 1});
  EXPECT_EQ(o.obs[9], 0.0f);
  EXPECT_EQ(o.obs[10], 0.0f);
  EXPECT_EQ(env.data()->ctrl[0], 0.0);
  EXPECT_EQ(env.steps(), 10);
}

TEST(FetchEnv, RewardAndSuccessThreshold) {
  const float g[3] = {1.3f, 0.7f, 0.45f};
  const float near_x[3] = {1.3f + 0.049f, 0.7f, 0.45f};
  const float far_x[3] = {1.3f + 0.051f, 0.7f, 0.45f};
  EXPECT_EQ(FetchEnv::ComputeReward(near_x, g), 0.0f);
  EXPECT_TRUE(FetchEnv::IsSuccess(near_x, g));
  EXPECT_EQ(FetchEnv::ComputeReward(far_x, g), -1.0f);
  EXPECT_FALSE(FetchEnv::IsSuccess(far_x, g));
  const float s = 0.049f / std::sqrt(3.0f), t = 0.051f / std::sqrt(3.0f);
  const float near_d[3] = {g[0] + s, g[1] - s, g[2] + s};
  const float far_d[3] = {g[0] - t, g[1] + t, g[2] - t};
  EXPECT_EQ(FetchEnv::ComputeReward(near_d, g), 0.0f);
  EXPECT_EQ(FetchEnv::ComputeReward(far_d, g), -1.0f);
  EXPECT_FALSE(FetchEnv::IsSuccess(far_d, g));
}

// ---------------------------------------------------------------------------
TEST(FetchEnv, ResetIsBitExact) {
  for (Task task : {Task::kPush, Task::kPickAndPlace, Task::kReach}) {
    SCOPED_TRACE(TaskName(task));
    FetchEnv a(Model(), task), b(Model(), task);
    // b has a messy history first: random steps, settle, a divergence.
    b.Reset(9, 9);
    for (int i = 0; i < 40; ++i) b.Step(TestAction(100 + i));
    b.Settle(3);
    b.data()->qfrc_applied[0] = std::numeric_limits<double>::quiet_NaN();
    b.Step(TestAction(0));
    EXPECT_TRUE(b.diverged());
    b.data()->qfrc_applied[0] = 0.0;

    Observation oa = a.Reset(11, 42), ob = b.Reset(11, 42);
    EXPECT_FALSE(b.diverged());
    EXPECT_EQ(b.steps(), 0);
    EXPECT_TRUE(SameState(a, b));
    EXPECT_EQ(std::memcmp(&oa, &ob, sizeof(oa)), 0);
    for (int i = 0; i < 25; ++i) {
      oa = a.Step(TestAction(i));
      ob = b.Step(TestAction(i));
    }
    EXPECT_TRUE(SameState(a, b));
    EXPECT_EQ(std::memcmp(&oa, &ob, sizeof(oa)), 0);

    // the same env, reset again to the same episode, replays it exactly
    const Observation first = a.Reset(11, 43);
    for (int i = 0; i < 10; ++i) oa = a.Step(TestAction(i));
    std::vector<mjtNum> qpos(a.data()->qpos, a.data()->qpos + a.model()->nq);
    const Observation again = b.Reset(11, 43);
    EXPECT_EQ(std::memcmp(&first, &again, sizeof(first)), 0);
    for (int i = 0; i < 10; ++i) ob = b.Step(TestAction(i));
    EXPECT_EQ(std::memcmp(qpos.data(), b.data()->qpos, sizeof(mjtNum) * qpos.size()), 0);
    EXPECT_EQ(std::memcmp(&oa, &ob, sizeof(oa)), 0);
  }
}

TEST(FetchEnv, DivergenceIsFlaggedNotThrown) {
  FetchEnv env(Model(), Task::kPickAndPlace);
  env.Reset(0, 0);
  env.data()->qfrc_applied[2] = std::numeric_limits<double>::infinity();
  EXPECT_NO_THROW(env.Step({0, 0, 0, 0}));
  EXPECT_TRUE(env.diverged());
  EXPECT_NO_THROW(env.Step({0, 0, 0, 0}));  // later steps are no-ops
  EXPECT_EQ(env.steps(), 2);
  env.data()->qfrc_applied[2] = 0.0;
  env.Reset(0, 0);
  EXPECT_FALSE(env.diverged());
  env.Step({0, 0, 0, 0});
  EXPECT_FALSE(env.diverged());
}

// ---------------------------------------------------------------------------
TEST(FetchEnv, SamplingRanges) {
  FetchEnv push(Model(), Task::kPush), pick(Model(), Task::kPickAndPlace),
      reach(Model(), Task::kReach);
  const auto g0 = pick.initial_gripper_xpos();
  const double hoff = pick.height_offset();
  int in_air = 0, distinct = 0;
  constexpr int kEpisodes = 400;
  float last_x = 0.0f;
  for (int ep = 0; ep < kEpisodes; ++ep) {
    const Observation o = pick.Reset(123, ep);
    const double ox = o.obs[3] - g0[0], oy = o.obs[4] - g0[1];
    EXPECT_LE(std::abs(ox), 0.15 + 1e-6);
    EXPECT_LE(std::abs(oy), 0.15 + 1e-6);
    EXPECT_GE(std::hypot(ox, oy), 0.1 - 1e-6);
    EXPECT_NEAR(o.obs[5], hoff, 1e-6);
    const auto& g = pick.goal();
    EXPECT_LE(std::abs(g[0] - g0[0]), 0.15);
    EXPECT_LE(std::abs(g[1] - g0[1]), 0.15);
    EXPECT_GE(g[2], hoff);
    EXPECT_LE(g[2], hoff + 0.45);
    if (g[2] > hoff) ++in_air;
    distinct += o.obs[3] != last_x;
    last_x = o.obs[3];

    push.Reset(123, ep);
    const auto& gp = push.goal();
    EXPECT_LE(std::abs(gp[0] - push.initial_gripper_xpos()[0]), 0.15);
    EXPECT_EQ(gp[2], push.height_offset());

    reach.Reset(123, ep);
    for (int i = 0; i < 3; ++i)
      EXPECT_LE(std::abs(reach.goal()[i] - reach.initial_gripper_xpos()[i]), 0.15);
  }
  EXPECT_GT(in_air, kEpisodes * 0.4);
  EXPECT_LT(in_air, kEpisodes * 0.6);
  EXPECT_EQ(distinct, kEpisodes);
  // Different seeds give different episodes.
  const Observation a = pick.Reset(1, 0), b = pick.Reset(2, 0);
  EXPECT_NE(a.obs[3], b.obs[3]);
}

// ---------------------------------------------------------------------------
TEST(FetchEnv, SetPuckReachesModelAndRestsOnTable) {
  FetchEnv env(Model(), Task::kPickAndPlace);
  const mjModel* m = env.model();
  const int g = Id(m, mjOBJ_GEOM, "object0"), b = Id(m, mjOBJ_BODY, "object0");
  // The defaults equal the XML's compiled puck (and PuckParams' defaults).
  const PuckParams def;
  EXPECT_DOUBLE_EQ(env.puck().mass, def.mass);
  EXPECT_DOUBLE_EQ(env.puck().radius, def.radius);
  EXPECT_NEAR(m->body_inertia[3 * b], def.mass * (3 * 0.025 * 0.025 + 4 * 0.025 * 0.025) / 12,
              1e-12);

  PuckParams p;
  p.mass = 0.5;
  p.radius = 0.04;
  p.half_height = 0.015;
  p.sliding_friction = 0.6;
  p.torsional_friction = 0.01;
  p.rolling_friction = 0.0002;
  env.SetPuck(p);
  EXPECT_DOUBLE_EQ(m->geom_size[3 * g], 0.04);
  EXPECT_DOUBLE_EQ(m->geom_size[3 * g + 1], 0.015);
  EXPECT_DOUBLE_EQ(m->geom_rbound[g], std::sqrt(0.04 * 0.04 + 0.015 * 0.015));
  EXPECT_DOUBLE_EQ(m->body_mass[b], 0.5);
  EXPECT_DOUBLE_EQ(m->body_subtreemass[b], 0.5);  // mj_setConst ran
  EXPECT_DOUBLE_EQ(m->body_inertia[3 * b], 0.5 * (3 * 0.04 * 0.04 + 0.03 * 0.03) / 12);
  EXPECT_DOUBLE_EQ(m->body_inertia[3 * b + 1], m->body_inertia[3 * b]);
  EXPECT_DOUBLE_EQ(m->body_inertia[3 * b + 2], 0.5 * 0.04 * 0.04 / 2);
  EXPECT_DOUBLE_EQ(m->geom_friction[3 * g], 0.6);
  EXPECT_DOUBLE_EQ(m->geom_friction[3 * g + 1], 0.01);
  EXPECT_DOUBLE_EQ(m->geom_friction[3 * g + 2], 0.0002);
  EXPECT_NEAR(env.height_offset(), 0.4 + 0.015, 5e-4);

  const Observation o = env.Reset(5, 5);
  EXPECT_NEAR(o.obs[5], 0.415, 5e-4);
  Observation later = o;
  for (int i = 0; i < 10; ++i) later = env.Step({0, 0, 0.5f, 0});  // gripper away, puck left alone
  EXPECT_NEAR(later.obs[5], 0.415, 5e-4);
  EXPECT_NEAR(later.obs[3], o.obs[3], 1e-4);
  // The puck-table contact points lie on the rim: collision uses the new radius.
  const mjData* d = env.data();
  const mjtNum* c = SitePos(env, "object0");
  int rim = 0;
  for (int i = 0; i < d->ncon; ++i) {
    if (d->contact[i].geom1 != g && d->contact[i].geom2 != g) continue;
    const double r = std::hypot(d->contact[i].pos[0] - c[0], d->contact[i].pos[1] - c[1]);
    EXPECT_LE(r, 0.04 + 1e-4);
    rim += r > 0.04 - 1e-3;
  }
  EXPECT_GE(rim, 1);

  for (const char* field : {"mass", "radius", "half_height", "sliding_friction"}) {
    PuckParams bad = p;
    if (std::string(field) == "mass") bad.mass = 0.0;
    if (std::string(field) == "radius") bad.radius = -0.01;
    if (std::string(field) == "half_height")
      bad.half_height = std::numeric_limits<double>::quiet_NaN();
    if (std::string(field) == "sliding_friction")
      bad.sliding_friction = std::numeric_limits<double>::infinity();
    try {
      env.SetPuck(bad);
      ADD_FAILURE() << "no throw for " << field;
    } catch (const std::invalid_argument& e) {
      EXPECT_NE(std::string(e.what()).find(field), std::string::npos) << e.what();
    }
  }
  EXPECT_DOUBLE_EQ(env.puck().radius, 0.04);  // a rejected SetPuck changes nothing
}

TEST(FetchEnv, SetPuckIsReproducible) {
  // A puck set after another one gives the same episodes as setting it on a fresh env.
  PuckParams p, other;
  p.mass = 1.2;
  p.radius = 0.03;
  p.half_height = 0.02;
  other.mass = 4.0;
  other.radius = 0.015;
  FetchEnv a(Model(), Task::kPickAndPlace), b(Model(), Task::kPickAndPlace);
  a.SetPuck(p);
  b.SetPuck(other);
  b.Reset(1, 1);
  for (int i = 0; i < 10; ++i) b.Step(TestAction(i));
  b.SetPuck(p);
  EXPECT_EQ(a.height_offset(), b.height_offset());
  Observation oa = a.Reset(8, 8), ob = b.Reset(8, 8);
  for (int i = 0; i < 20; ++i) {
    oa = a.Step(TestAction(i));
    ob = b.Step(TestAction(i));
  }
  EXPECT_TRUE(SameState(a, b));
  EXPECT_EQ(std::memcmp(&oa, &ob, sizeof(oa)), 0);
}

TEST(FetchEnv, WiderPuckCollidesAtItsRadius) {
  // Place the puck beside the closed fingers of the Push gripper: the finger
  // face is 0.0135 from the grip site in x. At centre distance 0.0135 + 0.03 the
  // default puck (r 0.025) is 5 mm clear; a r = 0.04 puck overlaps by 10 mm.
  for (double radius : {0.025, 0.04}) {
    FetchEnv env(Model(), Task::kPush);
    PuckParams p;
    p.radius = radius;
    env.SetPuck(p);
    const auto g0 = env.initial_gripper_xpos();
    env.ResetTo({g0[0] + 0.0135 + 0.03, g0[1]}, {1.3, 0.75, 0.425});
    const mjModel* m = env.model();
    const mjData* d = env.data();
    const int puck = Id(m, mjOBJ_GEOM, "object0");
    const int rf = Id(m, mjOBJ_GEOM, "robot0:r_gripper_finger_link");
    const int lf = Id(m, mjOBJ_GEOM, "robot0:l_gripper_finger_link");
    double min_dist = 1.0;
    for (int i = 0; i < d->ncon; ++i) {
      const mjContact& c = d->contact[i];
      const bool finger = c.geom1 == rf || c.geom2 == rf || c.geom1 == lf || c.geom2 == lf;
      if ((c.geom1 == puck || c.geom2 == puck) && finger) min_dist = std::min(min_dist, c.dist);
    }
    if (radius == 0.025) {
      EXPECT_EQ(min_dist, 1.0) << "no finger contact expected";
    } else {
      EXPECT_NEAR(min_dist, 0.0135 + 0.03 - 0.0135 - 0.04, 1.5e-3);
    }
  }
}

// ---------------------------------------------------------------------------
TEST(FetchEnv, ScriptedGraspLiftsThePuck) {
  FetchEnv env(Model(), Task::kPickAndPlace);
  const auto g0 = env.initial_gripper_xpos();
  Observation o = env.ResetTo({g0[0] + 0.08, g0[1] - 0.06}, {1.3, 0.75, 0.6});
  const double px = o.obs[3], py = o.obs[4], pz = o.obs[5];
  o = MoveGrip(env, {px, py, pz + 0.08}, 1.0f, 15);  // above, fingers open
  o = MoveGrip(env, {px, py, pz}, 1.0f, 15);         // descend around it
  EXPECT_GT(o.obs[9], 0.045f);
  o = MoveGrip(env, {px, py, pz}, -1.0f, 8);         // close
  EXPECT_GT(o.obs[9], 0.015f);                       // stopped by the puck, not closed
  o = MoveGrip(env, {px, py, pz + 0.2}, -1.0f, 20);  // lift
  EXPECT_GT(o.obs[5], pz + 0.15) << "puck not lifted";
  EXPECT_LT(std::abs(o.obs[8]), 0.02f);  // and held at the grip site
  // carry it to an air goal and check success there
  o = MoveGrip(env, {px - 0.1, py + 0.1, pz + 0.25}, -1.0f, 20);
  const float goal[3] = {static_cast<float>(px - 0.1), static_cast<float>(py + 0.1),
                         static_cast<float>(pz + 0.25)};
  EXPECT_TRUE(FetchEnv::IsSuccess(o.achieved_goal.data(), goal));
  // opening drops it back to the table
  o = env.Settle(25);
  EXPECT_NEAR(o.obs[5], pz, 2e-3);
  EXPECT_FALSE(env.diverged());
}

// The pick-and-place exploration aid: the episode starts with the puck held
// between the fingers at the gripper's start height, for pucks across the
// FetchBox ranges, reproducibly; the other tasks refuse it.
TEST(FetchEnv, ResetGraspedStartsWithThePuckHeld) {
  for (const PuckParams& puck : {PuckParams{}, PuckParams{1.0, 0.02, 0.02, 1.0, 0.005, 0.0001},
                                 PuckParams{5.0, 0.04, 0.03, 0.5, 0.005, 0.0001}}) {
    FetchEnv env(Model(), Task::kPickAndPlace);
    env.SetPuck(puck);
    for (uint64_t episode = 0; episode < 4; ++episode) {
      const Observation plain = env.Reset(9, episode);
      const Observation o = env.ResetGrasped(9, episode);
      SCOPED_TRACE("radius " + std::to_string(puck.radius) + " episode " + std::to_string(episode));
      EXPECT_EQ(env.steps(), 0);
      EXPECT_FALSE(env.diverged());
      EXPECT_EQ(o.desired_goal, plain.desired_goal);    // the same episode's goal
      EXPECT_GT(o.obs[5], env.height_offset() + 0.08);  // lifted off the table
      for (int k = 6; k < 9; ++k)
        EXPECT_LT(std::abs(o.obs[k]), 0.015f) << "rel pos " << k;  // at the grip site
      EXPECT_NEAR(o.obs[9] + o.obs[10], 2 * puck.radius, 0.01);    // fingers closed on it
      // closed fingers and no motion: still held ten steps later
      Observation held = o;
      for (int i = 0; i < 10; ++i) held = env.Step({0, 0, 0, -1});
      EXPECT_GT(held.obs[5], env.height_offset() + 0.07);
      // bit-identical on a second call
      const Observation again = env.ResetGrasped(9, episode);
      EXPECT_EQ(again.obs, o.obs);
    }
  }
  FetchEnv push(Model(), Task::kPush);
  EXPECT_THROW(push.ResetGrasped(9, 0), std::logic_error);
}

TEST(FetchEnv, ScriptedPushSlidesThePuck) {
  FetchEnv env(Model(), Task::kPush);
  const auto g0 = env.initial_gripper_xpos();
  Observation o = env.ResetTo({g0[0] + 0.1, g0[1]}, {g0[0] + 0.25, g0[1], env.height_offset()});
  const double px = o.obs[3];
  // straight push in +x at constant grip height
  for (int i = 0; i < 40 && o.obs[3] < px + 0.15; ++i) {
    o = env.Step({0.4f, static_cast<float>(10.0 * (g0[1] - o.obs[1])),
                  static_cast<float>(10.0 * (g0[2] - o.obs[2])), 0});
  }
  EXPECT_GT(o.obs[3], px + 0.12);
  EXPECT_NEAR(o.obs[4], g0[1], 0.02);                // it went straight
  EXPECT_NEAR(o.obs[5], env.height_offset(), 1e-3);  // slid, not lifted or tipped
  EXPECT_LT(std::abs(o.obs[11]) + std::abs(o.obs[12]), 0.1f);
  EXPECT_TRUE(FetchEnv::IsSuccess(o.achieved_goal.data(), o.desired_goal.data()));
}

TEST(FetchEnv, PushWhilePressingDownStillSlides) {
  // a[2] = -1 drives the mocap 5 cm into the table each step; the low
  // finger-table friction (tabletop.xml <pair>s) keeps lateral motion free.
  FetchEnv env(Model(), Task::kPush);
  const auto g0 = env.initial_gripper_xpos();
  Observation o = env.ResetTo({g0[0] + 0.1, g0[1]}, {1.5, 0.75, 0.425});
  for (int i = 0; i < 5; ++i) o = env.Step({0, 0, -1, 0});
  EXPECT_GT(o.obs[2] - 0.012, 0.4 - 2e-3);  // the fingertips stay on (not in) the table
  const double px = o.obs[3];
  for (int i = 0; i < 15; ++i) o = env.Step({0.5f, 0, -1, 0});
  EXPECT_GT(o.obs[0] - g0[0], 0.1);
  EXPECT_GT(o.obs[3] - px, 0.05);
  EXPECT_FALSE(env.diverged());
}

TEST(FetchEnv, OnlyUsefulContacts) {
  FetchEnv env(Model(), Task::kPickAndPlace);
  const mjModel* m = env.model();
  const int table = Id(m, mjOBJ_GEOM, "table0:top"), puck = Id(m, mjOBJ_GEOM, "object0");
  int max_con = 0;
  for (int ep = 0; ep < 4; ++ep) {
    env.Reset(77, ep);
    for (int i = 0; i < kEpisodeSteps; ++i) {
      env.Step(TestAction(ep * 50 + i));
      const mjData* d = env.data();
      max_con = std::max(max_con, d->ncon);
      for (int c = 0; c < d->ncon; ++c) {
        const int g1 = d->contact[c].geom1, g2 = d->contact[c].geom2;
        EXPECT_TRUE(g1 == table || g2 == table || g1 == puck || g2 == puck);
      }
    }
  }
  EXPECT_LT(max_con, m->nconmax);
}

}  // namespace
}  // namespace ivpost::envs::fetch
