// FetchBox scene helpers (docs/fetchbox.md).
#include "ivpost/envs/fetchbox/fetchbox.h"

#include <mujoco/mujoco.h>

#include <cmath>
#include <cstdio>
#include <stdexcept>

#include "ivpost/util/paths.h"

namespace ivpost::envs::fetchbox {
namespace {

// Column order of ParameterNames(); ThetaMapper indexes by it.
enum Field { kX, kY, kMass, kRadius, kHalfHeight, kSliding, kTorsional, kRolling, kFieldCount };

// Table top extent: table0 pos (1.3, 0.75), half-size (0.25, 0.35) (gym assets/fetch/push.xml).
constexpr double kTableX[2] = {1.05, 1.55};
constexpr double kTableY[2] = {0.40, 1.10};

std::string KnownList() {
  std::string s;
  for (const auto& n : ParameterNames()) s += (s.empty() ? "" : ", ") + n;
  return s;
}

int FieldOf(const std::string& name) {
  const auto& names = ParameterNames();
  for (size_t i = 0; i < names.size(); ++i) {
    if (names[i] == name) return static_cast<int>(i);
  }
  return -1;
}

std::string Num(double v) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%g", v);
  return buf;
}

}  // namespace

std::string DefaultFetchBoxPath() { return util::AssetsDir() + "/fetchbox/fetchbox.xml"; }

const std::vector<std::string>& ParameterNames() {
  static const std::vector<std::string> names = {"x",
                                                 "y",
                                                 "mass",
                                                 "radius",
                                                 "half_height",
                                                 "sliding_friction",
                                                 "torsional_friction",
                                                 "rolling_friction"};
  return names;
}

std::string CheckParameter(const std::string& name, double low, double high) {
  const int f = FieldOf(name);
  if (f < 0) return "unknown fetchbox parameter '" + name + "' (known: " + KnownList() + ")";
  if (f == kX && (low < kTableX[0] || high > kTableX[1])) {
    return "x must lie on the table top (" + Num(kTableX[0]) + " .. " + Num(kTableX[1]) +
           "), got " + Num(low) + " .. " + Num(high);
  }
  if (f == kY && (low < kTableY[0] || high > kTableY[1])) {
    return "y must lie on the table top (" + Num(kTableY[0]) + " .. " + Num(kTableY[1]) +
           "), got " + Num(low) + " .. " + Num(high);
  }
  if (f >= kMass && !(low > 0.0)) {
    return name + " must be > 0 over the whole prior (the puck needs positive values), got low " +
           Num(low);
  }
  return "";
}

std::array<double, 2> PaperRange(const std::string& name) {
  switch (FieldOf(name)) {
    case kX:
      return {1.245, 1.445};  // the start region (ours, docs/fetchbox.md)
    case kY:
      return {0.60, 0.68};
    case kMass:
      return {1.0, 20.0};  // the paper's parameter table (body_mass)
    case kRadius:
      return {0.02, 0.045};  // geom_size[0]
    case kHalfHeight:
      return {0.02, 0.03};  // geom_size[1]
    case kSliding:
    case kTorsional:
    case kRolling:
      return {0.1, 1.0};  // geom_friction[0..2]
    default:
      break;
  }
  throw std::invalid_argument("unknown fetchbox parameter '" + name + "' (known: " + KnownList() +
                              ")");
}

BoxGeometry ReadBox(const mjModel* m, const std::string& path) {
  const int site = mj_name2id(m, mjOBJ_SITE, "fetchbox:inner");
  if (site < 0)
    throw std::runtime_error(path +
                             ": FetchBox needs the site 'fetchbox:inner' (the box's inner volume)");
  if (m->site_type[site] != mjGEOM_BOX)
    throw std::runtime_error(path + ": site 'fetchbox:inner' must be a box");
  if (m->site_bodyid[site] != 0)
    throw std::runtime_error(path + ": site 'fetchbox:inner' must be in the worldbody");
  BoxGeometry box;
  for (int i = 0; i < 3; ++i) {
    box.centre[i] = m->site_pos[3 * site + i];
    box.half[i] = m->site_size[3 * site + i];
  }
  return box;
}

std::array<double, 3> GoalFor(fetch::Task task, const BoxGeometry& box, double height_offset,
                              double pickplace_goal_height) {
  if (task == fetch::Task::kPickAndPlace)
    return {box.centre[0], box.centre[1], box.floor() + pickplace_goal_height};
  return {box.centre[0], box.centre[1], height_offset};
}

bool InsideBox(const BoxGeometry& box, const std::array<double, 3>& p) {
  // Written as "within" so that NaN compares false and counts as outside.
  return std::fabs(p[0] - box.centre[0]) < box.half[0] &&
         std::fabs(p[1] - box.centre[1]) < box.half[1] && p[2] < box.wall_top() &&
         p[2] > box.floor();
}

ThetaMapper::ThetaMapper(const std::vector<std::string>& names, const fetch::PuckParams& defaults,
                         const std::array<double, 2>& default_start)
    : names_(names), defaults_(defaults), default_start_(default_start) {
  for (size_t i = 0; i < names.size(); ++i) {
    const int f = FieldOf(names[i]);
    if (f < 0) {
      throw std::invalid_argument("fetchbox: unknown parameter '" + names[i] +
                                  "' (known: " + KnownList() + ")");
    }
    for (size_t k = 0; k < i; ++k) {
      if (names[k] == names[i])
        throw std::invalid_argument("fetchbox: parameter '" + names[i] + "' given twice");
    }
    field_.push_back(f);
  }
}

void ThetaMapper::Map(const double* row, fetch::PuckParams* puck,
                      std::array<double, 2>* start) const {
  *puck = defaults_;
  *start = default_start_;
  for (size_t i = 0; i < field_.size(); ++i) {
    const double v = row[i];
    switch (field_[i]) {
      case kX:
        (*start)[0] = v;
        break;
      case kY:
        (*start)[1] = v;
        break;
      case kMass:
        puck->mass = v;
        break;
      case kRadius:
        puck->radius = v;
        break;
      case kHalfHeight:
        puck->half_height = v;
        break;
      case kSliding:
        puck->sliding_friction = v;
        break;
      case kTorsional:
        puck->torsional_friction = v;
        break;
      case kRolling:
        puck->rolling_friction = v;
        break;
      default:
        break;
    }
  }
}

}  // namespace ivpost::envs::fetchbox
