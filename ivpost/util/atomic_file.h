// Crash-safe file replacement: write a temporary beside the target, fsync it,
// rename it over the target, fsync the folder. A reader sees the old file or
// the new one, never half of one; a failed write leaves no temporary behind.
//
// Outputs that are not regular files (stdout as "-", FIFOs, character and block
// devices) are written in place: renaming over them would replace the device
// node or pipe with a plain file. Symlinks are followed: the temporary goes
// beside the link's final target and the target is replaced, the link kept.
#pragma once

#include <functional>
#include <iosfwd>
#include <string>
#include <string_view>

namespace ivpost::util {

/// The temporary name AtomicWrite uses for `path`: `<path>.tmp.<pid>`, so that two
/// processes never share one and RemoveStaleTemporaries can tell a dead writer's.
std::string TemporaryPath(const std::string& path);

/// Writes `bytes` to `path` (complete or absent, see above) with checked POSIX writes.
/// Throws one std::runtime_error "<path>: cannot write: <step>: <errno text>" on any
/// failure (ENOSPC, EIO, EFBIG, ...); the old file is then intact and no temporary is left.
void AtomicWriteBytes(const std::string& path, std::string_view bytes);

/// `path` with symlinks followed to their final target (which need not exist).
/// Throws std::runtime_error naming `path` on a symlink loop.
std::string FollowSymlinks(const std::string& path);

/// True when a write to `path` goes in place rather than through a temporary: "-"
/// (stdout), or a FIFO, device or socket (after following symlinks).
bool IsWrittenInPlace(const std::string& path);

/// AtomicWriteBytes of a text.
void AtomicWriteText(const std::string& path, const std::string& text);

/// Calls write(out) on an in-memory stream, then AtomicWriteBytes of what it wrote.
/// For torch archives (OutputArchive::save_to(std::ostream&), jit::Module::save(std::ostream&)):
/// LibTorch's zip writer throws c10::Error from its destructor when a file write fails,
/// which terminates the process; in memory it cannot fail that way. An exception from
/// `write` is rethrown as one std::runtime_error naming `path` (its first line only).
void AtomicWriteStream(const std::string& path, const std::function<void(std::ostream&)>& write);

/// Removes, under `dir` and its subfolders, the temporaries `<name>.tmp.<pid>` whose
/// process is gone (killed mid-write); a live process's are kept. Returns how many
/// were removed. A missing `dir` removes nothing.
int RemoveStaleTemporaries(const std::string& dir);

/// Registers a temporary file for as long as it is alive, so that an interrupt
/// (util/signals.h) removes it: for a temporary that stays open across long work
/// (io::CsvWriter streams rows into one). Create it with `path` under the same
/// CommitSection as the registration, and rename it in a CommitSection, so that
/// the watcher never misses a file that is being created. A temporary written and
/// renamed within one section (AtomicWriteBytes) needs none.
class TemporaryFileRegistration {
 public:
  explicit TemporaryFileRegistration(std::string path);
  ~TemporaryFileRegistration();
  TemporaryFileRegistration(const TemporaryFileRegistration&) = delete;
  TemporaryFileRegistration& operator=(const TemporaryFileRegistration&) = delete;

 private:
  std::string path_;
};

/// Unlinks every registered temporary (the watcher of util/signals.h, once no
/// CommitSection is in progress). Returns how many it removed.
int RemoveInFlightTemporaries();

}  // namespace ivpost::util
