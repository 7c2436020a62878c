// Kitchen2D-Pouring on Box2D 2.4.1. Behaviour ported from zi-w/Kitchen2D
// (file names below are in its kitchen2d/ folder; docs/kitchen2d.md "Sources");
// no Kitchen2D code is copied. docs/kitchen2d.md has the geometry and the speed shortcuts.
#include "ivpost/envs/kitchen2d/pour.h"

#include <box2d/box2d.h>

#include <algorithm>
#include <cmath>
#include <functional>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

namespace ivpost::envs::kitchen2d {
namespace {

// ---- Constants (kitchen_constants.py, kitchen_stuff.py unless noted) ---------

constexpr double kDt = 1.0 / 100.0;        // TIME_STEP, seconds
constexpr int32 kVelocityIterations = 10;  // VEL_ITERS
constexpr int32 kPositionIterations = 10;  // POS_ITERS
constexpr double kGravityY = -10.0;        // m/s^2

constexpr double kGripperWidth = 0.6;       // finger box width (m)
constexpr double kGripperHeight = 2.0;      // finger box height (m)
constexpr double kOpenWidth = 5.0;          // inner gap of an open gripper (m)
constexpr double kMotorSpeed = 5.0;         // prismatic motor speed (m/s), - closes
constexpr double kMaxMotorForce = 10000.0;  // N
constexpr float kFingerDensity = 100.0f;    // kg/m^2 -> 120 kg per finger
constexpr float kFingerFriction = 10.0f;
constexpr double kEps = 0.1;       // EPS, grasp offset (m)
constexpr double kAccThres = 0.1;  // ACC_THRES: find_path's "already there"

constexpr double kWall = 0.5;  // cup wall thickness d (m), pour.py check_legal
constexpr float kCupDensity = 0.5f;
constexpr float kCupFriction = 1.0f;
constexpr float kStaticFriction = 0.2f;  // b2FixtureDef default, pybox2d `shapes=` fixtures

constexpr double kParticleRadius = 0.05;  // m
constexpr float kParticleDensity = 0.01f;
constexpr float kParticleFriction = 0.0f;

constexpr double kPourMaxTime = 30.0;  // s, includes the rotation (gripper.py pour)
constexpr double kPourSpeed = 0.1;     // rad/s (m/s) of the pour rotation and holds
constexpr double kCheckSpeed = 1.0;    // of the collision-check sweep (pour.py check_legal)
constexpr double kReturnSpeed = 0.5;   // of the return rotation, after scoring
constexpr double kStopSpeed = 0.01;    // m/s, |v_y| threshold of the stop test
constexpr double kStopMinY = 0.1;      // m, particles below are ignored by the stop test

// Fast path: a particle on the table this far outside the target's outer wall
// (m) is retired. The margin is a safety distance only: a resting particle
// cannot climb a wall at least 4 m high with restitution 0.
constexpr double kRetireMargin = 0.25;
constexpr double kRetireMaxY = kStopMinY;   // centre below this: lying on the table (top at y = 0)
constexpr double kUprightTolerance = 0.05;  // rad: retire only while the target stands upright

struct V2 {
  double x = 0, y = 0;
};
V2 Of(const b2Vec2& v) { return {v.x, v.y}; }
b2Vec2 ToB2(double x, double y) { return b2Vec2(static_cast<float>(x), static_cast<float>(y)); }

// ---- Bodies -----------------------------------------------------------------

b2PolygonShape Box(double x0, double y0, double x1, double y1) {
  // An axis-aligned box from its corners, in body coordinates.
  b2PolygonShape s;
  s.SetAsBox(static_cast<float>((x1 - x0) / 2), static_cast<float>((y1 - y0) / 2),
             ToB2((x0 + x1) / 2, (y0 + y1) / 2), 0.0f);
  return s;
}

void AddStaticFixture(b2Body* body, const b2PolygonShape& shape, bool sensor) {
  b2FixtureDef fd;
  fd.shape = &shape;
  fd.density = 0.0f;
  fd.friction = kStaticFriction;
  fd.isSensor = sensor;
  body->CreateFixture(&fd);
}

/// The kitchen of pour.py settings[0] (geometry from kitchen_stuff.py Kitchen2D):
/// the countertop body at (50, -5) (tables and sink) and the faucet at (49, -5).
/// The faucet's liquid sensor is left out: nothing reaches it during a pour.
/// `sensor` builds them as collision-check obstacles.
void MakeKitchen(b2World* world, bool sensor) {
  b2BodyDef bd;
  bd.type = b2_staticBody;
  bd.position = ToB2(50.0, -5.0);
  b2Body* base = world->CreateBody(&bd);
  // Body coordinates: sink_w 4, sink_h 5, sink_d 1, tables 100 wide.
  AddStaticFixture(base, Box(0, 0, 4, 1), sensor);     // sink bottom
  AddStaticFixture(base, Box(0, 1, 1, 5), sensor);     // sink left wall
  AddStaticFixture(base, Box(3, 1, 4, 5), sensor);     // sink right wall
  AddStaticFixture(base, Box(-100, 4, 0, 5), sensor);  // left table: world x -50..50, y -1..0
  AddStaticFixture(base, Box(4, 4, 104, 5), sensor);   // right table: world x 54..154
  bd.position = ToB2(49.0, -5.0);
  b2Body* faucet = world->CreateBody(&bd);
  AddStaticFixture(faucet, Box(4, 5, 4.5, 13), sensor);       // world x 53..53.5, y 0..8
  AddStaticFixture(faucet, Box(-1, 12.5, 4, 13), sensor);     // world x 48..53, y 7.5..8
  AddStaticFixture(faucet, Box(-1, 12, -0.5, 12.5), sensor);  // world x 48..48.5, y 7..7.5
}

struct Cup {
  b2Body* body = nullptr;
  double w = 0, h = 0, d = kWall;

  /// Kitchen2D's incup rectangle test (gripper.py incup): [0, w] x [0, h] in the
  /// cup frame whose origin is the bottom-left outer corner; walls included.
  bool Contains(const b2Vec2& p) const {
    const b2Vec2 o = body->GetPosition();
    const double a = body->GetAngle();
    const double dx = double(p.x) - o.x, dy = double(p.y) - o.y;
    const double c = std::cos(a), s = std::sin(a);
    const double lx = c * dx + s * dy + w / 2, ly = -s * dx + c * dy;
    return lx >= 0.0 && lx <= w && ly >= 0.0 && ly <= h;
  }
};

/// make_cup (kitchen_stuff.py): one body, origin at the bottom centre, three boxes
/// (bottom overlapping the walls by d/2), friction 1, density 0.5. A static
/// sensor copy is the collision-check obstacle.
Cup MakeCup(b2World* world, V2 pos, double angle, double w, double h, bool obstacle) {
  const double d = kWall;
  b2BodyDef bd;
  bd.type = obstacle ? b2_staticBody : b2_dynamicBody;
  bd.position = ToB2(pos.x, pos.y);
  bd.angle = static_cast<float>(angle);
  Cup cup{world->CreateBody(&bd), w, h, d};
  const b2PolygonShape shapes[3] = {Box(d / 2 - w / 2, 0, w / 2 - d / 2, d),
                                    Box(-w / 2, 0, -w / 2 + d, h), Box(w / 2 - d, 0, w / 2, h)};
  for (const auto& s : shapes) {
    if (obstacle) {
      AddStaticFixture(cup.body, s, true);
    } else {
      b2FixtureDef fd;
      fd.shape = &s;
      fd.density = kCupDensity;
      fd.friction = kCupFriction;
      cup.body->CreateFixture(&fd);
    }
  }
  return cup;
}

// ---- The gripper (gripper.py create_gripper, apply_lowlevel_control) ------------

struct Gripper {
  b2Body* left = nullptr;
  b2Body* right = nullptr;
  b2PrismaticJoint* joint = nullptr;
  const Cup* held = nullptr;  ///< the attached cup
  double mass = 0;            ///< M of the controller: fingers + cup + liquid in the cup, per call

  // Pose and velocity are derived from the two fingers, as Kitchen2D's properties do.
  V2 Position() const {
    const V2 l = Of(left->GetPosition()), r = Of(right->GetPosition());
    return {(l.x + r.x) / 2, (l.y + r.y) / 2};
  }
  double Angle() const {
    const V2 l = Of(left->GetPosition()), r = Of(right->GetPosition());
    return std::atan2(r.y - l.y, r.x - l.x);
  }
  double Radius() const {
    const V2 l = Of(left->GetPosition()), c = Position();
    return std::hypot(l.x - c.x, l.y - c.y);
  }
  /// (vx, vy, omega): mean finger velocity and the angular rate from their tangential parts.
  void Velocity(double v[3]) const {
    const V2 vl = Of(left->GetLinearVelocity()), vr = Of(right->GetLinearVelocity());
    const double a = Angle();
    const double tx = -std::sin(a), ty = std::cos(a);
    v[0] = (vl.x + vr.x) / 2;
    v[1] = (vl.y + vr.y) / 2;
    const double r_av = tx * vr.x + ty * vr.y;
    const double l_av = -(tx * vl.x + ty * vl.y);
    v[2] = (r_av + l_av) / 2 / Radius();
  }
  /// Sum of finger I_c + m r^2 plus m_cup |cup centre - gripper centre|^2 (kg m^2).
  double Inertia() const {
    const double r = Radius();
    double inertia = left->GetInertia() + left->GetMass() * r * r + right->GetInertia() +
                     right->GetMass() * r * r;
    if (held != nullptr) {
      const V2 wc = Of(held->body->GetWorldCenter()), c = Position();
      const double dx = wc.x - c.x, dy = wc.y - c.y;
      inertia += held->body->GetMass() * (dx * dx + dy * dy);
    }
    return inertia;
  }
  void ResetMass() { mass = double(left->GetMass()) + double(right->GetMass()); }
};

/// create_gripper: two 0.6 x 2 dynamic finger boxes joined by a prismatic joint
/// (bodyA = left, anchor = left centre, axis along the gripper), limit
/// [-w0, 5 - w0] for the inner gap w0 at creation, motor 10000 N at +-5 m/s.
Gripper CreateGripper(b2World* world, V2 lpos, V2 rpos, double angle, double motor_speed) {
  Gripper g;
  b2BodyDef bd;
  bd.type = b2_dynamicBody;
  bd.angle = static_cast<float>(angle);
  bd.gravityScale = 1.0f;
  bd.allowSleep = true;
  b2PolygonShape shape;
  shape.SetAsBox(static_cast<float>(kGripperWidth / 2), static_cast<float>(kGripperHeight / 2));
  b2FixtureDef fd;
  fd.shape = &shape;
  fd.density = kFingerDensity;
  fd.friction = kFingerFriction;
  bd.position = ToB2(lpos.x, lpos.y);
  g.left = world->CreateBody(&bd);
  g.left->CreateFixture(&fd);
  bd.position = ToB2(rpos.x, rpos.y);
  g.right = world->CreateBody(&bd);
  g.right->CreateFixture(&fd);

  const double init_width = std::hypot(lpos.x - rpos.x, lpos.y - rpos.y) - kGripperWidth;
  b2PrismaticJointDef jd;
  jd.Initialize(g.left, g.right, g.left->GetWorldCenter(), ToB2(std::cos(angle), std::sin(angle)));
  jd.lowerTranslation = static_cast<float>(-init_width);
  jd.upperTranslation = static_cast<float>(kOpenWidth - init_width);
  jd.enableLimit = true;
  jd.maxMotorForce = static_cast<float>(kMaxMotorForce);
  jd.motorSpeed = static_cast<float>(motor_speed);
  jd.enableMotor = true;
  g.joint = static_cast<b2PrismaticJoint*>(world->CreateJoint(&jd));
  g.ResetMass();
  return g;
}

void StepWorld(b2World* world) {
  world->Step(static_cast<float>(kDt), kVelocityIterations, kPositionIterations);
  world->ClearForces();
}

/// apply_lowlevel_control: open-loop force feed-forward along the straight
/// line from the current pose to (target, target_angle) at `maxspeed` (m/s and
/// rad/s share it). T = int(max|delta| / maxspeed / dt + 1) + 1 steps: accelerate
/// on the first, coast, decelerate on the last. Each step each finger gets
/// (a - g) M / 2 at its centre plus a tangential pair whose torque is
/// a_theta I + the held cup's gravity torque (the liquid's is not compensated).
/// `after_step` (may be empty) is called after every step; returning true
/// ends the call early (a collision, or the fast path's settled liquid).
/// Returns the steps run.
int64_t LowLevelControl(b2World* world, Gripper& g, V2 target, double target_angle, double maxspeed,
                        const std::function<bool()>& after_step, bool* ended_early = nullptr) {
  const V2 p0 = g.Position();
  const double cur[3] = {p0.x, p0.y, g.Angle()};
  const double goal[3] = {target.x, target.y, target_angle};
  double v0[3];
  g.Velocity(v0);
  double max_delta = 0;
  for (int i = 0; i < 3; ++i) max_delta = std::max(max_delta, std::fabs(goal[i] - cur[i]));
  const int64_t steps = static_cast<int64_t>(max_delta / maxspeed / kDt + 1) + 1;
  double v[3];
  for (int i = 0; i < 3; ++i) v[i] = (goal[i] - cur[i] - v0[i] * kDt / 2) / double(steps - 1) / kDt;

  for (int64_t k = 0; k < steps; ++k) {
    double a[3] = {0, 0, 0};
    for (int i = 0; i < 3; ++i) {
      if (k == 0)
        a[i] = (v[i] - v0[i]) / kDt;
      else if (k == steps - 1)
        a[i] = -v[i] / kDt;
    }
    const V2 c = g.Position();
    const double angle = g.Angle();
    const double radius = g.Radius();
    const double fx = (a[0] - 0.0) * g.mass / 2;
    const double fy = (a[1] - kGravityY) * g.mass / 2;
    double torque_force = a[2] * g.Inertia() / radius;
    if (g.held != nullptr) {
      torque_force += -kGravityY * g.held->body->GetMass() *
                      (double(g.held->body->GetWorldCenter().x) - c.x) / radius;
    }
    const double tx = torque_force * std::sin(angle) / 2, ty = -torque_force * std::cos(angle) / 2;
    g.left->ApplyForce(ToB2(fx + tx, fy + ty), g.left->GetPosition(), true);
    g.right->ApplyForce(ToB2(fx - tx, fy - ty), g.right->GetPosition(), true);
    StepWorld(world);
    if (after_step && after_step()) {
      if (ended_early != nullptr) *ended_early = true;
      return k + 1;
    }
  }
  return steps;
}

/// Touching contact of the fingers or the held cup with a static body (in the
/// check world every static body is an obstacle sensor; a sensor "touches"
/// when the shapes, skins included, overlap).
bool TouchesObstacle(const Gripper& g) {
  for (b2Body* b : {g.left, g.right, g.held->body}) {
    for (b2ContactEdge* e = b->GetContactList(); e != nullptr; e = e->next) {
      if (e->contact->IsTouching() && e->other->GetType() == b2_staticBody) return true;
    }
  }
  return false;
}

/// The start pose of the pour (gripper.py set_grasped): the gripper centre at (rel_x,
/// rel_y), fingers touching the source cup's outer walls, cup bottom at
/// rel_y - (ratio (ch2 - EPS) + GRIPPER_HEIGHT/2 + EPS/2).
struct StartPose {
  V2 left, right, cup;
};
StartPose MakeStartPose(const PourAction& act, const CupContext& cups) {
  const double half = (cups.source_width + kGripperWidth) / 2;
  const double drop = act.grasp_ratio * (cups.source_height - kEps) + kGripperHeight / 2 + kEps / 2;
  return {
      {act.rel_x - half, act.rel_y}, {act.rel_x + half, act.rel_y}, {act.rel_x, act.rel_y - drop}};
}

/// check_legal (pour.py): a copy world where the kitchen and the target
/// cup are static sensors, a fresh closed gripper and a dynamic copy of the
/// source cup at the start pose, swept to the tilt at 1 rad/s; infeasible on
/// the first touching contact. Returns true when feasible.
bool FeasibleSweep(const PourAction& act, const CupContext& cups, double signed_dangle,
                   int64_t* steps) {
  b2World world(b2Vec2(0.0f, static_cast<float>(kGravityY)));
  world.SetAllowSleeping(true);
  MakeKitchen(&world, true);
  MakeCup(&world, {0, 0}, 0, cups.target_width, cups.target_height, true);
  const StartPose s = MakeStartPose(act, cups);
  Gripper g = CreateGripper(&world, s.left, s.right, 0.0, -kMotorSpeed);
  const Cup cup = MakeCup(&world, s.cup, 0, cups.source_width, cups.source_height, false);
  g.held = &cup;
  g.mass += cup.body->GetMass();
  bool collided = false;
  *steps = LowLevelControl(
      &world, g, {act.rel_x, act.rel_y}, signed_dangle, kCheckSpeed,
      [&] { return TouchesObstacle(g); }, &collided);
  return !collided;
}

void CaptureScene(b2World* world, const Cup& target, const Cup& source, const Gripper& g,
                  const std::vector<b2Body*>& particles, const std::vector<b2Vec2>& retired_at,
                  std::vector<SceneShape>* out) {
  for (b2Body* b = world->GetBodyList(); b != nullptr; b = b->GetNext()) {
    SceneShape::Kind kind = SceneShape::Kind::kStatic;
    if (b == target.body)
      kind = SceneShape::Kind::kTargetCup;
    else if (b == source.body)
      kind = SceneShape::Kind::kSourceCup;
    else if (b == g.left || b == g.right)
      kind = SceneShape::Kind::kFinger;
    else if (b->GetType() != b2_staticBody)
      continue;  // particles below
    for (b2Fixture* f = b->GetFixtureList(); f != nullptr; f = f->GetNext()) {
      if (f->GetType() != b2Shape::e_polygon) continue;
      const auto* poly = static_cast<const b2PolygonShape*>(f->GetShape());
      SceneShape s;
      s.kind = kind;
      for (int32 i = 0; i < poly->m_count; ++i) {
        const b2Vec2 v = b2Mul(b->GetTransform(), poly->m_vertices[i]);
        s.xy.push_back(v.x);
        s.xy.push_back(v.y);
      }
      out->push_back(std::move(s));
    }
  }
  for (size_t i = 0; i < particles.size(); ++i) {
    SceneShape s;
    s.kind = SceneShape::Kind::kParticle;
    const b2Vec2 p = particles[i] != nullptr ? particles[i]->GetPosition() : retired_at[i];
    s.cx = p.x;
    s.cy = p.y;
    s.radius = static_cast<float>(kParticleRadius);
    s.in_target = particles[i] != nullptr && target.Contains(p);
    out->push_back(s);
  }
}

}  // namespace

double SignedTilt(const PourAction& act) {
  // dangle *= sign(rel_x): rel_x > 0 turns CCW towards the target, rel_x = 0 not at all.
  const double sign = act.rel_x > 0 ? 1.0 : (act.rel_x < 0 ? -1.0 : 0.0);
  return act.dangle * sign;
}

std::vector<std::pair<double, double>> LiquidSpawn(const CupContext& cups, int64_t particles) {
  // x = i mod gx, y = i / gx as Python-2 float operations (gx is a float), so
  // the rows are slanted, and about one particle per row starts inside the
  // right wall (Box2D pushes it out on the first step).
  const double r = kParticleRadius, d = kWall;
  const double grid_x = (cups.source_width - 2 * d) / r / 2;
  std::vector<std::pair<double, double>> out;
  out.reserve(static_cast<size_t>(std::max<int64_t>(particles, 0)));
  for (int64_t i = 0; i < particles; ++i) {
    const double gx = std::fmod(double(i), grid_x), gy = double(i) / grid_x;
    out.emplace_back(r * (2 * gx + 1) + d, r * (2 * gy + 1) + d);
  }
  return out;
}

double PourReward(double fraction) { return std::exp(2.0 * (fraction * 10.0 - 9.5)) - 1.0; }

std::string CheckContext(const CupContext& c, int64_t particles) {
  const double v[4] = {c.target_width, c.target_height, c.source_width, c.source_height};
  for (double x : v) {
    if (!std::isfinite(x)) return "cup sizes must be finite";
  }
  if (c.target_width <= 2 * kWall || c.source_width <= 2 * kWall)
    return "cup widths must exceed the two walls (1 m)";
  if (c.target_height <= kWall || c.source_height <= kWall)
    return "cup heights must exceed the bottom (0.5 m)";
  if (c.source_width > kOpenWidth) return "the source cup must fit the open gripper (width <= 5 m)";
  if (particles < 1) return "particles must be >= 1";
  // gen_liquid_in_cup's fit check, widths in both factors as in Kitchen2D (kitchen_stuff.py).
  const double grid_x = (c.source_width - 2 * kWall) / kParticleRadius / 2;
  const double grid_y = (c.source_width - kWall) / kParticleRadius / 2;
  if (!(grid_x * grid_y > double(particles))) {
    return "the source cup cannot hold " + std::to_string(particles) +
           " particles (Kitchen2D's fit check needs (10(w-1)) (10(w-0.5)) > N; w = 3 fails)";
  }
  return "";
}

bool PourFeasible(const PourAction& act, const CupContext& cups, int64_t* check_steps) {
  if (const std::string why = CheckContext(cups); !why.empty())
    throw std::invalid_argument("kitchen2d: " + why);
  int64_t steps = 0;
  const bool ok = FeasibleSweep(act, cups, SignedTilt(act), &steps);
  if (check_steps != nullptr) *check_steps = steps;
  return ok;
}

PourResult SimulatePour(const PourAction& act, const CupContext& cups, const PourOptions& opt) {
  if (const std::string why = CheckContext(cups, opt.particles); !why.empty()) {
    throw std::invalid_argument("kitchen2d: " + why);
  }
  if (!std::isfinite(act.grasp_ratio) || !std::isfinite(act.rel_x) || !std::isfinite(act.rel_y) ||
      !std::isfinite(act.dangle)) {
    throw std::invalid_argument("kitchen2d: non-finite action");
  }
  PourResult res;
  const double dangle = SignedTilt(act);

  // 1. Feasibility first (check_legal runs before any liquid exists in
  // Kitchen2D too; its copy world shares nothing with the main world).
  res.feasible = FeasibleSweep(act, cups, dangle, &res.check_steps);
  if (!res.feasible && !opt.keep_scene) return res;

  // 2. The main world, in Kitchen2D's creation order: kitchen, gripper at (5, 8)
  // open, target cup at (0, 0), source cup at (-15, 0).
  b2World world(b2Vec2(0.0f, static_cast<float>(kGravityY)));
  world.SetAllowSleeping(true);
  // Fast path, "no continuous collision" (docs/kitchen2d.md): Box2D's TOI pass
  // acts only between dynamic and static bodies, here the kitchen. The source
  // cup and fingers never touch it in a feasible pour, the target cup rests on
  // it, and a particle that reaches the table has already missed the target;
  // at <= 17 m/s (0.17 m per step) nothing tunnels through the 1 m table.
  // The pass rescans all ~10k contacts per event: ~20% of a step.
  if (!opt.literal) world.SetContinuousPhysics(false);
  MakeKitchen(&world, false);
  const double open = kOpenWidth + kGripperWidth;
  Gripper g = CreateGripper(&world, {5 - open / 2, 8}, {5 + open / 2, 8}, 0.0, kMotorSpeed);
  const Cup target = MakeCup(&world, {0, 0}, 0, cups.target_width, cups.target_height, false);
  const Cup source = MakeCup(&world, {-15, 0}, 0, cups.source_width, cups.source_height, false);

  // set_grasped + set_position: pure teleports to the start pose, motor closing,
  // velocities zero; no step happens before the pour (pour.py Pour.__call__).
  g.joint->SetMotorSpeed(static_cast<float>(-kMotorSpeed));
  g.held = &source;
  const StartPose s = MakeStartPose(act, cups);
  g.left->SetTransform(ToB2(s.left.x, s.left.y), 0.0f);
  g.right->SetTransform(ToB2(s.right.x, s.right.y), 0.0f);
  source.body->SetTransform(ToB2(s.cup.x, s.cup.y), 0.0f);
  for (b2Body* b : {g.left, g.right, source.body}) {
    b->SetLinearVelocity(b2Vec2(0, 0));
    b->SetAngularVelocity(0);
  }

  std::vector<b2Body*> particles;
  std::vector<b2Vec2> retired_at;
  auto capture = [&] {
    if (opt.keep_scene) CaptureScene(&world, target, source, g, particles, retired_at, &res.scene);
  };
  if (!res.feasible) {
    capture();  // the start pose that collides; Kitchen2D makes no liquid here
    return res;
  }

  // 3. gen_liquid_in_cup (kitchen_stuff.py), from the bottom-left outer corner.
  {
    b2CircleShape circle;
    circle.m_radius = static_cast<float>(kParticleRadius);
    b2FixtureDef fd;
    fd.shape = &circle;
    fd.density = kParticleDensity;
    fd.friction = kParticleFriction;
    b2BodyDef bd;
    bd.type = b2_dynamicBody;
    const V2 corner = {s.cup.x - cups.source_width / 2, s.cup.y};
    particles.reserve(static_cast<size_t>(opt.particles));
    for (const auto& [lx, ly] : LiquidSpawn(cups, opt.particles)) {
      bd.position = ToB2(corner.x + lx, corner.y + ly);
      b2Body* p = world.CreateBody(&bd);
      p->CreateFixture(&fd);
      particles.push_back(p);
    }
    retired_at.assign(particles.size(), b2Vec2(0, 0));
  }

  // compute_post_grasp_mass: M = fingers + cup + the liquid inside the cup;
  // also the stop test over all particles (only consulted inside the loop).
  const double p_range = cups.target_width / 2;
  std::vector<uint8_t> initially_in;
  auto update_mass_and_stopped = [&]() {
    g.ResetMass();
    g.mass += source.body->GetMass();
    bool stopped = true;
    for (b2Body* p : particles) {
      if (p == nullptr) continue;  // retired: on the table (y < 0.1), outside both cups
      const b2Vec2 pos = p->GetPosition();
      if (source.Contains(pos)) g.mass += p->GetMass();
      // |x| (not x - target.x) because the target sits at x = 0 (gripper.py incup).
      if (std::fabs(p->GetLinearVelocity().y) > kStopSpeed && std::fabs(pos.x) < p_range &&
          pos.y >= kStopMinY) {
        stopped = false;
      }
    }
    return stopped;
  };
  update_mass_and_stopped();
  initially_in.resize(particles.size());
  for (size_t i = 0; i < particles.size(); ++i) {
    initially_in[i] = source.Contains(particles[i]->GetPosition()) ? 1 : 0;
    res.n_particles += initially_in[i];
  }
  // (close(timeout=0.1) and check_grasp are no-ops here, docs/kitchen2d.md;
  // find_path returns at once because the pose error is 0 < ACC_THRES.)
  static_assert(kAccThres > 0, "find_path is a no-op only because the start pose is exact");

  // Fast path, "retire settled particles" (docs/kitchen2d.md): a particle lying on
  // the table (centre below the stop test's 0.1 m, so the stop test ignores it
  // anyway), not moving up, outside the upright target's outer walls by a margin
  // and outside the source cup can never end inside the target: it leaves the solver.
  int64_t live = static_cast<int64_t>(particles.size());
  auto retire_settled = [&]() {
    const double ta = target.body->GetAngle();
    if (std::fabs(ta) > kUprightTolerance) return;  // knocked target: keep everything
    const double tx = target.body->GetPosition().x;
    const double half = cups.target_width / 2 + kRetireMargin;
    for (size_t i = 0; i < particles.size(); ++i) {
      b2Body* p = particles[i];
      if (p == nullptr) continue;
      const b2Vec2 pos = p->GetPosition();
      if (pos.y >= kRetireMaxY || p->GetLinearVelocity().y > kStopSpeed) continue;
      if (std::fabs(double(pos.x) - tx) <= half || source.Contains(pos)) continue;
      retired_at[i] = pos;
      world.DestroyBody(p);
      particles[i] = nullptr;
      --live;
      ++res.retired;
    }
  };
  // Every particle settled outside: nothing can enter the target any more.
  auto all_settled = [&]() { return live == 0; };
  std::function<bool()> fast_after_step;
  if (!opt.literal) {
    fast_after_step = [&]() {
      retire_settled();
      return all_settled();
    };
  }

  // 4. The pour loop: one rotation call to the tilt at 0.1 rad/s, then holds,
  // until the stop test holds or 30 s (counted from the start, rotation included).
  const V2 dpos = {act.rel_x, act.rel_y};
  bool stopped = false;
  int64_t t = 0;
  bool settled = false;
  while (!stopped && double(t) * kDt < kPourMaxTime) {
    const int64_t n =
        LowLevelControl(&world, g, dpos, dangle, kPourSpeed, fast_after_step, &settled);
    if (t == 0) res.rotation_steps = n;
    t += n;
    stopped = update_mass_and_stopped();
    if (settled) {
      res.stopped_early = true;
      break;
    }
  }
  res.pour_steps = t;
  res.final_angle = g.Angle();

  // 5. Score before the return rotation: initial particles now inside the target.
  int64_t inside = 0;
  for (size_t i = 0; i < particles.size(); ++i) {
    if (initially_in[i] && particles[i] != nullptr && target.Contains(particles[i]->GetPosition()))
      ++inside;
  }
  res.fraction = res.n_particles > 0 ? double(inside) / double(res.n_particles) : 0.0;
  res.reward = PourReward(res.fraction);

  // 6. The return rotation cannot change the score; only the literal port runs it.
  if (opt.literal) res.return_steps = LowLevelControl(&world, g, dpos, 0.0, kReturnSpeed, nullptr);
  capture();
  return res;
}

}  // namespace ivpost::envs::kitchen2d
