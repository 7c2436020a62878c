// Internal: how the fused MAF pass spreads rows over threads. Rows are cut
// into fixed chunks (their number depends on the row count and
// settings.h g_chunk_rows only, never on the thread count) that threads take
// in any order; every chunk writes its own buffers and the caller reduces
// them in chunk order, so results do not depend on the number of threads or
// on scheduling.
#pragma once

#include <cstdint>
#include <functional>
#include <utility>

namespace ivpost::flows::fused {

/// The number of chunks for `rows` rows: ceil(rows / g_chunk_rows), >= 1.
int64_t ChunksFor(int64_t rows);

/// Rows [first, second) of chunk c of `chunks`.
inline std::pair<int64_t, int64_t> ChunkRange(int64_t rows, int64_t chunks, int64_t c) {
  return {rows * c / chunks, rows * (c + 1) / chunks};
}

/// Runs fn(c) for every c < chunks and returns when all are done: on the
/// calling thread where one thread is wanted (or one chunk given), else on
/// the caller and the workers of a small pool (chunks.cc says why not
/// util::WorkerPool). The threads wanted: those of the innermost
/// FusedThreadsScope on this thread, else at::get_num_threads(). BLAS runs
/// single-threaded inside fn. If a chunk throws, the first exception is
/// rethrown once all chunks are done.
void RunChunks(int64_t chunks, const std::function<void(int64_t)>& fn);

}  // namespace ivpost::flows::fused
