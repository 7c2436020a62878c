// A run directory belongs to one run (issue 15, items 1, 5, 10 and 11): `--out`
// refuses a directory that holds anything else, a run holds an exclusive lock,
// `--resume` refuses a RUN/spec.yaml whose model changed, and the messages on
// failure and resume say what is true.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <sys/file.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <regex>
#include <sstream>
#include <string>
#include <tuple>
#include <vector>

#include "ivpost/inference/certificate.h"
#include "tests/test_support.h"

namespace ivpost {
namespace {
namespace fs = std::filesystem;

using Result = testing::ShellResult;

// Runs ivpost with `args` (no spaces in them) and waits for it.
Result Ivpost(const std::string& args) {
  return testing::Shell(std::string(IVPOST_BINARY) + " " + args);
}

void Write(const fs::path& p, const std::string& text) { std::ofstream(p) << text; }

// Replaces the first occurrence of `from` in the file.
void Edit(const fs::path& p, const std::string& from, const std::string& to) {
  std::string text = testing::ReadFile(p);
  const size_t at = text.find(from);
  ASSERT_NE(at, std::string::npos) << from << " not in " << text;
  text.replace(at, from.size(), to);
  Write(p, text);
}

size_t Count(const std::string& text, const std::string& what) {
  size_t n = 0;
  for (size_t at = text.find(what); at != std::string::npos; at = text.find(what, at + 1)) ++n;
  return n;
}

class RunDir : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::temp_directory_path() /
           ("ivpost_rundir_" + std::to_string(::getpid()) + "_" +
            ::testing::UnitTest::GetInstance()->current_test_info()->name());
    fs::remove_all(dir_);
    fs::create_directories(dir_);
    spec_ = dir_ / "spec.yaml";
    Write(spec_,
          "name: rd\nseed: 3\nparameters:\n  - {name: a, low: -3, high: 3}\n"
          "simulator: {type: linear_gaussian, workers: 1}\n"
          "inference:\n  rounds: 1\n  simulations_per_round: 50\n"
          "  condition: {value: [0.5]}\n"
          "  flow: {hidden: 8, transforms: 1}\n  training: {max_epochs: 2}\n");
    ::setenv("IVPOST_TOOLS_DIR", (dir_ / "no_tools").c_str(), 1);  // no plots: faster
  }
  void TearDown() override {
    ::unsetenv("IVPOST_TOOLS_DIR");
    fs::remove_all(dir_);
  }
  // A one-round run made with `sets`, whose recorded spec then loses `lines`
  // (spec.yaml's indentation; run.yaml's started spec is two deeper), as an
  // older ivpost recorded it, then resumed for a second round: its certificate.
  inference::Certificate ResumedAsRecordedBefore(const std::string& sets,
                                                 const std::vector<std::string>& lines) {
    const fs::path run = dir_ / "run";
    EXPECT_EQ(Ivpost("run " + spec_.string() + " --out " + run.string() + " " + sets).code, 0);
    for (const std::string& line : lines) {
      Edit(run / "spec.yaml", line, "");
      Edit(run / "run.yaml", "  " + line, "");
    }
    Edit(run / "spec.yaml", "rounds: 1", "rounds: 2");
    const Result r = Ivpost("run --resume " + run.string());
    EXPECT_EQ(r.code, 0) << r.out;
    EXPECT_NE(r.out.find("resuming " + run.string() + " at round 2/2"), std::string::npos) << r.out;
    return inference::LoadCertificate((run / "certificate.pt").string());
  }
  fs::path dir_, spec_;
};

TEST_F(RunDir, OutRefusesANonEmptyFolderAndAnotherRunButTakesAnEmptyOne) {
  const fs::path mine = dir_ / "mine";
  fs::create_directories(mine);
  Write(mine / "notes.txt", "keep me\n");
  Result r = Ivpost("run " + spec_.string() + " --out " + mine.string());
  EXPECT_EQ(r.code, 1) << r.out;
  EXPECT_NE(r.out.find(mine.string() + ": exists and is not empty"), std::string::npos) << r.out;
  EXPECT_EQ(Count(r.out, "\n"), 1u) << r.out;  // one line
  EXPECT_FALSE(fs::exists(mine / "spec.yaml"));
  EXPECT_FALSE(fs::exists(mine / "ivpost.lock"));
  EXPECT_EQ(testing::ReadFile(mine / "notes.txt"), "keep me\n");

  const fs::path run = dir_ / "run";
  fs::create_directories(run);  // empty: fine
  r = Ivpost("run " + spec_.string() + " --out " + run.string());
  ASSERT_EQ(r.code, 0) << r.out;
  const std::string certificate = testing::ReadFile(run / "certificate.pt");

  r = Ivpost("run " + spec_.string() + " --set seed=4 --out " + run.string());
  EXPECT_EQ(r.code, 1) << r.out;
  EXPECT_NE(r.out.find(run.string() +
                       ": already holds a run; continue it with: ivpost run "
                       "--resume " +
                       run.string() + ", or pick another --out"),
            std::string::npos)
      << r.out;
  EXPECT_EQ(testing::ReadFile(run / "certificate.pt"), certificate);
  EXPECT_EQ(testing::ReadFile(run / "spec.yaml").find("seed: 4"), std::string::npos);
}

TEST_F(RunDir, ARunStoppedBeforeItsFirstCheckpointMayBeStartedAgainWithTheSameSpec) {
  const fs::path run = dir_ / "run";
  ASSERT_EQ(Ivpost("run " + spec_.string() + " --out " + run.string()).code, 0);
  fs::remove_all(run / "checkpoint");  // as if killed before the checkpoint was written
  const Result r = Ivpost("run " + spec_.string() + " --out " + run.string());
  EXPECT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("restarting this spec's run from round 1"), std::string::npos) << r.out;
  int events = 0;
  for (const auto& e : fs::directory_iterator(run))
    events += e.path().filename().string().rfind("events.out.tfevents.", 0) == 0;
  EXPECT_EQ(events, 1);
}

TEST_F(RunDir, ASecondProcessOnALockedRunGetsTheHoldersPid) {
  const fs::path run = dir_ / "run";
  ASSERT_EQ(Ivpost("run " + spec_.string() + " --out " + run.string()).code, 0);
  const std::string pid = testing::ReadFile(run / "ivpost.lock");
  EXPECT_TRUE(std::regex_match(pid, std::regex("[0-9]+\n"))) << pid;

  // Hold the lock as a running ivpost would, with a PID of its own.
  const int fd = ::open((run / "ivpost.lock").c_str(), O_RDWR);
  ASSERT_GE(fd, 0);
  ASSERT_EQ(::flock(fd, LOCK_EX | LOCK_NB), 0);
  ASSERT_EQ(::ftruncate(fd, 0), 0);
  ASSERT_EQ(::pwrite(fd, "424242\n", 7, 0), 7);
  Result r = Ivpost("run --resume " + run.string());
  EXPECT_EQ(r.code, 1) << r.out;
  EXPECT_NE(r.out.find(run.string() + ": in use by another ivpost process (PID 424242)"),
            std::string::npos)
      << r.out;
  EXPECT_EQ(Count(r.out, "\n"), 1u) << r.out;
  r = Ivpost("run " + spec_.string() + " --out " + run.string());  // a new run there too
  EXPECT_EQ(r.code, 1) << r.out;
  ::close(fd);  // released: the resume goes ahead (the run is complete)
  const auto event_files = [&run] {
    std::vector<std::string> names;
    for (const auto& e : fs::directory_iterator(run)) {
      const std::string name = e.path().filename().string();
      if (name.rfind("events.out.tfevents.", 0) == 0) names.push_back(name);
    }
    return names;
  };
  const std::vector<std::string> before = event_files();
  ASSERT_EQ(before.size(), 1u);
  r = Ivpost("run --resume " + run.string());
  EXPECT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("is complete (1 of 1 rounds)"), std::string::npos) << r.out;
  // The report is written again, but TensorBoard already has the whole run.
  EXPECT_EQ(event_files(), before);
}

// A finished run is diagnosed into its directory (docs/diagnostics.md) unless
// the spec turns it off; a diagnosis setting may change on resume.
TEST_F(RunDir, TheDiagnosisIsWrittenAtTheEndUnlessTheSpecTurnsItOff) {
  const fs::path run = dir_ / "run";
  Result r = Ivpost("run " + spec_.string() + " --out " + run.string());
  ASSERT_EQ(r.code, 0) << r.out;
  ASSERT_TRUE(fs::exists(run / "diagnostics.json"));
  const std::string json = testing::ReadFile(run / "diagnostics.json");
  EXPECT_NE(json.find("\"sbc\""), std::string::npos) << json;
  EXPECT_NE(json.find("\"calibration\""), std::string::npos) << json;
  EXPECT_NE(testing::ReadFile(run / "summary.md").find("(diagnostics.md)"), std::string::npos);
  EXPECT_NE(testing::ReadFile(run / "diagnostics.md").find("50 fresh prior draws and 50"),
            std::string::npos)
      << testing::ReadFile(run / "diagnostics.md");

  // A complete run resumed with the diagnosis gone writes it again.
  fs::remove(run / "diagnostics.json");
  Edit(run / "spec.yaml", "name: rd", "name: rd\ndiagnostics: {prior_rollouts: 20}");
  r = Ivpost("run --resume " + run.string());
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_NE(testing::ReadFile(run / "diagnostics.md").find("20 fresh prior draws and 50"),
            std::string::npos);

  const fs::path off = dir_ / "off";
  r = Ivpost("run " + spec_.string() + " --out " + off.string() +
             " --set diagnostics.enabled=false");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_FALSE(fs::exists(off / "diagnostics.json"));
  EXPECT_FALSE(fs::exists(off / "diagnostics.md"));
  EXPECT_EQ(testing::ReadFile(off / "summary.md").find("diagnostics.md"), std::string::npos);
}

TEST_F(RunDir, TwoProcessesAtOnceOnOneDirectory) {
  // Process A's simulator answers nothing for 3 s, so A holds the lock while B starts.
  Edit(spec_, "{type: linear_gaussian, workers: 1}",
       "{type: command, command: {argv: [/bin/sh, -c, 'sleep 3']}}");
  const fs::path run = dir_ / "run";
  const pid_t a = ::fork();
  if (a == 0) {
    const int devnull = ::open("/dev/null", O_WRONLY);
    ::dup2(devnull, 1);
    ::dup2(devnull, 2);
    ::execl(IVPOST_BINARY, IVPOST_BINARY, "run", spec_.c_str(), "--out", run.c_str(), nullptr);
    ::_exit(127);
  }
  const std::string a_pid = std::to_string(a) + "\n";
  for (int i = 0; i < 1000 && testing::ReadFile(run / "ivpost.lock") != a_pid; ++i) ::usleep(10000);
  ASSERT_EQ(testing::ReadFile(run / "ivpost.lock"), a_pid);
  const Result b = Ivpost("run " + spec_.string() + " --out " + run.string());
  EXPECT_EQ(b.code, 1) << b.out;
  EXPECT_NE(b.out.find("in use by another ivpost process (PID " + std::to_string(a) + ")"),
            std::string::npos)
      << b.out;
  int status = 0;
  ::waitpid(a, &status, 0);
  EXPECT_EQ(WEXITSTATUS(status), 1);  // A's simulator failed, as it was made to
}

TEST_F(RunDir, ResumeRefusesAChangedModelKeyAndLetsRoundsRiseButNotFall) {
  const fs::path run = dir_ / "run";
  ASSERT_EQ(Ivpost("run " + spec_.string() + " --out " + run.string()).code, 0);
  const fs::path edited = run / "spec.yaml";
  const std::string original = testing::ReadFile(edited);

  Edit(edited, "high: 3", "high: 4");
  Result r = Ivpost("run --resume " + run.string());
  EXPECT_EQ(r.code, 1) << r.out;
  EXPECT_NE(
      r.out.find(edited.string() + ": parameters[0].high is 4 but the run was started with 3"),
      std::string::npos)
      << r.out;

  for (const auto& [from, to, key] : std::vector<std::tuple<std::string, std::string, std::string>>{
           {"hidden: 8", "hidden: 9", "inference.flow.hidden"},
           {"simulations_per_round: 50", "simulations_per_round: 60",
            "inference.simulations_per_round"},
           {"value: [0.5]", "value: [0.25]", "inference.condition.value[0]"},
           {"  workers: 1\n", "  workers: 1\n  linear_gaussian: {noise_std: 0.2}\n",
            "simulator.linear_gaussian"}}) {
    Write(edited, original);
    Edit(edited, from, to);
    r = Ivpost("run --resume " + run.string());
    EXPECT_EQ(r.code, 1) << r.out;
    EXPECT_NE(r.out.find(": " + key + " is "), std::string::npos) << key << ": " << r.out;
  }

  // More rounds and more workers: allowed, and said.
  Write(edited, original);
  Edit(edited, "rounds: 1", "rounds: 2");
  Edit(edited, "workers: 1", "workers: 2");
  r = Ivpost("run --resume " + run.string());
  EXPECT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("inference.rounds raised from 1 to 2"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("resuming " + run.string() + " at round 2/2"), std::string::npos) << r.out;

  // Fewer rounds than are done: refused, not "resuming at round 3/1".
  Edit(edited, "rounds: 2", "rounds: 1");
  r = Ivpost("run --resume " + run.string());
  EXPECT_EQ(r.code, 1) << r.out;
  EXPECT_NE(r.out.find(edited.string() +
                       ": inference.rounds is 1 but 2 rounds are already done; rounds can "
                       "only be raised"),
            std::string::npos)
      << r.out;
  EXPECT_EQ(r.out.find("3/1"), std::string::npos) << r.out;
}

// A run of ivpost 0.1 recorded no inference.flow.support (its flow was
// unbounded, the default then): it resumes as unbounded although the default
// is now box support, and its certificate stays unbounded.
TEST_F(RunDir, ARunOfIvpost01WithoutASupportResumesUnbounded) {
  // ivpost 0.1 recorded neither the support (unbounded) nor the type (MAF).
  const inference::Certificate resumed = ResumedAsRecordedBefore(
      "--set inference.flow.support=unbounded --set inference.flow.type=maf",
      {"    support: unbounded\n", "    type: maf\n"});
  ASSERT_TRUE(resumed.flow);
  EXPECT_FALSE(resumed.flow->options().bounded());
  // A new run of the same spec file is an NSF on the box, and says so.
  ASSERT_EQ(Ivpost("run " + spec_.string() + " --out " + (dir_ / "new").string()).code, 0);
  const inference::Certificate fresh =
      inference::LoadCertificate((dir_ / "new" / "certificate.pt").string());
  ASSERT_TRUE(fresh.nsf);
  EXPECT_TRUE(fresh.nsf->options().bounded());
  const std::string recorded = testing::ReadFile(dir_ / "new" / "spec.yaml");
  EXPECT_NE(recorded.find("  flow:\n    type: nsf\n"), std::string::npos) << recorded;
  EXPECT_NE(recorded.find("    support: box\n"), std::string::npos) << recorded;
}

TEST_F(RunDir, ARunOfIvpost02WithoutATypeResumesAsAMaf) {
  // ivpost 0.2 recorded the support but no type: its estimator was MAF.
  const inference::Certificate resumed =
      ResumedAsRecordedBefore("--set inference.flow.type=maf", {"    type: maf\n"});
  ASSERT_TRUE(resumed.flow);
  EXPECT_TRUE(resumed.flow->options().bounded());
}

TEST_F(RunDir, ABrokenRunSpecIsReportedUnderItsOwnPath) {
  const fs::path run = dir_ / "run";
  ASSERT_EQ(Ivpost("run " + spec_.string() + " --out " + run.string()).code, 0);
  Edit(run / "spec.yaml", "simulations_per_round: 50", "simulations_per_round: -5");
  const Result r = Ivpost("run --resume " + run.string());
  EXPECT_EQ(r.code, 1) << r.out;
  EXPECT_NE(r.out.find("ivpost run: " + (run / "spec.yaml").string() + ":"), std::string::npos)
      << r.out;
  EXPECT_EQ(r.out.find(spec_.string()), std::string::npos) << r.out;
}

TEST_F(RunDir, ARoundOneFailureSaysNoRoundIsSavedAndLogsTheErrorOnce) {
  Edit(spec_, "{type: linear_gaussian, workers: 1}",
       "{type: command, command: {argv: [/bin/false]}}");
  const fs::path run = dir_ / "run";
  const Result r = Ivpost("run " + spec_.string() + " --out " + run.string());
  EXPECT_EQ(r.code, 1) << r.out;
  EXPECT_NE(r.out.find("no round is saved"), std::string::npos) << r.out;
  EXPECT_EQ(r.out.find("rounds 1..0"), std::string::npos) << r.out;
  const size_t at = r.out.find("ivpost run: ");
  ASSERT_NE(at, std::string::npos) << r.out;
  const std::string error = r.out.substr(at + 12, 40);
  EXPECT_EQ(Count(r.out, error), 1u) << r.out;                      // stderr: once
  EXPECT_EQ(Count(testing::ReadFile(run / "log.txt"), error), 1u);  // the log has it too
  // A failed run ends no HParams session: TensorBoard would keep the first end
  // it reads, and a resumed run may still succeed.
  size_t starts = 0, ends = 0;
  for (const auto& e : fs::directory_iterator(run)) {
    const std::string name = e.path().filename().string();
    if (name.rfind("events.out.tfevents.", 0) != 0) continue;
    const std::string bytes = testing::ReadFile(e.path());
    starts += Count(bytes, "_hparams_/session_start_info");
    ends += Count(bytes, "_hparams_/session_end_info");
  }
  EXPECT_EQ(starts, 1u);
  EXPECT_EQ(ends, 0u);
}

}  // namespace
}  // namespace ivpost
