// A small fixed pool of worker threads for rollouts (style habit 6): N
// threads started once, then `ParallelFor(n, fn(item, worker))` batches.
// Generic: Box2D pours use it now, MuJoCo rollouts later.
//
// Determinism is the caller's side of the contract: fn writes item i's result
// into a pre-allocated slot i and derives any randomness from (seed, global
// row) via util/random.h, never from the worker id or the order in which items
// run. Then results do not depend on the worker count (tests/test_rollout.cc).
#pragma once

#include <condition_variable>
#include <cstdint>
#include <exception>
#include <functional>
#include <limits>
#include <mutex>
#include <thread>
#include <vector>

namespace ivpost::util {

/// The most threads (or worker processes) one count may ask for, in a spec or on
/// the command line: far above any machine this runs on, low enough that a typo
/// (`threads: 100000`) cannot start thousands of threads.
inline constexpr int64_t kMaxThreads = 1024;

class WorkerPool {
 public:
  /// fn(item, worker_id): item in [0, n_items), worker_id in [0, size()).
  using ItemFn = std::function<void(int64_t item, int64_t worker_id)>;

  /// Starts `workers` threads (in [1, kMaxThreads]; std::invalid_argument
  /// otherwise). They sleep on a condition variable between batches. Typical: 1-16.
  explicit WorkerPool(int64_t workers);
  /// Joins the threads (waits for nothing else: ParallelFor is synchronous).
  ~WorkerPool();
  WorkerPool(const WorkerPool&) = delete;
  WorkerPool& operator=(const WorkerPool&) = delete;

  /// The number of worker threads.
  int64_t size() const { return static_cast<int64_t>(threads_.size()); }

  /// Runs fn for every item on the pool's threads and returns when all are
  /// done. Items are handed out one at a time in index order (they are
  /// expected to be heavy: a pour is ~1 ms to 5 s). Every item runs even if
  /// some throw; afterwards the exception of the lowest failing item is
  /// rethrown, so the error reported does not depend on scheduling. Calls from
  /// several threads are serialised; a call from inside fn (the same pool)
  /// throws std::logic_error instead of deadlocking.
  void ParallelFor(int64_t n_items, const ItemFn& fn);

 private:
  void WorkerLoop(int64_t worker_id);

  std::mutex call_mu_;  // one ParallelFor at a time
  std::mutex mu_;       // guards everything below
  std::condition_variable work_cv_;
  std::condition_variable done_cv_;
  const ItemFn* fn_ = nullptr;
  int64_t n_items_ = 0;
  int64_t next_item_ = 0;
  int64_t busy_workers_ = 0;  // workers still in the current batch
  uint64_t generation_ = 0;   // batch counter: a change wakes the workers
  bool stop_ = false;
  std::exception_ptr error_;
  int64_t error_item_ = std::numeric_limits<int64_t>::max();
  std::vector<std::thread> threads_;
};

}  // namespace ivpost::util
