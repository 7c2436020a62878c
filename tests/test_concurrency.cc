// io::Progress from several threads at once, as a run's rollout progress is
// updated (experiment/run.cc: kitchen2d's pours report from util::WorkerPool
// items, envs/kitchen2d/kitchen2d_simulator.cc). Small enough for
// ThreadSanitizer (tools/test.sh --sanitize=thread), which is what these tests
// are for: the assertions only check that every update was drawn.
#include <gtest/gtest.h>
#include <spdlog/sinks/ostream_sink.h>
#include <spdlog/spdlog.h>

#include <atomic>
#include <cstdint>
#include <memory>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "ivpost/io/log.h"
#include "ivpost/io/progress.h"
#include "ivpost/util/worker_pool.h"

namespace ivpost::io {
namespace {

// Sends spdlog's default logger (where Progress writes when stderr is not a
// terminal, as under ctest) into a string for the test's lifetime.
class CapturedLog {
 public:
  CapturedLog() : previous_(spdlog::default_logger()) {
    auto sink = std::make_shared<spdlog::sinks::ostream_sink_mt>(out_);
    sink->set_pattern("%v");
    spdlog::set_default_logger(std::make_shared<spdlog::logger>("progress_test", sink));
  }
  ~CapturedLog() { spdlog::set_default_logger(previous_); }
  std::vector<std::string> Lines() const {
    std::vector<std::string> lines;
    std::istringstream in(out_.str());
    for (std::string line; std::getline(in, line);) lines.push_back(line);
    return lines;
  }

 private:
  std::ostringstream out_;
  std::shared_ptr<spdlog::logger> previous_;
};

TEST(Progress, ConcurrentUpdatesFromWorkerPoolItems) {
  if (StderrIsTerminal()) GTEST_SKIP() << "stderr is a terminal: Progress redraws, not logs";
  CapturedLog log;
  constexpr int64_t kItems = 200;
  {
    // log_interval_s 0: every Update logs, so the threads contend on every call.
    Progress progress("rollouts", kItems, "rollouts", 0.0);
    util::WorkerPool pool(4);
    std::atomic<int64_t> done{0};
    pool.ParallelFor(kItems, [&](int64_t, int64_t) { progress.Update(++done, "note"); });
    progress.Finish();
  }
  const auto lines = log.Lines();
  ASSERT_EQ(static_cast<int64_t>(lines.size()), kItems);
  for (const auto& line : lines) EXPECT_EQ(line.rfind("rollouts ", 0), 0u) << line;
}

TEST(Progress, UpdatesRacingFinishFromPlainThreads) {
  if (StderrIsTerminal()) GTEST_SKIP() << "stderr is a terminal: Progress redraws, not logs";
  CapturedLog log;
  for (int round = 0; round < 20; ++round) {
    Progress progress("epochs", -1, "epochs", 0.0);
    std::vector<std::thread> threads;
    for (int t = 0; t < 3; ++t) {
      threads.emplace_back([&progress, t] {
        for (int64_t k = 0; k < 20; ++k) progress.Update(t * 100 + k);
      });
    }
    progress.Finish("stopped");
    progress.Finish("twice is harmless");
    for (auto& th : threads) th.join();
  }
  EXPECT_EQ(log.Lines().size(), 20u * 3u * 20u);
}

}  // namespace
}  // namespace ivpost::io
