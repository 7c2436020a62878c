// The `command` simulator (docs/command_simulator.md has the protocol).
//
// Process model: one child per simulator, started with fork/execve (no shell),
// in its own process group so that a timeout or shutdown also stops whatever
// the program spawned (e.g. `sh -c "python3 sim.py"`). The parent talks to it
// through three pipes: stdin and stdout are non-blocking and driven by poll()
// from the calling thread; stderr is drained by a background thread that logs
// each line. Nothing here touches process-global state (no signal handlers, no
// SIGPIPE disposition): SIGPIPE is blocked on the writing thread only, so that
// several simulators, or an MPI layer around them, can coexist.

#include "ivpost/envs/command/command_simulator.h"

#include <ATen/ATen.h>
#include <spdlog/spdlog.h>

#include <fcntl.h>
#include <poll.h>
#include <pthread.h>
#include <signal.h>
#include <sys/stat.h>
#include <sys/types.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <charconv>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdlib>
#include <cstring>
#include <deque>
#include <filesystem>
#include <mutex>
#include <stdexcept>
#include <sstream>
#include <functional>
#include <string>
#include <string_view>
#include <thread>
#include <utility>
#include <vector>

extern char** environ;

namespace ivpost::envs {
namespace {

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

// How long the program gets to exit on its own after its stdin is closed (or
// after it failed), and after SIGTERM, before the next escalation.
constexpr double kExitGraceS = 1.0;
constexpr double kTermGraceS = 0.5;
// How long to wait for the stderr reader to reach EOF after the program died,
// so that an error message can quote the program's last words.
constexpr double kStderrDrainS = 0.3;
constexpr size_t kStderrTailLines = 5;
constexpr size_t kMaxQuote = 200;             // characters of a line quoted in an error
constexpr size_t kMaxLineBytes = 1 << 20;     // an answer line longer than this is an error
constexpr size_t kIoChunk = 64 * 1024;

std::shared_ptr<spdlog::logger> Logger() {
  // Looked up on every use: the run's logger may be installed after the
  // simulator was built, and tests swap it.
  auto logger = spdlog::get("ivpost");
  return logger ? logger : spdlog::default_logger();
}

std::string Quote(std::string_view s) {
  std::string out(s.substr(0, kMaxQuote));
  if (s.size() > kMaxQuote) out += "...";
  return "'" + out + "'";
}

std::string FormatSeconds(double s) {
  // "2.0 s", "0.5 s", "0.25 s": one decimal unless the value needs more.
  if (std::fabs(s * 10 - std::round(s * 10)) < 1e-9) return fmt::format("{:.1f} s", s);
  return fmt::format("{:g} s", s);
}

std::string ShapeText(const at::Tensor& t) {
  std::ostringstream os;
  os << t.sizes();
  return os.str();
}

std::string ErrnoText(int err) { return std::strerror(err); }

void CloseFd(int& fd) {
  if (fd >= 0) ::close(fd);
  fd = -1;
}

// Pipe ends must not be fds 0-2 (if the host process closed its stdio, pipe()
// can return them), or the dup2 dance in the child would clobber one with another.
int AboveStdio(int fd) {
  if (fd > 2) return fd;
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

bool IsExecutableFile(const fs::path& p) {
  struct stat st {};
  return ::stat(p.c_str(), &st) == 0 && S_ISREG(st.st_mode) && ::access(p.c_str(), X_OK) == 0;
}

std::string DescribeStatus(int status) {
  if (WIFEXITED(status)) return fmt::format("exited with status {}", WEXITSTATUS(status));
  if (WIFSIGNALED(status)) {
    int sig = WTERMSIG(status);
    const char* text = ::strsignal(sig);
    return fmt::format("was killed by signal {} ({})", sig, text ? text : "?");
  }
  return fmt::format("ended with wait status {}", status);
}

// Blocks SIGPIPE on the calling thread for the guard's lifetime, so that a
// write to a pipe whose reader died fails with EPIPE instead of killing us.
// SIGPIPE from a write is thread-directed, so this is enough, and it leaves the
// process-wide disposition alone. A SIGPIPE our own write raised is consumed
// before the old mask is restored.
class SigpipeGuard {
 public:
  SigpipeGuard() {
    sigemptyset(&set_);
    sigaddset(&set_, SIGPIPE);
    pthread_sigmask(SIG_BLOCK, &set_, &old_);
    sigset_t pending;
    sigemptyset(&pending);
    sigpending(&pending);
    was_pending_ = sigismember(&pending, SIGPIPE) == 1;
  }
  ~SigpipeGuard() {
    if (raised_ && !was_pending_) {
      timespec zero{0, 0};
      while (sigtimedwait(&set_, nullptr, &zero) < 0 && errno == EINTR) {
      }
    }
    pthread_sigmask(SIG_SETMASK, &old_, nullptr);
  }
  void NoteEpipe() { raised_ = true; }
  SigpipeGuard(const SigpipeGuard&) = delete;
  SigpipeGuard& operator=(const SigpipeGuard&) = delete;

 private:
  sigset_t set_{};
  sigset_t old_{};
  bool was_pending_ = false;
  bool raised_ = false;
};

// Parses one number of an answer line. Locale-independent (from_chars), so a
// host program that called setlocale() cannot turn "0.5" into a parse error.
// Accepts what C's strtod accepts for decimals, including nan/inf/infinity in
// any case and a leading '+'. Parsed straight to float (no double rounding, so
// the text of any float32 reads back bit for bit); values beyond float range
// become +-inf, values below it +-0.
bool ParseNumber(std::string_view tok, float* out) {
  std::string_view body = tok;
  if (!body.empty() && body.front() == '+') body.remove_prefix(1);
  if (body.size() < tok.size() && (body.empty() || body.front() == '-')) return false;  // "+-1"

  float v = 0.0f;
  auto res = std::from_chars(body.data(), body.data() + body.size(), v);
  if (res.ptr != body.data() + body.size()) return false;
  if (res.ec == std::errc::result_out_of_range) {
    // from_chars leaves v unset on overflow/underflow; strtof says which.
    std::string copy(body);
    v = std::strtof(copy.c_str(), nullptr);
  } else if (res.ec != std::errc()) {
    return false;
  }
  *out = v;
  return true;
}

// Last lines of the program's stderr, shared with the reader thread.
struct StderrState {
  std::mutex mu;
  std::condition_variable cv;
  std::deque<std::string> tail;
  bool eof = false;
};

void EmitStderrLine(StderrState& state, std::string line) {
  if (!line.empty() && line.back() == '\r') line.pop_back();
  Logger()->info("[command] {}", line);
  std::lock_guard<std::mutex> lock(state.mu);
  state.tail.push_back(std::move(line));
  while (state.tail.size() > kStderrTailLines) state.tail.pop_front();
}

// The stderr reader: logs each line until EOF, or until `wake_fd` becomes
// readable (shutdown), after which it only drains what is already buffered
// (a grandchild holding stderr open must not hang the destructor).
void StderrReader(int err_fd, int wake_fd, StderrState* state) {
  std::string partial;
  char buf[4096];
  bool stopping = false;
  for (;;) {
    pollfd fds[2] = {{err_fd, POLLIN, 0}, {wake_fd, POLLIN, 0}};
    int r = ::poll(fds, stopping ? 1 : 2, stopping ? 0 : -1);
    if (r < 0 && errno == EINTR) continue;
    if (r < 0) break;
    if (r == 0) break;  // stopping and nothing more buffered
    if (!stopping && (fds[1].revents & (POLLIN | POLLHUP | POLLERR))) {
      stopping = true;
      SetNonBlocking(err_fd);
    }
    if (fds[0].revents & (POLLIN | POLLHUP | POLLERR)) {
      ssize_t n = ::read(err_fd, buf, sizeof buf);
      if (n < 0 && (errno == EINTR || errno == EAGAIN)) {
        if (stopping) break;
        continue;
      }
      if (n <= 0) break;  // EOF or a hard error
      partial.append(buf, static_cast<size_t>(n));
      size_t start = 0;
      for (size_t nl; (nl = partial.find('\n', start)) != std::string::npos; start = nl + 1) {
        EmitStderrLine(*state, partial.substr(start, nl - start));
      }
      partial.erase(0, start);
      if (partial.size() > kIoChunk) EmitStderrLine(*state, std::exchange(partial, {}));
    }
  }
  if (!partial.empty()) EmitStderrLine(*state, std::move(partial));
  std::lock_guard<std::mutex> lock(state->mu);
  state->eof = true;
  state->cv.notify_all();
}

}  // namespace

struct CommandSimulator::Impl {
  // Configuration.
  std::vector<std::string> argv;  // resolved
  std::string label;              // the argv as the user wrote it, for messages
  int64_t outputs = 1;
  double timeout_s = 60.0;

  // The running program.
  pid_t pid = -1;
  bool reaped = true;
  int wait_status = 0;
  int in_fd = -1;   // our end of the program's stdin
  int out_fd = -1;  // our end of the program's stdout
  int err_fd = -1;  // read by the stderr thread
  int wake_rd = -1, wake_wr = -1;
  std::thread err_thread;
  std::unique_ptr<StderrState> err_state;
  std::string out_buf;  // stdout bytes not yet consumed as lines

  // Where the program stands in the experiment.
  uint64_t seed = 0;
  int64_t next_row = 0;

  // Call bookkeeping.
  std::mutex call_mu;
  int64_t batch_count = 0;
  std::string broken;  // first error; non-empty = unusable

  std::string Prefix() const { return fmt::format("command simulator {}", Quote(label)); }
  std::string BatchPrefix() const { return fmt::format("{}: batch {}", Prefix(), batch_count); }

  // ---- process lifecycle ----------------------------------------------------

  void Spawn(uint64_t run_seed, int64_t first_row) {
    int in[2] = {-1, -1}, out[2] = {-1, -1}, err[2] = {-1, -1}, exec_err[2] = {-1, -1},
        wake[2] = {-1, -1};
    auto close_all = [&] {
      for (int* p : {in, out, err, exec_err, wake}) {
        CloseFd(p[0]);
        CloseFd(p[1]);
      }
    };
    if (!MakePipe(in) || !MakePipe(out) || !MakePipe(err) || !MakePipe(exec_err) ||
        !MakePipe(wake)) {
      int e = errno;
      close_all();
      throw SimulatorError(
          fmt::format("{}: cannot start the program: pipe: {}", Prefix(), ErrnoText(e)));
    }

    // Everything the child needs is built before fork(): between fork and exec
    // only async-signal-safe calls are allowed (the parent has other threads).
    std::vector<char*> cargv;
    for (auto& a : argv) cargv.push_back(const_cast<char*>(a.c_str()));
    cargv.push_back(nullptr);
    std::vector<std::string> env_strings;
    for (char** e = environ; e && *e; ++e) {
      std::string_view kv(*e);
      if (kv.rfind("IVPOST_SEED=", 0) == 0 || kv.rfind("IVPOST_FIRST_ROW=", 0) == 0) continue;
      env_strings.emplace_back(kv);
    }
    env_strings.push_back(fmt::format("IVPOST_SEED={}", run_seed));
    env_strings.push_back(fmt::format("IVPOST_FIRST_ROW={}", first_row));
    std::vector<char*> cenv;
    for (auto& s : env_strings) cenv.push_back(const_cast<char*>(s.c_str()));
    cenv.push_back(nullptr);

    pid_t child = ::fork();
    if (child < 0) {
      int e = errno;
      close_all();
      throw SimulatorError(
          fmt::format("{}: cannot start the program: fork: {}", Prefix(), ErrnoText(e)));
    }
    if (child == 0) {
      // Child. Own process group, so the parent can signal the whole tree.
      ::setpgid(0, 0);
      // Signal mask and SIGPIPE disposition are inherited across exec; give the
      // program a default environment (the parent may have SIGPIPE blocked).
      sigset_t none;
      sigemptyset(&none);
      ::sigprocmask(SIG_SETMASK, &none, nullptr);
      struct sigaction dfl {};
      dfl.sa_handler = SIG_DFL;
      ::sigaction(SIGPIPE, &dfl, nullptr);
      if (::dup2(in[0], 0) < 0 || ::dup2(out[1], 1) < 0 || ::dup2(err[1], 2) < 0) {
        int e = errno;
        (void)!::write(exec_err[1], &e, sizeof e);
        ::_exit(127);
      }
      // All other pipe ends are O_CLOEXEC and vanish at exec.
      ::execve(cargv[0], cargv.data(), cenv.data());
      int e = errno;
      (void)!::write(exec_err[1], &e, sizeof e);
      ::_exit(127);
    }

    // Parent. Also set the group here: whichever of parent and child runs first,
    // the group exists before we might signal it.
    ::setpgid(child, child);
    CloseFd(in[0]);
    CloseFd(out[1]);
    CloseFd(err[1]);
    CloseFd(exec_err[1]);
    // The exec-error pipe closes (EOF) when execve succeeds, or carries errno.
    int exec_errno = 0;
    ssize_t got;
    do {
      got = ::read(exec_err[0], &exec_errno, sizeof exec_errno);
    } while (got < 0 && errno == EINTR);
    CloseFd(exec_err[0]);
    if (got > 0) {
      int status = 0;
      while (::waitpid(child, &status, 0) < 0 && errno == EINTR) {
      }
      close_all();
      throw SimulatorError(fmt::format("{}: cannot start the program {}: {}", Prefix(),
                                       Quote(argv[0]), ErrnoText(exec_errno)));
    }

    pid = child;
    reaped = false;
    wait_status = 0;
    in_fd = std::exchange(in[1], -1);
    out_fd = std::exchange(out[0], -1);
    err_fd = std::exchange(err[0], -1);
    wake_rd = std::exchange(wake[0], -1);
    wake_wr = std::exchange(wake[1], -1);
    SetNonBlocking(in_fd);
    SetNonBlocking(out_fd);
    out_buf.clear();
    seed = run_seed;
    next_row = first_row;
    err_state = std::make_unique<StderrState>();
    err_thread = std::thread(StderrReader, err_fd, wake_rd, err_state.get());
    Logger()->info("[command] started {} (pid {}, IVPOST_SEED={}, IVPOST_FIRST_ROW={})", label,
                   static_cast<long>(pid), run_seed, first_row);
  }

  bool Running() const { return pid > 0; }

  // Reaps the program if it has exited; returns true once it is reaped.
  bool TryReap() {
    if (reaped) return true;
    int status = 0;
    pid_t r = ::waitpid(pid, &status, WNOHANG);
    if (r == pid) {
      reaped = true;
      wait_status = status;
    } else if (r < 0 && errno == ECHILD) {
      reaped = true;  // someone else reaped it (a SIGCHLD handler set to SIG_IGN)
      wait_status = 0;
    }
    return reaped;
  }

  bool WaitForExit(double seconds) {
    auto deadline = Clock::now() + std::chrono::duration<double>(seconds);
    auto step = std::chrono::milliseconds(1);
    while (!TryReap()) {
      if (Clock::now() >= deadline) return false;
      std::this_thread::sleep_for(step);
      step = std::min(step * 2, std::chrono::milliseconds(20));
    }
    return true;
  }

  void SignalGroup(int sig) {
    if (reaped) return;  // the pid may be reused once reaped
    ::kill(-pid, sig);
    ::kill(pid, sig);  // in case setpgid failed
  }

  // Makes sure the program is gone and reaped: waits `grace_s` for it to exit
  // by itself (its stdin closed), then SIGTERM, then SIGKILL, each to its whole
  // process group. Returns how it ended, e.g. "exited with status 3".
  std::string Terminate(double grace_s) {
    CloseFd(in_fd);  // EOF on its stdin asks a well-behaved program to exit
    if (reaped) return DescribeStatus(wait_status);
    std::string how;
    if (WaitForExit(grace_s)) {
      how = DescribeStatus(wait_status);
    } else {
      const char* sig_name = "SIGTERM";
      SignalGroup(SIGTERM);
      if (!WaitForExit(kTermGraceS)) {
        sig_name = "SIGKILL";
        SignalGroup(SIGKILL);
        while (!reaped) {
          int status = 0;
          pid_t r = ::waitpid(pid, &status, 0);
          if (r == pid || (r < 0 && errno != EINTR)) {
            reaped = true;
            wait_status = status;
          }
        }
      }
      how = fmt::format("{}was stopped with {}", grace_s > 0 ? "did not exit by itself and " : "",
                        sig_name);
    }
    // Whatever the program left behind in its group (a shell wrapper's child)
    // goes too. Done right after the reap: Linux does not recycle a pid while a
    // process group of that id still has members.
    ::kill(-pid, SIGKILL);
    return how;
  }

  // The program's last stderr lines, after giving the reader a moment to
  // catch up with a dead program.
  std::string StderrTail() {
    if (!err_state) return {};
    std::unique_lock<std::mutex> lock(err_state->mu);
    err_state->cv.wait_for(lock, std::chrono::duration<double>(kStderrDrainS),
                           [&] { return err_state->eof; });
    if (err_state->tail.empty()) return {};
    std::string joined;
    for (auto& l : err_state->tail) {
      if (!joined.empty()) joined += " | ";
      joined += l.substr(0, kMaxQuote);
    }
    return "; last stderr: " + Quote(joined);
  }

  // Stops the program (if any) and releases everything. Idempotent.
  void Stop(double grace_s) {
    if (pid > 0) {
      Terminate(grace_s);
    }
    if (err_thread.joinable()) {
      char b = 1;
      (void)!::write(wake_wr, &b, 1);
      err_thread.join();
    }
    CloseFd(in_fd);
    CloseFd(out_fd);
    CloseFd(err_fd);
    CloseFd(wake_rd);
    CloseFd(wake_wr);
    err_state.reset();
    pid = -1;
    reaped = true;
  }

  // ---- failures -----------------------------------------------------------------

  // The program went away mid-batch (EOF on stdout, EPIPE on stdin). Collects
  // its exit status and last stderr lines into one message.
  [[noreturn]] void FailGone(const std::string& what) {
    std::string how = Terminate(kExitGraceS);
    std::string tail = StderrTail();
    std::string msg = fmt::format("{}: {} (the program {}{})", BatchPrefix(), what, how, tail);
    Stop(0);
    throw SimulatorError(msg);
  }

  [[noreturn]] void FailNow(const std::string& msg) {
    Stop(0);
    throw SimulatorError(msg);
  }

  // ---- one batch ------------------------------------------------------------------

  void ParseLine(std::string_view line, int64_t row, float* out) {
    if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
    std::vector<std::string_view> toks;
    size_t i = 0;
    while (i < line.size()) {
      while (i < line.size() && (line[i] == ' ' || line[i] == '\t')) ++i;
      size_t j = i;
      while (j < line.size() && line[j] != ' ' && line[j] != '\t') ++j;
      if (j > i) toks.push_back(line.substr(i, j - i));
      i = j;
    }
    if (static_cast<int64_t>(toks.size()) != outputs) {
      FailNow(fmt::format("{}, row {}: expected {} number{}, got {}: {}", BatchPrefix(), row,
                          outputs, outputs == 1 ? "" : "s", toks.size(), Quote(line)));
    }
    for (int64_t c = 0; c < outputs; ++c) {
      if (!ParseNumber(toks[c], out + c)) {
        FailNow(fmt::format("{}, row {}: cannot parse {} as a number", BatchPrefix(), row,
                            Quote(toks[c])));
      }
    }
  }

  at::Tensor RunBatch(const at::Tensor& theta, const std::function<void(int64_t)>& progress) {
    const int64_t n = theta.size(0), d = theta.size(1);
    const float* tp = theta.data_ptr<float>();

    // The whole request, formatted up front. to_chars gives the shortest text
    // that reads back as the same float32 (at most 9 significant digits, like
    // %.9g), and it is locale-independent.
    std::string request = fmt::format("batch {} {}\n", n, d);
    request.reserve(request.size() + static_cast<size_t>(n * std::max<int64_t>(d, 1) * 16));
    char num[64];
    for (int64_t r = 0; r < n; ++r) {
      for (int64_t c = 0; c < d; ++c) {
        if (c) request.push_back(' ');
        auto res = std::to_chars(num, num + sizeof num, tp[r * d + c]);
        request.append(num, res.ptr);
      }
      request.push_back('\n');
    }

    at::Tensor x = at::empty({n, outputs}, at::kFloat);
    float* xp = x.data_ptr<float>();
    size_t written = 0;
    int64_t lines = 0;
    const auto deadline = Clock::now() + std::chrono::duration<double>(timeout_s);
    SigpipeGuard sigpipe;
    std::vector<char> buf(kIoChunk);

    // Interleave writing the request and reading answers: a program that
    // answers row by row fills its stdout pipe long before a 10000-row request
    // has been written, and waiting for either side alone would deadlock.
    while (lines < n) {
      auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - Clock::now());
      if (left.count() <= 0) {
        std::string how = Terminate(0);
        FailNow(fmt::format("{}: timed out after {} with {} of {} rows answered (the program {})",
                            BatchPrefix(), FormatSeconds(timeout_s), lines, n, how));
      }
      pollfd fds[2] = {{out_fd, POLLIN, 0}, {in_fd, POLLOUT, 0}};
      const bool writing = written < request.size();
      int r = ::poll(fds, writing ? 2 : 1,
                     static_cast<int>(std::min<int64_t>(left.count() + 1, 1 << 30)));
      if (r < 0) {
        if (errno == EINTR) continue;
        FailNow(fmt::format("{}: poll: {}", BatchPrefix(), ErrnoText(errno)));
      }
      if (r == 0) continue;  // the deadline check above reports it

      // Reads first: when the program died, EOF on stdout (with the count of
      // answers so far) says more than EPIPE on stdin.
      if (fds[0].revents & (POLLIN | POLLHUP | POLLERR)) {
        ssize_t got = ::read(out_fd, buf.data(), buf.size());
        if (got == 0) {
          FailGone(fmt::format("expected {} line{}, got {}", n, n == 1 ? "" : "s", lines));
        }
        if (got < 0 && errno != EAGAIN && errno != EINTR) {
          FailNow(fmt::format("{}: read from the program: {}", BatchPrefix(), ErrnoText(errno)));
        }
        if (got > 0) {
          out_buf.append(buf.data(), static_cast<size_t>(got));
          size_t start = 0;
          for (size_t nl; (nl = out_buf.find('\n', start)) != std::string::npos; start = nl + 1) {
            if (lines == n) break;  // surplus: reported after the loop
            ParseLine(std::string_view(out_buf).substr(start, nl - start), lines,
                      xp + lines * outputs);
            ++lines;
          }
          if (progress) progress(lines);
          out_buf.erase(0, start);
          if (out_buf.size() > kMaxLineBytes) {
            FailNow(fmt::format("{}, row {}: answer line longer than {} bytes", BatchPrefix(),
                                lines, kMaxLineBytes));
          }
        }
      }

      if (writing && (fds[1].revents & (POLLOUT | POLLERR | POLLHUP))) {
        size_t chunk = std::min(request.size() - written, kIoChunk);
        ssize_t w = ::write(in_fd, request.data() + written, chunk);
        if (w > 0) {
          written += static_cast<size_t>(w);
        } else if (w < 0 && errno == EPIPE) {
          sigpipe.NoteEpipe();
          FailGone(fmt::format("the program stopped reading its input with {} of {} rows answered",
                               lines, n));
        } else if (w < 0 && errno != EAGAIN && errno != EINTR) {
          FailNow(fmt::format("{}: write to the program: {}", BatchPrefix(), ErrnoText(errno)));
        }
      }
    }

    if (written < request.size()) {
      FailNow(fmt::format("{}: the program answered all {} rows before reading the whole batch",
                          BatchPrefix(), n));
    }
    if (!out_buf.empty()) {
      std::string_view extra(out_buf);
      extra = extra.substr(0, extra.find('\n'));
      FailNow(fmt::format("{}: expected {} line{}, got more: {}", BatchPrefix(), n,
                          n == 1 ? "" : "s", Quote(extra)));
    }
    return x;
  }

  // Output the program wrote between batches can only be a protocol error
  // (answers for rows it was not asked, or chatter that belongs on stderr);
  // left alone it would be taken as the next batch's first answers.
  void CheckQuietBetweenBatches() {
    char buf[4096];
    for (;;) {
      ssize_t got = ::read(out_fd, buf, sizeof buf);
      if (got > 0) {
        out_buf.append(buf, static_cast<size_t>(got));
        continue;
      }
      if (got < 0 && errno == EINTR) continue;
      break;  // EAGAIN (nothing there) or EOF (reported by the batch itself)
    }
    if (!out_buf.empty()) {
      std::string_view extra(out_buf);
      extra = extra.substr(0, extra.find('\n'));
      FailNow(fmt::format("{}: the program wrote to stdout between batches: {}", BatchPrefix(),
                          Quote(extra)));
    }
  }
};

CommandSimulator::CommandSimulator(const CommandSimulatorSpec& spec, const std::string& spec_dir)
    : impl_(std::make_unique<Impl>()) {
  if (spec.argv.empty() || spec.argv[0].empty()) {
    throw std::invalid_argument("command simulator: argv is empty (simulator.command.argv)");
  }
  if (spec.outputs < 1) {
    throw std::invalid_argument(
        fmt::format("command simulator: outputs must be >= 1, got {}", spec.outputs));
  }
  if (!(spec.timeout_s > 0) || !std::isfinite(spec.timeout_s)) {
    throw std::invalid_argument(
        fmt::format("command simulator: timeout_s must be > 0, got {}", spec.timeout_s));
  }
  Impl& s = *impl_;
  s.outputs = spec.outputs;
  s.timeout_s = spec.timeout_s;
  for (size_t i = 0; i < spec.argv.size(); ++i) {
    if (i) s.label += ' ';
    s.label += spec.argv[i];
  }
  if (s.label.size() > 80) s.label = s.label.substr(0, 77) + "...";

  // Relative paths that exist next to the spec are meant relative to the spec,
  // not to wherever `ivpost` happens to be run from.
  s.argv = spec.argv;
  std::vector<bool> from_spec_dir(s.argv.size(), false);
  if (!spec_dir.empty()) {
    for (size_t i = 0; i < s.argv.size(); ++i) {
      const std::string& a = s.argv[i];
      if (a.empty() || a[0] == '-' || fs::path(a).is_absolute()) continue;
      std::error_code ec;
      fs::path candidate = fs::path(spec_dir) / a;
      if (fs::exists(candidate, ec)) {
        s.argv[i] = candidate.string();
        from_spec_dir[i] = true;
      }
    }
  }

  // argv[0]: resolved here, not by execvp in the child, so that "not found"
  // is reported now and plainly, and the child does no allocation after fork.
  const std::string& prog = spec.argv[0];
  if (!from_spec_dir[0] && prog.find('/') == std::string::npos) {
    const char* path_env = std::getenv("PATH");
    std::string path = path_env ? path_env : "/usr/local/bin:/usr/bin:/bin";
    bool found = false;
    size_t start = 0;
    while (start <= path.size()) {
      size_t colon = path.find(':', start);
      std::string dir = path.substr(start, colon == std::string::npos ? std::string::npos : colon - start);
      fs::path candidate = fs::path(dir.empty() ? "." : dir) / prog;
      if (IsExecutableFile(candidate)) {
        s.argv[0] = candidate.string();
        found = true;
        break;
      }
      if (colon == std::string::npos) break;
      start = colon + 1;
    }
    if (!found) {
      throw SimulatorError(fmt::format(
          "command simulator {}: program {} not found (not in the spec's folder {}, not on PATH)",
          Quote(s.label), Quote(prog), Quote(spec_dir.empty() ? "." : spec_dir)));
    }
  } else {
    struct stat st {};
    if (::stat(s.argv[0].c_str(), &st) != 0) {
      throw SimulatorError(fmt::format("command simulator {}: program {} not found",
                                       Quote(s.label), Quote(s.argv[0])));
    }
    if (!S_ISREG(st.st_mode) || ::access(s.argv[0].c_str(), X_OK) != 0) {
      throw SimulatorError(fmt::format(
          "command simulator {}: program {} is not an executable file (chmod +x, or name an "
          "interpreter first, e.g. argv: [python3, {}])",
          Quote(s.label), Quote(s.argv[0]), prog));
    }
  }
}

CommandSimulator::~CommandSimulator() {
  std::lock_guard<std::mutex> lock(impl_->call_mu);
  impl_->Stop(kExitGraceS);
}

at::Tensor CommandSimulator::simulate(const at::Tensor& theta, const BatchInfo& batch) {
  Impl& s = *impl_;
  std::lock_guard<std::mutex> lock(s.call_mu);
  if (!s.broken.empty()) {
    throw SimulatorError(
        fmt::format("{}: unusable after an earlier error: {}", s.Prefix(), s.broken));
  }
  if (!theta.defined() || theta.dim() != 2 || theta.scalar_type() != at::kFloat) {
    throw std::invalid_argument(fmt::format(
        "command simulator: simulate expects theta of shape [B, D] and dtype float32, got {}",
        theta.defined() ? fmt::format("shape {} and dtype {}", ShapeText(theta),
                                      c10::toString(theta.scalar_type()))
                        : std::string("an undefined tensor")));
  }
  ++s.batch_count;
  const int64_t n = theta.size(0);
  if (n == 0) return at::empty({0, s.outputs}, at::kFloat);
  at::Tensor t = theta.detach().to(at::kCPU).contiguous();

  try {
    // A program that counts rows itself is only deterministic if it sees rows
    // in one consecutive run from IVPOST_FIRST_ROW: restart it otherwise.
    if (s.Running() && (batch.seed != s.seed || batch.first_row != s.next_row)) {
      Logger()->info(
          "[command] restarting {}: batch {} has seed {} and first row {}, the program expects "
          "seed {} and row {}",
          s.label, s.batch_count, batch.seed, batch.first_row, s.seed, s.next_row);
      s.Stop(kExitGraceS);
    }
    if (!s.Running()) {
      s.Spawn(batch.seed, batch.first_row);
    } else {
      s.CheckQuietBetweenBatches();
    }
    at::Tensor x = s.RunBatch(t, batch.progress);
    s.next_row += n;
    return x;
  } catch (const std::exception& e) {
    // Whatever went wrong mid-protocol, the program's position in the stream
    // is unknown now: stop it and refuse further batches.
    s.broken = e.what();
    s.Stop(0);
    Logger()->error("[command] {}", s.broken);
    throw;
  }
}

int64_t CommandSimulator::output_dim() const { return impl_->outputs; }

std::string CommandSimulator::name() const { return "command"; }

const std::vector<std::string>& CommandSimulator::resolved_argv() const { return impl_->argv; }

int64_t CommandSimulator::child_pid() const { return impl_->Running() ? impl_->pid : -1; }

}  // namespace ivpost::envs
