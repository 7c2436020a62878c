// Progress for long stages (rounds, epochs, rollouts). On a terminal: one line
// on stderr redrawn in place with count, rate and ETA, at most 10 times a
// second. Otherwise (CI, files, pipes): a plain log line at most every
// `log_interval_s` seconds, plus one at the end.
#pragma once

#include <chrono>
#include <cstdint>
#include <mutex>
#include <string>

namespace ivpost::io {

class Progress {
 public:
  /// total < 0: unknown (no ETA, e.g. epochs under early stopping).
  Progress(std::string label, int64_t total, std::string unit, double log_interval_s = 10.0);
  ~Progress();
  /// Thread-safe; `note` is shown after the figures (e.g. the current loss).
  void Update(int64_t done, const std::string& note = "");
  void Finish(const std::string& note = "");

  /// The text of a progress line, for tests: "label 30/100 epochs | 12.5 epochs/s | ETA 0:05 |
  /// note".
  static std::string Format(const std::string& label, int64_t done, int64_t total,
                            const std::string& unit, double elapsed_s, const std::string& note);

 private:
  using Clock = std::chrono::steady_clock;
  std::string label_, unit_;
  int64_t total_;
  double log_interval_s_;
  bool tty_;
  bool finished_ = false;
  Clock::time_point start_, last_draw_;
  int64_t done_ = 0;
  std::mutex mutex_;
};

}  // namespace ivpost::io
