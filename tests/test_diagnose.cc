// `ivpost diagnose` (experiment/diagnose.h): the Kolmogorov p-value against
// scipy, SBC and success calibration on a toy whose posterior is known
// exactly, and the command line's outputs and errors.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "ivpost/experiment/diagnose.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/util/random.h"
#include "test_support.h"

namespace {

namespace fs = std::filesystem;
using ivpost::experiment::Diagnose;
using ivpost::experiment::DiagnoseOptions;
using ivpost::experiment::Diagnostics;
using ivpost::experiment::KolmogorovSurvival;
using ivpost::experiment::KsUniform;

TEST(Kolmogorov, SurvivalMatchesScipy) {
  // scipy.special.kolmogorov(t) (= scipy.stats.kstwobign.sf(t)), scipy 1.x.
  const std::vector<std::pair<double, double>> ref = {
      {0.3, 0.9999906941986655},     {0.5, 0.9639452436648751},    {0.8, 0.5441424115741981},
      {1.0, 0.26999967167735456},    {1.2, 0.11224966667072497},   {1.36, 0.049485876755377876},
      {1.628, 0.009975522431181053}, {2.0, 0.0006709252557796953}, {3.0, 3.045995948942526e-08}};
  for (const auto& [t, p] : ref) EXPECT_NEAR(KolmogorovSurvival(t), p, 1e-12 + 1e-9 * p) << t;
  EXPECT_EQ(KolmogorovSurvival(0.0), 1.0);
  EXPECT_EQ(KolmogorovSurvival(-1.0), 1.0);
}

TEST(Kolmogorov, FiniteSampleMatchesExactDistribution) {
  // scipy.stats.kstwo.sf(D, n), the exact distribution of D_n; Stephens'
  // correction of the limiting law is within 0.005 of it at these n.
  const std::vector<std::tuple<double, int, double>> ref = {{0.1, 100, 0.2526927570063874},
                                                            {0.05, 500, 0.15866260223815365},
                                                            {0.2, 30, 0.15796916101547398},
                                                            {0.03, 1000, 0.3226902143914636}};
  for (const auto& [d, n, p] : ref) {
    const double sn = std::sqrt(static_cast<double>(n));
    EXPECT_NEAR(KolmogorovSurvival((sn + 0.12 + 0.11 / sn) * d), p, 0.005) << d << " " << n;
  }
  // D of a known sample: {0.5} is 0.5 away from F at both ends; a grid of
  // midpoints (i + 0.5) / n is 0.5 / n away.
  EXPECT_DOUBLE_EQ(KsUniform({0.5}).statistic, 0.5);
  std::vector<double> grid;
  for (int i = 0; i < 200; ++i) grid.push_back((i + 0.5) / 200);
  EXPECT_NEAR(KsUniform(grid).statistic, 0.5 / 200, 1e-12);
  EXPECT_GT(KsUniform(grid).p_value, 0.999);
  std::vector<double> squeezed;  // everything in [0, 0.5): D = 0.5
  for (int i = 0; i < 200; ++i) squeezed.push_back((i + 0.5) / 400);
  EXPECT_LT(KsUniform(squeezed).p_value, 1e-10);
  EXPECT_THROW(KsUniform({}), std::invalid_argument);
}

// A toy with an exactly known posterior: theta ~ U([-3, 3]^2), success (x = 1)
// with probability g(theta) = exp(-|theta - mu|^2 / (2 s^2)), else x = 0. Then
// p(theta | success) is N(mu, s^2 I) restricted to the box and
// P0 = 2 pi s^2 m / 36, m the Gaussian's mass inside the box.
constexpr double kMu[2] = {0.3, -0.2};
constexpr double kS = 0.8;

class GaussianSuccess : public ivpost::inference::Simulator {
 public:
  at::Tensor simulate(const at::Tensor& theta, const ivpost::inference::BatchInfo& batch) override {
    const at::Tensor t = theta.to(at::kDouble).contiguous();
    at::Tensor x = at::zeros({t.size(0), 1}, at::kFloat);
    for (int64_t i = 0; i < t.size(0); ++i) {
      const double a = t[i][0].item<double>() - kMu[0], b = t[i][1].item<double>() - kMu[1];
      const double g = std::exp(-(a * a + b * b) / (2 * kS * kS));
      const double u =
          ivpost::util::CounterUniform(batch.seed, static_cast<uint64_t>(batch.first_row + i));
      x[i][0] = u < g ? 1.0f : 0.0f;
    }
    return x;
  }
  int64_t output_dim() const override { return 1; }
  std::string name() const override { return "gaussian_success"; }
};

double BoxMass(double mu, double s) {  // N(mu, s^2) mass in [-3, 3]
  return 0.5 *
         (std::erf((3 - mu) / (s * std::sqrt(2.0))) - std::erf((-3 - mu) / (s * std::sqrt(2.0))));
}

// A certificate whose flow is exactly N(mean, std^2 I): every MADE weight zero,
// so each of the T affine steps scales by softplus(0) + 1e-3 (flows/maf.h), and
// the z-score statistics set to mean and std * (log 2 + 1e-3)^T.
ivpost::inference::Certificate GaussianCertificate(double shift, double std, double p0_factor) {
  using namespace ivpost::inference;  // NOLINT: a test helper
  Certificate c;
  c.space = ParameterSpace({"a", "b"}, {-3.0, -3.0}, {3.0, 3.0});
  const int64_t transforms = 2;
  c.flow_options = ivpost::flows::MafOptions(2, 1).hidden(8).transforms(transforms).seed(3);
  c.flow = ivpost::flows::Maf(c.flow_options);
  {
    torch::NoGradGuard no_grad;
    for (auto& p : c.flow->parameters()) p.zero_();
  }
  const double scale = std::pow(std::log(2.0) + 1e-3, transforms);
  const double half = std * scale / std::sqrt(2.0);  // two rows mean +- half: unbiased std
  const at::Tensor theta =
      at::tensor({kMu[0] + shift - half, kMu[1] - half, kMu[0] + shift + half, kMu[1] + half},
                 at::kFloat)
          .reshape({2, 2});
  c.flow->FitStandardization(theta, at::tensor({0.0f, 2.0f}).reshape({2, 1}));
  c.condition = {0.5};
  c.context_names = {"reward"};
  const double p0 = 2 * M_PI * kS * kS * BoxMass(kMu[0], kS) * BoxMass(kMu[1], kS) / 36.0;
  c.calibration.prior_success_rate = p0 * p0_factor;
  c.calibration.prior_simulations = 1000;
  return c;
}

DiagnoseOptions SbcOnly(int64_t simulate) {
  DiagnoseOptions o;
  o.simulate = simulate;
  o.calibration = false;
  return o;
}

TEST(Diagnose, ToyCertificateIsTheGaussianItClaims) {
  const auto c = GaussianCertificate(0.0, kS, 1.0);
  const at::Tensor s =
      c.flow->Sample(20000, c.condition_tensor(), at::detail::createCPUGenerator(5));
  EXPECT_NEAR(s.select(1, 0).mean().item<double>(), kMu[0], 0.03);
  EXPECT_NEAR(s.select(1, 1).std().item<double>(), kS, 0.03);
}

TEST(Diagnose, SbcPassesForTheExactPosterior) {
  GaussianSuccess sim;
  const Diagnostics d =
      Diagnose(GaussianCertificate(0.0, kS, 1.0), at::Tensor(), at::Tensor(), &sim, SbcOnly(3000));
  ASSERT_TRUE(d.sbc.ran);
  EXPECT_GT(d.sbc.fresh_successes, 300);  // P0 ~ 0.11
  for (const auto& r : d.sbc.dims) EXPECT_GT(r.ks.p_value, 0.01) << r.name;
  EXPECT_GT(d.sbc.coverage.ks.p_value, 0.01);
  EXPECT_TRUE(d.sbc.pass);
  for (size_t i = 0; i < d.sbc.levels.size(); ++i) {
    EXPECT_NEAR(d.sbc.empirical[i], d.sbc.levels[i], 0.08) << d.sbc.levels[i];
  }
  EXPECT_FALSE(d.calibration.ran);
}

TEST(Diagnose, HeldOutLikelihoodIsTheLogScoreOfFreshSuccesses) {
  GaussianSuccess sim;
  const auto exact = GaussianCertificate(0.0, kS, 1.0);
  const Diagnostics d = Diagnose(exact, at::Tensor(), at::Tensor(), &sim, SbcOnly(3000));
  ASSERT_TRUE(d.heldout.ran);
  EXPECT_EQ(d.heldout.draws, d.sbc.fresh_successes);
  // Under the exact posterior N(mu, s^2 I) (its box mass ~1) the expected log
  // density is minus its entropy: -(log(2 pi s^2) + 1) in 2-D.
  const double minus_entropy = -(std::log(2 * M_PI * kS * kS) + 1.0);
  EXPECT_NEAR(d.heldout.mean, minus_entropy, 4 * d.heldout.standard_error);
  EXPECT_GT(d.heldout.standard_error, 0.0);
  EXPECT_LT(d.heldout.standard_error, 0.1);
  // Any other density scores lower on the same draws (Gibbs' inequality).
  for (const auto& [shift, std] : {std::pair{0.5 * kS, kS}, {0.0, 0.5 * kS}, {0.0, 2.0 * kS}}) {
    const Diagnostics other = Diagnose(GaussianCertificate(shift, std, 1.0), at::Tensor(),
                                       at::Tensor(), &sim, SbcOnly(3000));
    EXPECT_EQ(other.heldout.draws, d.heldout.draws);  // the same fresh draws
    EXPECT_LT(other.heldout.mean, d.heldout.mean - 0.1) << shift << " " << std;
  }
  // Round-0 draws were training data: they do not count.
  const Diagnostics round0_only =
      Diagnose(exact, at::zeros({4, 2}), at::ones({4, 1}), &sim, SbcOnly(0));
  EXPECT_FALSE(round0_only.heldout.ran);
  EXPECT_TRUE(DiagnosticsJson(d).at("heldout_log_likelihood").at("ran").get<bool>());
}

TEST(Diagnose, SbcFailsForShiftedAndOverNarrowPosteriors) {
  GaussianSuccess sim;
  const Diagnostics shifted = Diagnose(GaussianCertificate(0.5 * kS, kS, 1.0), at::Tensor(),
                                       at::Tensor(), &sim, SbcOnly(3000));
  EXPECT_FALSE(shifted.sbc.pass);
  EXPECT_LT(shifted.sbc.dims[0].ks.p_value, 0.01);  // the shifted coordinate
  const Diagnostics narrow = Diagnose(GaussianCertificate(0.0, 0.5 * kS, 1.0), at::Tensor(),
                                      at::Tensor(), &sim, SbcOnly(3000));
  EXPECT_FALSE(narrow.sbc.pass);
  EXPECT_LT(narrow.sbc.coverage.ks.p_value, 0.01);
  // Over-confident: the 50% HPD region holds far fewer than half of the truths.
  EXPECT_LT(narrow.sbc.empirical[10], 0.35);
}

TEST(Diagnose, SuccessCalibrationOfCalibratedAndMiscalibratedToys) {
  GaussianSuccess sim;
  DiagnoseOptions o;
  const Diagnostics good =
      Diagnose(GaussianCertificate(0.0, kS, 1.0), at::Tensor(), at::Tensor(), &sim, o);
  ASSERT_TRUE(good.calibration.ran);
  EXPECT_EQ(good.calibration.all.rollouts, 2000);
  EXPECT_LE(good.calibration.all.ece, 0.05);
  EXPECT_TRUE(good.calibration.pass);
  // Calibrated: its ECE is what sampling noise gives; the bold one's is far above.
  EXPECT_GT(good.calibration.all.ece_noise_mean, 0.005);
  EXPECT_LT(good.calibration.all.ece, good.calibration.all.ece_noise_q95);
  EXPECT_NEAR(good.calibration.prior.mean_predicted, good.calibration.prior.observed, 0.03);
  EXPECT_EQ(good.calibration.clipped, 0);
  int64_t by_faces = 0;
  for (const auto& f : good.calibration.faces) by_faces += f.rollouts;
  EXPECT_EQ(by_faces, 2000);
  // Twice the true P0: every claim doubles (clipped at 1).
  const Diagnostics bold =
      Diagnose(GaussianCertificate(0.0, kS, 2.0), at::Tensor(), at::Tensor(), &sim, o);
  EXPECT_GT(bold.calibration.all.ece, 0.1);
  EXPECT_FALSE(bold.calibration.pass);
  EXPECT_GT(bold.calibration.all.brier, good.calibration.all.brier);
  EXPECT_GT(bold.calibration.clipped, 0);
  EXPECT_GT(bold.calibration.all.ece, 2 * bold.calibration.all.ece_noise_q95);
  // The same fresh draws whatever the certificate claims: same prior outcomes.
  EXPECT_EQ(bold.calibration.prior.observed, good.calibration.prior.observed);
}

// P0 = 0 (no prior draw reached r*): every claim would be 0 and every outcome
// a failure, a "pass" that says nothing; the calibration is not run, and
// nothing is simulated for it.
TEST(Diagnose, NoCalibrationWhenNoPriorDrawReachedRStar) {
  GaussianSuccess sim;
  auto c = GaussianCertificate(0.0, kS, 1.0);
  c.calibration.prior_success_rate = 0.0;
  const Diagnostics d = Diagnose(c, at::Tensor(), at::Tensor(), &sim, DiagnoseOptions{});
  EXPECT_FALSE(d.calibration.ran);
  EXPECT_FALSE(d.calibration.pass);
  EXPECT_NE(d.calibration.note.find("P0 = 0"), std::string::npos) << d.calibration.note;
  EXPECT_EQ(d.calibration.all.rollouts, 0);
}

TEST(Diagnose, Round0DrawsAreUsedAndCounted) {
  GaussianSuccess sim;
  const auto c = GaussianCertificate(0.0, kS, 1.0);
  const at::Tensor theta = at::rand({400, 2}, at::kDouble) * 6 - 3;
  ivpost::inference::BatchInfo batch;
  batch.seed = 9;
  const at::Tensor x = sim.simulate(theta.to(at::kFloat), batch);
  DiagnoseOptions o = SbcOnly(0);
  const Diagnostics d = Diagnose(c, theta, x, nullptr, o);
  ASSERT_TRUE(d.sbc.ran);
  EXPECT_EQ(d.sbc.round0_draws, 400);
  EXPECT_EQ(d.sbc.round0_successes, x.sum().item<double>());
  EXPECT_EQ(d.sbc.fresh_draws, 0);
  EXPECT_EQ(d.sbc.coverage.histogram.size(), 10u);
}

TEST(Diagnose, RunWithTheCallersSimulatorWritesFilesAndScalars) {
  // As `ivpost run` would call it: the run directory and the run's simulator.
  const fs::path dir = ivpost::testing::TempDir("diagnose", "caller");
  ivpost::inference::SaveCertificate(GaussianCertificate(0.0, kS, 1.0),
                                     (dir / "certificate.pt").string());
  GaussianSuccess sim;
  DiagnoseOptions o;
  o.simulate = 1000;
  const auto files = ivpost::experiment::DiagnoseRun(dir.string(), o, &sim);
  EXPECT_TRUE(fs::exists(files.markdown));
  EXPECT_TRUE(fs::exists(files.json));
  auto scalar = [&](const std::string& name) {
    for (const auto& [k, v] : files.scalars) {
      if (k == name) return v;
    }
    ADD_FAILURE() << "no scalar " << name;
    return std::nan("");
  };
  EXPECT_GT(scalar("sbc/ks_p_a"), 0.0);
  EXPECT_GT(scalar("sbc/ks_p_log_prob"), 0.0);
  EXPECT_LE(scalar("calibration/ece"), 0.05);
  EXPECT_EQ(scalar("calibration/pass"), 1.0);
  if (ivpost::testing::PythonHasTorch()) {
    EXPECT_EQ(files.images.size(), 3u) << files.plot_warning;
    EXPECT_TRUE(fs::exists(dir / "plots" / "diagnostics_reliability.png"));
  }
}

// ---- the command line ------------------------------------------------------

constexpr const char* kSpec = R"(name: diag
seed: 1
parameters:
  - {name: a, low: -3.0, high: 3.0}
  - {name: b, low: -3.0, high: 3.0}
simulator:
  type: linear_gaussian
  linear_gaussian: {matrix: [[1.0, 0.0], [0.0, 1.0]], noise_std: 0.3}
inference:
  rounds: 1
  simulations_per_round: 100
  condition: {value: [0.0, 0.0]}
)";

// A run-like folder: spec.yaml, certificate.pt (context of 2) and round_0.
fs::path MakeRunDir(const std::string& name) {
  const fs::path dir = ivpost::testing::TempDir("diagnose", name);
  std::ofstream(dir / "spec.yaml") << kSpec;
  auto c = GaussianCertificate(0.0, 1.0, 1.0);
  c.flow_options = ivpost::flows::MafOptions(2, 2).hidden(8).transforms(2).seed(3);
  c.flow = ivpost::flows::Maf(c.flow_options);
  c.flow->FitStandardization(at::randn({20, 2}), at::randn({20, 2}));
  c.condition = {0.0, 0.0};
  c.context_names = {"x0", "x1"};
  c.calibration.prior_success_rate = 0.25;
  ivpost::inference::SaveCertificate(c, (dir / "certificate.pt").string());
  fs::create_directories(dir / "round_0");
  std::ofstream csv(dir / "round_0" / "simulations.csv");
  csv << "a,b,x0,x1\n";
  for (int i = 0; i < 60; ++i) {
    const double a = -3 + 6 * ivpost::util::CounterUniform(1, 2 * i);
    const double b = -3 + 6 * ivpost::util::CounterUniform(1, 2 * i + 1);
    csv << a << "," << b << "," << a + 0.1 << "," << b - 0.1 << "\n";
  }
  return dir;
}

std::string Ivpost(const std::string& args) { return std::string(IVPOST_BINARY) + " " + args; }

TEST(DiagnoseCli, RunDirectoryWritesMarkdownJsonAndPlots) {
  const fs::path dir = MakeRunDir("run");
  const fs::path out = dir / "out";
  const bool plot = ivpost::testing::PythonHasTorch();  // Debian's Python (with matplotlib)
  const auto r = ivpost::testing::Shell(
      Ivpost("diagnose " + dir.string() + " --out " + out.string() +
             " --prior-rollouts 40 --cert-rollouts 40 --samples 20 --simulate 30 --json" +
             (plot ? "" : " --no-plot")));
  ASSERT_EQ(r.code, 0) << r.out;
  ASSERT_TRUE(fs::exists(out / "diagnostics.md"));
  ASSERT_TRUE(fs::exists(out / "diagnostics.json"));
  const auto j = nlohmann::json::parse(ivpost::testing::ReadFile(out / "diagnostics.json"));
  EXPECT_TRUE(j["sbc"]["ran"].get<bool>());
  EXPECT_EQ(j["sbc"]["round0_draws"].get<int>(), 60);
  EXPECT_EQ(j["sbc"]["fresh_draws"].get<int>(), 30);
  EXPECT_EQ(j["sbc"]["dimensions"].size(), 2u);
  EXPECT_TRUE(j["calibration"]["ran"].get<bool>());
  EXPECT_EQ(j["calibration"]["all"]["rollouts"].get<int>(), 80);
  EXPECT_EQ(j["calibration"]["all"]["bins"].size(), 10u);
  EXPECT_EQ(j["calibration"]["faces"].size(), 4u);
  // --json prints the same document.
  EXPECT_NE(r.out.find("\"calibration\": {"), std::string::npos);
  const std::string md = ivpost::testing::ReadFile(out / "diagnostics.md");
  EXPECT_NE(md.find("## Simulation-based calibration at r*"), std::string::npos);
  EXPECT_NE(md.find("**SBC: "), std::string::npos);
  EXPECT_NE(md.find("**Calibration: "), std::string::npos);
  if (plot) {
    for (const char* png :
         {"diagnostics_ranks.png", "diagnostics_coverage.png", "diagnostics_reliability.png"}) {
      EXPECT_TRUE(fs::exists(out / "plots" / png)) << png << "\n" << r.out;
    }
  }
  // The same seed gives the same numbers (seconds aside).
  const fs::path again = dir / "again";
  ASSERT_EQ(ivpost::testing::Shell(Ivpost("diagnose " + dir.string() + " --out " + again.string() +
                                          " --prior-rollouts 40 --cert-rollouts 40 --samples 20 "
                                          "--simulate 30 --no-plot --workers 2"))
                .code,
            0);
  auto k = nlohmann::json::parse(ivpost::testing::ReadFile(again / "diagnostics.json"));
  auto jj = j;
  for (auto* v : {&jj, &k}) {
    v->erase("seconds");
    v->erase("simulate_seconds");
  }
  EXPECT_EQ(jj.dump(), k.dump());
}

TEST(DiagnoseCli, BareCertificateAsksForSpecOrRound0Data) {
  const fs::path dir = MakeRunDir("bare");
  const fs::path lone = dir / "lone";
  fs::create_directories(lone);
  fs::copy_file(dir / "certificate.pt", lone / "certificate.pt");
  const std::string cert = (lone / "certificate.pt").string();
  const auto r = ivpost::testing::Shell(Ivpost("diagnose " + cert + " --no-plot"));
  EXPECT_EQ(r.code, 2) << r.out;
  EXPECT_NE(r.out.find("--spec SPEC"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("--prior-data"), std::string::npos) << r.out;
  EXPECT_FALSE(fs::exists(lone / "diagnostics.md"));
  // A spec without --simulate and without calibration leaves nothing to check either.
  const auto none = ivpost::testing::Shell(
      Ivpost("diagnose " + cert + " --spec " + (dir / "spec.yaml").string() + " --no-calibration"));
  EXPECT_EQ(none.code, 2) << none.out;
  // With --spec the calibration runs; SBC is reported as not run.
  const auto spec =
      ivpost::testing::Shell(Ivpost("diagnose " + cert + " --spec " + (dir / "spec.yaml").string() +
                                    " --prior-rollouts 20 --cert-rollouts 20 --no-plot"));
  ASSERT_EQ(spec.code, 0) << spec.out;
  EXPECT_NE(spec.out.find("Not run: no prior draws"), std::string::npos) << spec.out;
  EXPECT_TRUE(fs::exists(lone / "diagnostics.json"));
  // With round-0 data SBC runs without a spec; the calibration is not run.
  const auto data = ivpost::testing::Shell(Ivpost("diagnose " + cert + " --prior-data " +
                                                  (dir / "round_0" / "simulations.csv").string() +
                                                  " --samples 10 --no-plot"));
  ASSERT_EQ(data.code, 0) << data.out;
  EXPECT_NE(data.out.find("Not run: needs a simulator"), std::string::npos) << data.out;
  // A missing spec file is named.
  const auto missing = ivpost::testing::Shell(
      Ivpost("diagnose " + cert + " --spec " + (dir / "nope.yaml").string()));
  EXPECT_EQ(missing.code, 1) << missing.out;
  EXPECT_NE(missing.out.find("nope.yaml: no such spec file"), std::string::npos) << missing.out;
}

}  // namespace

namespace {

TEST(DiagnoseCli, HelpAndBadOptions) {
  const auto help = ivpost::testing::Shell(Ivpost("diagnose --help"));
  EXPECT_EQ(help.code, 0) << help.out;
  for (const char* option : {"--simulate", "--samples", "--prior-rollouts", "--cert-rollouts",
                             "--spec", "--prior-data", "--json", "--out"}) {
    EXPECT_NE(help.out.find(option), std::string::npos) << option << "\n" << help.out;
  }
  const auto top = ivpost::testing::Shell(Ivpost("--help"));
  EXPECT_NE(top.out.find("  diagnose "), std::string::npos) << top.out;
  const auto bad = ivpost::testing::Shell(Ivpost("diagnose x.pt --samples 0"));
  EXPECT_EQ(bad.code, 2) << bad.out;
  const auto missing = ivpost::testing::Shell(Ivpost("diagnose /nonexistent/cert.pt"));
  EXPECT_EQ(missing.code, 1) << missing.out;
  EXPECT_NE(missing.out.find("/nonexistent/cert.pt"), std::string::npos) << missing.out;
}

}  // namespace
