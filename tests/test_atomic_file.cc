// util/atomic_file: every write complete or absent (issue 15, items 2 and 3).
// A full disk is simulated portably with RLIMIT_FSIZE in a forked child (writes past
// the limit fail with EFBIG once SIGXFSZ is ignored, setrlimit(2)) and with /dev/full
// (every write fails with ENOSPC, null(4)); no mount is needed.
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <sstream>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#include "ivpost/inference/dataset.h"
#include "ivpost/io/csv.h"
#include "ivpost/util/atomic_file.h"
#include "tests/test_support.h"

namespace fs = std::filesystem;
using ivpost::util::AtomicWriteStream;
using ivpost::util::AtomicWriteText;
using ivpost::util::RemoveStaleTemporaries;
using ivpost::util::TemporaryPath;

namespace {

// Names under `dir` that look like temporaries (".tmp" anywhere in the name).
std::vector<std::string> Temporaries(const fs::path& dir) {
  std::vector<std::string> found;
  for (const auto& e : fs::recursive_directory_iterator(dir))
    if (e.path().filename().string().find(".tmp") != std::string::npos)
      found.push_back(e.path().string());
  return found;
}

// Runs `write` in a child whose file-size limit is `limit` bytes. Exit 0: it threw
// std::runtime_error naming `path` and EFBIG's text; 2: it did not throw; 3: another
// message; 4: another exception. A signal (SIGABRT from std::terminate) shows as such.
int WriteUnderFileSizeLimit(const std::string& path, rlim_t limit,
                            const std::function<void()>& write) {
  const pid_t pid = ::fork();
  if (pid == 0) {
    ::signal(SIGXFSZ, SIG_IGN);
    const rlimit r{limit, limit};
    ::setrlimit(RLIMIT_FSIZE, &r);
    try {
      write();
    } catch (const std::runtime_error& e) {
      const std::string m = e.what();
      const bool ok = m.rfind(path + ":", 0) == 0 && m.find(std::strerror(EFBIG)) != m.npos &&
                      m.find('\n') == m.npos;
      ::_exit(ok ? 0 : 3);
    } catch (...) {
      ::_exit(4);
    }
    ::_exit(2);
  }
  int status = 0;
  ::waitpid(pid, &status, 0);
  if (WIFSIGNALED(status)) return 128 + WTERMSIG(status);
  return WEXITSTATUS(status);
}

}  // namespace

TEST(AtomicFile, TemporaryNameCarriesThePid) {
  EXPECT_EQ(TemporaryPath("run/metrics.csv"), "run/metrics.csv.tmp." + std::to_string(::getpid()));
}

TEST(AtomicFile, WritesAndReplacesLeavingNoTemporary) {
  const fs::path dir = ivpost::testing::TempDir("atomic", "replace");
  const std::string path = (dir / "a.txt").string();
  AtomicWriteText(path, "first\n");
  AtomicWriteText(path, "second\n");
  EXPECT_EQ(ivpost::testing::ReadFile(path), "second\n");
  EXPECT_TRUE(Temporaries(dir).empty());
  fs::remove_all(dir);
}

TEST(AtomicFile, FollowsSymlinksAndKeepsThem) {
  const fs::path dir = ivpost::testing::TempDir("atomic", "symlink");
  fs::create_directories(dir / "real");
  std::ofstream(dir / "real" / "target.csv") << "old\n";
  fs::create_symlink("real/target.csv", dir / "link.csv");  // relative to the link's folder
  fs::create_symlink(dir / "link.csv", dir / "link2.csv");  // a chain, absolute
  AtomicWriteText((dir / "link2.csv").string(), "new\n");
  EXPECT_TRUE(fs::is_symlink(fs::symlink_status(dir / "link.csv")));
  EXPECT_TRUE(fs::is_symlink(fs::symlink_status(dir / "link2.csv")));
  EXPECT_EQ(ivpost::testing::ReadFile(dir / "real" / "target.csv"), "new\n");
  // A dangling link creates its target.
  fs::create_symlink("real/later.csv", dir / "dangling.csv");
  AtomicWriteText((dir / "dangling.csv").string(), "made\n");
  EXPECT_TRUE(fs::is_symlink(fs::symlink_status(dir / "dangling.csv")));
  EXPECT_EQ(ivpost::testing::ReadFile(dir / "real" / "later.csv"), "made\n");
  EXPECT_TRUE(Temporaries(dir).empty());
  fs::remove_all(dir);
}

TEST(AtomicFile, WritesAFifoInPlace) {
  const fs::path dir = ivpost::testing::TempDir("atomic", "fifo");
  const fs::path fifo = dir / "pipe.csv";
  ASSERT_EQ(::mkfifo(fifo.c_str(), 0600), 0) << std::strerror(errno);
  std::string got;
  std::thread reader([&] { got = ivpost::testing::ReadFile(fifo); });
  AtomicWriteText(fifo.string(), "through the pipe\n");
  reader.join();
  EXPECT_EQ(got, "through the pipe\n");
  struct stat st {};
  ASSERT_EQ(::lstat(fifo.c_str(), &st), 0);
  EXPECT_TRUE(S_ISFIFO(st.st_mode));
  EXPECT_TRUE(Temporaries(dir).empty());
  fs::remove_all(dir);
}

TEST(AtomicFile, WritesStdoutInPlace) {
  testing::internal::CaptureStdout();
  AtomicWriteText("-", "to stdout\n");
  EXPECT_EQ(testing::internal::GetCapturedStdout(), "to stdout\n");
}

TEST(AtomicFile, ADeviceIsWrittenInPlaceAndAFullOneReported) {
  struct stat st {};
  if (::stat("/dev/full", &st) != 0 || !S_ISCHR(st.st_mode)) GTEST_SKIP() << "no /dev/full";
  try {
    AtomicWriteText("/dev/full", "x\n");
    FAIL() << "no error writing /dev/full";
  } catch (const std::runtime_error& e) {
    EXPECT_EQ(std::string(e.what()),
              std::string("/dev/full: cannot write: write: ") + std::strerror(ENOSPC));
  }
  ASSERT_EQ(::lstat("/dev/full", &st), 0);
  EXPECT_TRUE(S_ISCHR(st.st_mode)) << "/dev/full was replaced";
  EXPECT_FALSE(fs::exists("/dev/full.tmp." + std::to_string(::getpid())));
  AtomicWriteText("/dev/null", "discarded\n");  // a device that accepts writes
  ASSERT_EQ(::lstat("/dev/null", &st), 0);
  EXPECT_TRUE(S_ISCHR(st.st_mode));
}

TEST(AtomicFile, ADiskFullTextWriteKeepsTheOldFile) {
  const fs::path dir = ivpost::testing::TempDir("atomic", "full_text");
  const std::string path = (dir / "metrics.csv").string();
  AtomicWriteText(path, "old\n");
  const int rc = WriteUnderFileSizeLimit(
      path, 1024, [&] { AtomicWriteText(path, std::string(64 * 1024, 'x')); });
  EXPECT_EQ(rc, 0);
  EXPECT_EQ(ivpost::testing::ReadFile(path), "old\n");
  EXPECT_TRUE(Temporaries(dir).empty());
  fs::remove_all(dir);
}

// Before the fix, LibTorch's zip writer threw c10::Error from its destructor
// (inline_container.cc "unexpected pos") and the process aborted with SIGABRT.
TEST(AtomicFile, ADiskFullArchiveWriteThrowsKeepsTheOldFileAndLeavesNoTemporary) {
  const fs::path dir = ivpost::testing::TempDir("atomic", "full_archive");
  const std::string path = (dir / "data.pt").string();
  ivpost::inference::Dataset small(2, 3);
  small.Append(at::zeros({4, 2}), at::zeros({4, 3}), 1);
  small.Save(path);
  const std::string before = ivpost::testing::ReadFile(path);
  const int rc = WriteUnderFileSizeLimit(path, 64 * 1024, [&] {
    ivpost::inference::Dataset big(2, 3);
    big.Append(at::rand({20000, 2}), at::rand({20000, 3}), 1);
    big.Save(path);
  });
  EXPECT_EQ(rc, 0);
  EXPECT_EQ(ivpost::testing::ReadFile(path), before);
  EXPECT_TRUE(Temporaries(dir).empty());
  const auto loaded = ivpost::inference::Dataset::Load(path);
  EXPECT_EQ(loaded.size(), 4);
  fs::remove_all(dir);
}

TEST(AtomicFile, AStreamWriterErrorNamesTheFileInOneLine) {
  const fs::path dir = ivpost::testing::TempDir("atomic", "stream_error");
  const std::string path = (dir / "c.pt").string();
  try {
    AtomicWriteStream(path, [](std::ostream& out) {
      out << "partial";
      throw std::logic_error("serializer failed\n  at frame 1\n  at frame 2");
    });
    FAIL() << "no error";
  } catch (const std::runtime_error& e) {
    EXPECT_EQ(std::string(e.what()), path + ": cannot write: serializer failed");
  }
  EXPECT_FALSE(fs::exists(path));
  EXPECT_TRUE(Temporaries(dir).empty());
  fs::remove_all(dir);
}

TEST(AtomicFile, RemovesOnlyTheTemporariesOfDeadWriters) {
  const fs::path dir = ivpost::testing::TempDir("atomic", "stale");
  fs::create_directories(dir / "round_1");
  const pid_t dead = ::fork();
  if (dead == 0) ::_exit(0);
  ::waitpid(dead, nullptr, 0);
  const std::string mine = std::to_string(::getpid()), gone = std::to_string(dead);
  for (const fs::path p :
       {dir / ("certificate.pt.tmp." + gone), dir / "round_1" / ("simulations.csv.tmp." + gone),
        dir / ("metrics.csv.tmp." + mine), dir / "notes.tmp.txt"})
    std::ofstream(p) << "x";
  EXPECT_EQ(RemoveStaleTemporaries(dir.string()), 2);
  EXPECT_FALSE(fs::exists(dir / ("certificate.pt.tmp." + gone)));
  EXPECT_FALSE(fs::exists(dir / "round_1" / ("simulations.csv.tmp." + gone)));
  EXPECT_TRUE(fs::exists(dir / ("metrics.csv.tmp." + mine)));
  EXPECT_TRUE(fs::exists(dir / "notes.tmp.txt"));
  EXPECT_EQ(RemoveStaleTemporaries((dir / "missing").string()), 0);
  fs::remove_all(dir);
}

// io::WriteCsv (every CSV output, `ivpost sample --out` included) keeps the same promises.
TEST(AtomicFile, CsvFollowsSymlinksAndWritesDevicesInPlace) {
  const fs::path dir = ivpost::testing::TempDir("atomic", "csv");
  std::ofstream(dir / "target.csv") << "old\n";
  fs::create_symlink("target.csv", dir / "link.csv");
  ivpost::io::WriteCsv((dir / "link.csv").string(), {"a", "b"}, at::ones({1, 2}));
  EXPECT_TRUE(fs::is_symlink(fs::symlink_status(dir / "link.csv")));
  EXPECT_EQ(ivpost::testing::ReadFile(dir / "target.csv"), "a,b\n1,1\n");
  EXPECT_TRUE(Temporaries(dir).empty());
  fs::remove_all(dir);

  struct stat st {};
  if (::stat("/dev/full", &st) != 0 || !S_ISCHR(st.st_mode)) GTEST_SKIP() << "no /dev/full";
  EXPECT_THROW(ivpost::io::WriteCsv("/dev/full", {"a"}, at::ones({2, 1})), std::runtime_error);
  ASSERT_EQ(::lstat("/dev/full", &st), 0);
  EXPECT_TRUE(S_ISCHR(st.st_mode)) << "/dev/full was replaced";
}
