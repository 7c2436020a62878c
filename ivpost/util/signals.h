// SIGINT, SIGTERM and SIGHUP: stop the children, say what is saved, exit 128 + signal.
//
// The process model (docs/architecture.md, "Signals"):
// - StartInterruptWatcher, first thing in main and before any thread exists,
//   blocks SIGINT, SIGTERM and SIGHUP (every thread started later inherits the mask)
//   and starts one watcher thread that takes them with sigwait(3). No work
//   happens in an asynchronous handler, so the watcher may lock, allocate and
//   call anything.
// - On the first signal the watcher (1) marks the process interrupted, (2)
//   closes the commit gate: it waits for every CommitSection in progress (a
//   file being created or renamed into place, a checkpoint and the count of
//   what it holds) and lets no new one begin, (3) removes the temporaries of
//   writes still open (util/atomic_file.h, TemporaryFileRegistration), (4)
//   builds the line from the InterruptNotes, (5) runs the InterruptHooks (the
//   log writes the line to log.txt, flushes and goes quiet), (6) stops every
//   child process group util::Subprocess started (SIGTERM, then SIGKILL after
//   a short grace), (7) prints the one line on stderr and ends the process
//   with _exit(128 + signal): 130 for SIGINT, 143 for SIGTERM (129 for SIGHUP,
//   handled the same way: a closed terminal must not leave children running).
// - The other threads are not stopped cooperatively: a long torch computation
//   would delay the exit. _exit is safe because every file a command leaves is
//   written to a temporary and renamed into place within a CommitSection: once
//   the gate is closed, each output is the old file or the new one, never half
//   of one; the run lock is an flock the kernel drops. A thread that reaches a
//   CommitSection (from step 2 on), util::Subprocess::Start or a reap (from
//   step 6 on) blocks until the process ends. Error paths call ParkIfInterrupted before
//   they report, so that a simulator the watcher stopped is not reported as a
//   failure.
#pragma once

#include <cstdint>
#include <functional>
#include <string>

namespace ivpost::util {

/// Blocks SIGINT, SIGTERM and SIGHUP in the calling thread and starts the watcher
/// thread described above. Call it once, first thing in main, while the
/// process has one thread. `program` starts the line ("ivpost").
void StartInterruptWatcher(const std::string& program);

/// Everything as described above but no line on stderr (the serving ranks of
/// an MPI job: rank 0's line says what is saved; K copies of the bare line
/// would bury it).
void SetInterruptSilent(bool silent);

/// True once the watcher has taken SIGINT or SIGTERM.
bool Interrupted();

/// Returns at once unless an interrupt is being handled; then blocks the
/// calling thread until the watcher ends the process.
void ParkIfInterrupted();

/// ParkIfInterrupted, then marks the process as finishing: a signal from now
/// on still stops the children and prints the line, without notes or hooks
/// (the objects they use may be going away). Call it before main returns.
void FinishInterruptHandling();

/// While alive, a note for the line on interrupt: `text` is called on the
/// watcher thread (it must only read what is safe to read from another thread,
/// e.g. atomics) and returns what is saved and how to go on, e.g. "RUN has
/// rounds 1..2 saved; continue with: ivpost run --resume RUN" ("": nothing to
/// say). Notes alive at once are joined by "; ", the innermost (latest) first.
class InterruptNote {
 public:
  explicit InterruptNote(std::function<std::string()> text);
  ~InterruptNote();
  InterruptNote(const InterruptNote&) = delete;
  InterruptNote& operator=(const InterruptNote&) = delete;

 private:
  uint64_t id_;
};

/// While alive, `hook(line)` runs on the watcher thread on interrupt, after
/// the commit gate is closed and before the children are stopped (the log
/// writes the line to its file, flushes and stops logging). An exception from
/// a hook is ignored.
class InterruptHook {
 public:
  explicit InterruptHook(std::function<void(const std::string& line)> hook);
  ~InterruptHook();
  InterruptHook(const InterruptHook&) = delete;
  InterruptHook& operator=(const InterruptHook&) = delete;

 private:
  uint64_t id_;
};

/// A short stretch that an interrupt must not cut: creating a temporary file
/// and registering it, renaming a file into place, saving a checkpoint and
/// recording that it is saved. The watcher waits for sections in progress (at
/// most kCommitWaitSeconds) and none begins afterwards: the constructor then
/// blocks until the process ends. Sections nest on one thread. Keep them free
/// of long computations: an interrupt waits for them.
class CommitSection {
 public:
  CommitSection();
  ~CommitSection();
  CommitSection(const CommitSection&) = delete;
  CommitSection& operator=(const CommitSection&) = delete;
};

/// The longest the watcher waits for CommitSections in progress, in seconds (a
/// checkpoint on a slow disk); past it, it goes on (a temporary may then be left,
/// which RemoveStaleTemporaries removes on resume).
inline constexpr double kCommitWaitSeconds = 3.0;

/// How long child process groups get to exit after SIGTERM before SIGKILL, in
/// seconds (the command simulator's own grace, docs/command_simulator.md).
inline constexpr double kChildGraceSeconds = 0.5;

}  // namespace ivpost::util
