#include "ivpost/inference/distributed_simulator.h"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstring>
#include <exception>
#include <future>
#include <map>
#include <mutex>
#include <stdexcept>
#include <thread>
#include <vector>

#include "ivpost/dist/comm.h"
#include "ivpost/util/signals.h"
#include "ivpost/util/subprocess.h"

namespace ivpost::inference {
namespace {

using Clock = std::chrono::steady_clock;

double Since(Clock::time_point t) {
  return std::chrono::duration<double>(Clock::now() - t).count();
}

// Message tags of the protocol (docs/distributed.md, "The protocol").
enum Tag : int {
  kChunk = 101,      // 0 -> w: header + theta rows
  kRecipe = 102,     // 0 -> w: recipe id + recipe bytes, before its first chunk
  kResult = 103,     // w -> 0: chunk id + x rows
  kError = 104,      // w -> 0: chunk id + what the simulator threw
  kHeartbeat = 105,  // w -> 0: still simulating (every kHeartbeatSeconds)
  kStop = 106,       // 0 -> w: finish
  kBye = 107,        // w -> 0: finished
};

constexpr double kHeartbeatSeconds = 1.0;

// Chunk header: what BatchInfo needs, the chunk's place in the batch and theta's shape.
struct ChunkHeader {
  int64_t recipe_id;
  uint64_t seed;
  int64_t round;
  int64_t first_row;  // global row of the chunk's first row
  int64_t chunk_id;
  int64_t rows;
  int64_t cols;
};

struct ResultHeader {
  int64_t chunk_id;
  int64_t rows;
  int64_t cols;
};

template <typename T>
void Append(std::string* out, const T& v) {
  out->append(reinterpret_cast<const char*>(&v), sizeof(T));
}

template <typename T>
T Read(const std::string& in, size_t* off, const char* what) {
  if (*off + sizeof(T) > in.size()) {
    throw dist::CommError(std::string("distributed simulation: a short ") + what + " message");
  }
  T v;
  std::memcpy(&v, in.data() + *off, sizeof(T));
  *off += sizeof(T);
  return v;
}

void AppendFloats(std::string* out, const at::Tensor& t) {
  const at::Tensor c = t.to(at::kFloat).contiguous();
  out->append(static_cast<const char*>(c.data_ptr()), c.nbytes());
}

at::Tensor ReadFloats(const std::string& in, size_t off, int64_t rows, int64_t cols,
                      const char* what) {
  if (rows < 0 || cols < 0 || in.size() - off != static_cast<size_t>(rows * cols) * sizeof(float)) {
    throw dist::CommError(std::string("distributed simulation: a ") + what +
                          " message of the wrong size");
  }
  at::Tensor t = at::empty({rows, cols}, at::kFloat);
  if (rows * cols > 0) std::memcpy(t.data_ptr(), in.data() + off, in.size() - off);
  return t;
}

// One id per distinct recipe in this process, shared by rank 0's decorators.
int64_t RecipeId(const std::string& recipe) {
  static std::mutex mu;
  static std::map<std::string, int64_t> ids;
  const std::lock_guard<std::mutex> lock(mu);
  const auto it = ids.find(recipe);
  if (it != ids.end()) return it->second;
  const int64_t id = static_cast<int64_t>(ids.size()) + 1;
  ids.emplace(recipe, id);
  return id;
}

// Which recipes each serving rank has been sent (rank 0 only).
std::map<int, std::map<int64_t, bool>>& RecipesSent() {
  static std::map<int, std::map<int64_t, bool>> sent;
  return sent;
}

bool& Released() {
  static bool released = false;
  return released;
}

// Ranks declared lost: ReleaseServingRanks does not wait for them.
bool& AnyLost() {
  static bool lost = false;
  return lost;
}

std::string Rows(int64_t first, int64_t rows) {
  return rows == 1 ? "row " + std::to_string(first)
                   : "rows " + std::to_string(first) + ".." + std::to_string(first + rows - 1);
}

}  // namespace

// What each rank is simulating, read by the interrupt note on the watcher thread.
struct DistributedSimulator::Status {
  std::mutex mu;
  std::map<int, std::string> held;  // rank -> "round R rows a..b"
};

DistributedSimulator::DistributedSimulator(std::unique_ptr<Simulator> local, std::string recipe,
                                           DistributedOptions options)
    : local_(std::move(local)),
      recipe_(std::move(recipe)),
      recipe_id_(RecipeId(recipe_)),
      options_(options),
      status_(std::make_unique<Status>()) {
  // When a rank dies, mpirun stops every other rank with SIGTERM: rank 0's
  // line then says which ranks held which rows (util/signals.h).
  Status* status = status_.get();
  note_ = std::make_unique<util::InterruptNote>([status]() -> std::string {
    const std::lock_guard<std::mutex> lock(status->mu);
    std::string out;
    for (const auto& [rank, what] : status->held) {
      if (rank == 0) continue;
      out += (out.empty() ? "" : ", ") + ("rank " + std::to_string(rank) + " held " + what);
    }
    if (out.empty()) return "";
    return out + " (when a rank is lost, mpirun stops the others with SIGTERM)";
  });
}

std::vector<int64_t> ChunkStarts(int64_t rows, int ranks, int64_t chunk_rows) {
  if (rows < 0 || ranks < 1 || chunk_rows < 0) {
    throw std::invalid_argument("ChunkStarts: rows >= 0, ranks >= 1 and chunk_rows >= 0");
  }
  std::vector<int64_t> starts{0};
  if (chunk_rows > 0) {
    for (int64_t a = chunk_rows; a < rows; a += chunk_rows) starts.push_back(a);
  } else {
    // Factoring with the authors' factor 2: a stage hands out half of what is
    // left, in `ranks` equal chunks.
    int64_t at = 0;
    while (at < rows) {
      const int64_t left = rows - at;
      const int64_t size = std::max<int64_t>(1, (left + 2 * ranks - 1) / (2 * ranks));
      for (int r = 0; r < ranks && at < rows; ++r) {
        at = std::min(rows, at + size);
        if (at < rows) starts.push_back(at);
      }
    }
  }
  if (rows > 0) starts.push_back(rows);
  return starts;
}

DistributedSimulator::~DistributedSimulator() = default;

at::Tensor DistributedSimulator::simulate(const at::Tensor& theta_in, const BatchInfo& batch) {
  const auto t_call = Clock::now();
  const at::Tensor theta = theta_in.to(at::kFloat).contiguous();
  const int64_t b = theta.size(0), d = theta.dim() == 2 ? theta.size(1) : 0;
  const int64_t c = local_->output_dim();
  const int ranks =
      options_.active_ranks > 0 ? std::min(options_.active_ranks, dist::Size()) : dist::Size();
  DistributedRoundStats stats;
  stats.rows = b;
  if (ranks <= 1 || b == 0) {
    const at::Tensor x = local_->simulate(theta, batch);
    stats.local_rows = b;
    stats.chunks = 1;
    stats.seconds = Since(t_call);
    last_ = stats;
    return x;
  }
  const std::vector<int64_t> starts = ChunkStarts(b, ranks, options_.chunk_rows);
  const int64_t n_chunks = static_cast<int64_t>(starts.size()) - 1;
  const auto first_of = [&](int64_t id) { return starts[static_cast<size_t>(id)]; };
  const auto rows_of = [&](int64_t id) {
    return starts[static_cast<size_t>(id) + 1] - starts[static_cast<size_t>(id)];
  };
  stats.chunks = n_chunks;
  stats.largest_chunk = stats.smallest_chunk = rows_of(0);
  for (int64_t id = 1; id < n_chunks; ++id) {
    stats.largest_chunk = std::max(stats.largest_chunk, rows_of(id));
    stats.smallest_chunk = std::min(stats.smallest_chunk, rows_of(id));
  }
  at::Tensor x = at::empty({b, c}, at::kFloat);

  std::mutex mu;  // next, failure
  int64_t next = 0;
  bool stop = false;
  std::atomic<int64_t> local_done_rows(0), local_done_chunks(0);
  std::exception_ptr local_error;
  int64_t local_error_chunk = -1;
  const auto take = [&]() -> int64_t {
    const std::lock_guard<std::mutex> lock(mu);
    if (stop || next >= n_chunks) return -1;
    return next++;
  };
  const auto chunk_text = [&](int64_t id) {
    // Rounds as the run's lines count them (from 1); rows as the CSVs do (from 0).
    const std::string round = "round " + std::to_string(batch.round + 1) + " ";
    if (id < 0 || id >= n_chunks) return round + "chunk " + std::to_string(id) + " (no such chunk)";
    return round + Rows(batch.first_row + first_of(id), rows_of(id));
  };
  const auto set_held = [&](int rank, const std::string& what) {
    const std::lock_guard<std::mutex> lock(status_->mu);
    if (what.empty()) {
      status_->held.erase(rank);
    } else {
      status_->held[rank] = what;
    }
  };

  // Rank 0's own share, on a second thread: the main thread answers the ranks.
  std::thread local_thread([&] {
    for (int64_t id; (id = take()) >= 0;) {
      const int64_t first = first_of(id), rows = rows_of(id);
      BatchInfo info;
      info.seed = batch.seed;
      info.round = batch.round;
      info.first_row = batch.first_row + first;
      try {
        const at::Tensor xs = local_->simulate(theta.slice(0, first, first + rows), info);
        if (xs.dim() != 2 || xs.size(0) != rows || xs.size(1) != c) {
          throw SimulatorError(local_->name() + " simulator returned x of the wrong shape");
        }
        x.slice(0, first, first + rows).copy_(xs);
        local_done_rows += rows;
        local_done_chunks += 1;
      } catch (...) {
        const std::lock_guard<std::mutex> lock(mu);
        local_error = std::current_exception();
        local_error_chunk = id;
        stop = true;
        return;
      }
    }
  });

  std::vector<int64_t> held(static_cast<size_t>(ranks), -1);
  std::vector<Clock::time_point> heard(static_cast<size_t>(ranks), Clock::now());
  int64_t remote_done_rows = 0;
  std::string failure;
  double dispatch = 0;
  const auto send_chunk = [&](int rank, int64_t id) {
    if (!RecipesSent()[rank][recipe_id_]) {
      std::string m;
      Append(&m, recipe_id_);
      m += recipe_;
      dist::Send(rank, kRecipe, m);
      stats.bytes_sent += static_cast<int64_t>(m.size());
      RecipesSent()[rank][recipe_id_] = true;
    }
    const int64_t first = first_of(id), rows = rows_of(id);
    const ChunkHeader h{recipe_id_, batch.seed, batch.round, batch.first_row + first, id, rows, d};
    std::string m;
    Append(&m, h);
    AppendFloats(&m, theta.slice(0, first, first + rows));
    dist::Send(rank, kChunk, m);
    stats.bytes_sent += static_cast<int64_t>(m.size());
    held[static_cast<size_t>(rank)] = id;
    heard[static_cast<size_t>(rank)] = Clock::now();
    set_held(rank, chunk_text(id));
  };
  const auto fail = [&](const std::string& why) {
    if (failure.empty()) failure = why;
    const std::lock_guard<std::mutex> lock(mu);
    stop = true;
  };

  try {
    for (int r = 1; r < ranks; ++r) {
      if (const int64_t id = take(); id >= 0) send_chunk(r, id);
    }
    int64_t reported = -1;
    int sleep_us = 50;
    for (;;) {
      bool busy_remote = false;
      for (int r = 1; r < ranks; ++r) busy_remote = busy_remote || held[r] >= 0;
      bool local_failed;
      {
        const std::lock_guard<std::mutex> lock(mu);
        local_failed = local_error != nullptr;
      }
      const int64_t done_rows = local_done_rows.load() + remote_done_rows;
      if (batch.progress && done_rows != reported) {
        batch.progress(done_rows);
        reported = done_rows;
      }
      // Done, or failed: then only the chunks other ranks still hold are awaited.
      if (!busy_remote && (done_rows == b || !failure.empty() || local_failed)) break;

      const auto t0 = Clock::now();
      std::optional<dist::Message> m = dist::TryReceive(dist::kAnySource, dist::kAnyTag);
      if (m) {
        const int r = m->source;
        if (r <= 0 || r >= ranks) {
          throw dist::CommError("distributed simulation: a message from rank " + std::to_string(r) +
                                ", which takes no part");
        }
        heard[static_cast<size_t>(r)] = Clock::now();
        stats.bytes_received += static_cast<int64_t>(m->bytes.size());
        if (m->tag == kResult) {
          size_t off = 0;
          const auto h = Read<ResultHeader>(m->bytes, &off, "result");
          if (h.chunk_id != held[static_cast<size_t>(r)]) {
            throw dist::CommError("distributed simulation: rank " + std::to_string(r) +
                                  " returned a chunk it did not hold");
          }
          if (h.chunk_id < 0 || h.chunk_id >= n_chunks) {
            throw dist::CommError("distributed simulation: rank " + std::to_string(r) +
                                  " returned chunk " + std::to_string(h.chunk_id) + " of " +
                                  std::to_string(n_chunks));
          }
          const int64_t first = first_of(h.chunk_id), rows = rows_of(h.chunk_id);
          if (h.rows != rows || h.cols != c) {
            throw SimulatorError("rank " + std::to_string(r) + ": " + local_->name() +
                                 " simulator returned x of the wrong shape in " +
                                 chunk_text(h.chunk_id));
          }
          x.slice(0, first, first + rows).copy_(ReadFloats(m->bytes, off, rows, c, "result"));
          remote_done_rows += rows;
          stats.remote_chunks += 1;
          held[static_cast<size_t>(r)] = -1;
          set_held(r, "");
          if (failure.empty()) {
            if (const int64_t id = take(); id >= 0) send_chunk(r, id);
          }
        } else if (m->tag == kError) {
          size_t off = 0;
          const auto id = Read<int64_t>(m->bytes, &off, "error");
          held[static_cast<size_t>(r)] = -1;
          set_held(r, "");
          fail("rank " + std::to_string(r) + ", " + chunk_text(id) + ": " + m->bytes.substr(off));
        } else if (m->tag != kHeartbeat) {
          throw dist::CommError("distributed simulation: rank " + std::to_string(r) +
                                " sent an unexpected message (tag " + std::to_string(m->tag) + ")");
        }
        dispatch += Since(t0);
        sleep_us = 50;
        continue;
      }
      for (int r = 1; r < ranks; ++r) {
        if (held[r] >= 0 && Since(heard[r]) > options_.rank_timeout_s) {
          fail("rank " + std::to_string(r) + " sent nothing for " +
               std::to_string(static_cast<int>(options_.rank_timeout_s)) + " s while it held " +
               chunk_text(held[r]) + " (lost)");
          held[r] = -1;  // given up: its late answer is dropped by ReleaseServingRanks
          AnyLost() = true;
          set_held(r, "");
        }
      }
      std::this_thread::sleep_for(std::chrono::microseconds(sleep_us));
      sleep_us = std::min(sleep_us * 2, 1000);
    }
  } catch (...) {
    {
      const std::lock_guard<std::mutex> lock(mu);
      stop = true;
    }
    local_thread.join();
    throw;
  }
  local_thread.join();
  if (local_error) {
    try {
      std::rethrow_exception(local_error);
    } catch (const std::exception& e) {
      throw SimulatorError(std::string(e.what()) + " (rank 0, " + chunk_text(local_error_chunk) +
                           ")");
    }
  }
  if (!failure.empty()) throw SimulatorError(failure);
  stats.local_rows = local_done_rows.load();
  stats.seconds = Since(t_call);
  stats.dispatch_seconds = dispatch;
  last_ = stats;
  return x;
}

int ServeSimulations(
    const std::function<std::unique_ptr<Simulator>(const std::string& recipe)>& factory) {
  std::map<int64_t, std::string> recipes;
  std::map<int64_t, std::unique_ptr<Simulator>> simulators;
  for (;;) {
    const std::optional<dist::Message> m = dist::Receive(0, dist::kAnyTag);
    if (m->tag == kStop) {
      dist::Send(0, kBye, "");
      return 0;
    }
    if (m->tag == kRecipe) {
      size_t off = 0;
      const auto id = Read<int64_t>(m->bytes, &off, "recipe");
      recipes[id] = m->bytes.substr(off);
      continue;
    }
    if (m->tag != kChunk) {
      throw dist::CommError("distributed simulation: rank 0 sent an unexpected message (tag " +
                            std::to_string(m->tag) + ")");
    }
    size_t off = 0;
    const auto h = Read<ChunkHeader>(m->bytes, &off, "chunk");
    const at::Tensor theta = ReadFloats(m->bytes, off, h.rows, h.cols, "chunk");
    // The simulation runs on a second thread; this one keeps talking to rank 0.
    std::string reply;
    int tag = kResult;
    auto work = std::async(std::launch::async, [&]() -> at::Tensor {
      auto it = simulators.find(h.recipe_id);
      if (it == simulators.end()) {
        const auto r = recipes.find(h.recipe_id);
        if (r == recipes.end()) {
          throw SimulatorError("no recipe " + std::to_string(h.recipe_id) + " was sent");
        }
        it = simulators.emplace(h.recipe_id, factory(r->second)).first;
      }
      BatchInfo info;
      info.seed = h.seed;
      info.round = h.round;
      info.first_row = h.first_row;
      return it->second->simulate(theta, info);
    });
    auto beat = Clock::now();
    while (work.wait_for(std::chrono::milliseconds(20)) != std::future_status::ready) {
      if (Since(beat) >= kHeartbeatSeconds) {
        dist::Send(0, kHeartbeat, "");
        beat = Clock::now();
      }
      if (auto stop = dist::TryReceive(0, kStop)) {
        // Rank 0 is ending the job (it failed elsewhere): this chunk's answer
        // is not wanted. Stop its child processes and leave now.
        util::TerminateAllChildren(0.5);
        dist::Send(0, kBye, "");
        dist::Finalize();
        std::_Exit(0);
      }
    }
    try {
      const at::Tensor x = work.get().to(at::kFloat).contiguous();
      const ResultHeader r{h.chunk_id, x.dim() == 2 ? x.size(0) : -1,
                           x.dim() == 2 ? x.size(1) : -1};
      Append(&reply, r);
      if (x.dim() == 2) AppendFloats(&reply, x);
    } catch (const std::exception& e) {
      reply.clear();
      Append(&reply, h.chunk_id);
      reply += e.what();
      tag = kError;
    }
    dist::Send(0, tag, reply);
  }
}

bool ReleaseServingRanks(double timeout_s) {
  if (Released() || !dist::Active() || dist::Size() == 1 || dist::Rank() != 0) return true;
  Released() = true;
  for (int r = 1; r < dist::Size(); ++r) dist::Send(r, kStop, "");
  if (AnyLost()) return false;  // a lost rank would not answer: end the job
  int pending = dist::Size() - 1;
  const auto t0 = Clock::now();
  while (pending > 0) {
    const double left = timeout_s - Since(t0);
    if (left <= 0) return false;
    // Late results of a failed round are dropped here.
    const std::optional<dist::Message> m = dist::Receive(dist::kAnySource, dist::kAnyTag, left);
    if (m && m->tag == kBye) --pending;
  }
  return true;
}

}  // namespace ivpost::inference
