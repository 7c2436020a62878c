// `ivpost run` over MPI ranks (docs/distributed.md), with real `mpirun -np 2`:
// the same files as one process for a command simulator and for FetchBox, a
// run stopped under one rank count resumed under the other, a rank killed
// mid-round, a rank whose simulator fails, and a rank that goes silent. Each
// case has a deadline, so a hang fails the test instead of stalling ctest.
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/wait.h>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <map>
#include <string>
#include <thread>
#include <vector>

#include "ivpost/dist/comm.h"
#include "ivpost/util/subprocess.h"
#include "tests/test_support.h"

namespace ivpost {
namespace {
namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

// A command simulator that answers from (seed, row) alone. On the rank
// SLOW_RANK, from the global row SLOW_FROM_ROW on, it writes the PID of its
// ivpost (its parent) to DIR/slow and hangs; from FAIL_FROM_ROW on it answers
// garbage. PAUSE_PER_BATCH slows every batch, so that a round takes a while.
// A hung simulator ends once its ivpost is gone (its parent changes).
constexpr const char* kSimulator = R"(import os, random, sys, time
d = sys.argv[1]
rank = os.environ.get("OMPI_COMM_WORLD_RANK", "0")
seed = int(os.environ["IVPOST_SEED"])
row = int(os.environ["IVPOST_FIRST_ROW"])
slow_from = int(os.environ.get("SLOW_FROM_ROW", "-1"))
fail_from = int(os.environ.get("FAIL_FROM_ROW", "-1"))
slow_rank = os.environ.get("SLOW_RANK", "1")
pause = float(os.environ.get("PAUSE_PER_BATCH", "0"))
def hang():
    parent = os.getppid()
    while os.getppid() == parent:
        time.sleep(0.1)
    sys.exit(0)
while True:
    header = sys.stdin.readline()
    if not header:
        break
    rows = [sys.stdin.readline() for _ in range(int(header.split()[1]))]
    last = row + len(rows) - 1
    if rank == slow_rank and 0 <= slow_from <= last:
        with open(os.path.join(d, "slow.tmp"), "w") as f:
            f.write(f"{os.getppid()}\n")
        os.rename(os.path.join(d, "slow.tmp"), os.path.join(d, "slow"))
        hang()
    if rank == slow_rank and 0 <= fail_from <= last:
        sys.stdout.write("not a number\n")
        sys.stdout.flush()
        hang()
    time.sleep(pause)
    out = []
    for line in rows:
        a = float(line.split()[0])
        out.append(repr(-(a - 0.5) ** 2 + random.Random(f"{seed}:{row}").gauss(0, 0.1)))
        row += 1
    sys.stdout.write("\n".join(out) + "\n")
    sys.stdout.flush()
)";

constexpr int kRounds = 3;
constexpr int kPerRound = 64;  // rows 64..127 are round 2

struct Outcome {
  int code = -1;  ///< exit status; -1 when it did not exit in time (then killed)
  std::string output;
  double seconds = 0;
};

class MpiRun : public ::testing::Test {
 protected:
  void SetUp() override {
    if (!dist::BuiltWithMpi()) GTEST_SKIP() << "this build has no MPI (IVPOST_MPI off)";
    if (testing::FindMpirun().empty()) GTEST_SKIP() << "mpirun is not installed (openmpi-bin)";
    // The simulators' grandchildren come to this process, not to init.
    ::prctl(PR_SET_CHILD_SUBREAPER, 1);
    ::setenv("IVPOST_TOOLS_DIR", "/nonexistent/no_tools", 1);  // no plots: faster
    dir_ = testing::TempDir("mpi", ::testing::UnitTest::GetInstance()->current_test_info()->name());
    std::ofstream(dir_ / "sim.py") << kSimulator;
    std::ofstream(dir_ / "spec.yaml")
        << "name: mpi\nseed: 3\nparameters:\n  - {name: a, low: -3, high: 3}\n"
           "simulator: {type: command, command: {argv: [/usr/bin/python3, sim.py, "
        << dir_.string() << "]}}\ninference:\n  rounds: " << kRounds
        << "\n  simulations_per_round: " << kPerRound
        << "\n  condition: {value: [0.0]}\n"
           "  flow: {type: maf, hidden: 8, transforms: 1}\n  training: {max_epochs: 2}\n";
  }
  void TearDown() override {
    if (dir_.empty()) return;
    // The hung simulator of a killed rank is this process's now (subreaper);
    // it ends within 0.1 s of losing its ivpost: reap it.
    for (int i = 0; i < 50 && ::waitpid(-1, nullptr, WNOHANG) >= 0; ++i)
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    fs::remove_all(dir_);
  }

  // Runs ivpost in DIR/<where> (`ranks` = 0: one process, without mpirun),
  // output into DIR/<where>/out.txt. Every run is DIR/<where>/run: runs that
  // compare_runs.py compares must have the same name (summary.md cites it).
  util::Subprocess Start(int ranks, const std::string& where, const std::vector<std::string>& args,
                         const std::map<std::string, std::string>& env = {}) {
    fs::create_directories(dir_ / where);
    std::string cmd = "cd " + (dir_ / where).string() + " && exec ";
    if (ranks > 0) {
      cmd += testing::FindMpirun() + " --allow-run-as-root --oversubscribe -np " +
             std::to_string(ranks) + " ";
    }
    cmd += IVPOST_BINARY;
    for (const auto& a : args) cmd += " " + a;
    cmd += " >" + (dir_ / where / "out.txt").string() + " 2>&1";
    util::SpawnOptions options;
    options.stdin_mode = util::Stream::kNull;
    options.stdout_mode = util::Stream::kInherit;
    options.stderr_mode = util::Stream::kInherit;
    options.env = {{"PAUSE_PER_BATCH", "0"}};
    for (const auto& [k, v] : env) options.env.emplace_back(k, v);
    return util::Subprocess::Start({"/bin/sh", "-c", cmd}, options);
  }

  Outcome Finish(util::Subprocess& p, const std::string& where, double timeout_s,
                 Clock::time_point since = Clock::now()) {
    Outcome r;
    if (!p.WaitFor(timeout_s)) {
      p.Signal(SIGKILL);
      p.Wait();
    } else {
      r.code = p.status().exit_code;
    }
    r.seconds = std::chrono::duration<double>(Clock::now() - since).count();
    r.output = testing::ReadFile(dir_ / where / "out.txt");
    return r;
  }

  Outcome Run(int ranks, const std::string& where, const std::vector<std::string>& args,
              const std::map<std::string, std::string>& env = {}, double timeout_s = 240) {
    util::Subprocess p = Start(ranks, where, args, env);
    return Finish(p, where, timeout_s);
  }

  // Waits for DIR/slow (a rank's simulator hangs) and returns the PID it names.
  pid_t WaitForSlowRank(util::Subprocess& p) {
    const auto give_up = Clock::now() + std::chrono::seconds(120);
    while (!fs::exists(dir_ / "slow") && Clock::now() < give_up && !p.TryReap())
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    const std::string pid = testing::ReadFile(dir_ / "slow");
    return pid.empty() ? -1 : static_cast<pid_t>(std::stol(pid));
  }

  // tools/compare_runs.py: every tensor of every file equal, clock columns aside.
  void ExpectSameRun(const fs::path& a, const fs::path& b) {
    ASSERT_TRUE(testing::PythonHasTorch()) << "compare_runs.py needs /usr/bin/python3 with torch";
    const testing::ShellResult r =
        testing::Shell(std::string(testing::kPython) + " " + IVPOST_SOURCE_DIR +
                       "/tools/compare_runs.py " + a.string() + " " + b.string());
    EXPECT_EQ(r.code, 0) << r.out;
    EXPECT_NE(r.out.find(" 0 differ, 0 only in one run"), std::string::npos) << r.out;
  }

  // The reference: one process, uninterrupted, DIR/ref/run.
  fs::path Reference() {
    const Outcome r = Run(0, "ref", {"run", "../spec.yaml", "--out", "run"});
    EXPECT_EQ(r.code, 0) << r.output;
    return dir_ / "ref" / "run";
  }

  fs::path dir_;
};

TEST_F(MpiRun, TwoRanksGiveTheFilesOfOneProcess) {
  const fs::path ref = Reference();
  const Outcome r = Run(2, "two", {"run", "../spec.yaml", "--out", "run"});
  ASSERT_EQ(r.code, 0) << r.output;
  ExpectSameRun(ref, dir_ / "two" / "run");
  // Smaller and larger chunks change nothing either.
  for (const std::string rows : {"1", "50"}) {
    const Outcome c =
        Run(2, "c" + rows, {"run", "../spec.yaml", "--out", "run", "--chunk-rows", rows});
    ASSERT_EQ(c.code, 0) << c.output;
    ExpectSameRun(ref, dir_ / ("c" + rows) / "run");
  }
}

TEST_F(MpiRun, FetchBoxOverTwoRanksGivesTheFilesOfOneProcess) {
  // Two small rounds of the paper's push experiment, one env worker per rank.
  const std::vector<std::string> args = {
      "run",   std::string(IVPOST_SOURCE_DIR) + "/experiments/fetchbox_push_small.yaml",
      "--out", "run",
      "--set", "inference.rounds=2",
      "--set", "inference.simulations_per_round=8",
      "--set", "simulator.workers=1",
      "--set", "inference.training.max_epochs=3",
      "--set", "inference.training.batch_size=8",
      "--set", "inference.training.atoms=4",
      "--set", "inference.flow.support=box"};  // an untrained unbounded flow leaks: slow sampling
  const Outcome a = Run(0, "one", args);
  ASSERT_EQ(a.code, 0) << a.output;
  const Outcome b = Run(2, "two", args);
  ASSERT_EQ(b.code, 0) << b.output;
  ExpectSameRun(dir_ / "one" / "run", dir_ / "two" / "run");
}

TEST_F(MpiRun, KilledRankStopsTheRunAndResumeUnderOneProcessCompletesIt) {
  const fs::path ref = Reference();
  util::Subprocess p = Start(2, "k", {"run", "../spec.yaml", "--out", "run"},
                             {{"SLOW_FROM_ROW", "80"}, {"PAUSE_PER_BATCH", "0.02"}});
  const pid_t rank1 = WaitForSlowRank(p);
  ASSERT_GT(rank1, 0) << testing::ReadFile(dir_ / "k" / "out.txt");
  const auto killed = Clock::now();
  ASSERT_EQ(::kill(rank1, SIGKILL), 0);
  const Outcome r = Finish(p, "k", 60, killed);
  ASSERT_NE(r.code, -1) << "mpirun did not end within 60 s of the kill:\n" << r.output;
  EXPECT_NE(r.code, 0);
  EXPECT_LT(r.seconds, 30) << r.output;
  // Rank 0's one line: the rank, the round, the rows, what is saved, how to go on.
  EXPECT_NE(r.output.find("ivpost: interrupted by SIGTERM; rank 1 held round 2 row"),
            std::string::npos)
      << r.output;
  EXPECT_NE(r.output.find("run has round 1 saved; continue with: ivpost run --resume run"),
            std::string::npos)
      << r.output;
  const Outcome resumed = Run(0, "k", {"run", "--resume", "run"});
  ASSERT_EQ(resumed.code, 0) << resumed.output;
  ExpectSameRun(ref, dir_ / "k" / "run");
}

TEST_F(MpiRun, RunStoppedInOneProcessResumesOverTwoRanks) {
  const fs::path ref = Reference();
  util::Subprocess p =
      Start(0, "s", {"run", "../spec.yaml", "--out", "run"},
            {{"SLOW_RANK", "0"}, {"SLOW_FROM_ROW", "80"}, {"PAUSE_PER_BATCH", "0.02"}});
  ASSERT_GT(WaitForSlowRank(p), 0);
  p.Signal(SIGINT);
  const Outcome r = Finish(p, "s", 30);
  EXPECT_EQ(r.code, 130) << r.output;
  EXPECT_NE(r.output.find("run has round 1 saved"), std::string::npos) << r.output;
  const Outcome resumed = Run(2, "s", {"run", "--resume", "run"});
  ASSERT_EQ(resumed.code, 0) << resumed.output;
  ExpectSameRun(ref, dir_ / "s" / "run");
}

TEST_F(MpiRun, FailingSimulatorOnAnotherRankNamesRankRoundAndRows) {
  const Outcome r = Run(2, "f", {"run", "../spec.yaml", "--out", "run", "--chunk-rows", "8"},
                        {{"FAIL_FROM_ROW", "64"}}, 120);
  ASSERT_NE(r.code, -1) << "no exit within 120 s:\n" << r.output;
  EXPECT_EQ(r.code, 1) << r.output;
  // Rank 1's first chunk of round 2 (8 rows: a..a+7) fails.
  EXPECT_NE(r.output.find("ivpost run: rank 1, round 2 rows "), std::string::npos) << r.output;
  EXPECT_NE(r.output.find("expected 1 number"), std::string::npos) << r.output;
  EXPECT_NE(r.output.find("rounds 1..1 are saved; continue with: ivpost run --resume run"),
            std::string::npos)
      << r.output;
  // No abort was needed: rank 0 released rank 1 and both ended.
  EXPECT_EQ(r.output.find("MPI_ABORT"), std::string::npos) << r.output;
  const Outcome resumed = Run(2, "f", {"run", "--resume", "run"});
  ASSERT_EQ(resumed.code, 0) << resumed.output;
  ExpectSameRun(Reference(), dir_ / "f" / "run");
}

TEST_F(MpiRun, SilentRankIsDeclaredLostAfterTheTimeout) {
  util::Subprocess p = Start(2, "l", {"run", "../spec.yaml", "--out", "run", "--rank-timeout", "2"},
                             {{"SLOW_FROM_ROW", "80"}, {"PAUSE_PER_BATCH", "0.02"}});
  const pid_t rank1 = WaitForSlowRank(p);
  ASSERT_GT(rank1, 0) << testing::ReadFile(dir_ / "l" / "out.txt");
  const auto stopped = Clock::now();
  ASSERT_EQ(::kill(rank1, SIGSTOP), 0);  // alive to mpirun, silent to rank 0
  const Outcome r = Finish(p, "l", 60, stopped);
  ASSERT_NE(r.code, -1) << "no exit within 60 s:\n" << r.output;
  EXPECT_NE(r.code, 0);
  EXPECT_LT(r.seconds, 20) << r.output;
  EXPECT_NE(r.output.find("ivpost run: rank 1 sent nothing for 2 s while it held round 2 row"),
            std::string::npos)
      << r.output;
  EXPECT_NE(r.output.find("rounds 1..1 are saved"), std::string::npos) << r.output;
  ::kill(rank1, SIGKILL);
}

TEST(MpiRefusal, OtherCommandsRefuseToRunUnderMpirun) {
  if (testing::FindMpirun().empty()) GTEST_SKIP() << "mpirun is not installed (openmpi-bin)";
  const testing::ShellResult r =
      testing::Shell(testing::FindMpirun() + " --allow-run-as-root --oversubscribe -np 2 " +
                     IVPOST_BINARY + " validate " + IVPOST_SOURCE_DIR + "/experiments/throw.yaml");
  EXPECT_NE(r.code, 0);
  EXPECT_NE(r.out.find("ivpost validate: runs in one process; start it without mpirun"),
            std::string::npos)
      << r.out;
}

TEST(MpiRefusal, BuildWithoutMpiRefusesToRunAsOneOfSeveralRanks) {
  if (dist::BuiltWithMpi()) GTEST_SKIP() << "this build has MPI (the sanitizer builds have none)";
  if (testing::FindMpirun().empty()) GTEST_SKIP() << "mpirun is not installed (openmpi-bin)";
  const testing::ShellResult r = testing::Shell(
      testing::FindMpirun() + " --allow-run-as-root --oversubscribe -np 2 " + IVPOST_BINARY +
      " run " + IVPOST_SOURCE_DIR + "/experiments/throw.yaml --out /nonexistent/never");
  EXPECT_NE(r.code, 0);
  EXPECT_NE(r.out.find("ivpost run: started as one of 2 MPI ranks, but this ivpost was built "
                       "without MPI"),
            std::string::npos)
      << r.out;
}

}  // namespace
}  // namespace ivpost
