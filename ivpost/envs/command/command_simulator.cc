// The `command` simulator (docs/command_simulator.md has the protocol).
//
// Process model: one child per simulator, started through util::Subprocess
// (fork/execve, no shell) in its own process group, so that a timeout or
// shutdown also stops whatever the program spawned (e.g. `sh -c "python3
// sim.py"`). It stays running across batches. The parent talks to it through
// three pipes: stdin and stdout are non-blocking and driven by poll() from the
// calling thread; stderr is drained by a background thread that logs each
// line. The protocol's text (requests, answer parsing, error wording) lives in
// command_protocol.{h,cc}. Nothing here touches process-global state (no signal
// handlers, no SIGPIPE disposition): SIGPIPE is blocked on the writing thread
// only, so that several simulators, or an MPI layer around them, can coexist.

#include "ivpost/envs/command/command_simulator.h"

#include <ATen/ATen.h>
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <spdlog/spdlog.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstring>
#include <deque>
#include <filesystem>
#include <functional>
#include <mutex>
#include <optional>
#include <sstream>
#include <stdexcept>
#include <string>
#include <string_view>
#include <thread>
#include <utility>
#include <vector>

#include "ivpost/envs/command/command_protocol.h"
#include "ivpost/io/log.h"
#include "ivpost/util/shape_string.h"
#include "ivpost/util/subprocess.h"

namespace ivpost::envs {
namespace {

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;
using command::kMaxLineBytes;
using command::kMaxQuote;
using command::Quote;

// How long the program gets to exit on its own after its stdin is closed (or
// after it failed), and after SIGTERM, before the next escalation.
constexpr double kExitGraceS = 1.0;
constexpr double kTermGraceS = 0.5;
// How long to wait for the stderr reader to reach EOF after the program died,
// so that an error message can quote the program's last words.
constexpr double kStderrDrainS = 0.3;
constexpr size_t kStderrTailLines = 5;
constexpr size_t kIoChunk = 64 * 1024;

std::string ErrnoText(int err) { return std::strerror(err); }

void CloseFd(int& fd) {
  if (fd >= 0) ::close(fd);
  fd = -1;
}

void SetNonBlocking(int fd) {
  int flags = ::fcntl(fd, F_GETFL);
  if (flags >= 0) ::fcntl(fd, F_SETFL, flags | O_NONBLOCK);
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
  io::Logger()->info("[command] {}", line);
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
  std::optional<util::Subprocess> proc;
  int wake_rd = -1, wake_wr = -1;  // tells the stderr thread to stop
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
    int wake[2] = {-1, -1};
    if (::pipe2(wake, O_CLOEXEC) != 0) {
      throw inference::SimulatorError(
          fmt::format("{}: cannot start the program: pipe: {}", Prefix(), ErrnoText(errno)));
    }
    util::SpawnOptions options;  // stdin, stdout and stderr: pipes
    options.env = {{"IVPOST_SEED", fmt::format("{}", run_seed)},
                   {"IVPOST_FIRST_ROW", fmt::format("{}", first_row)}};
    try {
      proc = util::Subprocess::Start(argv, options);
    } catch (const util::SpawnError& e) {
      CloseFd(wake[0]);
      CloseFd(wake[1]);
      const std::string why = ErrnoText(e.error_number());
      switch (e.stage()) {
        case util::SpawnError::Stage::kPipe:
          throw inference::SimulatorError(
              fmt::format("{}: cannot start the program: pipe: {}", Prefix(), why));
        case util::SpawnError::Stage::kFork:
          throw inference::SimulatorError(
              fmt::format("{}: cannot start the program: fork: {}", Prefix(), why));
        default:  // kExec (argv[0] is a path by now, so never kNotFound)
          throw inference::SimulatorError(
              fmt::format("{}: cannot start the program {}: {}", Prefix(), Quote(argv[0]), why));
      }
    }

    wake_rd = wake[0];
    wake_wr = wake[1];
    SetNonBlocking(proc->stdin_fd());
    SetNonBlocking(proc->stdout_fd());
    out_buf.clear();
    seed = run_seed;
    next_row = first_row;
    err_state = std::make_unique<StderrState>();
    err_thread = std::thread(StderrReader, proc->stderr_fd(), wake_rd, err_state.get());
    io::Logger()->info("[command] started {} (pid {}, IVPOST_SEED={}, IVPOST_FIRST_ROW={})", label,
                       static_cast<long>(proc->pid()), run_seed, first_row);
  }

  bool Running() const { return proc.has_value(); }

  // Makes sure the program is gone and reaped: waits `grace_s` for it to exit
  // by itself (its stdin closed), then SIGTERM, then SIGKILL, each to its whole
  // process group. Returns how it ended, e.g. "exited with status 3".
  std::string Terminate(double grace_s) {
    if (!proc) return {};
    proc->CloseStdin();  // EOF on its stdin asks a well-behaved program to exit
    if (proc->reaped()) return proc->status().Describe();
    std::string how;
    if (proc->WaitFor(grace_s)) {
      how = proc->status().Describe();
    } else {
      const char* sig_name = "SIGTERM";
      proc->Signal(SIGTERM);
      if (!proc->WaitFor(kTermGraceS)) {
        sig_name = "SIGKILL";
        proc->Signal(SIGKILL);
        proc->Wait();
      }
      how = fmt::format("{}was stopped with {}", grace_s > 0 ? "did not exit by itself and " : "",
                        sig_name);
    }
    // Whatever the program left behind in its group (a shell wrapper's child)
    // goes too, right after the reap.
    proc->KillGroupRemains();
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
    if (proc) {
      Terminate(grace_s);
    }
    if (err_thread.joinable()) {
      char b = 1;
      (void)!::write(wake_wr, &b, 1);
      err_thread.join();
    }
    proc.reset();  // reaped by now; closes the pipes
    CloseFd(wake_rd);
    CloseFd(wake_wr);
    err_state.reset();
  }

  // ---- failures -----------------------------------------------------------------

  // The program went away mid-batch (EOF on stdout, EPIPE on stdin). Collects
  // its exit status and last stderr lines into one message; `what` is a
  // command_protocol error (": expected 3 lines, got 1").
  [[noreturn]] void FailGone(const std::string& what) {
    std::string how = Terminate(kExitGraceS);
    std::string tail = StderrTail();
    std::string msg = fmt::format("{}{} (the program {}{})", BatchPrefix(), what, how, tail);
    Stop(0);
    throw inference::SimulatorError(msg);
  }

  [[noreturn]] void FailNow(const std::string& msg) {
    Stop(0);
    throw inference::SimulatorError(msg);
  }

  // ---- one batch ------------------------------------------------------------------

  at::Tensor RunBatch(const at::Tensor& theta, const std::function<void(int64_t)>& progress) {
    const int64_t n = theta.size(0), d = theta.size(1);
    // The whole request, formatted up front.
    const std::string request = command::FormatRequest(theta.data_ptr<float>(), n, d);

    at::Tensor x = at::empty({n, outputs}, at::kFloat);
    float* xp = x.data_ptr<float>();
    const int in_fd = proc->stdin_fd(), out_fd = proc->stdout_fd();
    size_t written = 0;
    int64_t lines = 0;
    const auto deadline = Clock::now() + std::chrono::duration<double>(timeout_s);
    util::SigpipeGuard sigpipe;
    std::vector<char> buf(kIoChunk);

    // Interleave writing the request and reading answers: a program that
    // answers row by row fills its stdout pipe long before a 10000-row request
    // has been written, and waiting for either side alone would deadlock.
    while (lines < n) {
      auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - Clock::now());
      if (left.count() <= 0) {
        std::string how = Terminate(0);
        FailNow(fmt::format("{}: timed out after {} with {} of {} rows answered (the program {})",
                            BatchPrefix(), command::FormatSeconds(timeout_s), lines, n, how));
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
        if (got == 0) FailGone(command::TooFewLinesError(n, lines));
        if (got < 0 && errno != EAGAIN && errno != EINTR) {
          FailNow(fmt::format("{}: read from the program: {}", BatchPrefix(), ErrnoText(errno)));
        }
        if (got > 0) {
          out_buf.append(buf.data(), static_cast<size_t>(got));
          size_t start = 0;
          for (size_t nl; (nl = out_buf.find('\n', start)) != std::string::npos; start = nl + 1) {
            if (lines == n) break;  // surplus: reported after the loop
            std::string error =
                command::ParseAnswerLine(std::string_view(out_buf).substr(start, nl - start), lines,
                                         outputs, xp + lines * outputs);
            if (!error.empty()) FailNow(BatchPrefix() + error);
            ++lines;
          }
          if (progress) progress(lines);
          out_buf.erase(0, start);
          if (out_buf.size() > kMaxLineBytes) {
            FailNow(BatchPrefix() + command::LineTooLongError(lines));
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
          FailGone(command::StoppedReadingError(lines, n));
        } else if (w < 0 && errno != EAGAIN && errno != EINTR) {
          FailNow(fmt::format("{}: write to the program: {}", BatchPrefix(), ErrnoText(errno)));
        }
      }
    }

    if (written < request.size()) FailNow(BatchPrefix() + command::AnsweredEarlyError(n));
    if (!out_buf.empty()) {
      FailNow(BatchPrefix() + command::TooManyLinesError(n, command::FirstLine(out_buf)));
    }
    return x;
  }

  // Output the program wrote between batches can only be a protocol error
  // (answers for rows it was not asked, or chatter that belongs on stderr);
  // left alone it would be taken as the next batch's first answers.
  void CheckQuietBetweenBatches() {
    char buf[4096];
    for (;;) {
      ssize_t got = ::read(proc->stdout_fd(), buf, sizeof buf);
      if (got > 0) {
        out_buf.append(buf, static_cast<size_t>(got));
        continue;
      }
      if (got < 0 && errno == EINTR) continue;
      break;  // EAGAIN (nothing there) or EOF (reported by the batch itself)
    }
    if (!out_buf.empty()) {
      FailNow(BatchPrefix() + command::OutputBetweenBatchesError(command::FirstLine(out_buf)));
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
    s.argv[0] = util::FindProgram(prog);
    if (s.argv[0].empty()) {
      throw inference::SimulatorError(fmt::format(
          "command simulator {}: program {} not found (not in the spec's folder {}, not on PATH)",
          Quote(s.label), Quote(prog), Quote(spec_dir.empty() ? "." : spec_dir)));
    }
  } else {
    struct stat st {};
    if (::stat(s.argv[0].c_str(), &st) != 0) {
      throw inference::SimulatorError(fmt::format("command simulator {}: program {} not found",
                                                  Quote(s.label), Quote(s.argv[0])));
    }
    if (!S_ISREG(st.st_mode) || ::access(s.argv[0].c_str(), X_OK) != 0) {
      throw inference::SimulatorError(fmt::format(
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

at::Tensor CommandSimulator::simulate(const at::Tensor& theta, const inference::BatchInfo& batch) {
  Impl& s = *impl_;
  std::lock_guard<std::mutex> lock(s.call_mu);
  if (!s.broken.empty()) {
    throw inference::SimulatorError(
        fmt::format("{}: unusable after an earlier error: {}", s.Prefix(), s.broken));
  }
  if (!theta.defined() || theta.dim() != 2 || theta.scalar_type() != at::kFloat) {
    throw std::invalid_argument(fmt::format(
        "command simulator: simulate expects theta of shape [B, D] and dtype float32, got {}",
        theta.defined() ? fmt::format("shape {} and dtype {}", util::ShapeString(theta.sizes()),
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
      io::Logger()->info(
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
    throw;  // not logged here: whoever catches it reports it (once)
  }
}

int64_t CommandSimulator::output_dim() const { return impl_->outputs; }

std::string CommandSimulator::name() const { return "command"; }

const std::vector<std::string>& CommandSimulator::resolved_argv() const { return impl_->argv; }

int64_t CommandSimulator::child_pid() const { return impl_->Running() ? impl_->proc->pid() : -1; }

}  // namespace ivpost::envs
