// SIGINT and SIGTERM (see the header for the process model).

#include "ivpost/util/signals.h"

#include <fcntl.h>
#include <pthread.h>
#include <signal.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <condition_variable>
#include <cstring>
#include <mutex>
#include <thread>
#include <utility>
#include <vector>

#include "ivpost/util/atomic_file.h"
#include "ivpost/util/subprocess.h"

namespace ivpost::util {
namespace {

// Removes the (id, value) entry with this id from a registry of notes or hooks.
template <typename Registry>
void EraseId(Registry& entries, uint64_t id) {
  for (auto it = entries.begin(); it != entries.end(); ++it) {
    if (it->first == id) {
      entries.erase(it);
      return;
    }
  }
}

// Process-wide and never destroyed: the watcher may run while main's static
// destructors do.
struct State {
  std::mutex mu;  // guards everything below but the gate
  bool interrupted = false;
  bool finishing = false;
  bool silent = false;  // SetInterruptSilent
  std::string program = "ivpost";
  uint64_t next_id = 1;
  std::vector<std::pair<uint64_t, std::function<std::string()>>> notes;
  std::vector<std::pair<uint64_t, std::function<void(const std::string&)>>> hooks;

  // The commit gate.
  std::mutex gate_mu;
  std::condition_variable gate_cv;
  int active = 0;
  bool closed = false;
};

State& S() {
  static State* state = new State;
  return *state;
}

thread_local int section_depth = 0;

[[noreturn]] void BlockForever() {
  for (;;) std::this_thread::sleep_for(std::chrono::hours(1));
}

const char* SignalName(int sig) {
  return sig == SIGINT ? "SIGINT" : sig == SIGHUP ? "SIGHUP" : "SIGTERM";
}

void WriteAll(int fd, const std::string& text) {
  size_t done = 0;
  while (done < text.size()) {
    const ssize_t n = ::write(fd, text.data() + done, text.size() - done);
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) return;
    done += static_cast<size_t>(n);
  }
}

// The line goes to the terminal on a line of its own: after a progress bar and
// the terminal's "^C" the cursor is mid-line.
void PrintLine(int fd, const std::string& line) {
  WriteAll(fd, (::isatty(fd) == 1 ? "\n" : "") + line + "\n");
}

[[noreturn]] void HandleInterrupt(int sig) {
  State& s = S();
  bool finishing = false, silent = false;
  std::string line;
  {
    std::lock_guard<std::mutex> lock(s.mu);
    s.interrupted = true;
    finishing = s.finishing;
    silent = s.silent;
    line = s.program + ": interrupted by " + SignalName(sig);
  }
  if (finishing) {  // main is returning: its notes and hooks may be gone
    TerminateAllChildren(kChildGraceSeconds);
    if (!silent) PrintLine(STDERR_FILENO, line);
    ::_exit(128 + sig);
  }

  // (2) No file is half created or half renamed from here on, and the count a
  // note reports describes the files on disk (the run records its rounds in
  // the same section as the checkpoint's rename).
  {
    std::unique_lock<std::mutex> lock(s.gate_mu);
    s.closed = true;
    s.gate_cv.wait_for(lock, std::chrono::duration<double>(kCommitWaitSeconds),
                       [&] { return s.active == 0; });
  }
  // (3) The temporaries of writes still open (a CSV being streamed).
  RemoveInFlightTemporaries();

  // (4) and (5). Hooks run outside the lock: one may log, and logging code
  // may build an InterruptHook of its own.
  std::vector<std::function<void(const std::string&)>> hooks;
  {
    std::lock_guard<std::mutex> lock(s.mu);
    for (auto it = s.notes.rbegin(); it != s.notes.rend(); ++it) {
      std::string text;
      try {
        text = it->second();
      } catch (...) {
      }
      if (!text.empty()) line += "; " + text;
    }
    for (const auto& [id, hook] : s.hooks) hooks.push_back(hook);
  }
  for (const auto& hook : hooks) {
    try {
      hook(line);
    } catch (...) {
    }
  }

  // (6) Whatever the other threads write from now on (a simulator reported
  // dead, a progress bar) goes to /dev/null: the line is the last word.
  int err = ::fcntl(STDERR_FILENO, F_DUPFD_CLOEXEC, 3);
  if (err < 0) err = STDERR_FILENO;
  const int null_fd = ::open("/dev/null", O_WRONLY | O_CLOEXEC);
  if (null_fd >= 0 && err != STDERR_FILENO) ::dup2(null_fd, STDERR_FILENO);
  TerminateAllChildren(kChildGraceSeconds);

  // (7)
  if (!silent) PrintLine(err, line);
  ::_exit(128 + sig);
}

void Watch(sigset_t set) {
  for (;;) {
    int sig = 0;
    if (::sigwait(&set, &sig) == 0 && (sig == SIGINT || sig == SIGTERM || sig == SIGHUP)) {
      HandleInterrupt(sig);
    }
  }
}

}  // namespace

void StartInterruptWatcher(const std::string& program) {
  {
    std::lock_guard<std::mutex> lock(S().mu);
    S().program = program;
  }
  sigset_t set;
  sigemptyset(&set);
  sigaddset(&set, SIGINT);
  sigaddset(&set, SIGTERM);
  // A closed terminal (or ssh session) sends SIGHUP, whose default would end
  // ivpost and leave its children, each in its own process group, running.
  sigaddset(&set, SIGHUP);
  // Blocked before any other thread exists, so that every thread inherits the
  // mask and the watcher is the only one that takes these signals. Children
  // get the default mask back (util::Subprocess::Start).
  pthread_sigmask(SIG_BLOCK, &set, nullptr);
  std::thread(Watch, set).detach();
}

void SetInterruptSilent(bool silent) {
  std::lock_guard<std::mutex> lock(S().mu);
  S().silent = silent;
}

bool Interrupted() {
  std::lock_guard<std::mutex> lock(S().mu);
  return S().interrupted;
}

void ParkIfInterrupted() {
  if (Interrupted()) BlockForever();
}

void FinishInterruptHandling() {
  std::unique_lock<std::mutex> lock(S().mu);
  if (S().interrupted) {
    lock.unlock();
    BlockForever();
  }
  S().finishing = true;
}

InterruptNote::InterruptNote(std::function<std::string()> text) {
  std::lock_guard<std::mutex> lock(S().mu);
  id_ = S().next_id++;
  S().notes.emplace_back(id_, std::move(text));
}

InterruptNote::~InterruptNote() {
  std::lock_guard<std::mutex> lock(S().mu);
  EraseId(S().notes, id_);
}

InterruptHook::InterruptHook(std::function<void(const std::string&)> hook) {
  std::lock_guard<std::mutex> lock(S().mu);
  id_ = S().next_id++;
  S().hooks.emplace_back(id_, std::move(hook));
}

InterruptHook::~InterruptHook() {
  std::lock_guard<std::mutex> lock(S().mu);
  EraseId(S().hooks, id_);
}

CommitSection::CommitSection() {
  if (section_depth++ > 0) return;  // nested: the outer section holds the gate
  State& s = S();
  std::unique_lock<std::mutex> lock(s.gate_mu);
  if (s.closed) {
    lock.unlock();
    BlockForever();  // the watcher is ending the process
  }
  ++s.active;
}

CommitSection::~CommitSection() {
  if (--section_depth > 0) return;
  State& s = S();
  std::lock_guard<std::mutex> lock(s.gate_mu);
  --s.active;
  s.gate_cv.notify_all();
}

}  // namespace ivpost::util
