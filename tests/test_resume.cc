// A run killed with SIGKILL at random moments and resumed (as often as it takes)
// ends with exactly the certificate of an uninterrupted run with the same seed.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <random>
#include <set>
#include <thread>

#include "ivpost/inference/certificate.h"
#include "ivpost/io/csv.h"
#include "ivpost/io/tfevents.h"

namespace ivpost {
namespace {
namespace fs = std::filesystem;

// Starts ivpost with `args`, output to /dev/null; returns the pid.
pid_t Start(const std::vector<std::string>& args) {
  const pid_t pid = ::fork();
  if (pid == 0) {
    std::vector<char*> argv;
    std::string bin = IVPOST_BINARY;
    argv.push_back(bin.data());
    std::vector<std::string> copy = args;
    for (auto& a : copy) argv.push_back(a.data());
    argv.push_back(nullptr);
    const int devnull = ::open("/dev/null", O_WRONLY);
    ::dup2(devnull, 1);
    ::dup2(devnull, 2);
    ::execv(bin.c_str(), argv.data());
    ::_exit(127);
  }
  return pid;
}

// Waits up to `seconds`; returns the exit code, or -1 after killing it with SIGKILL.
int WaitOrKill(pid_t pid, double seconds) {
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::duration<double>(seconds);
  int status = 0;
  while (std::chrono::steady_clock::now() < deadline) {
    if (::waitpid(pid, &status, WNOHANG) == pid)
      return WIFEXITED(status) ? WEXITSTATUS(status) : -2;
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
  ::kill(pid, SIGKILL);
  ::waitpid(pid, &status, 0);
  return -1;
}

TEST(ResumeSlow, SigkillAtRandomPointsThenResumeGivesTheUninterruptedCertificate) {
  const fs::path dir = fs::temp_directory_path() / ("ivpost_kill_" + std::to_string(::getpid()));
  fs::remove_all(dir);
  fs::create_directories(dir);
  const fs::path spec = dir / "spec.yaml";
  std::ofstream(spec)
      << "name: kill\nseed: 9\nparameters:\n  - {name: a, low: -3, high: 3}\n"
         "  - {name: b, low: -3, high: 3}\n"
         "simulator: {type: linear_gaussian, linear_gaussian: {noise_std: 0.3}}\n"
         "inference:\n  rounds: 4\n  simulations_per_round: 300\n"
         "  condition: {value: [0.5, -0.5]}\n"
         "  flow: {type: maf, hidden: 20, transforms: 3}\n  training: {max_epochs: 40}\n";
  const fs::path ref = dir / "ref";
  ASSERT_EQ(WaitOrKill(Start({"run", spec.string(), "--out", ref.string()}), 300), 0);

  const fs::path run = dir / "killed";
  std::mt19937 rng(20261214);  // fixed: the kill times are part of the test
  std::uniform_real_distribution<double> delay(0.05, 1.2);
  int kills = 0, code = -1;
  for (int attempt = 0; attempt < 40 && code != 0; ++attempt) {
    const bool resumable = fs::exists(run / "checkpoint" / "state.pt");
    const std::vector<std::string> args =
        resumable ? std::vector<std::string>{"run", "--resume", run.string()}
                  : std::vector<std::string>{"run", spec.string(), "--out", run.string()};
    const double budget = kills < 4 ? delay(rng) : 300.0;  // then let it finish
    code = WaitOrKill(Start(args), budget);
    if (code == -1)
      ++kills;
    else
      ASSERT_EQ(code, 0) << "attempt " << attempt;
  }
  ASSERT_EQ(code, 0);
  EXPECT_GE(kills, 1);

  const inference::Certificate a = inference::LoadCertificate((ref / "certificate.pt").string());
  const inference::Certificate b = inference::LoadCertificate((run / "certificate.pt").string());
  EXPECT_EQ(b.provenance.rounds, 4);
  EXPECT_EQ(a.condition, b.condition);
  const at::Tensor probe = at::rand({200, 2}) * 6 - 3;
  const at::Tensor r = a.condition_tensor();
  EXPECT_TRUE(at::equal(a.MakePosterior().LogProb(probe, r), b.MakePosterior().LogProb(probe, r)));
  const io::CsvTable ma = io::ReadCsv((ref / "metrics.csv").string());
  const io::CsvTable mb = io::ReadCsv((run / "metrics.csv").string());
  ASSERT_EQ(mb.values.size(0), 4);
  // Everything but the timing columns agrees.
  const int64_t timing = 3;
  EXPECT_TRUE(at::equal(ma.values.narrow(1, 0, ma.values.size(1) - timing),
                        mb.values.narrow(1, 0, mb.values.size(1) - timing)));
  for (int k = 0; k < 4; ++k) {
    const std::string f = "round_" + std::to_string(k) + "/posterior_samples.csv";
    EXPECT_TRUE(
        at::equal(io::ReadCsv((ref / f).string()).values, io::ReadCsv((run / f).string()).values))
        << f;
  }
  fs::remove_all(dir);
}

TEST(RunDirectory, EventFileHoldsTheDocumentedTagsWithValidCrcs) {
  const fs::path dir = fs::temp_directory_path() / ("ivpost_tb_run_" + std::to_string(::getpid()));
  fs::remove_all(dir);
  fs::create_directories(dir);
  std::ofstream(dir / "spec.yaml")
      << "name: tb\nseed: 2\nparameters:\n  - {name: a, low: -3, high: 3}\n"
         "simulator: {type: linear_gaussian}\n"
         "inference:\n  rounds: 2\n  simulations_per_round: 100\n"
         "  condition: {value: [0.5]}\n"
         "  flow: {type: maf, hidden: 8, transforms: 1}\n  training: {max_epochs: 3}\n";
  ASSERT_EQ(WaitOrKill(
                Start({"run", (dir / "spec.yaml").string(), "--out", (dir / "run").string()}), 120),
            0);
  std::string events;
  for (const auto& e : fs::directory_iterator(dir / "run")) {
    if (e.path().filename().string().rfind("events.out.tfevents.", 0) == 0)
      events = e.path().string();
  }
  ASSERT_FALSE(events.empty());
  std::set<std::string> tags;
  int64_t epochs = 0;
  for (const auto& rec : io::ReadRecords(events)) {
    for (const auto& v : io::DecodeEvent(rec).values) {
      tags.insert(v.tag);
      epochs += v.tag == "training/train_loss";
    }
  }
  for (const char* t :
       {"spec", "training/train_loss", "training/validation_loss", "round/reward_mean",
        "round/success_rate", "round/proposal_acceptance", "time/train_seconds", "posterior/a"}) {
    EXPECT_TRUE(tags.count(t)) << t;
  }
  EXPECT_EQ(epochs, 6);  // 2 rounds x 3 epochs
  for (const char* t :
       {"_hparams_/experiment", "_hparams_/session_start_info", "_hparams_/session_end_info",
        "time/wall_seconds", "diagnostics/calibration/ece", "diagnostics/sbc/ks_p_a"}) {
    EXPECT_TRUE(tags.count(t)) << t;
  }
  // The HParams columns, decoded by the independent reader: the spec's values,
  // the metrics, a finished session; the wall time is the rounds' seconds.
  const std::string script = std::string(IVPOST_SOURCE_DIR) + "/tools/check_tfevents.py";
  if (std::system("/usr/bin/python3 -c 'import google.protobuf' 2>/dev/null") == 0 &&
      std::system("command -v protoc >/dev/null 2>&1") == 0) {
    const io::CsvTable metrics = io::ReadCsv((dir / "run" / "metrics.csv").string());
    size_t col = 0;
    while (col < metrics.header.size() && metrics.header[col] != "round_seconds") ++col;
    ASSERT_LT(col, metrics.header.size());
    const double wall = metrics.values.select(1, static_cast<int64_t>(col)).sum().item<double>();
    const std::string cmd =
        "/usr/bin/python3 " + script + " " + events +
        " --expect-hparam name=tb --expect-hparam seed=2.0 --expect-hparam rounds=2.0"
        " --expect-hparam simulations=100.0 --expect-hparam parameters=a"
        " --expect-hparam flow=maf --expect-hparam flow_transforms=1.0"
        " --expect-hparam flow_hidden=8.0 --expect-hparam support=box"
        " --expect-hparam loss=atomic --expect-hparam condition='fixed 0.5'"
        " --expect-hparam simulator=linear_gaussian --expect-hparam policy="
        " --expect-metric round/success_rate --expect-metric round/r_star_reward"
        " --expect-metric round/best_validation_loss --expect-metric time/wall_seconds"
        " --expect-metric diagnostics/calibration/ece"
        " --expect-scalar time/wall_seconds=2:" +
        io::FormatNumber(wall) + " --expect-status SUCCESS > /dev/null";
    EXPECT_EQ(std::system(cmd.c_str()), 0) << cmd;
  }
  fs::remove_all(dir);
}

TEST(RunDirectory, MissingPlotToolsAreAWarningNotAFailure) {
  const fs::path dir = fs::temp_directory_path() / ("ivpost_noplot_" + std::to_string(::getpid()));
  fs::remove_all(dir);
  fs::create_directories(dir / "no_tools");
  std::ofstream(dir / "spec.yaml")
      << "name: np\nseed: 2\nparameters:\n  - {name: a, low: -3, high: 3}\n"
         "simulator: {type: linear_gaussian}\n"
         "inference:\n  rounds: 1\n  simulations_per_round: 50\n"
         "  condition: {value: [0.5]}\n"
         "  flow: {hidden: 8, transforms: 1}\n  training: {max_epochs: 2}\n";
  ::setenv("IVPOST_TOOLS_DIR", (dir / "no_tools").c_str(), 1);
  const int code = WaitOrKill(
      Start({"run", (dir / "spec.yaml").string(), "--out", (dir / "run").string()}), 120);
  ::unsetenv("IVPOST_TOOLS_DIR");
  EXPECT_EQ(code, 0);
  EXPECT_TRUE(fs::exists(dir / "run" / "certificate.pt"));
  EXPECT_TRUE(fs::exists(dir / "run" / "summary.md"));
  EXPECT_FALSE(fs::exists(dir / "run" / "plots" / "pairs.png"));
  std::ifstream log(dir / "run" / "log.txt");
  const std::string text((std::istreambuf_iterator<char>(log)), std::istreambuf_iterator<char>());
  EXPECT_NE(text.find("plot_run.py not found: plots skipped"), std::string::npos) << text;
  fs::remove_all(dir);
}

}  // namespace
}  // namespace ivpost
