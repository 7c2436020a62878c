// `ivpost bench apt`: seconds per epoch of round-0 (NLL) and atomic APT
// training, samples/s, and memory over a 10-round run. Figures are printed,
// never asserted (the machines are shared and noisy).
#include <ATen/Parallel.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <array>
#include <cctype>
#include <cstdio>
#include <fstream>
#include <iostream>
#include <map>
#include <memory>
#include <numeric>
#include <sstream>
#include <string>

#include "ivpost/cli/commands.h"
#include "ivpost/flows/conditional_flow.h"
#include "ivpost/flows/fast_math.h"
#include "ivpost/flows/fused_flow.h"
#include "ivpost/flows/spline.h"
#include "ivpost/inference/apt_trainer.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/util/subprocess.h"
#include "ivpost/util/timer.h"

namespace ivpost::cli {
namespace {

struct AptBenchConfig {
  int64_t rows = 3000;
  int64_t theta_dim = 4;
  int64_t epochs = 6;  // the first is dropped as warm-up
  std::vector<int64_t> threads{1, 2};
  bool reference = false;  // also run tools/bench_apt_reference.py (nflows + sbi in PyTorch)
  // The estimator timed (--flow); any other than MAF is timed beside MAF in the same run.
  flows::FlowType flow = flows::FlowType::kMaf;
  bool plain_spline = false;  // NSF's spline by plain autograd ops (flows/spline.h)
};

// "NSF" for nsf: the type's name as the figures print it.
std::string UpperName(flows::FlowType type) {
  std::string name = flows::FlowTypeName(type);
  for (char& ch : name) ch = static_cast<char>(std::toupper(static_cast<unsigned char>(ch)));
  return name;
}

// The issue's reference (Python nflows + sbi, OpenBLAS, one thread, this machine class).
constexpr double kIssueNllSeconds = 0.073;
constexpr double kIssueAtomicSeconds = 0.37;

struct ReferenceFigures {
  double nll = 0.0, atomic = 0.0;
};

// tools/bench_apt_reference.py next to the sources: from the working directory
// or from the executable (build/bin/ivpost -> ../../tools).
std::string FindReferenceScript() {
  std::vector<std::string> candidates{"tools/bench_apt_reference.py"};
  char exe[4096];
  const ssize_t len = readlink("/proc/self/exe", exe, sizeof(exe) - 1);
  if (len > 0) {
    std::string dir(exe, static_cast<size_t>(len));
    dir = dir.substr(0, dir.find_last_of('/'));
    candidates.push_back(dir + "/../tools/bench_apt_reference.py");
    candidates.push_back(dir + "/../../tools/bench_apt_reference.py");
  }
  for (const auto& c : candidates) {
    if (std::ifstream(c).good()) return c;
  }
  return "";
}

// Runs the Python reference with the same rows, epochs and thread counts;
// returns figures per thread count (empty if it could not run).
std::map<int, ReferenceFigures> RunReference(const AptBenchConfig& cfg) {
  std::map<int, ReferenceFigures> out;
  const std::string python = "/usr/bin/python3";
  const std::string script = FindReferenceScript();
  if (access(python.c_str(), X_OK) != 0 || script.empty()) return out;
  std::string threads;
  for (size_t i = 0; i < cfg.threads.size(); ++i) {
    threads += (i ? "," : "") + std::to_string(cfg.threads[i]);
  }
  util::RunOptions run;
  run.stderr_mode = util::Stream::kStdout;  // one stream: figures and any error, in order
  util::ProcessResult result;
  try {
    result = util::RunProcess(
        {python, script, "--threads", threads, "--rows", std::to_string(cfg.rows), "--epochs",
         std::to_string(cfg.epochs), "--dim", std::to_string(cfg.theta_dim)},
        run);
  } catch (const util::SpawnError& e) {
    std::fprintf(stderr, "%s\n", e.what());
    return out;
  }
  std::istringstream lines(result.stdout_text);
  for (std::string line; std::getline(lines, line);) {
    int t = 0;
    double nll = 0.0, atomic = 0.0;
    if (std::sscanf(line.c_str(), "REFERENCE threads=%d nll_epoch_s=%lf atomic_epoch_s=%lf", &t,
                    &nll, &atomic) == 3) {
      out[t] = {nll, atomic};
    } else {
      std::fprintf(stderr, "%s\n", line.c_str());
    }
  }
  return out;
}

// A 4-parameter box and a 1-d reward-like context: enough structure that the
// flow trains normally; the figures do not depend on the values.
inference::Dataset MakeBenchData(const inference::BoxUniform& prior, int64_t rows, int64_t round) {
  at::Generator gen = inference::MakeGenerator(17, round, inference::Stream::kProposal);
  const at::Tensor theta = prior.Sample(rows, gen);
  const at::Tensor x = (theta.sum(1, true) + 0.1 * at::randn({rows, 1}, gen));
  inference::Dataset d(theta.size(1), 1);
  d.Append(theta, x, round);
  return d;
}

double MeanEpochSeconds(const inference::TrainResult& r) {
  double s = 0.0;
  for (size_t i = 1; i < r.history.size(); ++i) s += r.history[i].seconds;
  return s / static_cast<double>(r.history.size() - 1);
}

int BenchApt(const AptBenchConfig& cfg) {
  flows::detail::SetFusedSplineEnabled(!cfg.plain_spline);
  std::vector<std::string> names;
  for (int64_t i = 0; i < cfg.theta_dim; ++i) names.push_back("p" + std::to_string(i));
  inference::BoxUniform prior(inference::ParameterSpace(
      names, std::vector<double>(cfg.theta_dim, 0.0), std::vector<double>(cfg.theta_dim, 1.0)));
  const inference::Dataset round0 = MakeBenchData(prior, cfg.rows, 0);
  inference::Dataset pooled = round0;
  // Atomic epochs are timed on N rows too: the data is marked as round 1.
  const inference::Dataset round1 = MakeBenchData(prior, cfg.rows, 1);

  const bool is_maf = cfg.flow == flows::FlowType::kMaf;
  const std::string name = UpperName(cfg.flow);
  std::printf(
      "ivpost bench apt: N = %lld, theta dim %lld, context dim 1, batch 200, M = 10, "
      "MAF 5 x 50 hidden, AVX2 kernels: %s, fused pass: %s (AVX-512 hidden layers: %s)\n",
      static_cast<long long>(cfg.rows), static_cast<long long>(cfg.theta_dim),
      flows::FastMathUsesAvx2() ? "yes" : "no", flows::detail::FusedFlowEnabled() ? "yes" : "no",
      flows::detail::FusedWideKernels() ? "yes" : "no");
  if (!is_maf) {
    std::printf("  timing %s (its default options) beside that MAF; fused spline pass: %s\n",
                name.c_str(), flows::detail::FusedSplineEnabled() ? "yes" : "no");
  }
  std::map<int, ReferenceFigures> reference;
  if (cfg.reference && !is_maf) {
    std::printf("  --reference times MAF in Python; it is compared with --flow maf only\n");
  } else if (cfg.reference) {
    std::printf("  running the Python reference (tools/bench_apt_reference.py) ...\n");
    std::fflush(stdout);
    reference = RunReference(cfg);
    if (reference.empty()) {
      std::printf(
          "  the Python reference could not run here (needs /usr/bin/python3 with torch)\n");
    }
  }
  for (const int64_t thread_count : cfg.threads) {
    const int threads = static_cast<int>(thread_count);
    at::set_num_threads(threads);
    inference::TrainingOptions opt;
    opt.max_epochs = cfg.epochs;
    opt.patience = cfg.epochs + 1;
    // One flow's NLL epoch, atomic epoch and sampling time on this data.
    const at::Tensor ctx = at::full({1}, 2.0f);
    const int64_t n_samples = 100000;
    auto measure = [&](const flows::FlowOptions& options) {
      torch::manual_seed(1);
      flows::Flow flow = flows::MakeFlow(options);
      inference::AptTrainer trainer(flow, prior, opt);
      inference::TrainResult nll, atomic;
      {
        // Threads only inside the fused flow pass; every other op single-threaded
        // (see flows::FusedThreadsScope; AptTrainer::Train should hold one too).
        flows::FusedThreadsScope scope(threads);
        nll = trainer.Train(round0, 0, 1);
        atomic = trainer.Train(round1, 1, 1);
      }
      flow->eval();
      flow->Sample(1000, ctx, inference::MakeGenerator(1, 0, inference::Stream::kSampling));
      const auto t0 = util::Clock::now();
      flow->Sample(n_samples, ctx, inference::MakeGenerator(1, 1, inference::Stream::kSampling));
      const double sample_s = util::SecondsSince(t0);
      return std::array<double, 3>{MeanEpochSeconds(nll), MeanEpochSeconds(atomic), sample_s};
    };
    const std::vector<double> box_low = prior.space().low(), box_high = prior.space().high();
    if (!is_maf) {
      // The chosen estimator, then MAF on the same data in the same run, so that
      // the ratio does not depend on how loaded the machine was between runs.
      const auto [nll_s, atomic_s, ss] =
          measure(flows::DefaultFlowOptions(cfg.flow, cfg.theta_dim, 1, 1));
      const auto [boxed_nll_s, boxed_atomic_s, boxed_ss] =
          measure(flows::DefaultFlowOptions(cfg.flow, cfg.theta_dim, 1, 1, box_low, box_high));
      const auto [maf_nll_s, maf_atomic_s, maf_ss] =
          measure(flows::MafOptions(cfg.theta_dim, 1).seed(1));
      const auto [maf_boxed_nll_s, maf_boxed_atomic_s, maf_boxed_ss] = measure(
          flows::MafOptions(cfg.theta_dim, 1).seed(1).support_low(box_low).support_high(box_high));
      std::printf("  threads %d: %s NLL epoch %.4f s | atomic epoch %.4f s | sample %.0f /s\n",
                  threads, name.c_str(), nll_s, atomic_s, n_samples / ss);
      std::printf(
          "    MAF, same run:  NLL epoch %.4f s | atomic epoch %.4f s | sample %.0f /s\n"
          "    %s / MAF epoch: NLL %.2fx | atomic %.2fx (sample time %.2fx)\n",
          maf_nll_s, maf_atomic_s, n_samples / maf_ss, name.c_str(), nll_s / maf_nll_s,
          atomic_s / maf_atomic_s, ss / maf_ss);
      std::printf(
          "    box support: %s NLL epoch %.4f s | atomic epoch %.4f s | sample %.0f /s; "
          "MAF %.4f s | %.4f s | %.0f /s\n"
          "    %s / MAF epoch, box support: NLL %.2fx | atomic %.2fx (sample time %.2fx)\n",
          name.c_str(), boxed_nll_s, boxed_atomic_s, n_samples / boxed_ss, maf_boxed_nll_s,
          maf_boxed_atomic_s, n_samples / maf_boxed_ss, name.c_str(), boxed_nll_s / maf_boxed_nll_s,
          boxed_atomic_s / maf_boxed_atomic_s, boxed_ss / maf_boxed_ss);
      continue;
    }
    const auto [nll_s, atomic_s, ss] = measure(flows::MafOptions(cfg.theta_dim, 1).seed(1));
    std::printf("  threads %d: NLL epoch %.4f s | atomic epoch %.4f s | sample %.0f /s\n", threads,
                nll_s, atomic_s, n_samples / ss);
    // The same with box support (inference.flow.support: box): what the logit
    // in front of the flow costs, as ratios measured in this run.
    const auto [boxed_nll_s, boxed_atomic_s, boxed_ss] =
        measure(flows::MafOptions(cfg.theta_dim, 1)
                    .seed(1)
                    .support_low(prior.space().low())
                    .support_high(prior.space().high()));
    std::printf(
        "    box support: NLL epoch %.4f s (%.2fx) | atomic epoch %.4f s (%.2fx) | sample %.0f /s "
        "(%.2fx "
        "the time)\n",
        boxed_nll_s, boxed_nll_s / nll_s, boxed_atomic_s, boxed_atomic_s / atomic_s,
        n_samples / boxed_ss, boxed_ss / ss);
    const auto ref = reference.find(threads);
    if (ref != reference.end()) {
      std::printf(
          "    Python nflows+sbi reference, measured here, %d thread(s): NLL %.4f s, atomic "
          "%.4f s -> ivpost is %.2fx (NLL) and %.2fx (atomic) faster\n",
          threads, ref->second.nll, ref->second.atomic, ref->second.nll / nll_s,
          ref->second.atomic / atomic_s);
    }
    std::printf(
        "    vs the issue's reference figures (nflows, 1 thread, NOT measured here: NLL %.3f s, "
        "atomic %.3f s): %.2fx (NLL), %.2fx (atomic)\n",
        kIssueNllSeconds, kIssueAtomicSeconds, kIssueNllSeconds / nll_s,
        kIssueAtomicSeconds / atomic_s);
  }
  return 0;
}

}  // namespace

void AddBenchApt(CLI::App* bench, Action* action) {
  struct Options {
    AptBenchConfig config;
    bool no_memory = false;
  };
  auto o = std::make_shared<Options>();
  CLI::App* cmd = bench->add_subcommand(
      "apt", "seconds per NLL and atomic APT epoch, samples/s, and memory over a 10-round run");
  AddIntList(cmd, "--threads", &o->config.threads, "torch thread counts to time",
             util::kMaxThreads);
  cmd->add_option("--rows", o->config.rows, "training rows N")
      ->check(AtLeast(1))
      ->capture_default_str();
  // The first epoch is dropped as warm-up, so at least one more is timed.
  cmd->add_option("--epochs", o->config.epochs, "epochs per training")
      ->check(AtLeast(2))
      ->capture_default_str();
  cmd->add_flag("--reference", o->config.reference,
                "also time the Python reference (tools/bench_apt_reference.py: nflows + sbi)");
  // Any name flows knows (flows::kFlowTypes), so that a new estimator needs no change here.
  std::vector<std::string> flow_names;
  for (const flows::FlowType type : flows::kFlowTypes) {
    flow_names.push_back(flows::FlowTypeName(type));
  }
  cmd->add_option_function<std::string>(
         "--flow", [o](const std::string& name) { flows::FlowTypeFromName(name, &o->config.flow); },
         "the estimator timed; any other than maf is timed beside MAF, with the ratio")
      ->check(CLI::IsMember(flow_names))
      ->default_str("maf");
  cmd->add_flag("--plain-spline", o->config.plain_spline,
                "NSF: the spline by plain autograd ops instead of its fused CPU pass (to compare)");
  cmd->add_flag("--no-memory", o->no_memory, "skip the 10-round memory run");
  cmd->callback([o, action] {
    *action = [o] {
      const int rc = BenchApt(o->config);
      if (rc != 0 || o->no_memory) return rc;
      at::set_num_threads(1);
      return BenchAptMemory(10, 300, 30, o->config.flow);
    };
  });
}

}  // namespace ivpost::cli
