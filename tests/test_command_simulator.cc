// Tests for the `command` simulator: real child processes (python3, /bin/sh)
// speaking the batch line protocol, well-behaved and misbehaving.

#include <ATen/ATen.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <spdlog/sinks/ringbuffer_sink.h>
#include <spdlog/spdlog.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "ivpost/envs/command/command_simulator.h"
#include "ivpost/util/timer.h"
#include "tests/test_support.h"

namespace {

using ivpost::envs::CommandSimulator;
using ivpost::envs::CommandSimulatorSpec;
using ivpost::inference::BatchInfo;
using ivpost::inference::SimulatorError;
using ivpost::testing::ExpectNoChildren;
using ivpost::testing::OpenFdCount;
using ivpost::util::Clock;
using ivpost::util::SecondsSince;

const std::string kSource = IVPOST_SOURCE_DIR;
const std::string kDataDir = kSource + "/tests/data/command";
const std::string kExperiments = kSource + "/experiments";

CommandSimulatorSpec Spec(std::vector<std::string> argv, int64_t outputs = 1,
                          double timeout_s = 10.0) {
  CommandSimulatorSpec spec;
  spec.argv = std::move(argv);
  spec.outputs = outputs;
  spec.timeout_s = timeout_s;
  return spec;
}

std::unique_ptr<CommandSimulator> Sh(const std::string& script, int64_t outputs = 1,
                                     double timeout_s = 10.0) {
  return std::make_unique<CommandSimulator>(Spec({"/bin/sh", "-c", script}, outputs, timeout_s),
                                            "");
}

// Values that are multiples of 1/4 and small: exact in float, in double and in
// the shortest decimal text, so sums computed by the child are exact oracles.
at::Tensor QuarterTheta(int64_t n, int64_t d, int64_t salt = 0) {
  at::Tensor t = at::empty({n, d}, at::kFloat);
  float* p = t.data_ptr<float>();
  for (int64_t i = 0; i < n * d; ++i)
    p[i] = static_cast<float>((i * 37 + salt * 11) % 4001 - 2000) * 0.25f;
  return t;
}

// Arbitrary floats, including awkward ones, for the exact round-trip check.
at::Tensor AwkwardTheta(int64_t n, int64_t d) {
  at::Tensor t = at::empty({n, d}, at::kFloat);
  float* p = t.data_ptr<float>();
  const float special[] = {1.0f / 3.0f,      -0.0f,    1e-30f, 3.4028235e38f,
                           -1.17549435e-38f, 1.4e-45f, 0.1f,   123456.789f};
  for (int64_t i = 0; i < n * d; ++i) {
    p[i] = i < 8 ? special[i] : std::sin(static_cast<float>(i)) * std::pow(10.0f, (i % 13) - 6);
  }
  return t;
}

std::vector<float> RowSums(const at::Tensor& theta) {
  std::vector<float> sums;
  for (int64_t r = 0; r < theta.size(0); ++r) {
    double acc = 0.0;
    for (int64_t c = 0; c < theta.size(1); ++c) acc += theta[r][c].item<float>();
    sums.push_back(static_cast<float>(acc));
  }
  return sums;
}

// Runs `f` expecting a SimulatorError and returns its message.
template <typename F>
std::string ErrorOf(F&& f) {
  try {
    f();
  } catch (const SimulatorError& e) {
    return e.what();
  }
  ADD_FAILURE() << "expected a SimulatorError";
  return {};
}

TEST(CommandSimulator, SumsRowsExactlyOverSeveralBatchesIncludingALargeOne) {
  // argv[0] relative to the spec's folder, found there (not in PATH).
  CommandSimulator sim(Spec({"sum_rows.py"}), kDataDir);
  EXPECT_EQ(sim.resolved_argv()[0], kDataDir + "/sum_rows.py");
  EXPECT_EQ(sim.output_dim(), 1);
  EXPECT_EQ(sim.name(), "command");
  int64_t row = 0;
  for (int64_t n : {1, 5, 10000, 3}) {
    at::Tensor theta = QuarterTheta(n, 3, n);
    auto t0 = Clock::now();
    at::Tensor x = sim.simulate(theta, BatchInfo{1, 0, row});
    EXPECT_LT(SecondsSince(t0), 2.0) << "batch of " << n;
    ASSERT_EQ(x.sizes(), (at::IntArrayRef{n, 1}));
    ASSERT_EQ(x.scalar_type(), at::kFloat);
    std::vector<float> want = RowSums(theta);
    for (int64_t r = 0; r < n; ++r) ASSERT_EQ(x[r][0].item<float>(), want[r]) << "row " << r;
    row += n;
  }
  EXPECT_GT(sim.child_pid(), 0);
}

TEST(CommandSimulator, ReportsRowsAnsweredThroughTheProgressHook) {
  CommandSimulator sim(Spec({"sum_rows.py"}), kDataDir);
  BatchInfo batch{1, 0, 0};
  std::vector<int64_t> seen;
  batch.progress = [&](int64_t done) { seen.push_back(done); };
  sim.simulate(QuarterTheta(5000, 2, 1), batch);
  ASSERT_FALSE(seen.empty());
  EXPECT_EQ(seen.back(), 5000);
  EXPECT_TRUE(std::is_sorted(seen.begin(), seen.end()));
}

TEST(CommandSimulator, EchoRoundTripsFloatsExactlyWithoutDeadlock) {
  // 10000 x 4 echoed while still reading: ~400 KB each way, far beyond a pipe's
  // 64 KiB, so writing the batch before reading would hang until the timeout.
  CommandSimulator sim(Spec({"python3", "sum_rows.py", "--echo"}, 4, 5.0), kDataDir);
  EXPECT_EQ(sim.resolved_argv()[1], kDataDir + "/sum_rows.py");
  at::Tensor theta = AwkwardTheta(10000, 4);
  auto t0 = Clock::now();
  at::Tensor x = sim.simulate(theta, BatchInfo{});
  EXPECT_LT(SecondsSince(t0), 2.0);
  ASSERT_EQ(x.sizes(), theta.sizes());
  // Bitwise equal: -0.0 keeps its sign, FLT_MAX and denormals survive.
  for (int64_t i = 0; i < 10000 * 4; ++i) {
    float u = x.data_ptr<float>()[i], v = theta.data_ptr<float>()[i];
    if (std::memcmp(&u, &v, sizeof u) != 0) {
      ADD_FAILURE() << "element " << i << ": got " << u << ", want " << v;
      break;
    }
  }
  EXPECT_TRUE(std::signbit(x[0][1].item<float>()));
}

TEST(CommandSimulator, NonFiniteAnswersPassThrough) {
  auto sim =
      Sh("read h; i=0; while [ $i -lt 9 ]; do read row; i=$((i+1)); done;"
         "echo nan; echo inf; echo -INF; echo NaN; echo Infinity; echo +1.5;"
         "echo 1e39; echo -1e39; echo 1e-50",
         1);
  at::Tensor x = sim->simulate(QuarterTheta(9, 2), BatchInfo{});
  ASSERT_EQ(x.size(0), 9);
  EXPECT_TRUE(std::isnan(x[0][0].item<float>()));
  EXPECT_EQ(x[1][0].item<float>(), std::numeric_limits<float>::infinity());
  EXPECT_EQ(x[2][0].item<float>(), -std::numeric_limits<float>::infinity());
  EXPECT_TRUE(std::isnan(x[3][0].item<float>()));
  EXPECT_EQ(x[4][0].item<float>(), std::numeric_limits<float>::infinity());
  EXPECT_EQ(x[5][0].item<float>(), 1.5f);
  // Beyond float range: overflow is a (signed) infinity, underflow zero.
  EXPECT_EQ(x[6][0].item<float>(), std::numeric_limits<float>::infinity());
  EXPECT_EQ(x[7][0].item<float>(), -std::numeric_limits<float>::infinity());
  EXPECT_EQ(x[8][0].item<float>(), 0.0f);
  sim.reset();
  ExpectNoChildren();
}

TEST(CommandSimulator, TooFewLinesNamesCountsAndExitStatus) {
  auto sim = Sh("read h; read a; echo 1; exit 0");
  std::string msg = ErrorOf([&] { sim->simulate(QuarterTheta(3, 2), BatchInfo{}); });
  EXPECT_NE(msg.find("batch 1"), std::string::npos) << msg;
  EXPECT_NE(msg.find("expected 3 lines, got 1"), std::string::npos) << msg;
  EXPECT_NE(msg.find("exited with status 0"), std::string::npos) << msg;
  EXPECT_NE(msg.find("/bin/sh -c"), std::string::npos) << msg;  // names the program
  EXPECT_EQ(sim->child_pid(), -1);
  ExpectNoChildren();
  // Unusable from now on, and says why.
  std::string again = ErrorOf([&] { sim->simulate(QuarterTheta(3, 2), BatchInfo{0, 0, 3}); });
  EXPECT_NE(again.find("unusable"), std::string::npos) << again;
  EXPECT_NE(again.find("expected 3 lines, got 1"), std::string::npos) << again;
}

TEST(CommandSimulator, TooManyLinesIsAnError) {
  // One write, so both lines arrive together.
  auto sim = Sh("read h; read a; printf '1\\n2\\n'; cat >/dev/null");
  std::string msg = ErrorOf([&] { sim->simulate(QuarterTheta(1, 2), BatchInfo{}); });
  EXPECT_NE(msg.find("expected 1 line, got more: '2'"), std::string::npos) << msg;
  sim.reset();
  ExpectNoChildren();
}

TEST(CommandSimulator, WrongNumberOfNumbersNamesBatchRowAndLine) {
  // The first batch is fine, the second answers two numbers on its row 1.
  auto sim =
      Sh("read h; read a; echo 1;"
         "read h; read a; read b; read c; echo 1; echo '0.5 0.7'; echo 2; cat >/dev/null");
  sim->simulate(QuarterTheta(1, 2), BatchInfo{});
  std::string msg = ErrorOf([&] { sim->simulate(QuarterTheta(3, 2), BatchInfo{0, 0, 1}); });
  EXPECT_NE(msg.find("batch 2, row 1: expected 1 number, got 2: '0.5 0.7'"), std::string::npos)
      << msg;
  sim.reset();
  ExpectNoChildren();
}

TEST(CommandSimulator, UnparsableTextNamesTheToken) {
  auto sim = Sh("read h; read a; read b; echo 0.25 1; echo '2 abc'; cat >/dev/null", 2);
  std::string msg = ErrorOf([&] { sim->simulate(QuarterTheta(2, 1), BatchInfo{}); });
  EXPECT_NE(msg.find("batch 1, row 1: cannot parse 'abc' as a number"), std::string::npos) << msg;
  // Trailing garbage is not silently dropped either.
  auto sim2 = Sh("read h; read a; echo 1.5x; cat >/dev/null");
  std::string msg2 = ErrorOf([&] { sim2->simulate(QuarterTheta(1, 1), BatchInfo{}); });
  EXPECT_NE(msg2.find("cannot parse '1.5x' as a number"), std::string::npos) << msg2;
  sim.reset();
  sim2.reset();
  ExpectNoChildren();
}

TEST(CommandSimulator, CrashMidBatchReportsStatusAndLastStderr) {
  auto sim = Sh("read h; read a; echo 1; echo 'boom: out of cheese' >&2; exit 3");
  std::string msg = ErrorOf([&] { sim->simulate(QuarterTheta(4, 2), BatchInfo{}); });
  EXPECT_NE(msg.find("batch 1"), std::string::npos) << msg;
  EXPECT_NE(msg.find("expected 4 lines, got 1"), std::string::npos) << msg;
  EXPECT_NE(msg.find("exited with status 3"), std::string::npos) << msg;
  EXPECT_NE(msg.find("boom: out of cheese"), std::string::npos) << msg;
  EXPECT_EQ(msg.find('\n'), std::string::npos) << "one line: " << msg;
  ExpectNoChildren();
}

TEST(CommandSimulator, KilledBySignalIsReported) {
  auto sim = Sh("read h; kill -USR1 $$");  // USR1: no core dump
  std::string msg = ErrorOf([&] { sim->simulate(QuarterTheta(2, 1), BatchInfo{}); });
  EXPECT_NE(msg.find("killed by signal " + std::to_string(SIGUSR1)), std::string::npos) << msg;
  ExpectNoChildren();
}

TEST(CommandSimulator, ProgramThatStopsReadingDoesNotKillUsWithSigpipe) {
  // Closes its stdin at once: the 10000-row write hits EPIPE. Without SIGPIPE
  // handling this test binary would die here.
  auto sim = Sh("exec 0<&-; sleep 0.2; exit 4");
  std::string msg = ErrorOf([&] { sim->simulate(QuarterTheta(10000, 4), BatchInfo{}); });
  EXPECT_NE(msg.find("stopped reading its input"), std::string::npos) << msg;
  EXPECT_NE(msg.find("exited with status 4"), std::string::npos) << msg;
  sigset_t pending;
  sigemptyset(&pending);
  sigpending(&pending);
  EXPECT_FALSE(sigismember(&pending, SIGPIPE)) << "a SIGPIPE was left pending";
  ExpectNoChildren();
}

TEST(CommandSimulator, ProgramNotFoundIsReportedAtConstruction) {
  std::string msg = ErrorOf([] {
    CommandSimulator sim(Spec({"ivpost-no-such-program-42", "x"}), kDataDir);
  });
  EXPECT_NE(msg.find("'ivpost-no-such-program-42' not found"), std::string::npos) << msg;
  std::string msg2 = ErrorOf([] { CommandSimulator sim(Spec({"./missing.py"}), kDataDir); });
  EXPECT_NE(msg2.find("not found"), std::string::npos) << msg2;
  EXPECT_THROW({ CommandSimulator s(Spec({}), kDataDir); }, std::invalid_argument);
  EXPECT_THROW({ CommandSimulator s(Spec({"/bin/sh"}, 0), kDataDir); }, std::invalid_argument);
  EXPECT_THROW({ CommandSimulator s(Spec({"/bin/sh"}, 1, 0.0), kDataDir); }, std::invalid_argument);
}

TEST(CommandSimulator, NonExecutableAndUnexecutableFilesAreReported) {
  char dir_template[] = "/tmp/ivpost-cmd-XXXXXX";
  ASSERT_NE(::mkdtemp(dir_template), nullptr);
  const std::string dir = dir_template;
  {
    std::ofstream(dir + "/plain.txt") << "not a program\n";
    ::chmod((dir + "/plain.txt").c_str(), 0644);
    std::string msg = ErrorOf([&] { CommandSimulator sim(Spec({"plain.txt"}), dir); });
    EXPECT_NE(msg.find("not an executable file"), std::string::npos) << msg;
  }
  {
    // Executable bit but no #! line and not a binary: execve fails (ENOEXEC)
    // in the child, which must come back as a start failure, not a wrong count.
    std::ofstream(dir + "/junk") << "not a program\n";
    ::chmod((dir + "/junk").c_str(), 0755);
    CommandSimulator sim(Spec({"junk"}), dir);
    std::string msg = ErrorOf([&] { sim.simulate(QuarterTheta(2, 1), BatchInfo{}); });
    EXPECT_NE(msg.find("cannot start the program"), std::string::npos) << msg;
    EXPECT_NE(msg.find("Exec format error"), std::string::npos) << msg;
    EXPECT_EQ(sim.child_pid(), -1);
    ExpectNoChildren();
  }
  std::remove((dir + "/plain.txt").c_str());
  std::remove((dir + "/junk").c_str());
  ::rmdir(dir.c_str());
}

TEST(CommandSimulator, TimeoutKillsTheProgramQuickly) {
  auto sim = Sh("read h; sleep 30", 1, 0.5);
  auto t0 = Clock::now();
  std::string msg = ErrorOf([&] { sim->simulate(QuarterTheta(2, 1), BatchInfo{}); });
  double elapsed = SecondsSince(t0);
  EXPECT_NE(msg.find("batch 1: timed out after 0.5 s"), std::string::npos) << msg;
  EXPECT_GE(elapsed, 0.45);
  EXPECT_LT(elapsed, 1.5);
  ExpectNoChildren();
}

TEST(CommandSimulator, TimeoutEscalatesToSigkillForAProgramIgnoringSigterm) {
  const int fds_before = OpenFdCount();
  auto sim = Sh("trap '' TERM; sleep 30", 1, 0.3);
  auto t0 = Clock::now();
  std::string msg = ErrorOf([&] { sim->simulate(QuarterTheta(2, 1), BatchInfo{}); });
  EXPECT_NE(msg.find("timed out after 0.3 s"), std::string::npos) << msg;
  EXPECT_NE(msg.find("SIGKILL"), std::string::npos) << msg;
  EXPECT_LT(SecondsSince(t0), 2.0);
  ExpectNoChildren();
  EXPECT_EQ(OpenFdCount(), fds_before) << "the error path leaked file descriptors";
}

TEST(CommandSimulator, StderrLinesReachTheLog) {
  auto sink = std::make_shared<spdlog::sinks::ringbuffer_sink_mt>(64);
  auto logger = std::make_shared<spdlog::logger>("ivpost", sink);
  spdlog::drop("ivpost");
  spdlog::register_logger(logger);
  {
    auto sim =
        Sh("echo 'hello from the program' >&2; read h; read a; echo 1;"
           "printf 'second line\\nno newline at the end' >&2");
    at::Tensor x = sim->simulate(QuarterTheta(1, 1), BatchInfo{});
    EXPECT_EQ(x[0][0].item<float>(), 1.0f);
  }  // destruction joins the stderr reader
  spdlog::drop("ivpost");
  std::vector<std::string> lines = sink->last_formatted();
  auto has = [&](const std::string& s) {
    for (auto& l : lines)
      if (l.find(s) != std::string::npos) return true;
    return false;
  };
  EXPECT_TRUE(has("[command] hello from the program"));
  EXPECT_TRUE(has("[command] second line"));
  EXPECT_TRUE(has("[command] no newline at the end"));
  ExpectNoChildren();
}

TEST(CommandSimulator, ChildIsReapedOnDestructionEvenIfItIgnoresEof) {
  pid_t pid = -1;
  const int fds_before = OpenFdCount();
  auto t0 = Clock::now();
  {
    auto sim = Sh("read h; read a; echo 1; sleep 30");
    sim->simulate(QuarterTheta(1, 1), BatchInfo{});
    pid = static_cast<pid_t>(sim->child_pid());
    ASSERT_GT(pid, 0);
    EXPECT_EQ(::kill(pid, 0), 0) << "running while the simulator lives";
  }
  EXPECT_LT(SecondsSince(t0), 2.5);
  errno = 0;
  EXPECT_EQ(::waitpid(pid, nullptr, WNOHANG), -1);
  EXPECT_EQ(errno, ECHILD);
  ExpectNoChildren();
  EXPECT_EQ(OpenFdCount(), fds_before) << "the simulator leaked file descriptors";
}

TEST(CommandSimulator, ShapeAndDtypeAreChecked) {
  CommandSimulator sim(Spec({"sum_rows.py"}), kDataDir);
  try {
    sim.simulate(at::zeros({3}, at::kFloat), BatchInfo{});
    ADD_FAILURE() << "1-D theta accepted";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("[B, D]"), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find("[3]"), std::string::npos) << e.what();
  }
  EXPECT_THROW(sim.simulate(at::zeros({2, 2}, at::kDouble), BatchInfo{}), std::invalid_argument);
  // A bad call does not break the simulator; an empty batch starts nothing.
  at::Tensor empty = sim.simulate(at::zeros({0, 2}, at::kFloat), BatchInfo{});
  EXPECT_EQ(empty.sizes(), (at::IntArrayRef{0, 1}));
  EXPECT_EQ(sim.child_pid(), -1);
  at::Tensor x = sim.simulate(QuarterTheta(2, 2), BatchInfo{});
  EXPECT_EQ(x[1][0].item<float>(), RowSums(QuarterTheta(2, 2))[1]);
}

TEST(CommandSimulator, OutputBetweenBatchesIsAnError) {
  // Answers its row and then an unrequested extra line shortly after: caught
  // as surplus in batch 1, or as unexpected output before/inside batch 2.
  auto sim = Sh("while read h; do read a; echo 1; sleep 0.05; echo 7; done");
  std::string msg = ErrorOf([&] {
    sim->simulate(QuarterTheta(1, 1), BatchInfo{});
    std::this_thread::sleep_for(std::chrono::milliseconds(200));
    sim->simulate(QuarterTheta(1, 1), BatchInfo{0, 0, 1});
  });
  EXPECT_TRUE(msg.find("between batches: '7'") != std::string::npos ||
              msg.find("got more: '7'") != std::string::npos)
      << msg;
  sim.reset();
  ExpectNoChildren();
}

// The example program: deterministic given (IVPOST_SEED, row), whatever the
// batching, and a sensible reward.
class CommandExample : public ::testing::Test {
 protected:
  static at::Tensor Theta() {
    at::Tensor t = at::empty({100, 2}, at::kFloat);
    for (int64_t r = 0; r < 100; ++r) {
      t[r][0] = 0.1f + 1.3f * static_cast<float>((r * 37) % 100) / 100.0f;
      t[r][1] = 5.0f + 10.0f * static_cast<float>((r * 61) % 100) / 100.0f;
    }
    t[0][0] = static_cast<float>(M_PI / 4);  // lands at 10 m: the target
    t[0][1] = static_cast<float>(std::sqrt(9.81 * 10.0));
    t[1][0] = static_cast<float>(M_PI / 4);  // lands at ~2.5 m
    t[1][1] = 5.0f;
    t[2][0] = -1.0f;  // impossible throw: a failed rollout
    return t;
  }
  static std::unique_ptr<CommandSimulator> Make() {
    // python3 from PATH, the script relative to the spec's folder.
    return std::make_unique<CommandSimulator>(Spec({"python3", "command_example.py"}),
                                              kExperiments);
  }
  static void ExpectSame(const at::Tensor& a, const at::Tensor& b) {
    ASSERT_EQ(a.sizes(), b.sizes());
    for (int64_t r = 0; r < a.size(0); ++r) {
      float u = a[r][0].item<float>(), v = b[r][0].item<float>();
      if (std::isnan(u)) {
        EXPECT_TRUE(std::isnan(v)) << "row " << r;
      } else {
        EXPECT_EQ(u, v) << "row " << r;
      }
    }
  }
};

TEST_F(CommandExample, RewardIsSensible) {
  at::Tensor x = Make()->simulate(Theta(), BatchInfo{7, 0, 0});
  EXPECT_GT(x[0][0].item<float>(), 0.9f);
  EXPECT_LT(x[1][0].item<float>(), 1e-6f);
  EXPECT_TRUE(std::isnan(x[2][0].item<float>()));
  for (int64_t r = 3; r < 100; ++r) {
    float v = x[r][0].item<float>();
    EXPECT_TRUE(v >= 0.0f && v <= 1.0f) << "row " << r << ": " << v;
  }
}

TEST_F(CommandExample, DeterministicGivenSeedAndRowWhateverTheBatching) {
  at::Tensor theta = Theta();
  at::Tensor whole = Make()->simulate(theta, BatchInfo{7, 0, 0});

  auto split = Make();
  at::Tensor a = split->simulate(theta.slice(0, 0, 50).contiguous(), BatchInfo{7, 0, 0});
  at::Tensor b = split->simulate(theta.slice(0, 50, 100).contiguous(), BatchInfo{7, 1, 50});
  ExpectSame(at::cat({a, b}), whole);

  // A fresh program that starts at row 50 (a resumed run) draws the same noise.
  at::Tensor late = Make()->simulate(theta.slice(0, 50, 100).contiguous(), BatchInfo{7, 1, 50});
  ExpectSame(late, whole.slice(0, 50, 100));

  // Rows out of sequence restart the program rather than miscounting.
  pid_t before = static_cast<pid_t>(split->child_pid());
  at::Tensor again = split->simulate(theta.slice(0, 0, 50).contiguous(), BatchInfo{7, 2, 0});
  EXPECT_NE(split->child_pid(), before);
  ExpectSame(again, a);

  // Another seed, other noise.
  at::Tensor other = Make()->simulate(theta, BatchInfo{8, 0, 0});
  int differ = 0;
  for (int64_t r = 3; r < 100; ++r)
    differ += other[r][0].item<float>() != whole[r][0].item<float>();
  EXPECT_GT(differ, 50);
}

}  // namespace
