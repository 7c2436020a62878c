// Wall-clock intervals for timing columns and log lines (monotonic, so a
// clock adjustment during a run cannot make a duration negative).
#pragma once

#include <chrono>

namespace ivpost::util {

using Clock = std::chrono::steady_clock;

/// Seconds elapsed since `start` (a Clock::now() taken earlier), as a double.
inline double SecondsSince(Clock::time_point start) {
  return std::chrono::duration<double>(Clock::now() - start).count();
}

}  // namespace ivpost::util
