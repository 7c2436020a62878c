// The MPI calls live in this file only; it is compiled without the shared
// precompiled header, with mpi.h on its include path when IVPOST_WITH_MPI is 1
// (ivpost/CMakeLists.txt), so no other target sees MPI's usage requirements.
#include "ivpost/dist/comm.h"

#include <algorithm>
#include <chrono>
#include <cstdlib>
#include <cstring>
#include <thread>
#include <type_traits>

#if IVPOST_WITH_MPI
#include <mpi.h>
#endif

namespace ivpost::dist {
namespace {

int EnvInt(const char* name) {
  const char* v = std::getenv(name);
  if (v == nullptr || *v == '\0') return 0;
  char* end = nullptr;
  const long n = std::strtol(v, &end, 10);
  return (end != nullptr && *end == '\0' && n > 0 && n < (1 << 30)) ? static_cast<int>(n) : 0;
}

struct State {
  bool active = false;
  int rank = 0;
  int size = 1;
  Traffic traffic;
};

State& S() {
  static State s;
  return s;
}

using Clock = std::chrono::steady_clock;

double Since(Clock::time_point t) {
  return std::chrono::duration<double>(Clock::now() - t).count();
}

// Probe, then sleep 50 us doubling to 2 ms (comm.h, "Why the waits sleep").
class Backoff {
 public:
  void Wait() {
    std::this_thread::sleep_for(std::chrono::microseconds(us_));
    us_ = std::min(us_ * 2, 2000);
  }

 private:
  int us_ = 50;
};

#if IVPOST_WITH_MPI

void Check(int rc, const char* call, int peer = -1) {
  if (rc == MPI_SUCCESS) return;
  char text[MPI_MAX_ERROR_STRING];
  int len = 0;
  MPI_Error_string(rc, text, &len);
  std::string what = std::string("MPI: ") + call;
  if (peer >= 0) what += " (rank " + std::to_string(peer) + ")";
  throw CommError(what + " failed on rank " + std::to_string(S().rank) + ": " +
                  std::string(text, static_cast<size_t>(len)));
}

MPI_Datatype TypeOf(const at::Tensor& t) {
  switch (t.scalar_type()) {
    case at::kFloat:
      return MPI_FLOAT;
    case at::kDouble:
      return MPI_DOUBLE;
    case at::kLong:
      return MPI_INT64_T;
    default:
      throw std::invalid_argument("dist: tensors must be float32, float64 or int64, not " +
                                  std::string(c10::toString(t.scalar_type())));
  }
}

// MPI counts are int: send a long buffer as several pieces.
constexpr int64_t kMaxPiece = int64_t{1} << 30;

class CollectiveTimer {
 public:
  explicit CollectiveTimer(int64_t bytes) : t0_(Clock::now()) {
    S().traffic.collective_bytes += bytes;
  }
  ~CollectiveTimer() { S().traffic.collective_seconds += Since(t0_); }

 private:
  Clock::time_point t0_;
};

#endif  // IVPOST_WITH_MPI

void RequireContiguousCpu(const at::Tensor& t, const char* what) {
  if (!t.defined() || !t.is_contiguous() || !t.device().is_cpu()) {
    throw std::invalid_argument(std::string("dist::") + what +
                                ": the tensor must be defined, contiguous and on the CPU");
  }
}

}  // namespace

bool BuiltWithMpi() { return IVPOST_WITH_MPI != 0; }

int LaunchedSize() {
  for (const char* name : {"OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "SLURM_STEP_NUM_TASKS"}) {
    if (const int n = EnvInt(name); n > 0) return n;
  }
  return 1;
}

namespace {
bool Launched() {
  return std::getenv("OMPI_COMM_WORLD_SIZE") != nullptr || std::getenv("PMI_SIZE") != nullptr ||
         std::getenv("PMIX_RANK") != nullptr || std::getenv("SLURM_STEP_NUM_TASKS") != nullptr;
}
}  // namespace

void Init(int* argc, char*** argv) {
  if (S().active) return;
  if (!Launched()) return;
#if IVPOST_WITH_MPI
  int initialized = 0;
  MPI_Initialized(&initialized);
  if (!initialized) {
    int provided = 0;
    Check(MPI_Init_thread(argc, argv, MPI_THREAD_FUNNELED, &provided), "MPI_Init_thread");
    if (provided < MPI_THREAD_FUNNELED) {
      throw CommError("MPI: this MPI library does not provide MPI_THREAD_FUNNELED");
    }
  }
  // Errors come back as codes, so that a lost peer becomes a CommError that
  // names it instead of the default handler's abort of every rank.
  MPI_Comm_set_errhandler(MPI_COMM_WORLD, MPI_ERRORS_RETURN);
  MPI_Comm_rank(MPI_COMM_WORLD, &S().rank);
  MPI_Comm_size(MPI_COMM_WORLD, &S().size);
  S().active = true;
#else
  if (LaunchedSize() > 1) {
    throw std::runtime_error(
        "started as one of " + std::to_string(LaunchedSize()) +
        " MPI ranks, but this ivpost was built without MPI (install libopenmpi-dev and "
        "configure with -DIVPOST_MPI=ON); each rank would run the whole job alone");
  }
#endif
}

bool Active() { return S().active; }

void Finalize() {
#if IVPOST_WITH_MPI
  if (!S().active) return;
  S().active = false;
  MPI_Finalize();
#endif
}

void Abort(int code) {
#if IVPOST_WITH_MPI
  if (S().active) MPI_Abort(MPI_COMM_WORLD, code);
#endif
  std::_Exit(code);
}

int Rank() { return S().rank; }
int Size() { return S().size; }

void Broadcast(std::string* bytes, int root) {
#if IVPOST_WITH_MPI
  if (S().size == 1) return;
  const CollectiveTimer timer(S().rank == root ? static_cast<int64_t>(bytes->size()) : 0);
  int64_t n = static_cast<int64_t>(bytes->size());
  Check(MPI_Bcast(&n, 1, MPI_INT64_T, root, MPI_COMM_WORLD), "MPI_Bcast", root);
  if (S().rank != root) bytes->assign(static_cast<size_t>(n), '\0');
  for (int64_t off = 0; off < n; off += kMaxPiece) {
    const int piece = static_cast<int>(std::min(kMaxPiece, n - off));
    Check(MPI_Bcast(bytes->data() + off, piece, MPI_BYTE, root, MPI_COMM_WORLD), "MPI_Bcast", root);
  }
#else
  (void)bytes;
  (void)root;
#endif
}

void AllreduceSum(at::Tensor& t) {
  RequireContiguousCpu(t, "AllreduceSum");
#if IVPOST_WITH_MPI
  if (S().size == 1) return;
  const MPI_Datatype type = TypeOf(t);
  const CollectiveTimer timer(static_cast<int64_t>(t.nbytes()));
  char* p = static_cast<char*>(t.data_ptr());
  const int64_t n = t.numel(), elem = static_cast<int64_t>(t.element_size());
  for (int64_t off = 0; off < n; off += kMaxPiece) {
    const int piece = static_cast<int>(std::min(kMaxPiece, n - off));
    Check(MPI_Allreduce(MPI_IN_PLACE, p + off * elem, piece, type, MPI_SUM, MPI_COMM_WORLD),
          "MPI_Allreduce");
  }
#endif
}

namespace {
// One scalar combined over the ranks with `op` (the MPI datatype and op as ints
// so that the no-MPI build needs no MPI names).
template <typename T>
T AllreduceScalar(T value, [[maybe_unused]] bool max) {
#if IVPOST_WITH_MPI
  if (S().size == 1) return value;
  const CollectiveTimer timer(sizeof(T));
  const MPI_Datatype type = std::is_same_v<T, double> ? MPI_DOUBLE : MPI_INT64_T;
  Check(MPI_Allreduce(MPI_IN_PLACE, &value, 1, type, max ? MPI_MAX : MPI_SUM, MPI_COMM_WORLD),
        "MPI_Allreduce");
#endif
  return value;
}
}  // namespace

double AllreduceSum(double value) { return AllreduceScalar(value, /*max=*/false); }
int64_t AllreduceSum(int64_t value) { return AllreduceScalar(value, /*max=*/false); }
double AllreduceMax(double value) { return AllreduceScalar(value, /*max=*/true); }

std::vector<std::string> Allgather(const std::string& bytes) {
#if IVPOST_WITH_MPI
  if (S().size > 1) {
    const CollectiveTimer timer(static_cast<int64_t>(bytes.size()));
    const int k = S().size;
    int64_t mine = static_cast<int64_t>(bytes.size());
    std::vector<int64_t> lengths(static_cast<size_t>(k));
    Check(MPI_Allgather(&mine, 1, MPI_INT64_T, lengths.data(), 1, MPI_INT64_T, MPI_COMM_WORLD),
          "MPI_Allgather");
    int64_t total = 0;
    for (int64_t n : lengths) total += n;
    if (total >= (int64_t{1} << 31)) {
      throw CommError("MPI: Allgather of " + std::to_string(total) + " bytes is over 2 GiB");
    }
    std::vector<int> counts(static_cast<size_t>(k)), offsets(static_cast<size_t>(k));
    int64_t off = 0;
    for (int r = 0; r < k; ++r) {
      counts[r] = static_cast<int>(lengths[r]);
      offsets[r] = static_cast<int>(off);
      off += lengths[r];
    }
    std::string all(static_cast<size_t>(total), '\0');
    Check(MPI_Allgatherv(bytes.data(), counts[S().rank], MPI_BYTE, all.data(), counts.data(),
                         offsets.data(), MPI_BYTE, MPI_COMM_WORLD),
          "MPI_Allgatherv");
    std::vector<std::string> out;
    for (int r = 0; r < k; ++r) out.push_back(all.substr(offsets[r], counts[r]));
    return out;
  }
#endif
  return {bytes};
}

at::Tensor AllgatherRows(const at::Tensor& t) {
  RequireContiguousCpu(t, "AllgatherRows");
  if (t.dim() == 0) throw std::invalid_argument("dist::AllgatherRows: a 0-d tensor has no rows");
  if (S().size == 1) return t.clone();
  const std::string mine(static_cast<const char*>(t.data_ptr()), t.nbytes());
  const std::vector<std::string> parts = Allgather(mine);
  // Bytes per row from the trailing shape, which every rank shares.
  int64_t per_row = t.element_size();
  for (int64_t d = 1; d < t.dim(); ++d) per_row *= t.size(d);
  std::vector<at::Tensor> rows;
  std::vector<int64_t> shape = t.sizes().vec();
  for (int r = 0; r < S().size; ++r) {
    const std::string& p = parts[static_cast<size_t>(r)];
    if (per_row > 0 && static_cast<int64_t>(p.size()) % per_row != 0) {
      throw CommError("dist::AllgatherRows: rank " + std::to_string(r) +
                      " sent rows of another shape");
    }
    shape[0] = per_row == 0 ? 0 : static_cast<int64_t>(p.size()) / per_row;
    at::Tensor part = at::empty(shape, t.options());
    if (!p.empty()) std::memcpy(part.data_ptr(), p.data(), p.size());
    rows.push_back(part);
  }
  return at::cat(rows, 0);
}

void Barrier() {
#if IVPOST_WITH_MPI
  if (S().size == 1) return;
  const CollectiveTimer timer(0);
  Check(MPI_Barrier(MPI_COMM_WORLD), "MPI_Barrier");
#endif
}

void Send(int dest, int tag, const std::string& bytes) {
#if IVPOST_WITH_MPI
  if (!S().active) throw CommError("dist::Send: MPI is not running");
  if (bytes.size() >= (size_t{1} << 31)) {
    throw CommError("dist::Send: a message of " + std::to_string(bytes.size()) +
                    " bytes is over 2 GiB");
  }
  Check(MPI_Send(bytes.data(), static_cast<int>(bytes.size()), MPI_BYTE, dest, tag, MPI_COMM_WORLD),
        "MPI_Send", dest);
  S().traffic.messages_sent += 1;
  S().traffic.bytes_sent += static_cast<int64_t>(bytes.size());
#else
  (void)dest;
  (void)tag;
  (void)bytes;
  throw CommError("dist::Send: this ivpost was built without MPI");
#endif
}

std::optional<Message> TryReceive(int source, int tag) {
#if IVPOST_WITH_MPI
  if (!S().active) return std::nullopt;
  int flag = 0;
  MPI_Status status;
  Check(MPI_Iprobe(source == kAnySource ? MPI_ANY_SOURCE : source,
                   tag == kAnyTag ? MPI_ANY_TAG : tag, MPI_COMM_WORLD, &flag, &status),
        "MPI_Iprobe", source);
  if (!flag) return std::nullopt;
  int count = 0;
  MPI_Get_count(&status, MPI_BYTE, &count);
  Message m;
  m.source = status.MPI_SOURCE;
  m.tag = status.MPI_TAG;
  m.bytes.assign(static_cast<size_t>(count), '\0');
  Check(
      MPI_Recv(m.bytes.data(), count, MPI_BYTE, m.source, m.tag, MPI_COMM_WORLD, MPI_STATUS_IGNORE),
      "MPI_Recv", m.source);
  S().traffic.messages_received += 1;
  S().traffic.bytes_received += count;
  return m;
#else
  (void)source;
  (void)tag;
  return std::nullopt;
#endif
}

std::optional<Message> Receive(int source, int tag, double timeout_s) {
  const auto t0 = Clock::now();
  Backoff backoff;
  for (;;) {
    if (auto m = TryReceive(source, tag)) return m;
    if (!S().active) throw CommError("dist::Receive: MPI is not running");
    if (timeout_s >= 0 && Since(t0) >= timeout_s) return std::nullopt;
    backoff.Wait();
  }
}

Traffic CountedTraffic() { return S().traffic; }

}  // namespace ivpost::dist
