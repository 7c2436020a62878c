// Kitchen2D pouring: the reward curve, exact -1 for infeasible poses and
// sweeps, rel_x = 0 means no tilt, the spawn lattice, one of Kitchen2D's
// recorded successes against a clearly bad pour, the Simulator contract
// (NaN rows, shapes) and determinism across worker counts. Feasible pours cost
// ~2-4 s each here; each test stays under ~10 s.
#include <ATen/ATen.h>
#include <gtest/gtest.h>

#include <cmath>
#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <string>
#include <vector>

#include "ivpost/envs/kitchen2d/kitchen2d_simulator.h"
#include "ivpost/envs/kitchen2d/pour.h"
#include "ivpost/envs/kitchen2d/snapshot.h"
#include "ivpost/envs/registry.h"

namespace ivpost::envs {
namespace {

namespace k2d = kitchen2d;
constexpr double kPi = 3.14159265358979323846;

// Kitchen2D's recorded success with the stored context (Kitchen2D data/pour_gp_lse_0.pk).
const k2d::PourAction kRecordedSuccess{0.306, 3.70, 9.01, 1.596};
// Far left of the target and tilted almost upside down: all liquid on the table.
const k2d::PourAction kBadPour{0.5, -9.0, 9.0, 3.0};
// The source cup overlaps the target cup at the start (x = 0, bottom at y ~ 1.7 < 4.06).
const k2d::PourAction kOverlapsTarget{0.5, 0.0, 5.0, 2.0};
// Starts clear, but the sweep to 3.1 rad hits the target (200 steps into the check).
const k2d::PourAction kSweepHitsTarget{0.0, 4.0, 7.0, 3.1};
// The cup bottom would be below the table top (rel_y 1, gripped at the top).
const k2d::PourAction kBelowTable{1.0, -6.0, 1.0, 2.0};

at::Tensor Theta(const std::vector<k2d::PourAction>& rows) {
  at::Tensor t = at::empty({static_cast<int64_t>(rows.size()), 4}, at::kFloat);
  for (size_t i = 0; i < rows.size(); ++i) {
    t[i][0] = rows[i].grasp_ratio;
    t[i][1] = rows[i].rel_x;
    t[i][2] = rows[i].rel_y;
    t[i][3] = rows[i].dangle;
  }
  return t;
}

uint64_t HashRewards(const at::Tensor& x) {
  const at::Tensor c = x.contiguous();
  const auto* p = reinterpret_cast<const unsigned char*>(c.data_ptr<float>());
  uint64_t h = 14695981039346656037ull;  // FNV-1a over the float bytes
  for (int64_t i = 0; i < c.numel() * static_cast<int64_t>(sizeof(float)); ++i)
    h = (h ^ p[i]) * 1099511628211ull;
  return h;
}

TEST(Kitchen2dReward, ValuesAtZeroNinetyFiveAndOne) {
  EXPECT_NEAR(k2d::PourReward(0.0), std::exp(-19.0) - 1.0, 1e-15);  // -0.9999999944
  EXPECT_GT(k2d::PourReward(0.0), -1.0);  // never -1: that is reserved for infeasible
  EXPECT_NEAR(k2d::PourReward(0.95), 0.0, 1e-12);
  EXPECT_NEAR(k2d::PourReward(1.0), std::exp(1.0) - 1.0, 1e-12);   // 1.71828
  EXPECT_NEAR(k2d::PourReward(0.9), std::exp(-1.0) - 1.0, 1e-12);  // -0.632
}

TEST(Kitchen2dFeasibility, InfeasiblePosesReturnExactlyMinusOne) {
  const k2d::CupContext cups;
  int64_t steps = 0;
  EXPECT_FALSE(k2d::PourFeasible(kOverlapsTarget, cups, &steps));
  EXPECT_EQ(steps, 1);  // the start pose already touches: the first step's contacts
  EXPECT_FALSE(k2d::PourFeasible(kBelowTable, cups, &steps));
  EXPECT_EQ(steps, 1);
  EXPECT_FALSE(k2d::PourFeasible(kSweepHitsTarget, cups, &steps));
  EXPECT_GT(steps, 1);  // a collision during the rotation sweep

  for (const auto& a : {kOverlapsTarget, kBelowTable, kSweepHitsTarget}) {
    for (bool literal : {false, true}) {
      k2d::PourOptions opt;
      opt.literal = literal;
      const k2d::PourResult r = k2d::SimulatePour(a, cups, opt);
      EXPECT_FALSE(r.feasible);
      EXPECT_EQ(r.reward, -1.0);
      EXPECT_EQ(r.pour_steps, 0);  // no liquid, no pour
    }
  }
  // Through the Simulator: exactly -1.0f in the output.
  Kitchen2dPourSimulator sim(Kitchen2dSpec{}, 1, 4);
  const at::Tensor x =
      sim.simulate(Theta({kOverlapsTarget, kSweepHitsTarget}), inference::BatchInfo{});
  ASSERT_EQ(x.sizes(), (at::IntArrayRef{2, 1}));
  EXPECT_EQ(x[0][0].item<float>(), -1.0f);
  EXPECT_EQ(x[1][0].item<float>(), -1.0f);
}

TEST(Kitchen2dFeasibility, RelXZeroMeansNoTilt) {
  EXPECT_EQ(k2d::SignedTilt({0.3, 0.0, 9.0, 2.5}), 0.0);
  EXPECT_EQ(k2d::SignedTilt({0.3, 1.0, 9.0, 2.5}), 2.5);    // right of the target: CCW
  EXPECT_EQ(k2d::SignedTilt({0.3, -1.0, 9.0, 2.5}), -2.5);  // left: CW
  // The check sweep of a zero tilt is the minimal 2-step move.
  int64_t steps = 0;
  const k2d::PourAction above{0.0, 0.0, 10.0, kPi};  // held right above the target, bottom at 8.95
  ASSERT_TRUE(k2d::PourFeasible(above, k2d::CupContext{}, &steps));
  EXPECT_EQ(steps, 2);
  // The pour itself: nothing tilts, nothing is poured.
  const k2d::PourResult r = k2d::SimulatePour(above, k2d::CupContext{});
  ASSERT_TRUE(r.feasible);
  EXPECT_EQ(r.rotation_steps, 2);
  EXPECT_NEAR(r.final_angle, 0.0, 0.02);
  EXPECT_EQ(r.fraction, 0.0);
}

TEST(Kitchen2dLiquid, FiveHundredParticlesSpawnInsideTheSourceCup) {
  const k2d::CupContext cups;
  const auto spawn = k2d::LiquidSpawn(cups);
  ASSERT_EQ(spawn.size(), 500u);
  const double r = 0.05, d = 0.5, w = cups.source_width, h = cups.source_height;
  for (const auto& [x, y] : spawn) {
    // Above the bottom, right of the left wall; at most one radius into the right
    // wall (docs/kitchen2d.md: Box2D pushes those out), below the rim.
    EXPECT_GE(x, d + r - 1e-12);
    EXPECT_LE(x, w - d + r + 1e-12);
    EXPECT_GE(y, d + r - 1e-12);
    EXPECT_LT(y + r, h);
  }
  // The slanted Python-2 lattice: the top centre is at 0.55 + 4.99 / (w - 1).
  EXPECT_NEAR(spawn.back().second, 0.55 + 4.99 / (w - 1), 1e-9);
  // Kitchen2D's fit check refuses a 3 m source cup (500 is not > 500).
  k2d::CupContext narrow;
  narrow.source_width = 3.0;
  EXPECT_NE(k2d::CheckContext(narrow), "");
  EXPECT_THROW(k2d::SimulatePour(kRecordedSuccess, narrow), std::invalid_argument);
  EXPECT_EQ(k2d::CheckContext(cups), "");
}

TEST(Kitchen2dPour, RecordedSuccessPoursMostLiquidIntoTheTarget) {
  const k2d::PourResult r = k2d::SimulatePour(kRecordedSuccess, k2d::CupContext{});
  ASSERT_TRUE(r.feasible);
  EXPECT_EQ(r.n_particles, 500);  // every spawned particle starts inside the source cup
  EXPECT_GE(r.fraction, 0.9);
  EXPECT_GT(r.reward, k2d::PourReward(0.9));
  EXPECT_NEAR(r.final_angle, 1.596, 0.05);  // rel_x > 0: tilted CCW, towards the target
  EXPECT_EQ(r.return_steps, 0);             // the fast path skips the return rotation
}

TEST(Kitchen2dPour, ClearlyBadPourMissesTheTarget) {
  const k2d::PourResult r = k2d::SimulatePour(kBadPour, k2d::CupContext{});
  ASSERT_TRUE(r.feasible);
  EXPECT_LT(r.fraction, 0.1);
  EXPECT_LT(r.reward, -0.99);
  EXPECT_GT(r.reward,
            -1.0);  // feasible: not the infeasible -1 (in double; float32 rounds it to -1)
  EXPECT_LT(r.final_angle, -1.0);  // rel_x < 0: clockwise
  // Every particle ended on the table outside the target, so the fast path
  // stopped before the rotation's end (docs/kitchen2d.md, "settled stop").
  EXPECT_TRUE(r.stopped_early);
  EXPECT_EQ(r.retired, 500);
}

TEST(Kitchen2dSimulator, SameRewardsWithOneAndTwoWorkers) {
  // Two feasible pours that miss (cheap: their liquid is retired early) among
  // infeasible ones; the hash of the final rewards must not change with the
  // worker count or the batch split.
  const std::vector<k2d::PourAction> rows = {kOverlapsTarget,  kBadPour,
                                             kSweepHitsTarget, {0.124, -6.63, 4.30, 2.091},
                                             kBelowTable,      kOverlapsTarget};
  Kitchen2dPourSimulator one(Kitchen2dSpec{}, 1, 4), two(Kitchen2dSpec{}, 2, 4);
  const at::Tensor x1 = one.simulate(Theta(rows), inference::BatchInfo{7, 0, 0});
  const at::Tensor x2 = two.simulate(Theta(rows), inference::BatchInfo{7, 0, 0});
  EXPECT_EQ(HashRewards(x1), HashRewards(x2));
  EXPECT_TRUE(at::equal(x1, x2));
  // x = 0 gives exp(-19) - 1, which float32 rounds to -1 like an infeasible row:
  // check feasibility on the per-row results.
  EXPECT_TRUE(one.last_results()[1].feasible);
  EXPECT_TRUE(one.last_results()[3].feasible);
  EXPECT_FALSE(one.last_results()[0].feasible);
  EXPECT_EQ(x1[0][0].item<float>(), -1.0f);
  // The per-pour diagnostics agree too (same steps, same particles retired).
  for (size_t i = 0; i < rows.size(); ++i) {
    EXPECT_EQ(one.last_results()[i].pour_steps, two.last_results()[i].pour_steps);
    EXPECT_EQ(one.last_results()[i].retired, two.last_results()[i].retired);
  }
}

TEST(Kitchen2dSimulator, NonFiniteRowIsNaNAndShapesAreChecked) {
  Kitchen2dPourSimulator sim(Kitchen2dSpec{}, 2, 4);
  at::Tensor theta = Theta({kOverlapsTarget, kOverlapsTarget});
  theta[1][2] = std::numeric_limits<float>::quiet_NaN();
  const at::Tensor x = sim.simulate(theta, inference::BatchInfo{});
  EXPECT_EQ(x[0][0].item<float>(), -1.0f);
  EXPECT_TRUE(std::isnan(x[1][0].item<float>()));
  EXPECT_THROW(sim.simulate(at::zeros({2, 3}), inference::BatchInfo{}), std::invalid_argument);
  EXPECT_THROW(Kitchen2dPourSimulator(Kitchen2dSpec{}, 1, 3), std::invalid_argument);
  Kitchen2dSpec bad;
  bad.source_width = 3.0;
  EXPECT_THROW(Kitchen2dPourSimulator(bad, 1, 4), std::invalid_argument);
}

TEST(Kitchen2dSimulator, RegisteredAndWritesASnapshot) {
  SimulatorSpec spec;
  spec.type = "kitchen2d_pour";
  EXPECT_EQ(SimulatorOutputDim(spec, 4), 1);
  const std::string png =
      (std::filesystem::temp_directory_path() / "ivpost_test_kitchen2d.png").string();
  std::filesystem::remove(png);
  spec.mutable_options<Kitchen2dSpec>().snapshot_png = png;
  spec.mutable_options<Kitchen2dSpec>().snapshot_row =
      11;  // global row 11 = local row 1 of a batch starting at row 10
  auto sim = MakeSimulator(spec, 4, ".");
  EXPECT_EQ(sim->name(), "kitchen2d_pour");
  sim->simulate(Theta({kOverlapsTarget, kSweepHitsTarget}), inference::BatchInfo{1, 0, 10});
  std::ifstream in(png, std::ios::binary);
  ASSERT_TRUE(in.good());
  const std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  ASSERT_GT(bytes.size(), 100u);
  EXPECT_EQ(bytes.substr(0, 8), std::string("\x89PNG\r\n\x1a\n", 8));
  EXPECT_EQ(bytes.substr(12, 4), "IHDR");
  std::filesystem::remove(png);
}

TEST(Kitchen2dSnapshot, EncodesAValidPngHeader) {
  const std::vector<unsigned char> rgb(3 * 4 * 2, 128);
  const std::string png = k2d::EncodePng(rgb, 4, 2);
  EXPECT_EQ(png.substr(0, 8), std::string("\x89PNG\r\n\x1a\n", 8));
  EXPECT_EQ(png.substr(png.size() - 8, 4), "IEND");
  EXPECT_THROW(k2d::EncodePng(rgb, 5, 2), std::invalid_argument);
}

}  // namespace
}  // namespace ivpost::envs
