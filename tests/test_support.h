// Helpers shared by the test binaries: per-process temporary folders, running
// a shell command with its output, and whether Debian's Python has torch.
#pragma once

#include <gtest/gtest.h>
#include <sys/wait.h>
#include <unistd.h>

#include <array>
#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <string>

namespace ivpost::testing {

/// Debian's Python (python3-torch, python3-numpy); the default python3 may lack torch.
inline constexpr const char* kPython = "/usr/bin/python3";

/// A fresh, empty /tmp/ivpost_<prefix>_<name>_<pid>.
inline std::filesystem::path TempDir(const std::string& prefix, const std::string& name) {
  namespace fs = std::filesystem;
  const fs::path d = fs::temp_directory_path() /
                     ("ivpost_" + prefix + "_" + name + "_" + std::to_string(::getpid()));
  fs::remove_all(d);
  fs::create_directories(d);
  return d;
}

struct ShellResult {
  int code;
  std::string out;  ///< stdout and stderr together
};

/// Runs `cmd` with sh, returns its exit code (-1 if it did not exit) and output.
inline ShellResult Shell(const std::string& cmd) {
  ShellResult r{};
  FILE* pipe = ::popen((cmd + " 2>&1").c_str(), "r");
  if (!pipe) return {-1, "popen failed"};
  std::array<char, 4096> buf{};
  while (size_t n = std::fread(buf.data(), 1, buf.size(), pipe)) r.out.append(buf.data(), n);
  const int status = ::pclose(pipe);
  r.code = WIFEXITED(status) ? WEXITSTATUS(status) : -1;
  return r;
}

/// True when kPython exists and imports torch and numpy (cached).
inline bool PythonHasTorch() {
  static const bool ok = std::filesystem::exists(kPython) &&
                         Shell(std::string(kPython) + " -c 'import torch, numpy'").code == 0;
  return ok;
}

/// mpirun's path on PATH (Debian: openmpi-bin), "" when there is none: the
/// MPI tests skip without it.
inline std::string FindMpirun() {
  namespace fs = std::filesystem;
  const char* path = std::getenv("PATH");
  std::stringstream dirs(path ? path : "");
  std::string dir;
  while (std::getline(dirs, dir, ':')) {
    const fs::path p = fs::path(dir.empty() ? "." : dir) / "mpirun";
    std::error_code ec;
    if (fs::is_regular_file(p, ec) && ::access(p.c_str(), X_OK) == 0) return p.string();
  }
  return "";
}

/// The whole file as bytes ("" when it cannot be opened).
inline std::string ReadFile(const std::filesystem::path& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream text;
  text << in.rdbuf();
  return text.str();
}

/// Expects this process to have no child left, running or zombie (after every
/// subprocess or simulator is destroyed or stopped by an error).
inline void ExpectNoChildren() {
  errno = 0;
  const pid_t r = ::waitpid(-1, nullptr, WNOHANG);
  EXPECT_EQ(r, -1) << "a child process is still around (pid " << r << ")";
  EXPECT_EQ(errno, ECHILD);
}

/// This process's open file descriptors (pipes must not leak).
inline int OpenFdCount() {
  int n = 0;
  for (const auto& entry : std::filesystem::directory_iterator("/proc/self/fd")) {
    (void)entry;
    ++n;
  }
  return n;
}

}  // namespace ivpost::testing
