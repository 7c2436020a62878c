#include "ivpost/io/progress.h"

#include <spdlog/spdlog.h>

#include <cmath>
#include <cstdio>

#include "ivpost/io/log.h"

namespace ivpost::io {
namespace {

std::string Duration(double s) {
  if (!std::isfinite(s) || s < 0) return "?";
  const long long t = static_cast<long long>(s + 0.5);
  char buf[32];
  if (t >= 3600)
    std::snprintf(buf, sizeof buf, "%lld:%02lld:%02lld", t / 3600, (t / 60) % 60, t % 60);
  else
    std::snprintf(buf, sizeof buf, "%lld:%02lld", t / 60, t % 60);
  return buf;
}

}  // namespace

std::string Progress::Format(const std::string& label, int64_t done, int64_t total,
                             const std::string& unit, double elapsed_s, const std::string& note) {
  const double rate = elapsed_s > 0 ? done / elapsed_s : 0.0;
  char buf[256];
  std::string s = label + " " + std::to_string(done);
  if (total >= 0) s += "/" + std::to_string(total);
  s += " " + unit;
  std::snprintf(buf, sizeof buf, " | %.3g %s/s", rate, unit.c_str());
  s += buf;
  if (total >= 0) {
    s += " | ";
    s += done >= total ? "done in " + Duration(elapsed_s)
                       : "ETA " + (rate > 0 ? Duration((total - done) / rate) : std::string("?"));
  } else {
    s += " | " + Duration(elapsed_s);
  }
  if (!note.empty()) s += " | " + note;
  return s;
}

Progress::Progress(std::string label, int64_t total, std::string unit, double log_interval_s)
    : label_(std::move(label)),
      unit_(std::move(unit)),
      total_(total),
      log_interval_s_(log_interval_s),
      tty_(StderrIsTerminal()),
      start_(Clock::now()),
      last_draw_(start_) {}

Progress::~Progress() {
  if (!finished_ && tty_) std::fputs("\n", stderr);
}

void Progress::Update(int64_t done, const std::string& note) {
  std::lock_guard<std::mutex> lock(mutex_);
  done_ = done;
  const auto now = Clock::now();
  const double since = std::chrono::duration<double>(now - last_draw_).count();
  const double elapsed = std::chrono::duration<double>(now - start_).count();
  if (tty_) {
    if (since < 0.1) return;
    std::fprintf(stderr, "\r\033[K%s", Format(label_, done, total_, unit_, elapsed, note).c_str());
    std::fflush(stderr);
  } else {
    if (since < log_interval_s_) return;
    spdlog::info("{}", Format(label_, done, total_, unit_, elapsed, note));
  }
  last_draw_ = now;
}

void Progress::Finish(const std::string& note) {
  std::lock_guard<std::mutex> lock(mutex_);
  if (finished_) return;
  finished_ = true;
  if (tty_) {
    const double elapsed = std::chrono::duration<double>(Clock::now() - start_).count();
    std::fprintf(stderr, "\r\033[K%s\n",
                 Format(label_, done_, total_, unit_, elapsed, note).c_str());
    std::fflush(stderr);
  }
}

}  // namespace ivpost::io
