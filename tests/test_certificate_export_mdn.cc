// MDN certificates as TorchScript modules (certificate_export.h): log_prob
// equals the native Posterior::LogProb for D = 1, 2, 3 and C = 1, 2, with and
// without box support, inside, outside and on the box; seeded sampling is
// reproducible and draws the native mixture (moments and log score against
// MdnImpl::Sample); the saved file loads in LibTorch and in Python
// (tools/check_certificate.py with /usr/bin/python3) with the same numbers.
#include <gtest/gtest.h>
#include <torch/csrc/jit/serialization/import.h>

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <limits>
#include <string>
#include <vector>

#include "ivpost/inference/apt_trainer.h"
#include "ivpost/inference/certificate_export.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/io/csv.h"
#include "tests/certificate_export_support.h"
#include "tests/test_support.h"

namespace ivpost::inference {
namespace {
namespace fs = std::filesystem;
using export_test::kBoundRows;
using export_test::kInf;
using export_test::kLogProbTolerance;
using export_test::LogProb;
using export_test::RelDiff;
using export_test::TestTheta;

// An MDN certificate with seeded weights moved away from sbi's initialisation
// (so that the components have distinct weights, means and correlations),
// z-scoring fitted to draws over its box.
Certificate MakeMdnCertificate(int64_t d, int64_t c, uint64_t seed, bool box_support) {
  std::vector<std::string> names;
  std::vector<double> low, high;
  for (int64_t i = 0; i < d; ++i) {
    names.push_back("p" + std::to_string(i));
    low.push_back(-1.0 - 0.5 * static_cast<double>(i));
    high.push_back(0.45 + 2.0 * static_cast<double>(i));
  }
  Certificate cert;
  cert.space = ParameterSpace(names, low, high);
  flows::MdnOptions o = flows::MdnOptions(d, c).hidden(16).components(4).seed(seed);
  if (box_support) o.support_low(low).support_high(high);
  flows::Mdn mdn(o);
  InitializeFlowParameters(*flows::Flow(mdn), MakeGenerator(seed, 0, Stream::kInit));
  at::Generator gen = at::detail::createCPUGenerator(seed + 100);
  {
    torch::NoGradGuard no_grad;
    for (auto& p : mdn->parameters()) p.add_(0.4 * at::randn(p.sizes(), gen));
  }
  const at::Tensor lo = cert.space.low_tensor(), hi = cert.space.high_tensor();
  mdn->FitStandardization(lo + at::rand({200, d}, gen) * (hi - lo),
                          0.5 + 2.0 * at::randn({200, c}, gen));
  cert.set_estimator(flows::Flow(mdn));
  for (int64_t j = 0; j < c; ++j) {
    cert.condition.push_back(0.2 + 0.7 * static_cast<double>(j));
    cert.context_names.push_back("x" + std::to_string(j));
  }
  cert.provenance.name = "unit";
  return cert;
}

at::Tensor Sample(torch::jit::Module& m, int64_t n, const at::Tensor& r, int64_t seed) {
  return m.get_method("sample")({n, r, seed}).toTensor();
}

TEST(CertificateExportMdn, LogProbMatchesNativeInsideOutsideAndOnTheBox) {
  double worst = 0;
  for (bool box : {false, true}) {
    for (int64_t d : {1, 2, 3}) {
      for (int64_t c : {1, 2}) {
        SCOPED_TRACE("D = " + std::to_string(d) + ", C = " + std::to_string(c) +
                     (box ? ", box support" : ""));
        const Certificate cert = MakeMdnCertificate(d, c, static_cast<uint64_t>(10 * d + c), box);
        torch::jit::Module m = ExportCertificateModule(cert);
        EXPECT_EQ(m.attr("flow_type").toStringRef(), "mdn");
        EXPECT_EQ(m.attr("components").toInt(), 4);
        EXPECT_EQ(m.attr("transforms").toInt(), 0);
        EXPECT_EQ(m.attr("support").toStringRef(), box ? "box" : "unbounded");
        const Posterior native = cert.MakePosterior();
        at::Generator gen = at::detail::createCPUGenerator(static_cast<uint64_t>(d * 7 + c));
        const at::Tensor theta = TestTheta(cert, gen);
        const int64_t n = theta.size(0);
        const at::Tensor r_star = cert.condition_tensor();
        const at::Tensor per_row = r_star + 0.8 * at::randn({n, c}, gen);
        for (const at::Tensor& r : {r_star, per_row}) {
          const at::Tensor want = native.LogProb(theta, r);
          const at::Tensor got = LogProb(m, theta, r);
          ASSERT_EQ(got.sizes(), (std::vector<int64_t>{n}));
          EXPECT_GT(at::isfinite(want).sum().item<int64_t>(), 200);
          const double rel = RelDiff(got, want);
          EXPECT_LE(rel, kLogProbTolerance);
          worst = std::max(worst, rel);
        }
        const at::Tensor lp = LogProb(m, theta, r_star);
        for (int64_t i = 0; i < d; ++i) {
          const int64_t base = kBoundRows + 4 * i;
          EXPECT_TRUE(std::isfinite(lp[base].item<float>()));
          EXPECT_TRUE(std::isfinite(lp[base + 1].item<float>()));
          EXPECT_EQ(lp[base + 2].item<float>(), -kInf);
          EXPECT_EQ(lp[base + 3].item<float>(), -kInf);
        }
      }
    }
  }
  std::printf("MDN log_prob vs Posterior::LogProb: max rel diff %.3g\n", worst);
}

// The module's draws are the native mixture's: the same mean and covariance
// (within sampling error of 8000 draws each) and the same log score under the
// native density, whose mean over the draws estimates -H(q) either way.
TEST(CertificateExportMdn, SeededSamplingIsReproducibleAndDrawsTheNativeMixture) {
  constexpr int64_t kDraws = 8000;
  for (int64_t d : {1, 3}) {
    for (bool box : {false, true}) {
      SCOPED_TRACE("D = " + std::to_string(d) + (box ? ", box support" : ""));
      const Certificate cert = MakeMdnCertificate(d, 2, static_cast<uint64_t>(40 + d), box);
      torch::jit::Module m = ExportCertificateModule(cert);
      const at::Tensor r = cert.condition_tensor();
      const at::Tensor got = Sample(m, kDraws, r, 7);
      ASSERT_EQ(got.sizes(), (std::vector<int64_t>{kDraws, d}));
      EXPECT_TRUE(at::equal(got, Sample(m, kDraws, r, 7)));
      EXPECT_FALSE(at::equal(got, Sample(m, kDraws, r, 8)));
      EXPECT_TRUE(cert.space.Contains(got).all().item<bool>());
      const Posterior native = cert.MakePosterior();
      const at::Tensor want = native.Sample(kDraws, r, at::detail::createCPUGenerator(9));
      const at::Tensor g = got.to(at::kDouble), w = want.to(at::kDouble);
      const at::Tensor spread = w.std(0);
      // Means within 5 standard errors of their difference.
      const at::Tensor z_mean = (g.mean(0) - w.mean(0)).abs() / (spread * std::sqrt(2.0 / kDraws));
      EXPECT_LT(z_mean.max().item<double>(), 5.0);
      // Standard deviations within 6% (the standard error of a std is ~1% here,
      // more for the mixture's heavier tails).
      EXPECT_LT(((g.std(0) - spread).abs() / spread).max().item<double>(), 0.06);
      if (d > 1) {
        const at::Tensor cg = at::corrcoef(g.t()), cw = at::corrcoef(w.t());
        EXPECT_LT((cg - cw).abs().max().item<double>(), 0.06);
      }
      const at::Tensor score_got = native.LogProb(got, r).to(at::kDouble);
      const at::Tensor score_want = native.LogProb(want, r).to(at::kDouble);
      const double se =
          std::sqrt((score_got.var().item<double>() + score_want.var().item<double>()) /
                    static_cast<double>(kDraws));
      EXPECT_LT(std::abs(score_got.mean().item<double>() - score_want.mean().item<double>()),
                5.0 * se);
    }
  }
}

TEST(CertificateExportMdn, SavedModuleLoadsWithTheSameNumbersAndMetadata) {
  const fs::path dir = testing::TempDir("export_mdn", "save");
  Certificate cert = MakeMdnCertificate(3, 1, 5, true);
  torch::jit::Module m = ExportCertificateModule(cert);
  ExportCertificate(cert, (dir / "mdn.pt").string());
  torch::jit::Module loaded = torch::jit::load((dir / "mdn.pt").string());
  at::Generator gen = at::detail::createCPUGenerator(3);
  const at::Tensor theta = TestTheta(cert, gen);
  const at::Tensor r = cert.condition_tensor();
  EXPECT_TRUE(at::equal(LogProb(loaded, theta, r), LogProb(m, theta, r)));
  EXPECT_TRUE(at::equal(Sample(loaded, 50, r, 3), Sample(m, 50, r, 3)));
  EXPECT_EQ(loaded.attr("features").toInt(), 3);
  EXPECT_EQ(loaded.attr("components").toInt(), 4);
  EXPECT_EQ(loaded.attr("hidden").toInt(), 16);
  EXPECT_EQ(loaded.attr("r_star_acceptance").toDouble(), 1.0);  // box support
  EXPECT_EQ(loaded.parameters().size(), 0u);
  EXPECT_TRUE(at::allclose(
      loaded.get_method("log_prob_normalized")({theta, r, int64_t{500}, int64_t{0}}).toTensor(),
      LogProb(loaded, theta, r)));
  fs::remove_all(dir);
}

// Python (torch.jit.load through tools/check_certificate.py) gives C++'s numbers.
TEST(CertificateExportMdnPython, CheckCertificateMatchesCpp) {
  if (!testing::PythonHasTorch()) GTEST_SKIP() << testing::kPython << " with torch not found";
  const fs::path dir = testing::TempDir("export_mdn", "python");
  const Certificate cert = MakeMdnCertificate(2, 2, 12, true);
  const fs::path path = dir / "mdn.pt";
  ExportCertificate(cert, path.string());
  torch::jit::Module m = torch::jit::load(path.string());
  at::Generator gen = at::detail::createCPUGenerator(8);
  const at::Tensor theta = TestTheta(cert, gen);
  const at::Tensor r = cert.condition_tensor();
  io::WriteCsv((dir / "theta.csv").string(), cert.space.names(), theta);
  char r_text[64];
  std::snprintf(r_text, sizeof(r_text), "%.9g,%.9g", r[0].item<float>(), r[1].item<float>());
  const std::string tool = std::string(testing::kPython) + " " + IVPOST_SOURCE_DIR +
                           "/tools/check_certificate.py " + path.string();
  const testing::ShellResult py =
      testing::Shell(tool + " --theta " + (dir / "theta.csv").string() + " --context " + r_text +
                     " --out " + (dir / "lp.csv").string());
  ASSERT_EQ(py.code, 0) << py.out;
  const io::CsvTable table = io::ReadCsv((dir / "lp.csv").string());
  EXPECT_LE(RelDiff(table.values.select(1, 0), LogProb(m, theta, r)), 1e-6);
  const testing::ShellResult sampled =
      testing::Shell(tool + " --sample 200 --sample-seed 5 --out " + (dir / "s.csv").string());
  ASSERT_EQ(sampled.code, 0) << sampled.out;
  const io::CsvTable s = io::ReadCsv((dir / "s.csv").string());
  const at::Tensor cpp = Sample(m, 200, r, 5);
  ASSERT_EQ(s.values.sizes(), cpp.sizes());
  EXPECT_LE((s.values - cpp.to(at::kDouble)).abs().max().item<double>(), 1e-5);
  fs::remove_all(dir);
}

}  // namespace
}  // namespace ivpost::inference
