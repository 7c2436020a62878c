// Child processes without a shell: a program and its arguments as an argv
// vector (no quoting, no word splitting, no globbing), started with
// fork/execve in its own process group, so that one signal reaches whatever
// the program spawned in turn (e.g. `sh -c "python3 sim.py"`).
//
// Two levels:
// - Subprocess: one running child with pipes to its stdin/stdout/stderr, for
//   callers that drive the conversation themselves (envs/command keeps a
//   program running across batches).
// - RunProcess: run a tool to completion and collect its output, for one-shot
//   calls (the plotting scripts under tools/).
//
// Nothing here touches process-global state (no signal handlers, no SIGPIPE
// disposition) but one registry of the children not yet reaped, which
// TerminateAllChildren stops on SIGINT or SIGTERM (util/signals.h). The child
// gets a default signal mask and SIGPIPE disposition of its own, and
// RunProcess blocks SIGPIPE only on the calling thread while it writes. The child's file
// descriptors are only the three standard ones: every pipe end is close-on-exec.
#pragma once

#include <signal.h>
#include <sys/types.h>

#include <cstdint>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

namespace ivpost::util {

/// How one of the child's standard streams is connected.
enum class Stream {
  kPipe,     ///< a pipe to this process (Subprocess::stdin_fd() and friends)
  kInherit,  ///< the same file as this process's stream
  kNull,     ///< /dev/null
  kStdout,   ///< stderr only: wherever stdout goes (shell `2>&1`)
};

/// Options of Subprocess::Start.
struct SpawnOptions {
  Stream stdin_mode = Stream::kPipe;
  Stream stdout_mode = Stream::kPipe;
  Stream stderr_mode = Stream::kPipe;
  /// Variables set in the child's environment, in this order, on top of a copy
  /// of this process's environment (an existing variable of the same name is
  /// replaced). E.g. {{"IVPOST_SEED", "7"}}.
  std::vector<std::pair<std::string, std::string>> env;
};

/// A child could not be started. what() is one line naming the program, e.g.
/// "cannot start 'plot.py': program not found on PATH" or
/// "cannot start '/tmp/junk': Exec format error".
class SpawnError : public std::runtime_error {
 public:
  /// Where starting failed: kNotFound (argv[0] has no '/' and is on no PATH
  /// entry, checked before fork), kPipe, kFork, or kExec (execve or the
  /// descriptor setup before it failed in the child; errno() says why).
  enum class Stage { kNotFound, kPipe, kFork, kExec };

  SpawnError(Stage stage, int err, const std::string& message)
      : std::runtime_error(message), stage_(stage), errno_(err) {}
  Stage stage() const { return stage_; }
  /// The errno value of the failed call (ENOENT for kNotFound).
  int error_number() const { return errno_; }

 private:
  Stage stage_;
  int errno_;
};

/// How a child ended, decoded from its wait status.
struct ExitStatus {
  int exit_code = -1;   ///< WEXITSTATUS when it exited, else -1
  int signal = 0;       ///< the signal that killed it, else 0
  int wait_status = 0;  ///< the raw status from waitpid

  /// True when it exited with status 0.
  bool ok() const { return exit_code == 0 && signal == 0; }
  /// "exited with status 3", "was killed by signal 9 (Killed)".
  std::string Describe() const;
};

/// argv[0] as execvp would find it: unchanged when it contains '/', else the
/// first PATH entry (an empty entry is ".") holding an executable regular file
/// of that name; PATH unset means "/usr/local/bin:/usr/bin:/bin". Returns ""
/// when there is none.
std::string FindProgram(const std::string& name);

/// One running child process. Movable, not copyable. Destroying a child that
/// has not been reaped sends SIGKILL to its process group and reaps it (no
/// zombies); the pipe ends are closed.
class Subprocess {
 public:
  /// Starts argv[0] (looked up with FindProgram) with arguments argv[1..] in a
  /// new process group whose id is the child's pid. Returns once execve has
  /// succeeded in the child. Throws std::invalid_argument for an empty argv,
  /// SpawnError when the program cannot be started (nothing is left running
  /// and no descriptor leaks), std::invalid_argument for Stream::kStdout on
  /// stdin or stdout. Safe in a multi-threaded process: the child
  /// only makes async-signal-safe calls before execve.
  static Subprocess Start(const std::vector<std::string>& argv, const SpawnOptions& options = {});

  Subprocess(Subprocess&& other) noexcept;
  Subprocess& operator=(Subprocess&& other) noexcept;
  Subprocess(const Subprocess&) = delete;
  Subprocess& operator=(const Subprocess&) = delete;
  ~Subprocess();

  /// The child's pid, which is also its process group id.
  pid_t pid() const { return pid_; }

  /// This process's ends of the pipes (Stream::kPipe), or -1. They are
  /// blocking and close-on-exec; the caller may make them non-blocking.
  int stdin_fd() const { return in_fd_; }
  int stdout_fd() const { return out_fd_; }
  int stderr_fd() const { return err_fd_; }
  /// Close our end of a pipe (-1 afterwards). Closing stdin is EOF for the child.
  void CloseStdin();
  void CloseStdout();
  void CloseStderr();

  /// Reaps the child if it has exited, without blocking. True once reaped.
  /// When someone else reaped it (SIGCHLD set to SIG_IGN), counts as reaped
  /// with wait status 0.
  bool TryReap();
  /// Waits up to `seconds` (polling, 1 ms growing to 20 ms) for the child to
  /// exit. True once reaped.
  bool WaitFor(double seconds);
  /// Blocks until the child has exited and is reaped.
  void Wait();
  bool reaped() const { return reaped_; }
  /// How it ended. Meaningful once reaped().
  ExitStatus status() const;

  /// Sends `sig` to the child's process group (and to the child itself, should
  /// it have left the group). Does nothing once reaped: its pid may be reused.
  void Signal(int sig);
  /// SIGKILL to whatever is left in the process group after the child itself
  /// was reaped (a shell wrapper's children). Call it right after the reap:
  /// Linux does not recycle a pid while a process group of that id still has
  /// members, but may once the group is empty.
  void KillGroupRemains();

 private:
  Subprocess() = default;
  void Release();

  pid_t pid_ = -1;
  bool reaped_ = true;
  int wait_status_ = 0;
  int in_fd_ = -1;
  int out_fd_ = -1;
  int err_fd_ = -1;
};

/// Blocks SIGPIPE on the calling thread for the guard's lifetime, so that a
/// write to a pipe whose reader died fails with EPIPE instead of killing the
/// process. SIGPIPE from a write is thread-directed, so this is enough, and the
/// process-wide disposition is left alone. Call NoteEpipe() after a write
/// failed with EPIPE: the SIGPIPE it raised is then consumed before the old
/// mask is restored (unless one was already pending before the guard).
class SigpipeGuard {
 public:
  SigpipeGuard();
  ~SigpipeGuard();
  void NoteEpipe() { raised_ = true; }
  SigpipeGuard(const SigpipeGuard&) = delete;
  SigpipeGuard& operator=(const SigpipeGuard&) = delete;

 private:
  sigset_t set_{};
  sigset_t old_{};
  bool was_pending_ = false;
  bool raised_ = false;
};

/// Options of RunProcess.
struct RunOptions {
  /// Written to the child's stdin, which is then closed. Empty: stdin is /dev/null.
  std::string input;
  /// kPipe: captured into ProcessResult::stdout_text. kInherit or kNull otherwise.
  Stream stdout_mode = Stream::kPipe;
  /// kPipe: captured into ProcessResult::stderr_text; kStdout: merged into
  /// stdout's destination, interleaved as written (shell `2>&1`).
  Stream stderr_mode = Stream::kPipe;
  /// Seconds before the whole process group is killed with SIGKILL; 0: no limit.
  double timeout_s = 0.0;
  /// See SpawnOptions::env.
  std::vector<std::pair<std::string, std::string>> env;
};

/// The outcome of RunProcess.
struct ProcessResult {
  int exit_code = -1;  ///< the program's exit status, or -1 when killed by a signal
  int signal = 0;      ///< the signal that killed it (SIGKILL after a timeout), else 0
  bool timed_out = false;
  std::string stdout_text;  ///< everything it wrote to stdout (Stream::kPipe)
  std::string stderr_text;  ///< everything it wrote to stderr (Stream::kPipe)

  /// Exited with status 0 in time.
  bool ok() const { return exit_code == 0 && signal == 0 && !timed_out; }
  /// "exited with status 3", "was killed by signal 9 (Killed)", or
  /// "timed out and was killed".
  std::string Describe() const;
};

/// Runs argv to completion (see Subprocess::Start for the lookup and errors;
/// SpawnError when it cannot start) and returns how it ended and what it
/// wrote. Reads stdout and stderr while writing `input`, so any amount of
/// output passes without deadlock. When the program exits, whatever it left
/// running in its process group is killed, and its output is read until the
/// pipes close (at most 1 s longer, should something outside the group hold
/// them open). A program that neither exits nor ends before `timeout_s` is
/// killed with its whole process group.
ProcessResult RunProcess(const std::vector<std::string>& argv, const RunOptions& options = {});

/// Stops every child that Subprocess::Start made and that is not reaped yet,
/// with its process group: SIGTERM to each group, up to `grace_s` seconds for
/// the children to exit, then SIGKILL to each group (whatever is left of it: a
/// helper that ignored SIGTERM, a grandchild). For a process that is about to
/// end (util/signals.h): from the call on, Subprocess::Start and every reap
/// block for good, so that no child starts after it and no child's pid is freed
/// (and reused) while it signals the groups.
void TerminateAllChildren(double grace_s);

}  // namespace ivpost::util
