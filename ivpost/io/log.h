// Logging: one spdlog logger "ivpost" for the whole program, to stderr (stdout
// is kept for command output such as CSV) and, during a run, to the run's log.txt.
#pragma once

#include <memory>
#include <string>

namespace spdlog {
class logger;
}  // namespace spdlog

namespace ivpost::io {

/// Installs the "ivpost" logger as spdlog's default: stderr, plus `log_file`
/// when non-empty (appended, so a resumed run keeps its history). Safe to call
/// again to add or switch the file.
void SetupLogging(const std::string& log_file = "", bool verbose = false);

/// The "ivpost" logger when SetupLogging has installed it, else spdlog's
/// default logger. Looked up on every call, not cached: a run installs its
/// logger after simulators are built, and tests swap it.
std::shared_ptr<spdlog::logger> Logger();

/// True when stderr is a terminal (progress bars) rather than a file or pipe.
bool StderrIsTerminal();

}  // namespace ivpost::io
