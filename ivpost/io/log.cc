#include "ivpost/io/log.h"

#include <spdlog/sinks/basic_file_sink.h>
#include <spdlog/sinks/stdout_color_sinks.h>
#include <spdlog/spdlog.h>
#include <unistd.h>

#include <memory>
#include <vector>

#include "ivpost/util/signals.h"

namespace ivpost::io {

namespace {

// On SIGINT or SIGTERM (util/signals.h): the watcher's line goes into the log
// file too (stderr gets it from the watcher), everything is flushed, and the
// logger stops, so that what other threads report while the process ends (a
// simulator the watcher stopped) is not logged as a failure of the run.
void OnInterrupt(const std::string& line) {
  const std::shared_ptr<spdlog::logger> logger = Logger();
  for (const auto& sink : logger->sinks()) {
    if (std::dynamic_pointer_cast<spdlog::sinks::basic_file_sink_mt>(sink)) {
      spdlog::details::log_msg msg(logger->name(), spdlog::level::warn, line);
      sink->log(msg);
    }
  }
  logger->flush();
  logger->set_level(spdlog::level::off);
}

}  // namespace

void SetupLogging(const std::string& log_file, bool verbose) {
  static const util::InterruptHook* const hook = new util::InterruptHook(OnInterrupt);
  (void)hook;
  std::vector<spdlog::sink_ptr> sinks;
  auto console = std::make_shared<spdlog::sinks::stderr_color_sink_mt>();
  console->set_pattern("[%H:%M:%S] %^%l%$ %v");
  sinks.push_back(console);
  if (!log_file.empty()) {
    auto file = std::make_shared<spdlog::sinks::basic_file_sink_mt>(log_file, /*truncate=*/false);
    file->set_pattern("[%Y-%m-%d %H:%M:%S.%e] [%l] %v");
    sinks.push_back(file);
  }
  spdlog::drop("ivpost");
  auto logger = std::make_shared<spdlog::logger>("ivpost", sinks.begin(), sinks.end());
  logger->set_level(verbose ? spdlog::level::debug : spdlog::level::info);
  logger->flush_on(spdlog::level::info);
  spdlog::register_logger(logger);
  spdlog::set_default_logger(logger);
}

std::shared_ptr<spdlog::logger> Logger() {
  auto logger = spdlog::get("ivpost");
  return logger ? logger : spdlog::default_logger();
}

bool StderrIsTerminal() { return ::isatty(STDERR_FILENO) == 1; }

}  // namespace ivpost::io
