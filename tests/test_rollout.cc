// util::WorkerPool: every item exactly once, worker ids in range, results
// independent of the worker count when randomness comes from (seed, row),
// exceptions (lowest failing item), nested calls, many tiny batches, and
// concurrent callers.
#include "ivpost/util/worker_pool.h"

#include "ivpost/util/random.h"

#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <cstdint>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

namespace ivpost::util {
namespace {

// A fake rollout: a short random walk whose every step is drawn from
// (seed, row, step), so it does not matter which worker runs it.
double FakeRollout(uint64_t seed, int64_t row) {
  double x = 0;
  for (int64_t k = 0; k < 200; ++k) {
    x += util::CounterNormal(seed, static_cast<uint64_t>(row * 200 + k));
  }
  return x;
}

uint64_t HashDoubles(const std::vector<double>& v) {
  uint64_t h = 14695981039346656037ull;  // FNV-1a over the bytes
  for (double d : v) {
    const auto* p = reinterpret_cast<const unsigned char*>(&d);
    for (size_t i = 0; i < sizeof(double); ++i) h = (h ^ p[i]) * 1099511628211ull;
  }
  return h;
}

TEST(WorkerPool, RejectsZeroWorkers) {
  EXPECT_THROW(WorkerPool(0), std::invalid_argument);
  EXPECT_THROW(WorkerPool(-3), std::invalid_argument);
}

TEST(WorkerPool, EveryItemExactlyOnceWithValidWorkerIds) {
  for (int64_t workers : {1, 2, 3, 8}) {
    WorkerPool pool(workers);
    EXPECT_EQ(pool.size(), workers);
    for (int64_t n : {0, 1, 2, 7, 100, 1000}) {
      std::vector<std::atomic<int>> hits(static_cast<size_t>(n));
      std::atomic<bool> bad_worker{false};
      pool.ParallelFor(n, [&](int64_t item, int64_t worker) {
        hits[static_cast<size_t>(item)].fetch_add(1);
        if (worker < 0 || worker >= workers) bad_worker = true;
      });
      for (int64_t i = 0; i < n; ++i) ASSERT_EQ(hits[static_cast<size_t>(i)].load(), 1) << "item " << i;
      EXPECT_FALSE(bad_worker.load());
    }
  }
}

TEST(WorkerPool, ResultsDoNotDependOnTheWorkerCount) {
  constexpr int64_t kRows = 257;
  constexpr uint64_t kSeed = 42;
  std::vector<uint64_t> hashes;
  for (int64_t workers : {1, 2, 4, 7}) {
    WorkerPool pool(workers);
    std::vector<double> out(kRows);
    // Rows of a "batch" starting at global row 1000, split into two calls to
    // show that the batch split does not matter either.
    const int64_t first_row = 1000;
    pool.ParallelFor(100, [&](int64_t i, int64_t) { out[i] = FakeRollout(kSeed, first_row + i); });
    pool.ParallelFor(kRows - 100, [&](int64_t i, int64_t) { out[100 + i] = FakeRollout(kSeed, first_row + 100 + i); });
    hashes.push_back(HashDoubles(out));
  }
  for (size_t k = 1; k < hashes.size(); ++k) EXPECT_EQ(hashes[k], hashes[0]) << "worker configuration " << k;
}

TEST(WorkerPool, UsesSeveralThreadsWhenItemsBlock) {
  WorkerPool pool(4);
  std::atomic<int> running{0}, peak{0};
  pool.ParallelFor(8, [&](int64_t, int64_t) {
    const int now = ++running;
    int seen = peak.load();
    while (now > seen && !peak.compare_exchange_weak(seen, now)) {
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
    --running;
  });
  EXPECT_GE(peak.load(), 2);
}

TEST(WorkerPool, RethrowsTheLowestFailingItemAfterRunningAll) {
  WorkerPool pool(3);
  for (int repeat = 0; repeat < 20; ++repeat) {
    std::atomic<int> ran{0};
    try {
      pool.ParallelFor(50, [&](int64_t item, int64_t) {
        ++ran;
        if (item == 31 || item == 7 || item == 44) throw std::runtime_error("item " + std::to_string(item));
      });
      FAIL() << "expected an exception";
    } catch (const std::runtime_error& e) {
      EXPECT_STREQ(e.what(), "item 7");
    }
    EXPECT_EQ(ran.load(), 50);
  }
  // The pool is still usable afterwards.
  std::atomic<int> after{0};
  pool.ParallelFor(10, [&](int64_t, int64_t) { ++after; });
  EXPECT_EQ(after.load(), 10);
}

TEST(WorkerPool, NestedCallThrowsInsteadOfDeadlocking) {
  WorkerPool pool(2);
  EXPECT_THROW(pool.ParallelFor(4, [&](int64_t, int64_t) { pool.ParallelFor(2, [](int64_t, int64_t) {}); }),
               std::logic_error);
}

TEST(WorkerPool, StressManyTinyBatchesAndConcurrentCallers) {
  WorkerPool pool(3);
  std::atomic<int64_t> total{0};
  auto caller = [&](int64_t salt) {
    for (int64_t b = 0; b < 300; ++b) {
      const int64_t n = (b * 7 + salt) % 13;  // includes empty batches
      std::vector<int64_t> out(static_cast<size_t>(n), -1);
      pool.ParallelFor(n, [&](int64_t i, int64_t) { out[static_cast<size_t>(i)] = i * i; });
      for (int64_t i = 0; i < n; ++i) ASSERT_EQ(out[static_cast<size_t>(i)], i * i);
      total += n;
    }
  };
  std::thread a(caller, 1), b(caller, 5);
  caller(3);
  a.join();
  b.join();
  int64_t expected = 0;
  for (int64_t salt : {1, 3, 5}) {
    for (int64_t b2 = 0; b2 < 300; ++b2) expected += (b2 * 7 + salt) % 13;
  }
  EXPECT_EQ(total.load(), expected);
}

TEST(WorkerPool, ConstructAndDestroyRepeatedly) {
  for (int k = 0; k < 50; ++k) {
    WorkerPool pool(1 + k % 4);
    if (k % 2 == 0) {
      std::atomic<int> n{0};
      pool.ParallelFor(5, [&](int64_t, int64_t) { ++n; });
      ASSERT_EQ(n.load(), 5);
    }
  }
}

}  // namespace
}  // namespace ivpost::util
