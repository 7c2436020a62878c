#include "ivpost/util/atomic_file.h"

#include <fcntl.h>
#include <signal.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <mutex>
#include <sstream>
#include <stdexcept>
#include <system_error>
#include <utility>
#include <vector>

#include "ivpost/util/signals.h"

namespace ivpost::util {
namespace {

namespace fs = std::filesystem;

[[noreturn]] void Fail(const std::string& path, const std::string& step, int err) {
  throw std::runtime_error(path + ": cannot write: " + step + ": " + std::strerror(err));
}

// Writes all of `bytes` to `fd`; returns 0 or the errno of the failed write.
int WriteAll(int fd, std::string_view bytes) {
  size_t done = 0;
  while (done < bytes.size()) {
    const ssize_t n = ::write(fd, bytes.data() + done, bytes.size() - done);
    if (n < 0) {
      if (errno == EINTR) continue;
      return errno;
    }
    if (n == 0) return EIO;  // no progress and no errno: never loop forever
    done += static_cast<size_t>(n);
  }
  return 0;
}

// True when `target` exists and is something a rename must not replace (a FIFO,
// a device, a socket); a directory is not, so the rename reports EISDIR as before.
bool WriteInPlace(const std::string& target) {
  struct stat st {};
  if (::stat(target.c_str(), &st) != 0) return false;
  return !S_ISREG(st.st_mode) && !S_ISDIR(st.st_mode);
}

void WriteToFd(const std::string& path, int fd, std::string_view bytes) {
  if (const int err = WriteAll(fd, bytes)) Fail(path, "write", err);
}

void WriteInPlaceBytes(const std::string& path, const std::string& target, std::string_view bytes) {
  const int fd = ::open(target.c_str(), O_WRONLY | O_CLOEXEC);
  if (fd < 0) Fail(path, "open", errno);
  if (const int err = WriteAll(fd, bytes)) {
    ::close(fd);
    Fail(path, "write", err);
  }
  if (::close(fd) != 0) Fail(path, "close", errno);
}

void FsyncFolderOf(const std::string& target) {
  // Makes the rename itself durable; a failure here loses nothing already written.
  std::string dir = fs::path(target).parent_path().string();
  if (dir.empty()) dir = ".";
  const int fd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (fd >= 0) {
    ::fsync(fd);
    ::close(fd);
  }
}

// The temporaries of writes still open (TemporaryFileRegistration). Never
// destroyed: the watcher may use it while main's static destructors run.
struct Temporaries {
  std::mutex mu;
  std::vector<std::string> paths;
};

Temporaries& InFlight() {
  static Temporaries* t = new Temporaries;
  return *t;
}

std::string FirstLine(const char* what) {
  std::string s(what);
  const size_t end = s.find('\n');
  return end == std::string::npos ? s : s.substr(0, end);
}

}  // namespace

// Symlinks followed to their final target (which
// need not exist yet, so fs::canonical cannot be used), relative targets taken from
// the link's folder. 40 hops is Linux's own limit (MAXSYMLINKS, fs/namei.c).
std::string FollowSymlinks(const std::string& path) {
  fs::path p(path);
  for (int hops = 0; hops < 40; ++hops) {
    std::error_code ec;
    if (!fs::is_symlink(fs::symlink_status(p, ec))) return p.string();
    const fs::path next = fs::read_symlink(p, ec);
    if (ec) Fail(path, "read the symlink " + p.string(), ec.value());
    p = next.is_absolute() ? next : p.parent_path() / next;
  }
  Fail(path, "follow symlinks", ELOOP);
}

bool IsWrittenInPlace(const std::string& path) {
  return path == "-" || WriteInPlace(FollowSymlinks(path));
}

std::string TemporaryPath(const std::string& path) {
  return path + ".tmp." + std::to_string(::getpid());
}

void AtomicWriteBytes(const std::string& path, std::string_view bytes) {
  if (path == "-") {
    WriteToFd(path, STDOUT_FILENO, bytes);
    return;
  }
  const std::string target = FollowSymlinks(path);
  if (WriteInPlace(target)) {
    WriteInPlaceBytes(path, target, bytes);
    return;
  }
  // From the temporary's creation to its rename: an interrupt waits for this
  // to end, so it never leaves the temporary behind nor the target half
  // replaced (rename(2) replaces it whole or not at all).
  const CommitSection commit;
  const std::string tmp = TemporaryPath(target);
  const int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0666);
  if (fd < 0) Fail(path, "open " + tmp, errno);
  const auto abandon = [&](const std::string& step, int err) {
    ::close(fd);
    ::unlink(tmp.c_str());
    Fail(path, step, err);
  };
  if (const int err = WriteAll(fd, bytes)) abandon("write", err);
  if (::fsync(fd) != 0) abandon("fsync", errno);
  if (::close(fd) != 0) {
    const int err = errno;
    ::unlink(tmp.c_str());
    Fail(path, "close", err);
  }
  if (::rename(tmp.c_str(), target.c_str()) != 0) {
    const int err = errno;
    ::unlink(tmp.c_str());
    Fail(path, "rename the new file into place", err);
  }
  FsyncFolderOf(target);
}

void AtomicWriteText(const std::string& path, const std::string& text) {
  AtomicWriteBytes(path, text);
}

void AtomicWriteStream(const std::string& path, const std::function<void(std::ostream&)>& write) {
  std::ostringstream buffer(std::ios::out | std::ios::binary);
  try {
    write(buffer);
  } catch (const std::runtime_error&) {
    throw;  // the caller's own message, already naming the file
  } catch (const std::exception& e) {
    throw std::runtime_error(path + ": cannot write: " + FirstLine(e.what()));
  }
  if (!buffer) throw std::runtime_error(path + ": cannot write: the in-memory stream failed");
  AtomicWriteBytes(path, buffer.str());
}

int RemoveStaleTemporaries(const std::string& dir) {
  std::error_code ec;
  std::vector<fs::path> stale;
  for (fs::recursive_directory_iterator it(dir, fs::directory_options::skip_permission_denied, ec),
       end;
       !ec && it != end; it.increment(ec)) {
    if (!it->is_regular_file(ec)) continue;
    const std::string name = it->path().filename().string();
    const size_t at = name.rfind(".tmp.");
    if (at == std::string::npos || at == 0) continue;
    const std::string digits = name.substr(at + 5);
    if (digits.empty() || digits.size() > 9 ||
        digits.find_first_not_of("0123456789") != std::string::npos)
      continue;
    const pid_t pid = static_cast<pid_t>(std::stol(digits));
    if (pid <= 0 || pid == ::getpid()) continue;
    // kill(pid, 0) probes without signalling: 0 or EPERM means the writer still lives.
    if (::kill(pid, 0) == 0 || errno == EPERM) continue;
    stale.push_back(it->path());
  }
  int removed = 0;
  for (const auto& p : stale) removed += fs::remove(p, ec) ? 1 : 0;
  return removed;
}

TemporaryFileRegistration::TemporaryFileRegistration(std::string path) : path_(std::move(path)) {
  std::lock_guard<std::mutex> lock(InFlight().mu);
  InFlight().paths.push_back(path_);
}

TemporaryFileRegistration::~TemporaryFileRegistration() {
  std::lock_guard<std::mutex> lock(InFlight().mu);
  auto& paths = InFlight().paths;
  for (auto it = paths.begin(); it != paths.end(); ++it) {
    if (*it == path_) {
      paths.erase(it);
      break;
    }
  }
}

int RemoveInFlightTemporaries() {
  std::lock_guard<std::mutex> lock(InFlight().mu);
  int removed = 0;
  for (const std::string& p : InFlight().paths) removed += ::unlink(p.c_str()) == 0 ? 1 : 0;
  return removed;
}

}  // namespace ivpost::util
