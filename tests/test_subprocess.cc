// Tests for util/subprocess: real children (/bin/sh, printf, python3) started
// from an argv vector, without a shell in between.

#include <gtest/gtest.h>
#include <signal.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <string>
#include <thread>
#include <vector>

#include "ivpost/util/subprocess.h"
#include "ivpost/util/timer.h"
#include "tests/test_support.h"

namespace {

using ivpost::testing::ExpectNoChildren;
using ivpost::testing::OpenFdCount;
using ivpost::util::Clock;
using ivpost::util::ProcessResult;
using ivpost::util::RunOptions;
using ivpost::util::RunProcess;
using ivpost::util::SecondsSince;
using ivpost::util::SpawnError;
using ivpost::util::SpawnOptions;
using ivpost::util::Stream;
using ivpost::util::Subprocess;

// Alive: it exists and is not a zombie waiting for its (new) parent to reap it.
bool ProcessAlive(pid_t pid) {
  std::ifstream stat("/proc/" + std::to_string(pid) + "/stat");
  std::string line;
  if (!std::getline(stat, line)) return false;
  const size_t paren = line.rfind(')');
  return paren != std::string::npos && paren + 2 < line.size() && line[paren + 2] != 'Z';
}

TEST(RunProcess, ArgumentsPassThroughUnchanged) {
  // Spaces, quotes, a shell metacharacter, an empty argument, a newline: each
  // reaches the program as one argument, byte for byte.
  const std::vector<std::string> args = {"two words", "it's", "\"double\"", "$HOME; rm -rf /",
                                         "",          "a\nb", "*"};
  std::vector<std::string> argv = {"printf", "[%s]\\n"};
  argv.insert(argv.end(), args.begin(), args.end());
  ProcessResult r = RunProcess(argv);
  ASSERT_TRUE(r.ok()) << r.Describe() << ": " << r.stderr_text;
  std::string want;
  for (const auto& a : args) want += "[" + a + "]\n";
  EXPECT_EQ(r.stdout_text, want);
  EXPECT_EQ(r.stderr_text, "");
  ExpectNoChildren();
}

TEST(RunProcess, ReportsExitCodesAndCapturesBothStreams) {
  ProcessResult r = RunProcess({"/bin/sh", "-c", "echo out; echo err >&2; exit 3"});
  EXPECT_EQ(r.exit_code, 3);
  EXPECT_EQ(r.signal, 0);
  EXPECT_FALSE(r.timed_out);
  EXPECT_FALSE(r.ok());
  EXPECT_EQ(r.stdout_text, "out\n");
  EXPECT_EQ(r.stderr_text, "err\n");
  EXPECT_EQ(r.Describe(), "exited with status 3");
  EXPECT_TRUE(RunProcess({"true"}).ok());
  EXPECT_EQ(RunProcess({"false"}).exit_code, 1);
  ExpectNoChildren();
}

TEST(RunProcess, MergesStderrIntoStdoutInOrder) {
  RunOptions opts;
  opts.stderr_mode = Stream::kStdout;
  ProcessResult r = RunProcess({"/bin/sh", "-c", "echo 1; echo 2 >&2; echo 3"}, opts);
  EXPECT_TRUE(r.ok());
  EXPECT_EQ(r.stdout_text, "1\n2\n3\n");
  EXPECT_EQ(r.stderr_text, "");
}

TEST(RunProcess, DiscardsAndFeedsInput) {
  RunOptions opts;
  opts.stdout_mode = Stream::kNull;
  ProcessResult quiet = RunProcess({"echo", "hidden"}, opts);
  EXPECT_TRUE(quiet.ok());
  EXPECT_EQ(quiet.stdout_text, "");

  RunOptions feed;
  feed.input = "line one\nline two\n";
  ProcessResult r = RunProcess({"cat"}, feed);
  EXPECT_TRUE(r.ok());
  EXPECT_EQ(r.stdout_text, feed.input);

  // Without input, stdin is /dev/null: a reader sees EOF at once.
  EXPECT_EQ(RunProcess({"cat"}).stdout_text, "");
}

TEST(RunProcess, SetsEnvironmentVariables) {
  RunOptions opts;
  opts.env = {{"IVPOST_TEST_VAR", "a b"}, {"HOME", "/nowhere"}};
  ProcessResult r =
      RunProcess({"/bin/sh", "-c", "printf '%s|%s' \"$IVPOST_TEST_VAR\" \"$HOME\""}, opts);
  EXPECT_EQ(r.stdout_text, "a b|/nowhere");
}

TEST(RunProcess, ReportsTheSignalThatKilledIt) {
  ProcessResult r = RunProcess({"/bin/sh", "-c", "kill -USR1 $$"});
  EXPECT_EQ(r.signal, SIGUSR1);
  EXPECT_EQ(r.exit_code, -1);
  EXPECT_FALSE(r.ok());
  EXPECT_NE(r.Describe().find("killed by signal " + std::to_string(SIGUSR1)), std::string::npos)
      << r.Describe();
  ExpectNoChildren();
}

TEST(RunProcess, TimeoutKillsTheWholeProcessGroup) {
  // The shell starts a grandchild that sleeps and records its pid; the timeout
  // must stop both, not only the shell.
  const std::string pid_file = "/tmp/ivpost-subprocess-grandchild-" + std::to_string(::getpid());
  RunOptions opts;
  opts.timeout_s = 0.5;
  auto t0 = Clock::now();
  ProcessResult r =
      RunProcess({"/bin/sh", "-c", "sleep 30 & echo $! > '" + pid_file + "'; wait"}, opts);
  const double elapsed = SecondsSince(t0);
  EXPECT_TRUE(r.timed_out);
  EXPECT_EQ(r.signal, SIGKILL);
  EXPECT_FALSE(r.ok());
  EXPECT_EQ(r.Describe(), "timed out and was killed");
  EXPECT_GE(elapsed, 0.45);
  EXPECT_LT(elapsed, 1.5) << "the grandchild kept the pipes open";
  pid_t grandchild = -1;
  std::ifstream(pid_file) >> grandchild;
  std::remove(pid_file.c_str());
  ASSERT_GT(grandchild, 0);
  // It was reparented to init (or a subreaper), which reaps it shortly.
  bool gone = false;
  for (int i = 0; i < 100 && !gone; ++i) {
    gone = !ProcessAlive(grandchild);
    if (!gone) std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  EXPECT_TRUE(gone) << "grandchild " << grandchild << " survived the timeout";
  ExpectNoChildren();
}

TEST(RunProcess, LeftoversInTheGroupDoNotHangAFinishedCall) {
  // The shell exits at once, its background child holds stdout open.
  auto t0 = Clock::now();
  ProcessResult r = RunProcess({"/bin/sh", "-c", "sleep 30 & echo started"});
  EXPECT_TRUE(r.ok()) << r.Describe();
  EXPECT_EQ(r.stdout_text, "started\n");
  EXPECT_LT(SecondsSince(t0), 1.5);
}

TEST(RunProcess, MissingProgramIsAClearError) {
  try {
    RunProcess({"ivpost-no-such-program-42", "x"});
    ADD_FAILURE() << "expected a SpawnError";
  } catch (const SpawnError& e) {
    EXPECT_EQ(e.stage(), SpawnError::Stage::kNotFound);
    EXPECT_EQ(std::string(e.what()),
              "cannot start 'ivpost-no-such-program-42': program not found on PATH");
  }
  try {
    RunProcess({"/nonexistent/dir/tool"});
    ADD_FAILURE() << "expected a SpawnError";
  } catch (const SpawnError& e) {
    EXPECT_EQ(e.stage(), SpawnError::Stage::kExec);
    EXPECT_EQ(e.error_number(), ENOENT);
    EXPECT_NE(std::string(e.what()).find("No such file or directory"), std::string::npos)
        << e.what();
  }
  EXPECT_THROW(RunProcess({}), std::invalid_argument);
  RunOptions merged_stdout;
  merged_stdout.stdout_mode = Stream::kStdout;  // only stderr can follow stdout
  EXPECT_THROW(RunProcess({"true"}, merged_stdout), std::invalid_argument);
  ExpectNoChildren();
}

TEST(RunProcess, LargeOutputOnBothStreamsWithoutDeadlock) {
  // 4 MB on stdout and 4 MB on stderr while 4 MB of input is fed: far beyond
  // a pipe's 64 KiB, so a reader that drained one stream at a time would hang.
  RunOptions opts;
  opts.input.assign(4 << 20, 'x');
  opts.timeout_s = 20;
  ProcessResult r = RunProcess(
      {"python3", "-c",
       "import sys\n"
       "data = sys.stdin.buffer.read()\n"
       "for i in range(64):\n"
       "    sys.stdout.buffer.write(b'o' * 65536); sys.stderr.buffer.write(b'e' * 65536)\n"
       "sys.stdout.write(str(len(data)))\n"},
      opts);
  ASSERT_TRUE(r.ok()) << r.Describe() << ": " << r.stderr_text.substr(0, 200);
  EXPECT_EQ(r.stdout_text.size(), (64u << 16) + 7);
  EXPECT_EQ(r.stdout_text.substr(64 << 16), "4194304");
  EXPECT_EQ(r.stderr_text, std::string(64 << 16, 'e'));
}

TEST(RunProcess, ProgramThatIgnoresItsInputDoesNotKillUsWithSigpipe) {
  RunOptions opts;
  opts.input.assign(1 << 20, 'x');
  ProcessResult r = RunProcess({"/bin/sh", "-c", "exec 0<&-; exit 4"}, opts);
  EXPECT_EQ(r.exit_code, 4);
  sigset_t pending;
  sigemptyset(&pending);
  sigpending(&pending);
  EXPECT_FALSE(sigismember(&pending, SIGPIPE)) << "a SIGPIPE was left pending";
}

TEST(Subprocess, OwnProcessGroupPipesAndNoLeaks) {
  const int fds_before = OpenFdCount();
  {
    Subprocess p = Subprocess::Start({"/bin/sh", "-c", "read line; echo \"got $line\"; exit 5"});
    EXPECT_EQ(::getpgid(p.pid()), p.pid());
    ASSERT_GE(p.stdin_fd(), 3);
    ASSERT_GE(p.stdout_fd(), 3);
    ASSERT_GE(p.stderr_fd(), 3);
    ASSERT_EQ(::write(p.stdin_fd(), "hi\n", 3), 3);
    p.CloseStdin();
    char buf[64];
    ssize_t n = ::read(p.stdout_fd(), buf, sizeof buf);
    EXPECT_EQ(std::string(buf, n > 0 ? n : 0), "got hi\n");
    p.Wait();
    EXPECT_TRUE(p.reaped());
    EXPECT_EQ(p.status().exit_code, 5);
    EXPECT_EQ(p.status().Describe(), "exited with status 5");
  }
  EXPECT_EQ(OpenFdCount(), fds_before);
  ExpectNoChildren();
}

TEST(Subprocess, DestructionKillsAndReapsARunningChild) {
  const int fds_before = OpenFdCount();
  pid_t pid = -1;
  auto t0 = Clock::now();
  {
    SpawnOptions opts;
    opts.stdin_mode = Stream::kNull;
    Subprocess p = Subprocess::Start({"sleep", "30"}, opts);
    EXPECT_EQ(p.stdin_fd(), -1);
    pid = p.pid();
    EXPECT_FALSE(p.TryReap());
    EXPECT_FALSE(p.WaitFor(0.05));
    Subprocess moved = std::move(p);  // the moved-from one owns nothing
    EXPECT_EQ(moved.pid(), pid);
  }
  EXPECT_LT(SecondsSince(t0), 1.0);
  EXPECT_FALSE(ProcessAlive(pid));
  EXPECT_EQ(OpenFdCount(), fds_before);
  ExpectNoChildren();
}

TEST(Subprocess, ExecFailureComesBackAsSpawnError) {
  char dir_template[] = "/tmp/ivpost-subprocess-XXXXXX";
  ASSERT_NE(::mkdtemp(dir_template), nullptr);
  const std::string junk = std::string(dir_template) + "/junk";
  std::ofstream(junk) << "not a program\n";
  ::chmod(junk.c_str(), 0755);
  const int fds_before = OpenFdCount();
  try {
    Subprocess::Start({junk});
    ADD_FAILURE() << "expected a SpawnError";
  } catch (const SpawnError& e) {
    EXPECT_EQ(e.stage(), SpawnError::Stage::kExec);
    EXPECT_EQ(e.error_number(), ENOEXEC);
    EXPECT_EQ(std::string(e.what()), "cannot start '" + junk + "': Exec format error");
  }
  EXPECT_EQ(OpenFdCount(), fds_before);
  ExpectNoChildren();
  std::remove(junk.c_str());
  ::rmdir(dir_template);
}

TEST(FindProgram, LooksUpPathLikeExecvp) {
  EXPECT_EQ(ivpost::util::FindProgram("/bin/sh"), "/bin/sh");
  EXPECT_EQ(ivpost::util::FindProgram("./relative"), "./relative");
  const std::string sh = ivpost::util::FindProgram("sh");
  EXPECT_FALSE(sh.empty());
  EXPECT_EQ(sh.substr(sh.size() - 3), "/sh");
  EXPECT_EQ(ivpost::util::FindProgram("ivpost-no-such-program-42"), "");
  EXPECT_EQ(ivpost::util::FindProgram(""), "");
}

}  // namespace
