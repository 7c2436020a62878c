// Certificates as self-contained TorchScript modules (certificate_export.h,
// docs/certificates.md): log_prob equals the native Posterior::LogProb to float
// tolerance for D = 1, 2, 4 and C = 1, 2 (and with batch norm), inside, outside
// and on the box; sampling is reproducible, stays in the box and has the
// native (and, for a flow with zero weights, the analytic truncated-normal)
// distribution; the Philox generator meets the Random123 known answers; bad
// inputs give clear errors; the file loads and agrees in Python
// (tools/check_certificate.py with /usr/bin/python3) and through the CLI.
#include <gtest/gtest.h>
#include <torch/csrc/jit/serialization/import.h>

#include <array>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <functional>
#include <limits>
#include <sstream>

#include "ivpost/inference/apt_trainer.h"
#include "ivpost/inference/certificate_export.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/io/csv.h"
#include "tests/certificate_export_support.h"
#include "tests/test_support.h"

namespace ivpost::inference {
namespace {
namespace fs = std::filesystem;

using testing::kPython;
using testing::PythonHasTorch;
using testing::Shell;
using Result = testing::ShellResult;
using export_test::kBoundRows;
using export_test::kInf;
using export_test::kLogProbTolerance;
using export_test::LogProb;

fs::path TempDir(const std::string& name) { return testing::TempDir("export", name); }

// A certificate with random (torch default law) flow weights and z-scoring
// fitted to draws over its box: D parameters with different ranges, C context
// columns, r* drawn near the context statistics.
Certificate MakeCertificate(int64_t d, int64_t c, uint64_t seed, bool batch_norm = false,
                            bool box_support = false) {
  std::vector<std::string> names;
  std::vector<double> low, high;
  for (int64_t i = 0; i < d; ++i) {
    names.push_back("p" + std::to_string(i));
    low.push_back(-1.0 - 0.5 * static_cast<double>(i));
    high.push_back(0.45 +
                   2.0 * static_cast<double>(i));  // 0.45 is not a float: the box is float(high)
  }
  Certificate cert;
  cert.space = ParameterSpace(names, low, high);
  cert.flow_options =
      flows::MafOptions(d, c).hidden(16).transforms(3).blocks(2).batch_norm(batch_norm).seed(seed);
  if (box_support) cert.flow_options.support_low(low).support_high(high);
  cert.flow = flows::Maf(cert.flow_options);
  InitializeFlowParameters(*cert.flow, MakeGenerator(seed, 0, Stream::kInit));
  at::Generator gen = at::detail::createCPUGenerator(seed + 100);
  const at::Tensor lo = cert.space.low_tensor(), hi = cert.space.high_tensor();
  const at::Tensor theta = lo + at::rand({200, d}, gen) * (hi - lo);
  const at::Tensor x = 0.5 + 2.0 * at::randn({200, c}, gen);
  cert.flow->FitStandardization(theta, x);
  if (batch_norm) {
    torch::NoGradGuard no_grad;
    for (auto& item : cert.flow->named_buffers()) {
      if (item.key().find("running_mean") != std::string::npos)
        item.value().copy_(0.3 * at::randn(item.value().sizes(), gen));
      if (item.key().find("running_var") != std::string::npos)
        item.value().copy_(0.5 + at::rand(item.value().sizes(), gen));
    }
    for (auto& item : cert.flow->named_parameters()) {
      if (item.key().find("batch_norm") == std::string::npos) continue;
      const bool is_weight = item.key().find("weight") != std::string::npos;
      item.value().copy_((is_weight ? 1.0 : 0.0) + 0.2 * at::randn(item.value().sizes(), gen));
    }
  }
  for (int64_t j = 0; j < c; ++j)
    cert.condition.push_back(0.5 + 0.7 * static_cast<double>(j) - 0.3);
  for (int64_t j = 0; j < c; ++j) cert.context_names.push_back("x" + std::to_string(j));
  cert.provenance.name = "unit";
  cert.provenance.spec_hash = "abc123";
  cert.provenance.seed = 18446744073709551615ULL;  // uint64 max: kept exactly, as text
  cert.provenance.rounds = 3;
  cert.provenance.simulations = 900;
  cert.provenance.simulator = "linear_gaussian";
  cert.provenance.created = "2026-01-02T03:04:05Z";
  cert.provenance.ivpost_version = "0.test";
  return cert;
}

torch::jit::Module SaveAndLoad(const Certificate& cert, const fs::path& path) {
  ExportCertificate(cert, path.string());
  return torch::jit::load(path.string());
}

at::Tensor Sample(torch::jit::Module& m, int64_t n, const at::Tensor& r, int64_t seed,
                  int64_t max_proposals = -1) {
  return m.get_method("sample")({n, r, seed, max_proposals}).toTensor();
}

// The raised message: the last line of the error (a TorchScript error ends
// with it, after the traceback; torch::jit::JITException is not a c10::Error).
std::string ErrorOf(const std::function<void()>& fn) {
  std::string text = "no error";
  try {
    fn();
  } catch (const c10::Error& e) {
    text = e.what_without_backtrace();
  } catch (const std::exception& e) {
    text = e.what();
  }
  std::istringstream in(text);
  std::string line, last;
  while (std::getline(in, line)) {
    if (!line.empty()) last = line;
  }
  return last;
}

struct Diff {
  double abs = 0, rel = 0;  // over entries finite in both; rel = |a - b| / max(1, |b|)
  bool infinities_match = true;
  int64_t finite = 0;
};

Diff Compare(const at::Tensor& got, const at::Tensor& want) {
  const at::Tensor g = got.to(at::kDouble).flatten(), w = want.to(at::kDouble).flatten();
  Diff d;
  EXPECT_EQ(g.numel(), w.numel());
  for (int64_t i = 0; i < std::min(g.numel(), w.numel()); ++i) {
    const double a = g[i].item<double>(), b = w[i].item<double>();
    if (std::isfinite(a) && std::isfinite(b)) {
      d.abs = std::max(d.abs, std::abs(a - b));
      d.rel = std::max(d.rel, std::abs(a - b) / std::max(1.0, std::abs(b)));
      ++d.finite;
    } else if (!(a == b)) {
      d.infinities_match = false;  // also NaN anywhere
    }
  }
  return d;
}

// The shared rows (tests/certificate_export_support.h: inside the box, over the
// box widened by 50% per side, on and one float step beside each bound), with
// the two corners low and high before the bound rows (so those start at
// kBoundRows + 2) and a NaN row (outside) last.
at::Tensor TestTheta(const Certificate& cert, at::Generator& gen) {
  const at::Tensor shared = export_test::TestTheta(cert, gen);
  const at::Tensor lo = cert.space.low_tensor(), hi = cert.space.high_tensor();
  at::Tensor nan_row = (0.5 * (lo + hi)).unsqueeze(0);
  nan_row[0][0] = std::numeric_limits<float>::quiet_NaN();
  return at::cat({shared.narrow(0, 0, kBoundRows), lo.unsqueeze(0), hi.unsqueeze(0),
                  shared.narrow(0, kBoundRows, shared.size(0) - kBoundRows), nan_row});
}

TEST(CertificateExport, LogProbMatchesNativeInsideOutsideAndOnTheBox) {
  const fs::path dir = TempDir("logprob");
  double worst_abs = 0, worst_rel = 0;
  for (bool box : {false, true}) {
    for (int64_t d : {1, 2, 4}) {
      for (int64_t c : {1, 2}) {
        SCOPED_TRACE("D = " + std::to_string(d) + ", C = " + std::to_string(c) +
                     (box ? ", box support" : ""));
        const Certificate cert =
            MakeCertificate(d, c, static_cast<uint64_t>(10 * d + c), false, box);
        torch::jit::Module m0 = SaveAndLoad(cert, dir / "m.pt");
        EXPECT_EQ(m0.attr("support").toStringRef(), box ? "box" : "unbounded");
        torch::jit::Module m = SaveAndLoad(cert, dir / "m.pt");
        const Posterior native = cert.MakePosterior();
        at::Generator gen = at::detail::createCPUGenerator(static_cast<uint64_t>(d * 7 + c));
        const at::Tensor theta = TestTheta(cert, gen);
        const int64_t n = theta.size(0);
        const at::Tensor r_star = cert.condition_tensor();
        const at::Tensor per_row = r_star + 0.8 * at::randn({n, c}, gen);
        for (const at::Tensor& r : {r_star, r_star.unsqueeze(0), per_row}) {
          const at::Tensor want = native.LogProb(theta, r);
          const at::Tensor got = LogProb(m, theta, r);
          ASSERT_EQ(got.sizes(), (std::vector<int64_t>{n}));
          ASSERT_EQ(got.scalar_type(), at::kFloat);
          const Diff diff = Compare(got, want);
          EXPECT_TRUE(diff.infinities_match);
          EXPECT_LE(diff.rel, kLogProbTolerance) << "max abs " << diff.abs;
          EXPECT_GT(diff.finite, 200);
          worst_abs = std::max(worst_abs, diff.abs);
          worst_rel = std::max(worst_rel, diff.rel);
        }
        // The box is closed, and its bounds are the float32 values of low/high.
        const at::Tensor lp = LogProb(m, theta, r_star);
        for (int64_t i = 0; i < d; ++i) {
          const int64_t base = kBoundRows + 2 + 4 * i;
          EXPECT_TRUE(std::isfinite(lp[base].item<float>()));
          EXPECT_TRUE(std::isfinite(lp[base + 1].item<float>()));
          EXPECT_EQ(lp[base + 2].item<float>(), -kInf);
          EXPECT_EQ(lp[base + 3].item<float>(), -kInf);
        }
        EXPECT_EQ(lp[n - 1].item<float>(), -kInf);  // NaN row
        if (box) {
          // Draws of a flow with box support never leave the box: acceptance 1.
          EXPECT_EQ(m.get_method("acceptance")({r_star, 2000, 1}).toDouble(), 1.0);
          const at::Tensor drawn = Sample(m, 500, r_star, 3);
          EXPECT_TRUE(cert.space.Contains(drawn).all().item<bool>());
          const Diff back = Compare(LogProb(m, drawn, r_star), native.LogProb(drawn, r_star));
          EXPECT_TRUE(back.infinities_match);
          EXPECT_LE(back.rel, kLogProbTolerance);
        }
      }
    }
  }
  std::printf(
      "log_prob vs Posterior::LogProb (unbounded and box support): max abs diff %.3g, max rel diff "
      "%.3g\n",
      worst_abs, worst_rel);
  fs::remove_all(dir);
}

TEST(CertificateExport, BatchNormIsExportedAsItsEvalModeAffine) {
  const fs::path dir = TempDir("bn");
  Certificate cert = MakeCertificate(3, 2, 5, /*batch_norm=*/true);
  ASSERT_TRUE(
      cert.flow->is_training());  // a new flow; export must not depend on (or change) the mode
  torch::jit::Module m = SaveAndLoad(cert, dir / "m.pt");
  EXPECT_TRUE(cert.flow->is_training());
  EXPECT_TRUE(m.attr("batch_norm").toBool());
  EXPECT_TRUE(m.hasattr("made_2_bn_1_scale"));
  at::Generator gen = at::detail::createCPUGenerator(3);
  const at::Tensor theta = TestTheta(cert, gen);
  const at::Tensor r = cert.condition_tensor();
  const at::Tensor want =
      cert.MakePosterior().LogProb(theta, r);  // Posterior runs the flow in eval mode
  const Diff diff = Compare(LogProb(m, theta, r), want);
  EXPECT_TRUE(diff.infinities_match);
  EXPECT_LE(diff.rel, kLogProbTolerance);
  std::printf("batch norm: max abs diff %.3g, max rel diff %.3g\n", diff.abs, diff.rel);
  // Not the train-mode (batch statistics) density.
  at::Tensor train_mode;
  {
    torch::NoGradGuard no_grad;
    cert.flow->train();
    train_mode = cert.flow->LogProb(theta.slice(0, 0, 200), r);
    cert.flow->eval();
  }
  EXPECT_GT(Compare(LogProb(m, theta.slice(0, 0, 200), r), train_mode).abs, 1e-3);
  fs::remove_all(dir);
}

TEST(CertificateExport, AcceptsOneThetaRowDoubleInputAndEmptyBatches) {
  const Certificate cert = MakeCertificate(2, 1, 3);
  torch::jit::Module m = ExportCertificateModule(cert);
  const at::Tensor r = cert.condition_tensor();
  const at::Tensor theta = at::tensor({0.1f, 0.2f});
  const at::Tensor one = LogProb(m, theta, r);
  ASSERT_EQ(one.sizes(), (std::vector<int64_t>{1}));
  EXPECT_FLOAT_EQ(one.item<float>(), LogProb(m, theta.unsqueeze(0), r.unsqueeze(0)).item<float>());
  // float64 input is rounded to float32 first, as Posterior::LogProb does.
  const at::Tensor theta64 = at::tensor({0.1, 0.2}, at::kDouble).unsqueeze(0);
  EXPECT_TRUE(
      at::equal(LogProb(m, theta64, r.to(at::kDouble)), LogProb(m, theta64.to(at::kFloat), r)));
  EXPECT_EQ(LogProb(m, at::zeros({0, 2}), r).sizes(), (std::vector<int64_t>{0}));
  // forward is log_prob: module(theta, r).
  EXPECT_TRUE(at::equal(m.forward({theta.unsqueeze(0), r}).toTensor(), one));
}

TEST(CertificateExport, BadInputsGiveClearErrors) {
  const Certificate cert = MakeCertificate(2, 1, 3);
  torch::jit::Module m = ExportCertificateModule(cert);
  const at::Tensor r = cert.condition_tensor();
  EXPECT_EQ(ErrorOf([&] {
              LogProb(m, at::zeros({3, 3}), r);
            }),
            "RuntimeError: AssertionError: theta: expected [N, 2] or [2], got [3, 3]");
  EXPECT_EQ(ErrorOf([&] { LogProb(m, at::zeros({3}), r); }),
            "RuntimeError: AssertionError: theta: expected [N, 2] or [2], got [3]");
  EXPECT_EQ(ErrorOf([&] {
              LogProb(m, at::zeros({2, 3, 2}), r);
            }),
            "RuntimeError: AssertionError: theta: expected [N, 2] or [2], got [2, 3, 2]");
  EXPECT_EQ(ErrorOf([&] {
              LogProb(m, at::zeros({3, 2}), at::zeros({2}));
            }),
            "RuntimeError: AssertionError: r: expected [1], [1, 1] or [3, 1] (one row per theta "
            "row), got [2]");
  EXPECT_EQ(ErrorOf([&] {
              LogProb(m, at::zeros({3, 2}), at::zeros({2, 1}));
            }),
            "RuntimeError: AssertionError: r: expected [1], [1, 1] or [3, 1] (one row per theta "
            "row), got [2, 1]");
  EXPECT_EQ(ErrorOf([&] { Sample(m, -1, r, 0); }),
            "RuntimeError: AssertionError: sample: n must be >= 0, got -1");
  EXPECT_EQ(ErrorOf([&] {
              Sample(m, 5, at::zeros({2, 1}), 0);
            }),
            "RuntimeError: AssertionError: r: expected [1] or [1, 1] (one context), got [2, 1]");
  EXPECT_EQ(ErrorOf([&] {
              m.get_method("acceptance")({r, 0});
            }),
            "RuntimeError: AssertionError: acceptance: num_samples must be > 0, got 0");
  // Wrong argument types are refused by the method schema.
  EXPECT_NE(ErrorOf([&] {
              m.get_method("log_prob")({at::zeros({3, 2})});
            }).find("r"),
            std::string::npos);
}

TEST(CertificateExport, MetadataAttributesBuffersAndGetters) {
  const Certificate cert = MakeCertificate(2, 2, 4);
  torch::jit::Module m = ExportCertificateModule(cert);
  EXPECT_EQ(m.type()->name()->name(), "IvpostCertificate");
  EXPECT_EQ(m.attr("format_version").toInt(), kCertificateModuleFormatVersion);
  auto strings = [](const c10::IValue& v) {
    std::vector<std::string> out;
    for (const auto& s : v.toListRef()) out.push_back(s.toStringRef());
    return out;
  };
  auto doubles = [](const c10::IValue& v) { return v.toDoubleVector(); };
  EXPECT_EQ(strings(m.attr("names")), cert.space.names());
  EXPECT_EQ(strings(m.attr("context_names")), cert.context_names);
  EXPECT_EQ(doubles(m.attr("low")), cert.space.low());
  EXPECT_EQ(doubles(m.attr("high")), cert.space.high());
  EXPECT_EQ(doubles(m.attr("r_star")), cert.condition);
  EXPECT_EQ(m.attr("features").toInt(), 2);
  EXPECT_EQ(m.attr("context_features").toInt(), 2);
  EXPECT_EQ(m.attr("hidden").toInt(), 16);
  EXPECT_EQ(m.attr("transforms").toInt(), 3);
  EXPECT_EQ(m.attr("blocks").toInt(), 2);
  EXPECT_FALSE(m.attr("batch_norm").toBool());
  EXPECT_EQ(m.attr("max_batch").toInt(), cert.sampling.max_batch);
  EXPECT_EQ(m.attr("max_proposals").toInt(), cert.sampling.max_proposals);
  EXPECT_EQ(m.attr("provenance_name").toStringRef(), "unit");
  EXPECT_EQ(m.attr("provenance_spec_hash").toStringRef(), "abc123");
  EXPECT_EQ(m.attr("provenance_seed").toStringRef(), "18446744073709551615");
  EXPECT_EQ(m.attr("provenance_rounds").toInt(), 3);
  EXPECT_EQ(m.attr("provenance_simulations").toInt(), 900);
  EXPECT_EQ(m.attr("provenance_simulator").toStringRef(), "linear_gaussian");
  EXPECT_EQ(m.attr("provenance_created").toStringRef(), "2026-01-02T03:04:05Z");
  EXPECT_EQ(m.attr("provenance_ivpost_version").toStringRef(), "0.test");
  EXPECT_EQ(m.attr("r_star_acceptance").toDouble(),
            cert.MakePosterior().Acceptance(cert.condition_tensor()));

  EXPECT_EQ(strings(m.run_method("parameter_names")), cert.space.names());
  const auto bounds = m.run_method("bounds").toTuple();
  EXPECT_TRUE(at::equal(bounds->elements()[0].toTensor(), cert.space.low_tensor()));
  EXPECT_TRUE(at::equal(bounds->elements()[1].toTensor(), cert.space.high_tensor()));
  EXPECT_TRUE(at::equal(m.run_method("condition").toTensor(), cert.condition_tensor()));

  // Masked weights: exactly weight * mask, zero where the mask is.
  const flows::MadeTensors t = cert.flow->made(1)->Tensors();
  const at::Tensor w = m.attr("made_1_output_weight").toTensor();
  EXPECT_TRUE(at::equal(w, t.output_weight * t.output_mask));
  EXPECT_TRUE(at::equal(w.masked_select(t.output_mask == 0),
                        at::zeros({(t.output_mask == 0).sum().item<int64_t>()})));
  EXPECT_TRUE(at::equal(m.attr("permutation_2").toTensor(), cert.flow->permutation(2)));
  // Everything is a buffer: no parameters, nothing that requires grad.
  EXPECT_EQ(m.parameters().size(), 0u);
  for (const auto& b : m.buffers()) EXPECT_FALSE(b.requires_grad());
}

TEST(CertificateExport, PhiloxMeetsTheRandom123KnownAnswers) {
  torch::jit::Module m = ExportCertificateModule(MakeCertificate(1, 1, 1));
  // Random123 tests/kat_vectors, "philox4x32 10": counter[4] key[2] -> output[4].
  const std::vector<std::array<uint32_t, 10>> kat = {
      {0, 0, 0, 0, 0, 0, 0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8},
      {0xffffffff, 0xffffffff, 0xffffffff, 0xffffffff, 0xffffffff, 0xffffffff, 0x408f276d,
       0x41c83b0e, 0xa20bc7c6, 0x6d5451fd},
      {0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344, 0xa4093822, 0x299f31d0, 0xd16cfe09,
       0x94fdcceb, 0x5001e420, 0x24126ea1}};
  for (const auto& v : kat) {
    std::vector<c10::IValue> args;
    for (int i = 0; i < 4; ++i)
      args.emplace_back(at::full({1}, static_cast<int64_t>(v[i]), at::kLong));
    args.emplace_back(static_cast<int64_t>(v[4]));
    args.emplace_back(static_cast<int64_t>(v[5]));
    const auto out = m.get_method("_philox")(args).toTuple();
    for (int i = 0; i < 4; ++i)
      EXPECT_EQ(out->elements()[i].toTensor().item<int64_t>(), static_cast<int64_t>(v[6 + i]));
  }
}

TEST(CertificateExport, SeededSamplingIsReproducibleInsideTheBoxAndLeavesTheGlobalRngAlone) {
  const Certificate cert = MakeCertificate(4, 2, 9);
  torch::jit::Module m = ExportCertificateModule(cert);
  const at::Tensor r = cert.condition_tensor();
  const at::Tensor a = Sample(m, 500, r, 7);
  ASSERT_EQ(a.sizes(), (std::vector<int64_t>{500, 4}));
  EXPECT_EQ(a.scalar_type(), at::kFloat);
  EXPECT_TRUE(cert.space.Contains(a).all().item<bool>());
  EXPECT_TRUE(at::equal(a, Sample(m, 500, r, 7)));
  EXPECT_FALSE(at::equal(a, Sample(m, 500, r, 8)));
  EXPECT_EQ(Sample(m, 0, r, 7).sizes(), (std::vector<int64_t>{0, 4}));
  // A seed above 2^32 uses both key words.
  EXPECT_FALSE(at::equal(Sample(m, 50, r, 7), Sample(m, 50, r, 7 + (int64_t{1} << 32))));
  // A loaded copy gives the same draws.
  const fs::path dir = TempDir("sample");
  torch::jit::Module loaded = SaveAndLoad(cert, dir / "m.pt");
  EXPECT_TRUE(at::equal(a, Sample(loaded, 500, r, 7)));
  fs::remove_all(dir);

  // Seeded draws do not touch torch's global generator...
  at::manual_seed(5);
  const at::Tensor before = at::randn({4});
  at::manual_seed(5);
  Sample(m, 100, r, 7);
  EXPECT_TRUE(at::equal(at::randn({4}), before));
  // ...and seed = -1 draws from it, so torch.manual_seed makes them reproducible.
  at::manual_seed(11);
  const at::Tensor g1 = Sample(m, 100, r, -1);
  at::manual_seed(11);
  EXPECT_TRUE(at::equal(g1, Sample(m, 100, r, -1)));
  EXPECT_TRUE(cert.space.Contains(g1).all().item<bool>());
}

// Two-sample Kolmogorov-Smirnov statistic of 1-D samples.
double Ks(const at::Tensor& a, const at::Tensor& b) {
  const at::Tensor x = std::get<0>(a.to(at::kDouble).sort()),
                   y = std::get<0>(b.to(at::kDouble).sort());
  const double* p = x.data_ptr<double>();
  const double* q = y.data_ptr<double>();
  const int64_t n = x.numel(), k = y.numel();
  int64_t i = 0, j = 0;
  double worst = 0;
  while (i < n && j < k) {
    const double v = std::min(p[i], q[j]);
    while (i < n && p[i] <= v) ++i;
    while (j < k && q[j] <= v) ++j;
    worst = std::max(worst, std::abs(static_cast<double>(i) / n - static_cast<double>(j) / k));
  }
  return worst;
}

TEST(CertificateExport, SamplesFollowTheNativeSamplerDistribution) {
  const Certificate cert = MakeCertificate(2, 1, 21);
  torch::jit::Module m = ExportCertificateModule(cert);
  const at::Tensor r = cert.condition_tensor();
  const int64_t n = 6000;
  const at::Tensor ours = Sample(m, n, r, 1);
  const at::Tensor native =
      cert.MakePosterior().Sample(n, r, MakeGenerator(1, 0, Stream::kSampling));
  // KS critical value at alpha = 1e-3 for two samples of n: 1.95 sqrt(2 / n).
  const double ks_limit = 1.95 * std::sqrt(2.0 / static_cast<double>(n));
  for (int64_t i = 0; i < 2; ++i) {
    const at::Tensor a = ours.select(1, i).to(at::kDouble), b = native.select(1, i).to(at::kDouble);
    const double se =
        std::sqrt((a.var().item<double>() + b.var().item<double>()) / static_cast<double>(n));
    EXPECT_LT(std::abs(a.mean().item<double>() - b.mean().item<double>()), 4.5 * se) << "dim " << i;
    EXPECT_NEAR(a.std().item<double>() / b.std().item<double>(), 1.0, 0.06) << "dim " << i;
    EXPECT_LT(Ks(a, b), ks_limit) << "dim " << i;
  }
  // The density values of the draws, a 1-D summary of the joint law.
  const Posterior post = cert.MakePosterior();
  EXPECT_LT(Ks(post.LogProb(ours, r), post.LogProb(native, r)), ks_limit);
  // Correlation too.
  auto corr = [](const at::Tensor& s) {
    const at::Tensor c = s.to(at::kDouble) - s.to(at::kDouble).mean(0);
    return (c.select(1, 0) * c.select(1, 1)).mean().item<double>() /
           (c.select(1, 0).std().item<double>() * c.select(1, 1).std().item<double>());
  };
  EXPECT_NEAR(corr(ours), corr(native), 0.08);
}

double Phi(double x) { return 0.5 * std::erfc(-x / std::sqrt(2.0)); }
double phi(double x) { return std::exp(-0.5 * x * x) / std::sqrt(2.0 * M_PI); }

TEST(CertificateExport, ZeroWeightFlowSamplesTheAnalyticTruncatedNormal) {
  // All weights and biases zero: every MADE gives a = t = 0, so each layer
  // scales by s = softplus(0) + 1e-3 and q(theta) = N(mean, (std / s^K)^2) per
  // dimension; restricted to the box it is a truncated normal.
  Certificate cert;
  cert.space = ParameterSpace({"a", "b"}, {-2.0, -10.0}, {5.0, 10.0});
  cert.flow_options = flows::MafOptions(2, 1).hidden(8).transforms(3).seed(1);
  cert.flow = flows::Maf(cert.flow_options);
  {
    torch::NoGradGuard no_grad;
    for (auto& p : cert.flow->parameters()) p.zero_();
    auto buffers = cert.flow->named_buffers();
    buffers["theta_mean"].copy_(at::tensor({0.0f, 1.0f}));
    buffers["theta_std"].copy_(at::tensor({1.0f, 0.5f}));
  }
  cert.condition = {0.0};
  torch::jit::Module m = ExportCertificateModule(cert);
  const double s = std::log(2.0) + flows::kScaleEpsilon;
  const double sd[2] = {1.0 / std::pow(s, 3), 0.5 / std::pow(s, 3)};
  const double mu[2] = {0.0, 1.0};
  const at::Tensor r = at::zeros({1});

  // log_prob is the product of the two normal densities inside the box.
  const at::Tensor theta = at::tensor({0.3f, 1.2f, -1.5f, -3.0f, 4.0f, 7.5f}).reshape({3, 2});
  const at::Tensor lp = LogProb(m, theta, r);
  for (int64_t i = 0; i < 3; ++i) {
    double want = 0;
    for (int j = 0; j < 2; ++j) {
      const double x = theta[i][j].item<float>();
      want += -0.5 * std::pow((x - mu[j]) / sd[j], 2) - std::log(sd[j]) - 0.5 * std::log(2 * M_PI);
    }
    EXPECT_NEAR(lp[i].item<float>(), want, 1e-4 * std::max(1.0, std::abs(want)));
  }

  const int64_t n = 20000;
  const at::Tensor x = Sample(m, n, r, 3).to(at::kDouble);
  ASSERT_EQ(x.size(0), n);
  const double lo[2] = {-2.0, -10.0}, hi[2] = {5.0, 10.0};
  double z_all = 1.0;
  for (int j = 0; j < 2; ++j) {
    const double a = (lo[j] - mu[j]) / sd[j], b = (hi[j] - mu[j]) / sd[j];
    const double z = Phi(b) - Phi(a);
    z_all *= z;
    const double mean = mu[j] + sd[j] * (phi(a) - phi(b)) / z;
    const double var =
        sd[j] * sd[j] * (1 + (a * phi(a) - b * phi(b)) / z - std::pow((phi(a) - phi(b)) / z, 2));
    const at::Tensor col = x.select(1, j);
    EXPECT_NEAR(col.mean().item<double>(), mean, 4.5 * std::sqrt(var / n)) << "dim " << j;
    EXPECT_NEAR(col.var().item<double>() / var, 1.0, 0.05) << "dim " << j;
    EXPECT_GE(col.min().item<double>(), lo[j]);
    EXPECT_LE(col.max().item<double>(), hi[j]);
  }
  // The leakage normaliser is the box probability of the untruncated normal.
  const double acc = m.get_method("acceptance")({r, n, 0}).toDouble();
  EXPECT_NEAR(acc, z_all, 4.5 * std::sqrt(z_all * (1 - z_all) / n));
  const at::Tensor normalized = m.get_method("log_prob_normalized")({theta, r, n, 0}).toTensor();
  EXPECT_TRUE(at::allclose(normalized, lp - static_cast<float>(std::log(acc))));
}

TEST(CertificateExport, NormalizedLogProbAgreesWithNativeWithinMonteCarloError) {
  const Certificate cert = MakeCertificate(2, 1, 30);
  torch::jit::Module m = ExportCertificateModule(cert);
  const at::Tensor r = cert.condition_tensor();
  const double native_acc = cert.MakePosterior().Acceptance(r);
  const double acc = m.get_method("acceptance")({r}).toDouble();  // 10000 draws, seed 0
  EXPECT_NEAR(acc, native_acc, 5.0 * std::sqrt(2.0 * native_acc * (1 - native_acc) / 10000));
  EXPECT_EQ(m.get_method("acceptance")({r}).toDouble(), acc);  // deterministic
  at::Generator gen = at::detail::createCPUGenerator(2);
  const at::Tensor theta = TestTheta(cert, gen);
  const at::Tensor got = m.get_method("log_prob_normalized")({theta, r}).toTensor();
  // Exactly log_prob - log(acceptance); ivpost's own is log_prob - log(r_star_acceptance).
  const Diff own = Compare(got, LogProb(m, theta, r) - static_cast<float>(std::log(acc)));
  EXPECT_TRUE(own.infinities_match);
  EXPECT_LE(own.abs, 1e-6);
  const Diff vs_native = Compare(
      LogProb(m, theta, r) - static_cast<float>(std::log(m.attr("r_star_acceptance").toDouble())),
      cert.MakePosterior().LogProb(theta, r, /*normalize=*/true));
  EXPECT_LE(vs_native.rel, kLogProbTolerance);
  std::printf("acceptance at r*: module %.4f, native %.4f\n", acc, native_acc);
}

TEST(CertificateExport, SamplingGivesUpWithAClearErrorInsteadOfHanging) {
  // z-scoring far outside the box: every flow draw lands near theta = 100.
  Certificate cert = MakeCertificate(2, 1, 4);
  {
    torch::NoGradGuard no_grad;
    cert.flow->named_buffers()["theta_mean"].fill_(100.0);
  }
  cert.sampling.max_proposals = 3000;
  cert.sampling.max_batch = 1000;
  torch::jit::Module m = ExportCertificateModule(cert);
  EXPECT_EQ(m.attr("r_star_acceptance").toDouble(), 0.0);
  const at::Tensor r = cert.condition_tensor();
  const std::string limit_from_certificate = ErrorOf([&] { Sample(m, 10, r, 0); });
  EXPECT_NE(limit_from_certificate.find("sample: gave up for r = [0.2"), std::string::npos)
      << limit_from_certificate;
  EXPECT_NE(
      limit_from_certificate.find("0 of 10 samples after 3010 flow draws (0 inside the prior box)"),
      std::string::npos)
      << limit_from_certificate;
  EXPECT_NE(limit_from_certificate.find("leaked out of the prior support"), std::string::npos);
  const std::string explicit_limit = ErrorOf([&] { Sample(m, 10, r, 0, 200); });
  EXPECT_NE(explicit_limit.find("after 1010 flow draws"), std::string::npos) << explicit_limit;
  EXPECT_NE(ErrorOf([&] {
              m.get_method("log_prob_normalized")({at::zeros({1, 2}), r});
            }).find("no flow sample of 10000 lies inside the prior box for r = [0.2"),
            std::string::npos);
  // log_prob itself is still defined (and -inf far from the flow's mass is not needed: it is the
  // box).
  const at::Tensor theta = at::zeros({2, 2});
  EXPECT_LE(Compare(LogProb(m, theta, r), cert.MakePosterior().LogProb(theta, r)).rel,
            kLogProbTolerance);
}

TEST(CertificateExport, ExportWritesAtomicallyAndRefusesBadCertificates) {
  const fs::path dir = TempDir("write");
  const Certificate cert = MakeCertificate(2, 1, 6);
  const fs::path out = dir / "push.pt";
  ExportCertificate(cert, out.string());
  ASSERT_TRUE(fs::exists(out));
  EXPECT_EQ(std::distance(fs::directory_iterator(dir), fs::directory_iterator()),
            1);  // no temporary left
  EXPECT_NO_THROW(torch::jit::load(out.string()));
  const std::string missing_dir = (dir / "no" / "such" / "m.pt").string();
  EXPECT_NE(ErrorOf([&] { ExportCertificate(cert, missing_dir); }).find(missing_dir),
            std::string::npos);

  Certificate no_flow = cert;
  no_flow.flow = nullptr;
  EXPECT_EQ(ErrorOf([&] { ExportCertificateModule(no_flow); }),
            "ExportCertificateModule: the certificate has no flow");
  Certificate wrong_r = cert;
  wrong_r.condition = {1.0, 2.0};
  EXPECT_EQ(ErrorOf([&] { ExportCertificateModule(wrong_r); }),
            "ExportCertificateModule: the flow takes 1 context values but r* has 2");
  Certificate wrong_names = cert;
  wrong_names.context_names = {"a", "b"};
  EXPECT_EQ(ErrorOf([&] { ExportCertificateModule(wrong_names); }),
            "ExportCertificateModule: 2 context names for 1 context values");
  Certificate wrong_space = cert;
  wrong_space.space = ParameterSpace({"a"}, {0.0}, {1.0});
  EXPECT_EQ(ErrorOf([&] { ExportCertificateModule(wrong_space); }),
            "ExportCertificateModule: the flow has 2 features but the certificate 1 parameters");
  Certificate nan_weights = MakeCertificate(2, 1, 6);
  {
    torch::NoGradGuard no_grad;
    nan_weights.flow->made(0)->named_parameters()["output.bias"].fill_(NAN);
  }
  EXPECT_EQ(ErrorOf([&] { ExportCertificateModule(nan_weights); }),
            "ExportCertificateModule: made_0 output bias has non-finite values");
  fs::remove_all(dir);
}

void WriteText(const fs::path& path, const std::string& text) { std::ofstream(path) << text; }

TEST(CertificateExportPython, CheckCertificateMatchesCpp) {
  if (!PythonHasTorch()) GTEST_SKIP() << kPython << " with torch not found";
  const fs::path dir = TempDir("python");
  const Certificate cert = MakeCertificate(4, 2, 12);
  const fs::path module_path = dir / "push.pt";
  torch::jit::Module m = SaveAndLoad(cert, module_path);
  at::Generator gen = at::detail::createCPUGenerator(8);
  const at::Tensor r = cert.condition_tensor() + 0.25;
  // Columns in another order than the certificate's: picked by name.
  const at::Tensor theta = TestTheta(cert, gen).slice(0, 0, -1);  // no NaN row
  const at::Tensor reversed = theta.flip({1});
  io::WriteCsv((dir / "theta.csv").string(), {"p3", "p2", "p1", "p0"}, reversed);
  const at::Tensor cpp = LogProb(m, theta, r);
  const std::string tool = std::string(kPython) + " " + IVPOST_SOURCE_DIR +
                           "/tools/check_certificate.py " + module_path.string();
  // %.9g of a float32 reads back exactly, so the context is the same float.
  char r_text[64];
  std::snprintf(r_text, sizeof(r_text), "%.9g,%.9g", r[0].item<float>(), r[1].item<float>());
  const Result py = Shell(tool + " --theta " + (dir / "theta.csv").string() + " --context " +
                          r_text + " --out " + (dir / "lp.csv").string());
  ASSERT_EQ(py.code, 0) << py.out;
  EXPECT_NE(py.out.find("IvpostCertificate format 1, parameters p0,p1,p2,p3"), std::string::npos)
      << py.out;
  const io::CsvTable table = io::ReadCsv((dir / "lp.csv").string());
  ASSERT_EQ(table.header, std::vector<std::string>{"log_prob"});
  const Diff diff = Compare(table.values.select(1, 0), cpp);
  EXPECT_TRUE(diff.infinities_match);
  EXPECT_LE(diff.abs, 1e-5);
  std::printf(
      "Python vs C++ log_prob: max abs diff %.3g over %lld finite values (%s as float32)\n",
      diff.abs, static_cast<long long>(diff.finite),
      at::equal(table.values.select(1, 0).to(at::kFloat), cpp) ? "identical" : "not identical");

  // --expect compares on the Python side and fails on a wrong expectation.
  io::WriteCsv((dir / "cpp.csv").string(), {"log_prob"}, cpp.unsqueeze(1));
  const std::string expect =
      tool + " --theta " + (dir / "theta.csv").string() + " --context " + r_text + " --expect ";
  EXPECT_EQ(Shell(expect + (dir / "cpp.csv").string()).code, 0);
  io::WriteCsv((dir / "off.csv").string(), {"log_prob"}, (cpp + 1e-3).unsqueeze(1));
  EXPECT_EQ(Shell(expect + (dir / "off.csv").string()).code, 1);

  // Seeded sampling in Python gives the C++ draws (same generator, same ops).
  const Result sampled =
      Shell(tool + " --sample 300 --sample-seed 5 --out " + (dir / "s.csv").string());
  ASSERT_EQ(sampled.code, 0) << sampled.out;
  const io::CsvTable s = io::ReadCsv((dir / "s.csv").string());
  EXPECT_EQ(s.header, cert.space.names());
  const at::Tensor cpp_samples = Sample(m, 300, cert.condition_tensor(), 5);
  ASSERT_EQ(s.values.sizes(), cpp_samples.sizes());
  EXPECT_LE((s.values - cpp_samples.to(at::kDouble)).abs().max().item<double>(), 1e-6);

  // Errors from inside the module reach Python with their message.
  WriteText(dir / "bad.csv", "a,b,c\n1,2,3\n");
  const Result bad = Shell(tool + " --theta " + (dir / "bad.csv").string());
  EXPECT_NE(bad.code, 0);
  EXPECT_NE(bad.out.find("3 columns, expected the parameters p0, p1, p2, p3"), std::string::npos)
      << bad.out;
  const Result bad_r = Shell(tool + " --seed 1 --context 1,2,3");
  EXPECT_NE(bad_r.code, 0);
  EXPECT_NE(bad_r.out.find("r: expected [2], [1, 2] or [8, 2]"), std::string::npos) << bad_r.out;

  // A flow with box support: the same agreement, and Python's draws are C++'s.
  const Certificate boxed = MakeCertificate(4, 2, 13, false, /*box_support=*/true);
  const fs::path boxed_path = dir / "boxed.pt";
  torch::jit::Module mb = SaveAndLoad(boxed, boxed_path);
  io::WriteCsv((dir / "boxed_cpp.csv").string(), {"log_prob"}, LogProb(mb, theta, r).unsqueeze(1));
  const std::string boxed_tool = std::string(kPython) + " " + IVPOST_SOURCE_DIR +
                                 "/tools/check_certificate.py " + boxed_path.string();
  io::WriteCsv((dir / "theta_in_order.csv").string(), boxed.space.names(), theta);
  const Result boxed_py =
      Shell(boxed_tool + " --theta " + (dir / "theta_in_order.csv").string() + " --context " +
            r_text + " --expect " + (dir / "boxed_cpp.csv").string());
  EXPECT_EQ(boxed_py.code, 0) << boxed_py.out;
  EXPECT_NE(boxed_py.out.find(", support box, provenance"), std::string::npos) << boxed_py.out;
  const Result boxed_sampled =
      Shell(boxed_tool + " --sample 200 --sample-seed 2 --out " + (dir / "bs.csv").string());
  ASSERT_EQ(boxed_sampled.code, 0) << boxed_sampled.out;
  const at::Tensor boxed_samples = io::ReadCsv((dir / "bs.csv").string()).values;
  EXPECT_LE((boxed_samples - Sample(mb, 200, boxed.condition_tensor(), 2).to(at::kDouble))
                .abs()
                .max()
                .item<double>(),
            1e-6);
  fs::remove_all(dir);
}

TEST(CertificateExportCli, ExportCertWritesAModuleThatMatchesTheCertificate) {
  const fs::path dir = TempDir("cli");
  const Certificate cert = MakeCertificate(2, 1, 7);
  SaveCertificate(cert, (dir / "certificate.pt").string());
  const std::string ivpost = IVPOST_BINARY;
  const Result ok = Shell(ivpost + " export-cert " + (dir / "certificate.pt").string() + " " +
                          (dir / "push.pt").string());
  ASSERT_EQ(ok.code, 0) << ok.out;
  torch::jit::Module m = torch::jit::load((dir / "push.pt").string());
  at::Generator gen = at::detail::createCPUGenerator(4);
  const at::Tensor theta = TestTheta(cert, gen);
  const at::Tensor r = cert.condition_tensor();
  const Diff diff =
      Compare(LogProb(m, theta, r),
              LoadCertificate((dir / "certificate.pt").string()).MakePosterior().LogProb(theta, r));
  EXPECT_TRUE(diff.infinities_match);
  EXPECT_LE(diff.rel, kLogProbTolerance);

  const Result usage = Shell(ivpost + " export-cert " + (dir / "certificate.pt").string());
  EXPECT_EQ(usage.code, 2);
  EXPECT_NE(usage.out.find("ivpost export-cert: export-cert needs CERT and OUT.pt"),
            std::string::npos)
      << usage.out;
  const Result missing =
      Shell(ivpost + " export-cert " + (dir / "nope.pt").string() + " " + (dir / "o.pt").string());
  EXPECT_EQ(missing.code, 1);
  EXPECT_NE(missing.out.find("nope.pt: certificate file not found"), std::string::npos)
      << missing.out;
  EXPECT_FALSE(fs::exists(dir / "o.pt"));
  fs::remove_all(dir);
}

}  // namespace
}  // namespace ivpost::inference
