// Child processes without a shell (see the header for the process model).

#include "ivpost/util/subprocess.h"

#include <fcntl.h>
#include <poll.h>
#include <pthread.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <chrono>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <mutex>
#include <string_view>
#include <thread>

extern char** environ;

namespace ivpost::util {
namespace {

using Clock = std::chrono::steady_clock;

// After the program exited (and its group was killed), how long RunProcess
// keeps reading from pipes that something outside the group still holds open.
constexpr double kDrainAfterExitS = 1.0;
constexpr size_t kIoChunk = 64 * 1024;

Clock::duration Seconds(double s) {
  return std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(s));
}

void CloseFd(int& fd) {
  if (fd >= 0) ::close(fd);
  fd = -1;
}

// Our descriptors must not be 0-2 (if the host process closed its stdio,
// pipe() and open() can return them), or the dup2 calls in the child would
// clobber one with another.
int AboveStdio(int fd) {
  if (fd < 0 || fd > 2) return fd;
  int moved = ::fcntl(fd, F_DUPFD_CLOEXEC, 3);
  ::close(fd);
  return moved;
}

bool MakePipe(int fds[2]) {
  if (::pipe2(fds, O_CLOEXEC) != 0) return false;
  fds[0] = AboveStdio(fds[0]);
  fds[1] = AboveStdio(fds[1]);
  return fds[0] >= 0 && fds[1] >= 0;
}

void SetNonBlocking(int fd) {
  int flags = ::fcntl(fd, F_GETFL);
  if (flags >= 0) ::fcntl(fd, F_SETFL, flags | O_NONBLOCK);
}

bool IsExecutableFile(const std::string& p) {
  struct stat st {};
  return ::stat(p.c_str(), &st) == 0 && S_ISREG(st.st_mode) && ::access(p.c_str(), X_OK) == 0;
}

std::string Quoted(const std::string& s) { return "'" + s + "'"; }

// The children Start made and nobody reaped yet (their pids are their process
// group ids). Never destroyed: TerminateAllChildren may run while main's static
// destructors do. Holding `mu` while a child is forked, registered or reaped
// means TerminateAllChildren, which keeps it, sees every live child and no
// pid that was freed.
struct Registry {
  std::mutex mu;
  std::vector<pid_t> live;

  void Erase(pid_t pid) { live.erase(std::remove(live.begin(), live.end(), pid), live.end()); }
};

Registry& Children() {
  static Registry* registry = new Registry;
  return *registry;
}

// Writes errno to the exec-error pipe and ends the child. Async-signal-safe.
[[noreturn]] void ChildFail(int err_fd) {
  int e = errno;
  (void)!::write(err_fd, &e, sizeof e);
  ::_exit(127);
}

}  // namespace

// ---- ExitStatus ---------------------------------------------------------------

std::string ExitStatus::Describe() const {
  if (WIFEXITED(wait_status)) {
    return "exited with status " + std::to_string(WEXITSTATUS(wait_status));
  }
  if (WIFSIGNALED(wait_status)) {
    int sig = WTERMSIG(wait_status);
    const char* text = ::strsignal(sig);
    return "was killed by signal " + std::to_string(sig) + " (" + (text ? text : "?") + ")";
  }
  return "ended with wait status " + std::to_string(wait_status);
}

std::string ProcessResult::Describe() const {
  if (timed_out) return "timed out and was killed";
  ExitStatus s;
  s.exit_code = exit_code;
  s.signal = signal;
  // Re-encode the status the way waitpid reports it (glibc's W* layout).
  s.wait_status = signal != 0 ? signal : (exit_code & 0xff) << 8;
  return s.Describe();
}

// ---- FindProgram --------------------------------------------------------------

std::string FindProgram(const std::string& name) {
  if (name.empty()) return {};
  if (name.find('/') != std::string::npos) return name;
  const char* path_env = std::getenv("PATH");
  const std::string path = path_env ? path_env : "/usr/local/bin:/usr/bin:/bin";
  size_t start = 0;
  while (start <= path.size()) {
    size_t colon = path.find(':', start);
    std::string dir =
        path.substr(start, colon == std::string::npos ? std::string::npos : colon - start);
    std::string candidate = (std::filesystem::path(dir.empty() ? "." : dir) / name).string();
    if (IsExecutableFile(candidate)) return candidate;
    if (colon == std::string::npos) break;
    start = colon + 1;
  }
  return {};
}

// ---- SigpipeGuard -------------------------------------------------------------

SigpipeGuard::SigpipeGuard() {
  sigemptyset(&set_);
  sigaddset(&set_, SIGPIPE);
  pthread_sigmask(SIG_BLOCK, &set_, &old_);
  sigset_t pending;
  sigemptyset(&pending);
  sigpending(&pending);
  was_pending_ = sigismember(&pending, SIGPIPE) == 1;
}

SigpipeGuard::~SigpipeGuard() {
  if (raised_ && !was_pending_) {
    timespec zero{0, 0};
    while (sigtimedwait(&set_, nullptr, &zero) < 0 && errno == EINTR) {
    }
  }
  pthread_sigmask(SIG_SETMASK, &old_, nullptr);
}

// ---- Subprocess ---------------------------------------------------------------

Subprocess Subprocess::Start(const std::vector<std::string>& argv, const SpawnOptions& options) {
  if (argv.empty() || argv[0].empty()) {
    throw std::invalid_argument("util::Subprocess::Start: argv is empty");
  }
  if (options.stdin_mode == Stream::kStdout || options.stdout_mode == Stream::kStdout) {
    throw std::invalid_argument("util::Subprocess::Start: Stream::kStdout is for stderr only");
  }
  const std::string program = FindProgram(argv[0]);
  if (program.empty()) {
    throw SpawnError(SpawnError::Stage::kNotFound, ENOENT,
                     "cannot start " + Quoted(argv[0]) + ": program not found on PATH");
  }

  int in[2] = {-1, -1}, out[2] = {-1, -1}, err[2] = {-1, -1}, exec_err[2] = {-1, -1};
  int null_fd = -1;
  auto close_all = [&] {
    for (int* p : {in, out, err, exec_err}) {
      CloseFd(p[0]);
      CloseFd(p[1]);
    }
    CloseFd(null_fd);
  };
  const bool wants_null = options.stdin_mode == Stream::kNull ||
                          options.stdout_mode == Stream::kNull ||
                          options.stderr_mode == Stream::kNull;
  bool ok = (options.stdin_mode != Stream::kPipe || MakePipe(in)) &&
            (options.stdout_mode != Stream::kPipe || MakePipe(out)) &&
            (options.stderr_mode != Stream::kPipe || MakePipe(err)) && MakePipe(exec_err);
  if (ok && wants_null) {
    null_fd = AboveStdio(::open("/dev/null", O_RDWR | O_CLOEXEC));
    ok = null_fd >= 0;
  }
  if (!ok) {
    int e = errno;
    close_all();
    throw SpawnError(SpawnError::Stage::kPipe, e,
                     "cannot start " + Quoted(argv[0]) + ": pipe: " + std::strerror(e));
  }

  // Everything the child needs is built before fork(): between fork and exec
  // only async-signal-safe calls are allowed (the parent may have other threads).
  std::vector<char*> cargv;
  for (const auto& a : argv) cargv.push_back(const_cast<char*>(a.c_str()));
  cargv[0] = const_cast<char*>(program.c_str());
  cargv.push_back(nullptr);
  std::vector<std::string> env_strings;
  std::vector<char*> cenv;
  char** envp = environ;
  if (!options.env.empty()) {
    for (char** e = environ; e && *e; ++e) {
      std::string_view kv(*e);
      bool replaced = false;
      for (const auto& [key, value] : options.env) {
        if (kv.size() > key.size() && kv.compare(0, key.size(), key) == 0 &&
            kv[key.size()] == '=') {
          replaced = true;
          break;
        }
      }
      if (!replaced) env_strings.emplace_back(kv);
    }
    for (const auto& [key, value] : options.env) env_strings.push_back(key + "=" + value);
    for (auto& s : env_strings) cenv.push_back(const_cast<char*>(s.c_str()));
    cenv.push_back(nullptr);
    envp = cenv.data();
  }
  auto source_fd = [&](Stream mode, int pipe_end) {
    return mode == Stream::kNull ? null_fd : pipe_end;
  };
  const int child_in = source_fd(options.stdin_mode, in[0]);
  const int child_out = source_fd(options.stdout_mode, out[1]);
  const int child_err = source_fd(options.stderr_mode, err[1]);
  const bool err_to_out = options.stderr_mode == Stream::kStdout;

  std::unique_lock<std::mutex> registered(Children().mu);
  pid_t child = ::fork();
  if (child < 0) {
    int e = errno;
    close_all();
    throw SpawnError(SpawnError::Stage::kFork, e,
                     "cannot start " + Quoted(argv[0]) + ": fork: " + std::strerror(e));
  }
  if (child == 0) {
    // Own process group, so that the parent can signal the whole tree.
    ::setpgid(0, 0);
    // The signal mask and an ignored SIGPIPE survive exec: give the program
    // the defaults (the parent thread may have SIGPIPE blocked).
    sigset_t none;
    sigemptyset(&none);
    ::sigprocmask(SIG_SETMASK, &none, nullptr);
    struct sigaction dfl {};
    dfl.sa_handler = SIG_DFL;
    ::sigaction(SIGPIPE, &dfl, nullptr);
    if (child_in >= 0 && ::dup2(child_in, 0) < 0) ChildFail(exec_err[1]);
    if (child_out >= 0 && ::dup2(child_out, 1) < 0) ChildFail(exec_err[1]);
    if (err_to_out) {
      if (::dup2(1, 2) < 0) ChildFail(exec_err[1]);
    } else if (child_err >= 0 && ::dup2(child_err, 2) < 0) {
      ChildFail(exec_err[1]);
    }
    // All other descriptors of ours are close-on-exec and vanish here.
    ::execve(cargv[0], cargv.data(), envp);
    ChildFail(exec_err[1]);
  }

  // Parent. Also set the group here: whichever of parent and child runs first,
  // the group exists before the parent might signal it.
  ::setpgid(child, child);
  Children().live.push_back(child);
  registered.unlock();
  CloseFd(in[0]);
  CloseFd(out[1]);
  CloseFd(err[1]);
  CloseFd(exec_err[1]);
  CloseFd(null_fd);
  // The exec-error pipe closes (EOF) when execve succeeds, or carries errno.
  int exec_errno = 0;
  ssize_t got;
  do {
    got = ::read(exec_err[0], &exec_errno, sizeof exec_errno);
  } while (got < 0 && errno == EINTR);
  CloseFd(exec_err[0]);
  if (got > 0) {
    {
      std::lock_guard<std::mutex> lock(Children().mu);
      int status = 0;
      while (::waitpid(child, &status, 0) < 0 && errno == EINTR) {
      }
      Children().Erase(child);
    }
    close_all();
    throw SpawnError(SpawnError::Stage::kExec, exec_errno,
                     "cannot start " + Quoted(program) + ": " + std::strerror(exec_errno));
  }

  Subprocess p;
  p.pid_ = child;
  p.reaped_ = false;
  p.in_fd_ = std::exchange(in[1], -1);
  p.out_fd_ = std::exchange(out[0], -1);
  p.err_fd_ = std::exchange(err[0], -1);
  return p;
}

Subprocess::Subprocess(Subprocess&& other) noexcept { *this = std::move(other); }

Subprocess& Subprocess::operator=(Subprocess&& other) noexcept {
  if (this != &other) {
    Release();
    pid_ = std::exchange(other.pid_, -1);
    reaped_ = std::exchange(other.reaped_, true);
    wait_status_ = std::exchange(other.wait_status_, 0);
    in_fd_ = std::exchange(other.in_fd_, -1);
    out_fd_ = std::exchange(other.out_fd_, -1);
    err_fd_ = std::exchange(other.err_fd_, -1);
  }
  return *this;
}

Subprocess::~Subprocess() { Release(); }

void Subprocess::Release() {
  CloseFd(in_fd_);
  if (pid_ > 0 && !reaped_) {
    Signal(SIGKILL);
    Wait();
    KillGroupRemains();
  }
  CloseFd(out_fd_);
  CloseFd(err_fd_);
}

void Subprocess::CloseStdin() { CloseFd(in_fd_); }
void Subprocess::CloseStdout() { CloseFd(out_fd_); }
void Subprocess::CloseStderr() { CloseFd(err_fd_); }

bool Subprocess::TryReap() {
  if (reaped_) return true;
  std::lock_guard<std::mutex> lock(Children().mu);
  int status = 0;
  pid_t r = ::waitpid(pid_, &status, WNOHANG);
  if (r == pid_) {
    reaped_ = true;
    wait_status_ = status;
  } else if (r < 0 && errno == ECHILD) {
    reaped_ = true;  // someone else reaped it (SIGCHLD set to SIG_IGN)
    wait_status_ = 0;
  }
  if (reaped_) Children().Erase(pid_);
  return reaped_;
}

bool Subprocess::WaitFor(double seconds) {
  const auto deadline = Clock::now() + std::chrono::duration<double>(seconds);
  auto step = std::chrono::milliseconds(1);
  while (!TryReap()) {
    if (Clock::now() >= deadline) return false;
    std::this_thread::sleep_for(step);
    step = std::min(step * 2, std::chrono::milliseconds(20));
  }
  return true;
}

void Subprocess::Wait() {
  // Waits without reaping (WNOWAIT), then reaps under the registry's lock.
  while (!TryReap()) {
    siginfo_t info{};
    if (::waitid(P_PID, static_cast<id_t>(pid_), &info, WEXITED | WNOWAIT) < 0 && errno != EINTR &&
        errno != ECHILD) {
      std::this_thread::sleep_for(std::chrono::milliseconds(1));
    }
  }
}

ExitStatus Subprocess::status() const {
  ExitStatus s;
  s.wait_status = wait_status_;
  if (WIFEXITED(wait_status_)) s.exit_code = WEXITSTATUS(wait_status_);
  if (WIFSIGNALED(wait_status_)) s.signal = WTERMSIG(wait_status_);
  return s;
}

void Subprocess::Signal(int sig) {
  if (pid_ <= 0 || reaped_) return;
  ::kill(-pid_, sig);
  ::kill(pid_, sig);  // in case it left the group (or setpgid failed)
}

void Subprocess::KillGroupRemains() {
  if (pid_ > 0) ::kill(-pid_, SIGKILL);
}

// ---- RunProcess ---------------------------------------------------------------

ProcessResult RunProcess(const std::vector<std::string>& argv, const RunOptions& options) {
  SpawnOptions spawn;
  spawn.stdin_mode = options.input.empty() ? Stream::kNull : Stream::kPipe;
  spawn.stdout_mode = options.stdout_mode;
  spawn.stderr_mode = options.stderr_mode;
  spawn.env = options.env;
  Subprocess proc = Subprocess::Start(argv, spawn);

  const bool limited = options.timeout_s > 0;
  const Clock::time_point deadline = Clock::now() + Seconds(limited ? options.timeout_s : 0);
  Clock::time_point drain_deadline = Clock::time_point::max();
  ProcessResult result;
  SigpipeGuard sigpipe;
  size_t written = 0;
  std::vector<char> buf(kIoChunk);
  if (proc.stdin_fd() >= 0) SetNonBlocking(proc.stdin_fd());

  auto on_reaped = [&] {
    proc.KillGroupRemains();
    drain_deadline = Clock::now() + Seconds(kDrainAfterExitS);
  };
  auto kill_for_timeout = [&] {
    result.timed_out = true;
    proc.CloseStdin();
    proc.Signal(SIGKILL);
    proc.Wait();
    on_reaped();
  };

  for (;;) {
    if (!proc.reaped() && proc.TryReap()) on_reaped();
    const bool reading = proc.stdout_fd() >= 0 || proc.stderr_fd() >= 0;
    if (!reading && proc.stdin_fd() < 0) {
      // Nothing left to talk about: wait for the exit itself.
      if (proc.reaped()) break;
      if (!limited) {
        proc.Wait();
      } else if (!proc.WaitFor(std::chrono::duration<double>(deadline - Clock::now()).count())) {
        kill_for_timeout();
      }
      continue;
    }
    const auto now = Clock::now();
    if (limited && !proc.reaped() && now >= deadline) {
      kill_for_timeout();
      continue;
    }
    if (now >= drain_deadline) break;  // a pipe held open outside the group

    // Wake up regularly while the child runs to notice its exit even if a
    // pipe stays open; otherwise sleep until the nearest deadline.
    Clock::time_point until = proc.reaped() ? drain_deadline : now + std::chrono::milliseconds(50);
    if (limited && !proc.reaped()) until = std::min(until, deadline);
    const int wait_ms =
        static_cast<int>(std::chrono::ceil<std::chrono::milliseconds>(until - now).count());

    pollfd fds[3];
    int nfds = 0;
    int out_i = -1, err_i = -1, in_i = -1;
    if (proc.stdout_fd() >= 0) {
      out_i = nfds;
      fds[nfds++] = {proc.stdout_fd(), POLLIN, 0};
    }
    if (proc.stderr_fd() >= 0) {
      err_i = nfds;
      fds[nfds++] = {proc.stderr_fd(), POLLIN, 0};
    }
    if (proc.stdin_fd() >= 0) {
      in_i = nfds;
      fds[nfds++] = {proc.stdin_fd(), POLLOUT, 0};
    }
    int r = ::poll(fds, static_cast<nfds_t>(nfds), std::max(wait_ms, 0));
    if (r < 0 && errno == EINTR) continue;
    if (r < 0) {
      throw std::runtime_error("util::RunProcess: poll: " + std::string(std::strerror(errno)));
    }
    if (r == 0) continue;

    auto drain = [&](int index, std::string& sink, bool is_out) {
      if (index < 0 || !(fds[index].revents & (POLLIN | POLLHUP | POLLERR))) return;
      ssize_t got = ::read(fds[index].fd, buf.data(), buf.size());
      if (got > 0) {
        sink.append(buf.data(), static_cast<size_t>(got));
      } else if (got == 0 || (errno != EINTR && errno != EAGAIN)) {
        is_out ? proc.CloseStdout() : proc.CloseStderr();
      }
    };
    drain(out_i, result.stdout_text, true);
    drain(err_i, result.stderr_text, false);

    if (in_i >= 0 && (fds[in_i].revents & (POLLOUT | POLLERR | POLLHUP))) {
      const size_t chunk = std::min(options.input.size() - written, kIoChunk);
      ssize_t w = ::write(proc.stdin_fd(), options.input.data() + written, chunk);
      if (w > 0) {
        written += static_cast<size_t>(w);
        if (written == options.input.size()) proc.CloseStdin();
      } else if (w < 0 && errno != EAGAIN && errno != EINTR) {
        // EPIPE: the program stopped reading; what it does next is its answer.
        if (errno == EPIPE) sigpipe.NoteEpipe();
        proc.CloseStdin();
      }
    }
  }
  proc.CloseStdout();
  proc.CloseStderr();

  const ExitStatus status = proc.status();
  result.exit_code = status.exit_code;
  result.signal = status.signal;
  return result;
}

// ---- TerminateAllChildren ----------------------------------------------------

void TerminateAllChildren(double grace_s) {
  Registry& r = Children();
  r.mu.lock();  // never unlocked: the process is ending (see the header)
  const std::vector<pid_t> pids = r.live;
  for (pid_t pid : pids) {
    ::kill(-pid, SIGTERM);
    ::kill(pid, SIGTERM);  // in case it left the group
  }
  // Until each child has exited (a zombie now, which still holds its pid, as
  // nobody can reap it) or the grace is over.
  const auto deadline = Clock::now() + Seconds(grace_s);
  std::vector<pid_t> running = pids;
  while (!running.empty() && Clock::now() < deadline) {
    running.erase(std::remove_if(running.begin(), running.end(),
                                 [](pid_t pid) {
                                   siginfo_t info{};
                                   const int rc = ::waitid(P_PID, static_cast<id_t>(pid), &info,
                                                           WEXITED | WNOHANG | WNOWAIT);
                                   return (rc == 0 && info.si_pid == pid) ||
                                          (rc < 0 && errno == ECHILD);
                                 }),
                  running.end());
    if (!running.empty()) std::this_thread::sleep_for(std::chrono::milliseconds(2));
  }
  for (pid_t pid : pids) {
    ::kill(-pid, SIGKILL);
    ::kill(pid, SIGKILL);
  }
}

}  // namespace ivpost::util
