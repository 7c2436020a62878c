// FetchBox (ivpost/envs/fetchbox, ivpost/envs/fetch/rollout_pool, docs/fetchbox.md):
// the box geometry and goals, parameters reaching the physics (mass via the
// table's normal force, radius via a wall contact), the hole (a short puck
// slides through, a tall one is stopped), the inside-the-box test, bit-exact
// resets, determinism over worker counts / wave sizes / batch splits with a
// TorchScript policy, scripted push and pick-and-place rollouts through the
// Simulator, refused rows, and the spec keys. No test needs a trained policy.
#include <gtest/gtest.h>
#include <mujoco/mujoco.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <string>
#include <vector>

#include "ivpost/envs/fetch/rollout_pool.h"
#include "ivpost/envs/fetchbox/fetchbox.h"
#include "ivpost/envs/fetchbox/fetchbox_simulator.h"
#include "ivpost/envs/registry.h"
#include "ivpost/experiment/spec.h"
#include "ivpost/policies/torchscript_policy.h"

namespace ivpost::envs {
namespace {

namespace fs = std::filesystem;
using fetch::FetchEnv;
using fetch::FetchModel;
using fetch::Observation;
using fetch::PuckParams;
using fetch::Task;
using fetchbox::BoxGeometry;

std::shared_ptr<const FetchModel> BoxModel() {
  static std::shared_ptr<const FetchModel> model =
      FetchModel::Load(fetchbox::DefaultFetchBoxPath());
  return model;
}

BoxGeometry Box() { return fetchbox::ReadBox(BoxModel()->model(), BoxModel()->path()); }

int Id(const mjModel* m, int type, const char* name) {
  const int id = mj_name2id(m, type, name);
  EXPECT_GE(id, 0) << name;
  return id;
}

std::array<double, 3> PuckPos(const FetchEnv& env) {
  const mjtNum* p = env.data()->site_xpos + 3 * Id(env.model(), mjOBJ_SITE, "object0");
  return {p[0], p[1], p[2]};
}

bool SameState(const FetchEnv& a, const FetchEnv& b) {
  const mjModel* m = a.model();
  const mjData* x = a.data();
  const mjData* y = b.data();
  return std::memcmp(x->qpos, y->qpos, sizeof(mjtNum) * m->nq) == 0 &&
         std::memcmp(x->qvel, y->qvel, sizeof(mjtNum) * m->nv) == 0 &&
         std::memcmp(x->qacc_warmstart, y->qacc_warmstart, sizeof(mjtNum) * m->nv) == 0 &&
         std::memcmp(x->ctrl, y->ctrl, sizeof(mjtNum) * m->nu) == 0 &&
         std::memcmp(x->mocap_pos, y->mocap_pos, sizeof(mjtNum) * 3 * m->nmocap) == 0 &&
         std::memcmp(x->mocap_quat, y->mocap_quat, sizeof(mjtNum) * 4 * m->nmocap) == 0 &&
         x->time == y->time;
}

std::array<float, 4> TestAction(int i) {
  std::array<float, 4> a;
  for (int k = 0; k < 4; ++k) a[k] = static_cast<float>(std::sin(1.7 * i + 2.3 * k + 0.1 * i * k));
  return a;
}

float Clip(double v) { return static_cast<float>(std::clamp(v, -1.0, 1.0)); }

// ---- scripted controllers: stateless functions of (obs, goal), batched ----

// Straight push along the line puck -> goal: lift, go behind the puck (7 cm),
// lower, push with a proportional controller; hold once the puck is at the goal.
at::Tensor ScriptedPush(const at::Tensor& obs, const at::Tensor& goal) {
  const int64_t n = obs.size(0);
  at::Tensor out = at::zeros({n, 4}, at::kFloat);
  const float* o = obs.data_ptr<float>();
  const float* g = goal.data_ptr<float>();
  float* a = out.data_ptr<float>();
  constexpr double kLow = 0.415,
                   kHigh = 0.52;  // grip-site heights: pushing, travelling over the puck
  for (int64_t i = 0; i < n; ++i) {
    const float* r = o + i * 25;
    if (r[0] == 0.0f && r[1] == 0.0f && r[2] == 0.0f) continue;  // an empty slot
    const double gx = r[0], gy = r[1], gz = r[2], px = r[3], py = r[4];
    double dx = g[i * 3] - px, dy = g[i * 3 + 1] - py;
    const double dist = std::hypot(dx, dy);
    if (dist < 0.01) continue;  // arrived: hold still
    dx /= dist;
    dy /= dist;
    const double s = (gx - px) * dx + (gy - py) * dy;       // along the push line (< 0: behind)
    const double e = -(gx - px) * dy + (gy - py) * dx;      // across it
    const double bx = px - 0.07 * dx, by = py - 0.07 * dy;  // the approach point behind the puck
    const double to_behind = std::hypot(gx - bx, gy - by);
    double tx, ty, tz, gain = 10.0;
    if (std::fabs(e) < 0.02 && s < -0.02 && gz < kLow + 0.02) {  // push
      tx = px + 0.05 * dx - e * -dy;
      ty = py + 0.05 * dy - e * dx;
      tz = kLow;
      gain = 4.0;
    } else if (to_behind < 0.01 ||
               (gz < kHigh - 0.03 && to_behind < 0.03 && s < 0.0)) {  // descend behind it
      tx = bx;
      ty = by;
      tz = kLow;
    } else if (gz < kHigh - 0.02) {  // lift where it is
      tx = gx;
      ty = gy;
      tz = kHigh;
    } else {  // travel above the puck
      tx = bx;
      ty = by;
      tz = kHigh;
    }
    a[i * 4] = Clip(gain * (tx - gx));
    a[i * 4 + 1] = Clip(gain * (ty - gy));
    a[i * 4 + 2] = Clip(10.0 * (tz - gz));
  }
  return out;
}

// Grasp from above, lift straight up to the goal height, carry to the goal;
// `closed_q` = finger opening below which the puck counts as held (r + 5 mm).
at::Tensor ScriptedPick(const at::Tensor& obs, const at::Tensor& goal, double closed_q) {
  const int64_t n = obs.size(0);
  at::Tensor out = at::zeros({n, 4}, at::kFloat);
  const float* o = obs.data_ptr<float>();
  const float* g = goal.data_ptr<float>();
  float* a = out.data_ptr<float>();
  for (int64_t i = 0; i < n; ++i) {
    const float* r = o + i * 25;
    if (r[0] == 0.0f && r[1] == 0.0f && r[2] == 0.0f) continue;
    const double grip[3] = {r[0], r[1], r[2]}, puck[3] = {r[3], r[4], r[5]};
    const double rel_xy = std::hypot(r[6], r[7]), rel = std::hypot(rel_xy, r[8]);
    const double q = r[9];
    double t[3];
    float finger = 1.0f;
    if (rel < 0.02 && q < closed_q) {  // held: up first, then across
      finger = -1.0f;
      const bool high = puck[2] > g[i * 3 + 2] - 0.03;
      t[0] = high ? g[i * 3] : grip[0];
      t[1] = high ? g[i * 3 + 1] : grip[1];
      t[2] = g[i * 3 + 2];
    } else if (rel < 0.008) {  // around it: close
      finger = -1.0f;
      std::copy(puck, puck + 3, t);
    } else if (rel_xy < 0.01) {  // above it: descend, open
      std::copy(puck, puck + 3, t);
    } else {  // go above it, open
      t[0] = puck[0];
      t[1] = puck[1];
      t[2] = puck[2] + 0.1;
    }
    for (int k = 0; k < 3; ++k) a[i * 4 + k] = Clip(10.0 * (t[k] - grip[k]));
    a[i * 4 + 3] = finger;
  }
  return out;
}

FetchBoxSpec SmallSpec(int64_t envs_per_worker = 8) {
  FetchBoxSpec s;
  s.envs_per_worker = envs_per_worker;
  return s;
}

at::Tensor Theta(const std::vector<std::vector<double>>& rows) {
  at::Tensor t = at::empty(
      {static_cast<int64_t>(rows.size()), static_cast<int64_t>(rows[0].size())}, at::kFloat);
  for (size_t i = 0; i < rows.size(); ++i) {
    for (size_t j = 0; j < rows[i].size(); ++j) t[i][j] = static_cast<float>(rows[i][j]);
  }
  return t;
}

// A TianhongDai-layout actor (3 x 256) with fixed random weights, saved and
// loaded like a trained policy. Normalisers centred on the FetchBox scene so
// that actions vary with the state.
std::string WriteTestPolicy(const std::string& name) {
  at::Generator gen = at::detail::createCPUGenerator(42);
  policies::ActorWeights a;
  a.o_mean = at::zeros({25});
  for (int k : {0, 3}) {
    a.o_mean[k] = 1.345;
    a.o_mean[k + 1] = 0.75;
    a.o_mean[k + 2] = 0.43;
  }
  a.o_std = at::full({25}, 0.05);
  a.g_mean = at::tensor({1.345f, 0.85f, 0.45f});
  a.g_std = at::full({3}, 0.05);
  int64_t in = 28;
  for (int64_t out : {256, 256, 256, 4}) {
    const double bound = 2.0 / std::sqrt(static_cast<double>(in));
    a.weights.push_back((2 * at::rand({out, in}, gen) - 1) * bound);
    a.biases.push_back((2 * at::rand({out}, gen) - 1) * bound);
    in = out;
  }
  policies::PolicyMetadata meta;
  meta.task = "push";
  const std::string path =
      (fs::temp_directory_path() / (name + "_" + std::to_string(::getpid()) + ".pt")).string();
  policies::SavePolicy(a, meta, path);
  return path;
}

// ---------------------------------------------------------------------------
TEST(FetchBoxModel, GeometryAndGoalsAsDocumented) {
  const BoxGeometry box = Box();
  EXPECT_DOUBLE_EQ(box.centre[0], 1.345);
  EXPECT_DOUBLE_EQ(box.centre[1], 0.85);
  EXPECT_DOUBLE_EQ(box.half[0], 0.09);
  EXPECT_DOUBLE_EQ(box.half[1], 0.06);
  EXPECT_NEAR(box.floor(), 0.4, 1e-12);
  EXPECT_NEAR(box.wall_top(), 0.48, 1e-12);
  const mjModel* m = BoxModel()->model();
  // The hole: at table level, 0.055 high (inside the 2h range 0.04 .. 0.06), 0.12 wide (> the
  // widest puck, 0.09).
  const int hole = Id(m, mjOBJ_SITE, "fetchbox:hole");
  EXPECT_NEAR(m->site_pos[3 * hole + 2] - m->site_size[3 * hole + 2], 0.4, 1e-12);
  const double hole_height = 2 * m->site_size[3 * hole + 2];
  EXPECT_GT(hole_height, 2 * 0.02);
  EXPECT_LT(hole_height, 2 * 0.03);
  EXPECT_GT(2 * m->site_size[3 * hole], 2 * 0.045);
  const int lintel = Id(m, mjOBJ_GEOM, "fetchbox:lintel");
  EXPECT_NEAR(m->geom_pos[3 * lintel + 2] - m->geom_size[3 * lintel + 2], 0.4 + hole_height, 1e-12);
  // Walls touch the puck only (the table's bits), never the fingers or the palm.
  const int puck = Id(m, mjOBJ_GEOM, "object0");
  const int finger = Id(m, mjOBJ_GEOM, "robot0:r_gripper_finger_link");
  const int palm = Id(m, mjOBJ_GEOM, "robot0:palm");
  for (const char* wall : {"fetchbox:back", "fetchbox:left", "fetchbox:right",
                           "fetchbox:front_left", "fetchbox:front_right", "fetchbox:lintel"}) {
    const int w = Id(m, mjOBJ_GEOM, wall);
    auto collide = [m](int a, int b) {
      return (m->geom_contype[a] & m->geom_conaffinity[b]) ||
             (m->geom_contype[b] & m->geom_conaffinity[a]);
    };
    EXPECT_TRUE(collide(w, puck)) << wall;
    EXPECT_FALSE(collide(w, finger)) << wall;
    EXPECT_FALSE(collide(w, palm)) << wall;
    EXPECT_EQ(m->geom_bodyid[w], 0) << wall;
  }
  // Every goal and start lies in the +-0.15 square around the initial grip xy
  // that the HER policies were trained on (docs/her.md; gym fetch_env.py::_reset_sim,
  // _sample_goal).
  for (Task task : {Task::kPush, Task::kPickAndPlace}) {
    FetchEnv env(BoxModel(), task);
    const auto g0 = env.initial_gripper_xpos();
    const auto goal = fetchbox::GoalFor(task, box, env.height_offset(), 0.18);
    EXPECT_LE(std::fabs(goal[0] - g0[0]), 0.15);
    EXPECT_LE(std::fabs(goal[1] - g0[1]), 0.15);
    if (task == Task::kPush) {
      EXPECT_DOUBLE_EQ(goal[2], env.height_offset());
    } else {
      EXPECT_NEAR(goal[2], 0.58, 1e-12);
      EXPECT_LE(goal[2] - env.height_offset(), 0.45);    // the training's air range
      EXPECT_GT(goal[2] - 0.03, box.wall_top() + 0.05);  // a held tall puck clears the walls
    }
    const auto xr = fetchbox::PaperRange("x"), yr = fetchbox::PaperRange("y");
    for (double x : xr) {
      for (double y : yr) {
        EXPECT_LE(std::fabs(x - g0[0]), 0.15 + 1e-9);
        EXPECT_LE(std::fabs(y - g0[1]), 0.15 + 1e-9);
        // In front of the hole's wall with room for the widest puck, and clear of the start
        // gripper.
        EXPECT_LT(y + 0.045, box.centre[1] - box.half[1] - 0.01);
      }
    }
  }
}

TEST(FetchBox, ThetaMapperAndParameterChecks) {
  PuckParams def;
  const fetchbox::ThetaMapper mapper({"half_height", "x", "mass", "rolling_friction"}, def,
                                     {1.3, 0.65});
  const double row[4] = {0.021, 1.25, 7.5, 0.3};
  PuckParams p;
  std::array<double, 2> start;
  mapper.Map(row, &p, &start);
  EXPECT_EQ(p.half_height, 0.021);
  EXPECT_EQ(p.mass, 7.5);
  EXPECT_EQ(p.rolling_friction, 0.3);
  EXPECT_EQ(p.radius, def.radius);  // not in theta: the default
  EXPECT_EQ(p.sliding_friction, def.sliding_friction);
  EXPECT_EQ(start[0], 1.25);
  EXPECT_EQ(start[1], 0.65);  // y not in theta: the default start
  EXPECT_THROW(fetchbox::ThetaMapper({"mass", "width"}, def, {1.3, 0.65}), std::invalid_argument);
  EXPECT_THROW(fetchbox::ThetaMapper({"mass", "mass"}, def, {1.3, 0.65}), std::invalid_argument);
  EXPECT_EQ(fetchbox::CheckParameter("mass", 1, 20), "");
  EXPECT_NE(fetchbox::CheckParameter("mass", 0, 20).find("> 0"), std::string::npos);
  EXPECT_NE(fetchbox::CheckParameter("x", 1.0, 1.4).find("table"), std::string::npos);
  EXPECT_NE(fetchbox::CheckParameter("w", 0.02, 0.045).find("known: x, y, mass"),
            std::string::npos);
  for (const auto& name : fetchbox::ParameterNames()) {
    const auto r = fetchbox::PaperRange(name);
    EXPECT_EQ(fetchbox::CheckParameter(name, r[0], r[1]), "") << name;
  }
}

TEST(FetchBox, ParametersReachThePhysics) {
  const auto names = std::vector<std::string>{"x", "y", "mass", "radius"};
  const fetchbox::ThetaMapper mapper(names, PuckParams{}, {1.345, 0.64});
  const mjModel* m = BoxModel()->model();
  const int puck = Id(m, mjOBJ_GEOM, "object0"), table = Id(m, mjOBJ_GEOM, "table0:top");
  const int back = Id(m, mjOBJ_GEOM, "fetchbox:back");
  // Mass: at rest, the table carries the puck's weight: sum of normal forces = m g.
  for (double mass : {2.0, 15.0}) {
    FetchEnv env(BoxModel(), Task::kPickAndPlace);  // gripper high above, away from the puck
    const double row[4] = {1.30, 0.62, mass, 0.03};
    PuckParams p;
    std::array<double, 2> start;
    mapper.Map(row, &p, &start);
    env.SetPuck(p);
    EXPECT_EQ(env.model()->body_mass[Id(m, mjOBJ_BODY, "object0")], mass);
    env.ResetTo(start, {1.345, 0.85, 0.58});
    env.Settle(10);
    const mjData* d = env.data();
    double normal = 0.0;
    for (int i = 0; i < d->ncon; ++i) {
      const mjContact& c = d->contact[i];
      if (!((c.geom1 == puck && c.geom2 == table) || (c.geom1 == table && c.geom2 == puck)))
        continue;
      mjtNum f[6];
      mj_contactForce(env.model(), d, i, f);
      normal += f[0];
    }
    EXPECT_NEAR(normal, mass * 9.81, 0.01 * mass * 9.81) << "mass " << mass;
  }
  // Radius: centre 0.035 behind the back wall's outer face (y 0.92): a 0.025
  // puck is 1 cm clear, a 0.045 puck overlaps the wall by 1 cm.
  for (double radius : {0.025, 0.045}) {
    FetchEnv env(BoxModel(), Task::kPickAndPlace);
    const double row[4] = {1.345, 0.955, 2.0, radius};
    PuckParams p;
    std::array<double, 2> start;
    mapper.Map(row, &p, &start);
    env.SetPuck(p);
    env.ResetTo(start, {1.345, 0.85, 0.58});
    double min_dist = 1.0;
    for (int i = 0; i < env.data()->ncon; ++i) {
      const mjContact& c = env.data()->contact[i];
      if ((c.geom1 == puck && c.geom2 == back) || (c.geom1 == back && c.geom2 == puck)) {
        min_dist = std::min(min_dist, static_cast<double>(c.dist));
      }
    }
    if (radius == 0.025) {
      EXPECT_EQ(min_dist, 1.0) << "no wall contact expected";
    } else {
      EXPECT_NEAR(min_dist, -0.01, 1e-3);
    }
  }
}

TEST(FetchBox, HoleAdmitsAShortPuckAndBlocksATallOne) {
  // No policy: the pick-and-place gripper waits high above; the puck is sent
  // at 0.6 m/s straight at the hole over a table with sliding friction 0.1
  // (0.98 m/s^2 of deceleration: ~0.18 m of travel, enough to end inside).
  const BoxGeometry box = Box();
  for (double h : {0.02, 0.03}) {
    FetchEnv env(BoxModel(), Task::kPickAndPlace);
    PuckParams p;
    p.half_height = h;
    p.sliding_friction = 0.1;
    env.SetPuck(p);
    env.ResetTo({1.345, 0.70}, {1.345, 0.85, 0.58});
    const int dof = env.model()->jnt_dofadr[Id(env.model(), mjOBJ_JOINT, "object0:joint")];
    env.data()->qvel[dof + 1] = 0.6;  // free joint: linear velocity first, world frame
    env.Settle(50);
    const auto pos = PuckPos(env);
    EXPECT_FALSE(env.diverged());
    if (h == 0.02) {
      EXPECT_TRUE(fetchbox::InsideBox(box, pos)) << "short puck ended at y " << pos[1];
    } else {
      EXPECT_FALSE(fetchbox::InsideBox(box, pos));
      EXPECT_LT(pos[1], box.centre[1] - box.half[1] - 0.01) << "tall puck got past the front wall";
    }
  }
}

TEST(FetchBox, InsideTheBoxCheck) {
  const BoxGeometry box = Box();  // inner x 1.255 .. 1.435, y 0.79 .. 0.91, walls up to z 0.48
  EXPECT_TRUE(fetchbox::InsideBox(box, {1.345, 0.85, 0.425}));
  EXPECT_TRUE(fetchbox::InsideBox(box, {1.256, 0.909, 0.42}));
  EXPECT_TRUE(fetchbox::InsideBox(box, {1.40, 0.80, 0.479}));
  EXPECT_FALSE(fetchbox::InsideBox(box, {1.345, 0.70, 0.425}));   // in front of the box
  EXPECT_FALSE(fetchbox::InsideBox(box, {1.345, 0.785, 0.425}));  // in the hole
  EXPECT_FALSE(fetchbox::InsideBox(box, {1.345, 0.95, 0.425}));   // behind it
  EXPECT_FALSE(fetchbox::InsideBox(box, {1.25, 0.85, 0.425}));    // in the left wall
  EXPECT_FALSE(fetchbox::InsideBox(box, {1.44, 0.85, 0.425}));    // in the right wall
  EXPECT_FALSE(fetchbox::InsideBox(box, {1.345, 0.85, 0.58}));    // still above the box
  EXPECT_FALSE(fetchbox::InsideBox(box, {1.345, 0.85, 0.48}));    // at the wall tops
  const double nan = std::numeric_limits<double>::quiet_NaN();
  EXPECT_FALSE(fetchbox::InsideBox(box, {nan, 0.85, 0.425}));
  EXPECT_FALSE(fetchbox::InsideBox(box, {1.345, 0.85, nan}));
}

TEST(FetchBox, ResetRestoresBitIdenticalState) {
  PuckParams p1, p2;
  p1.mass = 12.0;
  p1.radius = 0.04;
  p2.mass = 3.5;
  p2.half_height = 0.021;
  p2.sliding_friction = 0.3;
  p2.torsional_friction = 0.7;
  // A messy episode on env a (pushing into the box's walls), then another puck.
  FetchEnv a(BoxModel(), Task::kPush), b(BoxModel(), Task::kPush);
  a.SetPuck(p1);
  a.ResetTo({1.345, 0.70}, {1.345, 0.85, a.height_offset()});
  for (int i = 0; i < 40; ++i) a.Step({0.1f * static_cast<float>(std::sin(i)), 1.0f, -0.3f, 0.0f});
  a.Settle(5);
  a.SetPuck(p2);
  b.SetPuck(p2);
  const Observation oa = a.ResetTo({1.30, 0.62}, {1.345, 0.85, a.height_offset()});
  const Observation ob = b.ResetTo({1.30, 0.62}, {1.345, 0.85, b.height_offset()});
  EXPECT_TRUE(SameState(a, b));
  EXPECT_EQ(std::memcmp(&oa, &ob, sizeof(oa)), 0);
  for (int i = 0; i < 30; ++i) {
    a.Step(TestAction(i));
    b.Step(TestAction(i));
  }
  EXPECT_TRUE(SameState(a, b));
  // The same through the pool: a job gives the same bits whatever ran before it on that env.
  fetch::FetchRolloutOptions opt;
  opt.envs_per_worker = 1;
  opt.policy_steps = 20;
  opt.settle_steps = 5;
  const BoxGeometry box = Box();
  fetch::FetchRolloutPool pool(BoxModel(), Task::kPush, opt, [box](const FetchEnv& env) {
    return fetchbox::GoalFor(Task::kPush, box, env.height_offset(), 0.18);
  });
  const fetch::BatchPolicyFn push = ScriptedPush;
  std::vector<fetch::FetchRolloutJob> jobs(3);
  jobs[0] = {p1, {1.30, 0.62}, 0};
  jobs[1] = {p2, {1.40, 0.66}, 1};
  jobs[2] = {p1, {1.30, 0.62}, 2};
  std::vector<fetch::FetchRolloutResult> r;
  pool.Run(jobs, push, &r);
  EXPECT_EQ(pool.last_stats().puck_changes, 3);
  ASSERT_TRUE(r[0].ok && r[2].ok);
  EXPECT_EQ(std::memcmp(&r[0].final_obs, &r[2].final_obs, sizeof(Observation)), 0);
  EXPECT_EQ(r[0].object_end, r[2].object_end);
  EXPECT_NE(r[0].object_end, r[1].object_end);
}

TEST(FetchBox, SettleStopsOnceThePuckRestsAndNotBefore) {
  // A puck at rest: the push gripper holds still, so 3 calm steps end it.
  FetchEnv push(BoxModel(), Task::kPush);
  push.ResetTo({1.30, 0.62}, {1.345, 0.85, push.height_offset()});
  push.SettleUntilRest(20, 3);
  EXPECT_EQ(push.steps(), 3);
  // rest_steps 0 is Settle, bit for bit.
  FetchEnv a(BoxModel(), Task::kPickAndPlace), b(BoxModel(), Task::kPickAndPlace);
  for (FetchEnv* e : {&a, &b}) {
    e->ResetTo({1.30, 0.62}, {1.345, 0.85, 0.58});
    for (int i = 0; i < 10; ++i) e->Step(TestAction(i));
  }
  const Observation oa = a.Settle(12), ob = b.SettleUntilRest(12, 0);
  EXPECT_TRUE(SameState(a, b));
  EXPECT_EQ(std::memcmp(&oa, &ob, sizeof(oa)), 0);
  // A puck held still in the air is not "at rest" until the fingers have let it go and it has
  // landed.
  FetchEnv env(BoxModel(), Task::kPickAndPlace);
  Observation o = env.ResetTo({1.30, 0.62}, {1.345, 0.85, 0.58});
  const at::Tensor goal = at::tensor({1.30f, 0.62f, 0.55f}).view({1, 3});
  for (int i = 0; i < 45; ++i) {
    const at::Tensor obs = at::from_blob(o.obs.data(), {1, 25}, at::kFloat).clone();
    const at::Tensor act = ScriptedPick(obs, goal, 0.03);
    o = env.Step({act[0][0].item<float>(), act[0][1].item<float>(), act[0][2].item<float>(),
                  act[0][3].item<float>()});
  }
  ASSERT_GT(o.obs[5], 0.5f) << "the scripted pick did not lift the puck";
  const int before = env.steps();
  o = env.SettleUntilRest(40, 3);
  EXPECT_GT(env.steps() - before, 6);   // opening (~2 steps), a 0.1 m fall (~4), 3 calm steps
  EXPECT_LT(env.steps() - before, 40);  // and then it stopped
  EXPECT_NEAR(o.obs[5], env.height_offset(), 2e-3);
}

TEST(FetchBox, SameRewardsForAnyWorkerCountWaveSizeAndBatchSplit) {
  const std::string path = WriteTestPolicy("ivpost_fetchbox_policy");
  const policies::Policy policy = policies::Policy::Load(path);
  // The scripted push moves the pucks; the TorchScript actor perturbs every
  // action, so each trajectory depends on the forward's exact bits.
  const fetch::BatchPolicyFn act = [policy](const at::Tensor& o, const at::Tensor& g) {
    return (ScriptedPush(o, g) + 0.05 * policy.Act(o, g)).clamp(-1, 1);
  };
  // 24 rows over the whole prior, plus a refused one (mass < 0) at row 5.
  const auto& names = fetchbox::ParameterNames();
  std::vector<std::vector<double>> rows;
  for (int i = 0; i < 24; ++i) {
    std::vector<double> row;
    for (size_t k = 0; k < names.size(); ++k) {
      const auto r = fetchbox::PaperRange(names[k]);
      row.push_back(r[0] +
                    (r[1] - r[0]) *
                        (0.5 + 0.5 * std::sin(1.3 * i + 2.1 * static_cast<double>(k) + 0.7)));
    }
    rows.push_back(row);
  }
  rows[5][2] = -1.0;
  const at::Tensor theta = Theta(rows);
  struct Config {
    int64_t workers, envs;
    std::vector<int64_t> split;  // first rows of the batches
  };
  const std::vector<Config> configs = {
      {1, 4, {0}}, {2, 5, {0}}, {2, 16, {0, 7, 13}}, {1, 24, {0, 1, 24}}};
  std::vector<std::vector<fetch::FetchRolloutResult>> all;
  std::vector<at::Tensor> rewards;
  for (const Config& c : configs) {
    FetchBoxSimulator sim(SmallSpec(c.envs), c.workers, names, Task::kPush, act);
    std::vector<fetch::FetchRolloutResult> results;
    std::vector<at::Tensor> parts;
    for (size_t s = 0; s < c.split.size(); ++s) {
      const int64_t lo = c.split[s], hi = s + 1 < c.split.size() ? c.split[s + 1] : theta.size(0);
      if (lo == hi) continue;
      inference::BatchInfo info;
      info.seed = 3;
      info.first_row = 100 + lo;  // rows of a later round: not aligned to the policy chunks
      parts.push_back(sim.simulate(theta.slice(0, lo, hi), info));
      results.insert(results.end(), sim.last_results().begin(), sim.last_results().end());
    }
    rewards.push_back(at::cat(parts));
    all.push_back(results);
  }
  EXPECT_TRUE(std::isnan(rewards[0][5][0].item<float>()));
  int moved = 0;
  for (size_t c = 1; c < configs.size(); ++c) {
    EXPECT_TRUE(at::equal(rewards[c].nan_to_num(-1), rewards[0].nan_to_num(-1))) << "config " << c;
    for (size_t i = 0; i < rows.size(); ++i) {
      EXPECT_EQ(std::memcmp(&all[c][i].final_obs, &all[0][i].final_obs, sizeof(Observation)), 0)
          << "config " << c << " row " << i;
      EXPECT_EQ(all[c][i].object_end, all[0][i].object_end) << "config " << c << " row " << i;
    }
  }
  for (size_t i = 0; i < rows.size(); ++i) {
    const auto& r = all[0][i];
    if (r.ok)
      moved += std::hypot(r.object_end[0] - rows[i][0], r.object_end[1] - rows[i][1]) > 0.005;
  }
  EXPECT_GT(moved, 0) << "the test policy never touched a puck: the comparison would be vacuous";
  fs::remove(path);
  fs::remove(policies::MetadataPath(path));
}

TEST(FetchBox, ScriptedStraightPushOfAShortPuckGoesThroughTheHole) {
  FetchBoxSimulator sim(SmallSpec(), 2, {"x", "y", "half_height"}, Task::kPush, ScriptedPush);
  const at::Tensor x = sim.simulate(Theta({{1.345, 0.64, 0.02},     // short, on the hole's axis
                                           {1.30, 0.62, 0.02},      // short, from the left
                                           {1.345, 0.64, 0.03},     // tall: stopped by the lintel
                                           {1.345, 0.64, 0.025}}),  // the policies' training puck
                                    inference::BatchInfo{});
  const auto& rows = sim.last_rows();
  EXPECT_EQ(x[0][0].item<float>(), 1.0f) << "ended at y " << rows[0].puck_end[1];
  EXPECT_EQ(x[1][0].item<float>(), 1.0f) << "ended at y " << rows[1].puck_end[1];
  EXPECT_EQ(x[2][0].item<float>(), 0.0f);
  EXPECT_LT(rows[2].puck_end[1], 0.78);
  EXPECT_EQ(x[3][0].item<float>(), 1.0f) << "ended at y " << rows[3].puck_end[1];
  for (const auto& r : rows) EXPECT_FALSE(r.diverged);
  // A policy that does nothing leaves the puck where it started: 0.
  FetchBoxSimulator idle(SmallSpec(), 1, {"x", "y"}, Task::kPush,
                         [](const at::Tensor& o, const at::Tensor&) {
                           return at::zeros({o.size(0), 4});
                         });
  EXPECT_EQ(idle.simulate(Theta({{1.345, 0.64}}), inference::BatchInfo{})[0][0].item<float>(),
            0.0f);
}

TEST(FetchBox, ScriptedPickAndPlaceOverTheWall) {
  // The training puck (r 0.025): held once the fingers are closed below 0.03.
  const fetch::BatchPolicyFn pick = [](const at::Tensor& o, const at::Tensor& g) {
    return ScriptedPick(o, g, 0.03);
  };
  FetchBoxSimulator sim(SmallSpec(), 1, {"x", "y", "half_height"}, Task::kPickAndPlace, pick);
  const at::Tensor x =
      sim.simulate(Theta({{1.345, 0.64, 0.025}, {1.30, 0.62, 0.03}}), inference::BatchInfo{});
  const auto& rows = sim.last_rows();
  for (int i = 0; i < 2; ++i) {
    EXPECT_EQ(x[i][0].item<float>(), 1.0f)
        << "row " << i << " ended at (" << rows[i].puck_end[0] << ", " << rows[i].puck_end[1]
        << ", " << rows[i].puck_end[2] << ")";
    // Carried: at the end of the policy steps it was held near the air goal.
    EXPECT_GT(rows[i].puck_policy_end[2], 0.5) << "row " << i;
  }
  // Without the settle phase the held puck would still be above the box: not a success.
  FetchBoxSpec no_settle = SmallSpec();
  no_settle.settle_steps = 0;
  FetchBoxSimulator held(no_settle, 1, {"x", "y"}, Task::kPickAndPlace, pick);
  EXPECT_EQ(held.simulate(Theta({{1.345, 0.64}}), inference::BatchInfo{})[0][0].item<float>(),
            0.0f);
}

TEST(FetchBox, RefusedRowsAreNaNAndTheBatchGoesOn) {
  FetchBoxSimulator sim(SmallSpec(), 1, {"x", "mass"}, Task::kPush, ScriptedPush);
  const double nan = std::numeric_limits<double>::quiet_NaN();
  const at::Tensor x = sim.simulate(Theta({{1.345, 2.0}, {1.345, -1.0}, {nan, 2.0}, {1.345, 0.0}}),
                                    inference::BatchInfo{});
  EXPECT_FALSE(std::isnan(x[0][0].item<float>()));
  for (int i = 1; i < 4; ++i) EXPECT_TRUE(std::isnan(x[i][0].item<float>())) << i;
  EXPECT_FALSE(sim.last_rows()[1].ok);
  EXPECT_NE(sim.last_results()[1].error.find("mass"), std::string::npos)
      << sim.last_results()[1].error;
  EXPECT_THROW(sim.simulate(at::zeros({2, 3}), inference::BatchInfo{}), std::invalid_argument);
}

// ---------------------------------------------------------------------------
struct SpecFiles {
  fs::path dir = fs::temp_directory_path() / ("ivpost_fetchbox_spec_" + std::to_string(::getpid()));
  SpecFiles() {
    fs::create_directories(dir);
    std::ofstream(dir / "p.pt") << "not a policy";  // the parser only checks that it exists
  }
  ~SpecFiles() { fs::remove_all(dir); }
  std::string path() const { return (dir / "s.yaml").string(); }
};

std::string Message(const std::string& yaml, const SpecFiles& f) {
  try {
    experiment::ParseSpec(yaml, f.path());
  } catch (const experiment::SpecError& e) {
    return e.what();
  }
  return "";
}

TEST(FetchBoxSpec, KeysNamesAndChecks) {
  const SpecFiles f;
  const std::string head =
      "name: fb\n"
      "parameters:\n"
      "  - {name: x, low: 1.245, high: 1.445}\n"
      "  - {name: mass, low: 1.0, high: 20.0}\n";
  const experiment::ExperimentSpec spec =
      experiment::ParseSpec(head +
                                "simulator:\n"
                                "  type: fetchbox\n"
                                "  policy: p.pt\n"
                                "  fetchbox:\n"
                                "    task: pickplace\n"
                                "    start: [1.3, 0.65]\n"
                                "    settle_steps: 25\n"
                                "    pickplace_goal_height: 0.2\n"
                                "    envs_per_worker: 8\n"
                                "    puck: {mass: 3, half_height: 0.021}\n",
                            f.path());
  EXPECT_EQ(spec.simulator.parameter_names, (std::vector<std::string>{"x", "mass"}));
  EXPECT_EQ(spec.simulator.options<FetchBoxSpec>().task, "pickplace");
  EXPECT_EQ(spec.simulator.options<FetchBoxSpec>().start, (std::vector<double>{1.3, 0.65}));
  EXPECT_EQ(spec.simulator.options<FetchBoxSpec>().settle_steps, 25);
  EXPECT_EQ(spec.simulator.options<FetchBoxSpec>().envs_per_worker, 8);
  EXPECT_DOUBLE_EQ(spec.simulator.options<FetchBoxSpec>().pickplace_goal_height, 0.2);
  EXPECT_DOUBLE_EQ(spec.simulator.options<FetchBoxSpec>().puck.mass, 3.0);
  EXPECT_DOUBLE_EQ(spec.simulator.options<FetchBoxSpec>().puck.half_height, 0.021);
  EXPECT_DOUBLE_EQ(spec.simulator.options<FetchBoxSpec>().puck.radius, 0.025);  // default
  EXPECT_EQ(spec.flow.context_features(), 1);
  EXPECT_EQ(SimulatorOutputDim(spec.simulator, 2), 1);
  // Other simulator types get the names too.
  const auto lg = experiment::ParseSpec(head + "simulator: {type: linear_gaussian}\n", f.path());
  EXPECT_EQ(lg.simulator.parameter_names, (std::vector<std::string>{"x", "mass"}));

  std::string msg = Message(head + "simulator: {type: fetchbox}\n", f);
  EXPECT_NE(msg.find("simulator.policy: required key is missing when simulator.type is fetchbox"),
            std::string::npos)
      << msg;
  msg = Message(
      "name: fb\nparameters:\n  - {name: x, low: 1.245, high: 1.445}\n  - {name: mas, low: 1, "
      "high: 20}\n"
      "simulator: {type: fetchbox, policy: p.pt}\n",
      f);
  EXPECT_NE(msg.find("s.yaml:4: parameters[1].name: unknown fetchbox parameter 'mas'"),
            std::string::npos)
      << msg;
  EXPECT_NE(msg.find("did you mean 'mass'?"), std::string::npos) << msg;
  msg = Message(
      "name: fb\nparameters:\n  - {name: x, low: 0.9, high: 1.4}\nsimulator: {type: fetchbox, "
      "policy: p.pt}\n",
      f);
  EXPECT_NE(msg.find("parameters[0]: x must lie on the table top"), std::string::npos) << msg;
  msg = Message(
      "name: fb\nparameters:\n  - {name: mass, low: 0, high: 20}\nsimulator: {type: fetchbox, "
      "policy: p.pt}\n",
      f);
  EXPECT_NE(msg.find("mass must be > 0"), std::string::npos) << msg;
  msg = Message(head + "simulator: {type: fetchbox, policy: p.pt, fetchbox: {task: reach}}\n", f);
  EXPECT_NE(msg.find("simulator.fetchbox.task: unknown task 'reach'"), std::string::npos) << msg;
  msg = Message(head + "simulator: {type: fetchbox, policy: p.pt, fetchbox: {puck: {mass: -2}}}\n",
                f);
  EXPECT_NE(msg.find("simulator.fetchbox.puck.mass: expected a number > 0"), std::string::npos)
      << msg;
  msg = Message(head + "simulator: {type: fetchbox, policy: p.pt, fetchbox: {colour: red}}\n", f);
  EXPECT_NE(msg.find("simulator.fetchbox"), std::string::npos) << msg;
  msg = Message(head + "simulator: {type: fetchbox, policy: p.pt, fetchbox: {start: [0.5, 0.6]}}\n",
                f);
  EXPECT_NE(msg.find("simulator.fetchbox.start: x must lie on the table top"), std::string::npos)
      << msg;
  msg =
      Message(head + "simulator: {type: fetchbox, policy: p.pt, fetchbox: {model: nope.xml}}\n", f);
  EXPECT_NE(msg.find("simulator.fetchbox.model: file not found"), std::string::npos) << msg;
  // The experiments parse (their policy files need not exist yet: point them at the dummy).
  for (const char* name :
       {"fetchbox_push", "fetchbox_pickplace", "fetchbox_push_small", "fetchbox_pickplace_small"}) {
    const std::string file = std::string(IVPOST_SOURCE_DIR) + "/experiments/" + name + ".yaml";
    const auto e = experiment::LoadSpec(file, {"simulator.policy=" + (f.dir / "p.pt").string()});
    EXPECT_EQ(e.simulator.type, "fetchbox") << name;
    EXPECT_EQ(e.inference.condition.kind, inference::ConditionRule::Kind::kFixed) << name;
  }
}

TEST(FetchBoxSpec, MakeSimulatorRefusesABadPolicy) {
  const SpecFiles f;
  const auto spec = experiment::ParseSpec(
      "name: fb\nparameters: [{name: mass, low: 1, high: 20}]\nsimulator: {type: fetchbox, policy: "
      "p.pt}\n",
      f.path());
  try {
    MakeSimulator(spec.simulator, 1, f.dir.string());
    ADD_FAILURE() << "no throw";
  } catch (const inference::SimulatorError& e) {
    EXPECT_NE(std::string(e.what()).find("p.pt"), std::string::npos) << e.what();
  }
}

}  // namespace
}  // namespace ivpost::envs
