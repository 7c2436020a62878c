// Simulations spread over MPI ranks (docs/distributed.md): a Simulator
// decorator on rank 0 that hands out rows in chunks on demand, and the loop
// that every other rank runs to simulate them.
//
// Rank 0 owns the run; the other ranks only simulate. Which simulator a chunk
// is for travels as an opaque recipe (the experiment layer writes the spec
// behind it; ServeSimulations' factory builds it on first use and keeps it),
// so every simulator type (command, kitchen2d, fetchbox, linear_gaussian) runs
// over ranks unchanged, and one serving loop serves a whole select-experiment.
//
// Why chunks on demand: the cost of a row varies by four orders of magnitude
// (an infeasible pour returns at once, a full one takes seconds), so K fixed
// slices would leave ranks idle while the slowest finishes. Each rank (rank 0
// too, on a second thread) takes the next chunk when it is done with one, so
// a round ends at most about one chunk's time after the work runs out; the
// default chunks shrink as the batch runs out (ChunkStarts), so that chunk is
// a row or two.
//
// Numbers do not depend on the rank count or the chunking: a chunk of rows
// [a, b) of a batch is simulated as theta[a:b] with first_row + a, and every
// simulator keys its draws by (seed, global row) (inference/simulator.h).
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "ivpost/inference/simulator.h"

namespace ivpost::util {
class InterruptNote;
}

namespace ivpost::inference {

struct DistributedOptions {
  /// Rows per chunk; 0 chooses chunks that shrink as the batch runs out
  /// (factoring, ChunkStarts).
  int64_t chunk_rows = 0;
  /// A rank that holds rows and has sent nothing (a busy rank sends a
  /// heartbeat every second) for this long is declared lost, seconds.
  double rank_timeout_s = 30;
  /// Ranks 1..active_ranks-1 take part (0: all); `ivpost bench mpi` measures
  /// fewer ranks in the same job.
  int active_ranks = 0;
};

/// Where each chunk of a batch of `rows` rows over `ranks` ranks starts, then
/// `rows`: chunk i is rows [starts[i], starts[i + 1]). `chunk_rows` > 0 gives
/// chunks of that many rows (the last one shorter). 0 gives factoring
/// (Hummel, Schonberg & Flynn, "Factoring: a method for scheduling parallel
/// loops", CACM 35(8), 1992): stages of `ranks` chunks of ceil(R / (2 ranks))
/// rows each, R the rows left when the stage begins. Each stage hands out
/// about half of what is left, so the first chunks are large (few messages,
/// large simulator calls) and the last ones a row each, whatever the batch:
/// the round ends at most about one row's time after the work runs out.
/// About ranks x log2(rows / ranks) chunks.
std::vector<int64_t> ChunkStarts(int64_t rows, int ranks, int64_t chunk_rows = 0);

/// What one simulate() call moved, for `ivpost bench mpi` and the logs.
struct DistributedRoundStats {
  int64_t rows = 0, chunks = 0, local_rows = 0;
  int64_t remote_chunks = 0;                      ///< chunks simulated on the other ranks
  int64_t largest_chunk = 0, smallest_chunk = 0;  ///< rows
  int64_t bytes_sent = 0, bytes_received = 0;     ///< rank 0's messages (theta out, x in)
  double seconds = 0;                             ///< wall time of the call
  double dispatch_seconds = 0;                    ///< rank 0's main thread busy with messages
};

/// Rank 0's side: simulate() splits the batch into chunks, simulates them on
/// this rank (on a second thread) and on the serving ranks, and returns x in
/// row order. A failed chunk on another rank throws SimulatorError naming the
/// rank, the round and the rows; so does a rank silent for rank_timeout_s.
class DistributedSimulator : public Simulator {
 public:
  /// `local` is this rank's simulator for `recipe` (what the other ranks'
  /// factory builds from the same recipe).
  DistributedSimulator(std::unique_ptr<Simulator> local, std::string recipe,
                       DistributedOptions options = {});
  ~DistributedSimulator() override;

  at::Tensor simulate(const at::Tensor& theta, const BatchInfo& batch) override;
  int64_t output_dim() const override { return local_->output_dim(); }
  std::string name() const override { return local_->name(); }
  bool x_is_reward() const override { return local_->x_is_reward(); }

  const DistributedRoundStats& last_stats() const { return last_; }

 private:
  std::unique_ptr<Simulator> local_;
  std::string recipe_;
  int64_t recipe_id_;
  DistributedOptions options_;
  DistributedRoundStats last_;
  struct Status;  // what each rank holds, for the interrupt line
  std::unique_ptr<Status> status_;
  std::unique_ptr<util::InterruptNote> note_;
};

/// The other ranks' loop: simulates the chunks rank 0 sends, building each
/// recipe's simulator with `factory` once, until rank 0 releases the ranks
/// (ReleaseServingRanks). Returns 0, or 1 after rank 0 has been told about a
/// factory that failed. Call it from the main thread.
int ServeSimulations(
    const std::function<std::unique_ptr<Simulator>(const std::string& recipe)>& factory);

/// Rank 0, at the end of a command: tells the serving ranks to finish and
/// waits (at most `timeout_s`) until each has; returns false when one did not
/// (the caller then ends the job with dist::Abort). Idempotent.
bool ReleaseServingRanks(double timeout_s = 10);

}  // namespace ivpost::inference
