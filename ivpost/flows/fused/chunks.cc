// Chunks of the fused MAF pass on threads (chunks.h), by a pool of its own.
//
// Why not util::WorkerPool: there the caller only waits, while here it takes
// chunks too, so a fork/join wakes one thread fewer. Measured in one process
// (`ivpost bench apt --threads 2 --rows 2000 --epochs 3`, the two pools
// alternated 48 times, a 2-core machine at load ~11): WorkerPool took 1.15x
// the time of this pool to draw 100k samples (about 20 fork/joins) and
// 1.02-1.06x for NLL and atomic epochs. And not OpenMP: libgomp's workers
// spin after every parallel region (GOMP_SPINCOUNT), which on a loaded
// two-core machine starved the main thread (a 2-thread step took 10x the
// 1-thread time); idle workers here block on a condition variable.
#include "ivpost/flows/fused/chunks.h"

#include <ATen/Parallel.h>

#include <algorithm>
#include <condition_variable>
#include <exception>
#include <mutex>
#include <thread>
#include <vector>

#include "ivpost/flows/fused/blas.h"
#include "ivpost/flows/fused/settings.h"
#include "ivpost/flows/fused_flow.h"

namespace ivpost::flows::fused {
namespace {

thread_local int t_scope_threads = 0;  // set by FusedThreadsScope on this thread

int WantedThreads() { return t_scope_threads > 0 ? t_scope_threads : at::get_num_threads(); }

// Workers are started on demand up to the largest count asked for; a job uses
// `threads - 1` of them plus the caller. One job at a time (callers from
// several threads queue); the first exception a chunk throws is rethrown.
class ChunkPool {
 public:
  static ChunkPool& Get() {
    static ChunkPool* pool = new ChunkPool();  // never destroyed: workers may outlive main
    return *pool;
  }

  // Runs fn(c) for c < chunks on `threads` threads (the caller included), threads >= 2.
  void Run(int64_t chunks, int64_t threads, const std::function<void(int64_t)>& fn) {
    std::lock_guard<std::mutex> one_job(run_mu_);
    {
      std::lock_guard<std::mutex> lock(mu_);
      while (static_cast<int64_t>(workers_.size()) < threads - 1) {
        workers_.emplace_back([this] { WorkerLoop(); });
      }
      job_ = &fn;
      chunks_ = chunks;
      next_ = 0;
      finished_ = 0;
      wanted_ = threads - 1;
      error_ = nullptr;
      ++generation_;
    }
    wake_.notify_all();
    {
      SingleThreadedBlas guard;
      Drain(generation_);
    }
    std::unique_lock<std::mutex> lock(mu_);
    done_.wait(lock, [&] { return finished_ == chunks_; });
    job_ = nullptr;
    if (error_) std::rethrow_exception(error_);
  }

 private:
  ChunkPool() = default;

  // Takes chunks of job `generation` until none is left.
  void Drain(int64_t generation) {
    for (;;) {
      const std::function<void(int64_t)>* fn = nullptr;
      int64_t c = 0;
      {
        std::lock_guard<std::mutex> lock(mu_);
        if (generation_ != generation || next_ >= chunks_) return;
        c = next_++;
        fn = job_;
      }
      std::exception_ptr error;
      try {
        (*fn)(c);
      } catch (...) {
        error = std::current_exception();
      }
      std::lock_guard<std::mutex> lock(mu_);
      if (error && !error_) error_ = error;
      if (++finished_ == chunks_) done_.notify_all();
    }
  }

  void WorkerLoop() {
    SetThreadBlasSerial();  // BLAS called from this thread stays single-threaded
    int64_t seen = 0;
    for (;;) {
      int64_t generation = 0;
      {
        std::unique_lock<std::mutex> lock(mu_);
        wake_.wait(lock, [&] { return generation_ != seen && wanted_ > 0; });
        seen = generation = generation_;
        --wanted_;
      }
      Drain(generation);
    }
  }

  std::mutex run_mu_;  // one job at a time
  std::mutex mu_;      // guards everything below
  std::condition_variable wake_, done_;
  std::vector<std::thread> workers_;
  const std::function<void(int64_t)>* job_ = nullptr;
  int64_t chunks_ = 0, next_ = 0, finished_ = 0, wanted_ = 0, generation_ = 0;
  std::exception_ptr error_;
};

}  // namespace

int64_t ChunksFor(int64_t rows) {
  const int64_t per = std::max<int64_t>(1, g_chunk_rows.load());
  return std::max<int64_t>(1, (rows + per - 1) / per);
}

void RunChunks(int64_t chunks, const std::function<void(int64_t)>& fn) {
  const int64_t threads = std::min<int64_t>(WantedThreads(), chunks);
  if (threads <= 1) {
    SingleThreadedBlas guard;
    for (int64_t c = 0; c < chunks; ++c) fn(c);
    return;
  }
  ChunkPool::Get().Run(chunks, threads, fn);
}

}  // namespace ivpost::flows::fused

namespace ivpost::flows {

FusedThreadsScope::FusedThreadsScope(int threads) {
  saved_scope_threads_ = fused::t_scope_threads;
  const int current = fused::WantedThreads();
  fused::t_scope_threads = threads > 0 ? threads : current;
  saved_omp_threads_ = fused::SerializeThreadBlas();
}

FusedThreadsScope::~FusedThreadsScope() {
  fused::RestoreThreadBlas(saved_omp_threads_);
  fused::t_scope_threads = saved_scope_threads_;
}

namespace detail {
void SetFusedChunkRows(int64_t rows) { fused::g_chunk_rows = std::max<int64_t>(1, rows); }
int64_t FusedChunkRows() { return fused::g_chunk_rows; }
}  // namespace detail

}  // namespace ivpost::flows
