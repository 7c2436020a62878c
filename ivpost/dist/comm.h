// The ranks of an MPI job (docs/distributed.md): who this process is, the
// collectives the distributed code needs, and point-to-point messages whose
// waits sleep instead of spinning.
//
// One process per rank, started by `mpirun -np K ivpost ...` (or srun). Without
// a launcher, or in a build without MPI (IVPOST_WITH_MPI off: CMake option
// IVPOST_MPI, on where FindMPI finds MPI), the process is rank 0 of 1 and every
// collective is the identity, so callers need no second code path.
//
// Threads: MPI is initialised with MPI_THREAD_FUNNELED, so every function here
// must be called from the thread that called Init (the main thread). Work that
// must overlap a wait (a rank simulating while it reports to rank 0) runs on
// another thread, and the main thread does the talking.
//
// Why the waits sleep: OpenMPI's blocking calls poll the transport in a busy
// loop, so a rank waiting for the next round (while rank 0 trains a flow for a
// minute) would take a whole core from the ranks that compute. Receive and
// WaitAll probe, then sleep (50 us doubling to 2 ms), so a waiting rank costs
// nothing and a message is seen within ~2 ms.
#pragma once

#include <ATen/ATen.h>

#include <cstdint>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

namespace ivpost::dist {

/// True when this build has MPI.
bool BuiltWithMpi();

/// The rank count the launcher announced in the environment (OpenMPI's
/// mpirun: OMPI_COMM_WORLD_SIZE; MPICH's Hydra and Slurm's PMI: PMI_SIZE; an
/// srun step: SLURM_STEP_NUM_TASKS); 1 without a launcher. Known before Init.
int LaunchedSize();

/// Initialises MPI when a launcher started this process (any rank count);
/// otherwise does nothing. Throws std::runtime_error when the launcher asks
/// for more than one rank and this build has no MPI (K copies of a one-process
/// run would write the same files). Idempotent.
void Init(int* argc, char*** argv);

/// True between a successful Init under a launcher and Finalize.
bool Active();

/// MPI_Finalize when Init started MPI. Every rank must call it.
void Finalize();

/// Ends every rank of the job now (MPI_Abort), after the caller has said why;
/// in a process without MPI, std::_Exit(code).
[[noreturn]] void Abort(int code);

int Rank();  ///< 0 without MPI
int Size();  ///< 1 without MPI
inline bool IsRoot() { return Rank() == 0; }

/// The error of a failed MPI call or of a message that breaks the protocol;
/// it names the call and the peer rank.
class CommError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

// ---- Collectives: every rank calls them in the same order. -------------------

/// Rank `root`'s bytes on every rank (length first, then the bytes).
void Broadcast(std::string* bytes, int root = 0);

/// Sums `t` over the ranks in place, on every rank. `t` must be a contiguous
/// CPU float32, float64 or int64 tensor. The summation order is MPI's: the
/// result is the same on every rank of one job, but it may differ in the last
/// bits between rank counts (use Allgather and sum in a fixed order where bit
/// equality across rank counts matters).
void AllreduceSum(at::Tensor& t);
double AllreduceSum(double value);
int64_t AllreduceSum(int64_t value);
/// The largest `value` over the ranks.
double AllreduceMax(double value);

/// Every rank's `bytes`, indexed by rank, on every rank.
std::vector<std::string> Allgather(const std::string& bytes);

/// Rows of every rank, concatenated in rank order on every rank: each rank's
/// `t` is [n_r, ...] with the same trailing shape and dtype (contiguous, CPU).
at::Tensor AllgatherRows(const at::Tensor& t);

void Barrier();

// ---- Point to point. ---------------------------------------------------------

struct Message {
  int source = -1;
  int tag = -1;
  std::string bytes;
};

/// Sends `bytes` to `dest` with `tag` (MPI_Send: returns once the buffer may be
/// reused; a large message waits for the receiver, who must be polling).
void Send(int dest, int tag, const std::string& bytes);

constexpr int kAnySource = -1;
constexpr int kAnyTag = -1;

/// The next message from `source` with `tag` (kAnySource / kAnyTag match all),
/// or nullopt when none has arrived. Never blocks.
std::optional<Message> TryReceive(int source = kAnySource, int tag = kAnyTag);

/// Waits (sleeping between probes, see above) for a message from `source` with
/// `tag`; nullopt after `timeout_s` seconds (< 0: wait for ever).
std::optional<Message> Receive(int source, int tag, double timeout_s = -1);

// ---- What this rank has sent and received, for `ivpost bench mpi`. ----------

struct Traffic {
  int64_t messages_sent = 0, bytes_sent = 0;
  int64_t messages_received = 0, bytes_received = 0;
  double collective_seconds = 0;  ///< inside collectives (waits included)
  int64_t collective_bytes = 0;   ///< this rank's payload into collectives
};
Traffic CountedTraffic();

}  // namespace ivpost::dist
