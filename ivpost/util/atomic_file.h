// Crash-safe file replacement: write a temporary beside the target, fsync it,
// rename it over the target, fsync the folder. A reader sees the old file or
// the new one, never half of one.
#pragma once

#include <functional>
#include <string>

namespace ivpost::util {

/// Calls write(tmp_path) to produce the file, then makes it durable and moves it
/// to `path`. Throws std::runtime_error naming `path` on failure (the target is
/// left untouched).
void AtomicWrite(const std::string& path, const std::function<void(const std::string&)>& write);

/// AtomicWrite of a text.
void AtomicWriteText(const std::string& path, const std::string& text);

}  // namespace ivpost::util
