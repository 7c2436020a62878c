// NSF certificates as TorchScript modules (certificate_export.h): log_prob
// equals the native Posterior::LogProb for D = 1, 2, 4 and C = 1, 2, with and
// without box support, inside, outside and on the box; the module's inverse
// of the same noise is NsfImpl::Inverse's, so seeded sampling gives the
// native flow's draws; the saved file loads in LibTorch and in Python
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

// An NSF certificate with seeded weights moved away from the identity
// initialisation (so that the splines bend and the LU layers mix), z-scoring
// fitted to draws over its box.
Certificate MakeNsfCertificate(int64_t d, int64_t c, uint64_t seed, bool box_support) {
  std::vector<std::string> names;
  std::vector<double> low, high;
  for (int64_t i = 0; i < d; ++i) {
    names.push_back("p" + std::to_string(i));
    low.push_back(-1.0 - 0.5 * static_cast<double>(i));
    high.push_back(0.45 + 2.0 * static_cast<double>(i));
  }
  Certificate cert;
  cert.space = ParameterSpace(names, low, high);
  flows::NsfOptions o = flows::NsfOptions(d, c).hidden(16).transforms(3).bins(6).seed(seed);
  if (box_support) o.support_low(low).support_high(high);
  flows::Nsf nsf(o);
  InitializeFlowParameters(*nsf, MakeGenerator(seed, 0, Stream::kInit));
  at::Generator gen = at::detail::createCPUGenerator(seed + 100);
  {
    torch::NoGradGuard no_grad;
    for (auto& p : nsf->parameters()) p.add_(0.4 * at::randn(p.sizes(), gen));
  }
  const at::Tensor lo = cert.space.low_tensor(), hi = cert.space.high_tensor();
  nsf->FitStandardization(lo + at::rand({200, d}, gen) * (hi - lo),
                          0.5 + 2.0 * at::randn({200, c}, gen));
  cert.set_estimator(flows::Flow(nsf));
  for (int64_t j = 0; j < c; ++j) {
    cert.condition.push_back(0.2 + 0.7 * static_cast<double>(j));
    cert.context_names.push_back("x" + std::to_string(j));
  }
  cert.provenance.name = "unit";
  return cert;
}

// The module's standard normals of seeded sampling (stream 0 from block 0),
// the noise its sample() draws first.
at::Tensor ModuleNoise(torch::jit::Module& m, int64_t rows, int64_t seed) {
  return m.get_method("_normal")({rows, seed, 0, 0}).toTuple()->elements()[0].toTensor();
}

TEST(CertificateExportNsf, LogProbMatchesNativeInsideOutsideAndOnTheBox) {
  double worst = 0;
  for (bool box : {false, true}) {
    for (int64_t d : {1, 2, 4}) {
      for (int64_t c : {1, 2}) {
        SCOPED_TRACE("D = " + std::to_string(d) + ", C = " + std::to_string(c) +
                     (box ? ", box support" : ""));
        const Certificate cert = MakeNsfCertificate(d, c, static_cast<uint64_t>(10 * d + c), box);
        torch::jit::Module m = ExportCertificateModule(cert);
        EXPECT_EQ(m.attr("flow_type").toStringRef(), "nsf");
        EXPECT_EQ(m.attr("bins").toInt(), 6);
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
  std::printf("NSF log_prob vs Posterior::LogProb: max rel diff %.3g\n", worst);
}

// The module inverts the same noise as NsfImpl::Inverse; with box support
// every draw is inside the box, so sample(n, r, seed) is that inverse of the
// module's first n normals, and matches the native flow on the same noise.
TEST(CertificateExportNsf, SamplingInvertsTheSameNoiseAsTheNativeFlow) {
  for (int64_t d : {1, 2, 4}) {
    for (bool box : {false, true}) {
      SCOPED_TRACE("D = " + std::to_string(d) + (box ? ", box support" : ""));
      const Certificate cert = MakeNsfCertificate(d, 2, static_cast<uint64_t>(40 + d), box);
      torch::jit::Module m = ExportCertificateModule(cert);
      const at::Tensor r = cert.condition_tensor();
      const at::Tensor z = ModuleNoise(m, 400, 7);
      ASSERT_EQ(z.sizes(), (std::vector<int64_t>{400, d}));
      const at::Tensor terms = m.get_method("_context_terms")({r.unsqueeze(0)}).toTensorList()[0];
      const at::Tensor got =
          m.get_method("_inverse")({z, c10::List<at::Tensor>({terms})}).toTensor();
      const at::Tensor want = cert.nsf->Inverse(z, r);
      EXPECT_LE((got - want).abs().max().item<double>(), 1e-4);
      std::printf("D = %lld%s: module inverse vs NsfImpl::Inverse, max abs diff %.3g\n",
                  static_cast<long long>(d), box ? ", box" : "",
                  (got - want).abs().max().item<double>());
      if (box) {
        const at::Tensor drawn = m.get_method("sample")({int64_t{400}, r, int64_t{7}}).toTensor();
        ASSERT_EQ(drawn.sizes(), want.sizes());
        EXPECT_TRUE(cert.space.Contains(drawn).all().item<bool>());
        EXPECT_LE((drawn - want).abs().max().item<double>(), 1e-4);
        EXPECT_TRUE(at::equal(drawn, got));
      }
    }
  }
}

TEST(CertificateExportNsf, SavedModuleLoadsWithTheSameNumbersAndMetadata) {
  const fs::path dir = testing::TempDir("export_nsf", "save");
  Certificate cert = MakeNsfCertificate(3, 1, 5, true);
  torch::jit::Module m = ExportCertificateModule(cert);
  ExportCertificate(cert, (dir / "nsf.pt").string());
  torch::jit::Module loaded = torch::jit::load((dir / "nsf.pt").string());
  at::Generator gen = at::detail::createCPUGenerator(3);
  const at::Tensor theta = TestTheta(cert, gen);
  const at::Tensor r = cert.condition_tensor();
  EXPECT_TRUE(at::equal(LogProb(loaded, theta, r), LogProb(m, theta, r)));
  const at::Tensor a = loaded.get_method("sample")({int64_t{50}, r, int64_t{3}}).toTensor();
  EXPECT_TRUE(at::equal(a, m.get_method("sample")({int64_t{50}, r, int64_t{3}}).toTensor()));
  EXPECT_EQ(loaded.attr("features").toInt(), 3);
  EXPECT_EQ(loaded.attr("transforms").toInt(), 3);
  EXPECT_EQ(loaded.attr("hidden").toInt(), 16);
  EXPECT_TRUE(loaded.attr("lu_linear").toBool());
  EXPECT_EQ(loaded.attr("tail_bound").toDouble(), 3.0);
  EXPECT_EQ(loaded.attr("r_star_acceptance").toDouble(), 1.0);  // box support
  EXPECT_EQ(loaded.parameters().size(), 0u);
  // The normalised density is the plain one for a flow that never leaks.
  EXPECT_TRUE(at::allclose(
      loaded.get_method("log_prob_normalized")({theta, r, int64_t{500}, int64_t{0}}).toTensor(),
      LogProb(loaded, theta, r)));
  fs::remove_all(dir);
}

// Python (torch.jit.load through tools/check_certificate.py) gives C++'s numbers.
TEST(CertificateExportNsfPython, CheckCertificateMatchesCpp) {
  if (!testing::PythonHasTorch()) GTEST_SKIP() << testing::kPython << " with torch not found";
  const fs::path dir = testing::TempDir("export_nsf", "python");
  const Certificate cert = MakeNsfCertificate(4, 2, 12, true);
  const fs::path path = dir / "nsf.pt";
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
  const at::Tensor cpp = m.get_method("sample")({int64_t{200}, r, int64_t{5}}).toTensor();
  ASSERT_EQ(s.values.sizes(), cpp.sizes());
  EXPECT_LE((s.values - cpp.to(at::kDouble)).abs().max().item<double>(), 1e-5);
  fs::remove_all(dir);
}

}  // namespace
}  // namespace ivpost::inference
