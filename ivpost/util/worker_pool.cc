#include "ivpost/util/worker_pool.h"

#include <stdexcept>
#include <string>

namespace ivpost::util {
namespace {
// The pool whose worker runs on this thread (nullptr elsewhere): detects a
// nested ParallelFor, which would otherwise wait for itself forever.
thread_local const WorkerPool* current_pool = nullptr;
}  // namespace

WorkerPool::WorkerPool(int64_t workers) {
  if (workers < 1) {
    throw std::invalid_argument("WorkerPool: workers must be >= 1, got " + std::to_string(workers));
  }
  if (workers > kMaxThreads) {
    throw std::invalid_argument("WorkerPool: at most " + std::to_string(kMaxThreads) +
                                " workers, got " + std::to_string(workers));
  }
  threads_.reserve(static_cast<size_t>(workers));
  for (int64_t w = 0; w < workers; ++w) threads_.emplace_back([this, w] { WorkerLoop(w); });
}

WorkerPool::~WorkerPool() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stop_ = true;
  }
  work_cv_.notify_all();
  for (auto& t : threads_) t.join();
}

void WorkerPool::ParallelFor(int64_t n_items, const ItemFn& fn) {
  if (current_pool == this) {
    throw std::logic_error("WorkerPool::ParallelFor called from inside one of its own items");
  }
  if (n_items <= 0) return;
  std::lock_guard<std::mutex> call(call_mu_);
  std::exception_ptr error;
  {
    std::unique_lock<std::mutex> lock(mu_);
    fn_ = &fn;
    n_items_ = n_items;
    next_item_ = 0;
    error_ = nullptr;
    error_item_ = std::numeric_limits<int64_t>::max();
    busy_workers_ = size();
    ++generation_;
    work_cv_.notify_all();
    // Every worker takes part in every batch, so the next batch cannot start
    // while a slow worker is still in this one.
    done_cv_.wait(lock, [this] { return busy_workers_ == 0; });
    fn_ = nullptr;
    error = error_;
    error_ = nullptr;
  }
  if (error) std::rethrow_exception(error);
}

void WorkerPool::WorkerLoop(int64_t worker_id) {
  current_pool = this;
  uint64_t seen = 0;
  std::unique_lock<std::mutex> lock(mu_);
  for (;;) {
    work_cv_.wait(lock, [&] { return stop_ || generation_ != seen; });
    if (stop_) return;
    seen = generation_;
    const ItemFn* fn = fn_;
    for (;;) {
      // Claiming under the lock costs nanoseconds against millisecond items.
      const int64_t item = next_item_;
      if (item >= n_items_) break;
      ++next_item_;
      lock.unlock();
      std::exception_ptr failure;
      try {
        (*fn)(item, worker_id);
      } catch (...) {
        failure = std::current_exception();
      }
      lock.lock();
      if (failure && item < error_item_) {
        error_item_ = item;
        error_ = failure;
      }
    }
    if (--busy_workers_ == 0) done_cv_.notify_all();
  }
}

}  // namespace ivpost::util
