// Fused CPU pass of the whole conditional MAF (data -> noise) with a
// hand-written backward, used by MafImpl for float32 CPU tensors without batch
// norm (the plain autograd path remains for everything else). Implemented in
// fused_flow.cc and ivpost/flows/fused/ (one file per part: plan, kernels per
// instruction set, row passes, chunks, autograd node).
//
// The math is exactly MadeImpl::ScaleShift + the affine step of MafImpl; only
// the way it is computed differs:
//  * one autograd node for the whole flow instead of ~300;
//  * masked weights are multiplied out once per call;
//  * hidden units are relabelled in order of degree (a permutation of units,
//    which leaves the function unchanged). The hidden masks then become block
//    lower-triangular (a unit of degree d sees units of degree <= d), and the
//    GEMMs skip the blocks that are all zero (about 1/3 of the hidden FLOPs for
//    D = 4);
//  * bias + tanh, softplus + log + sigmoid are fused elementwise kernels;
//  * rows are cut into fixed chunks shared by at::get_num_threads() threads of
//    a small blocking pool (one fork/join for the forward, one for the
//    backward; GEMMs inside run single-threaded; no OpenMP spin-waiting), and
//    per-chunk weight gradients are reduced in chunk order, so results do not
//    depend on the thread count.
#pragma once

#include <ATen/ATen.h>

#include <utility>
#include <vector>

namespace ivpost::flows {

/// The tensors of one MADE (MadeImpl::Tensors), in MadeImpl's layout: weights
/// [out, in], output rows = D scales then D shifts.
struct MadeTensors {
  at::Tensor input_weight, input_bias;                    // [H, D], [H]
  std::vector<at::Tensor> hidden_weights, hidden_biases;  // blocks x [H, H], [H]
  at::Tensor output_weight, output_bias;                  // [2D, H], [2D]
  at::Tensor input_mask;                                  // [H, D]
  std::vector<at::Tensor> hidden_masks;                   // blocks x [H, H]
  at::Tensor output_mask;                                 // [2D, H]
};

/// True when FusedFlowForward can run on these tensors (float32 CPU,
/// contiguous) and the fused path is enabled.
bool FusedFlowApplicable(const at::Tensor& y, const std::vector<at::Tensor>& context_terms,
                         const std::vector<MadeTensors>& mades);

/// Data -> noise through all MADEs: {z [N, D], sum of log scales [N]}.
/// y [N, D] standardised theta; context_terms[k] [Nc, H] = tanh(Wc c + bc) of
/// MADE k for the distinct contexts; context_index int64 [N] picks the row of
/// each y (undefined: Nc == N row by row, or Nc == 1 broadcast);
/// permutations[k] int64 [D]: y_next[:, j] = y_affine[:, perm[j]].
/// Differentiable in y, the context terms and every weight and bias.
std::pair<at::Tensor, at::Tensor> FusedFlowForward(const at::Tensor& y,
                                                   const std::vector<at::Tensor>& context_terms,
                                                   const at::Tensor& context_index,
                                                   const std::vector<MadeTensors>& mades,
                                                   const std::vector<at::Tensor>& permutations);

/// No-gradient scale/shift of one MADE (the inner step of sampling):
/// {a [N, D], t [N, D]} for x [N, D] and one context term row per x row
/// (context_term [N, H] or [1, H]).
std::pair<at::Tensor, at::Tensor> FusedMadeScaleShift(const at::Tensor& x,
                                                      const at::Tensor& context_term,
                                                      const MadeTensors& made);

/// Parallelism at the level of the fused pass only. While alive on a thread,
/// every ATen op and BLAS call made from that thread runs single-threaded (its
/// OpenMP nthreads ICV is 1), and the fused MAF passes it starts use `threads`
/// workers (default: at::get_num_threads() when the scope opens).
///
/// Why: ATen's vectorised math (sqrt, exp, log, tanh: at::vml) opens an
/// OpenMP region for any tensor over 2048 elements, e.g. Adam's sqrt on each
/// 50x50 weight. libgomp's workers then spin-wait (GOMP_SPINCOUNT) after
/// every region; on a loaded 2-core machine a 2-thread training epoch took
/// 30x the 1-thread time. The small ops gain nothing from two threads, the
/// fused pass does. Wrap a training loop in one of these (AptTrainer::Train).
class FusedThreadsScope {
 public:
  explicit FusedThreadsScope(int threads = 0);
  ~FusedThreadsScope();
  FusedThreadsScope(const FusedThreadsScope&) = delete;
  FusedThreadsScope& operator=(const FusedThreadsScope&) = delete;

 private:
  int saved_scope_threads_ = 0;
  int saved_omp_threads_ = 0;
};

namespace detail {
/// Switches for tests and benchmarks (process-wide, not thread-safe to change
/// while flows run). Enabled by default.
void SetFusedFlowEnabled(bool enabled);
bool FusedFlowEnabled();
/// At most this many diagonal blocks of hidden units (1 = plain dense GEMMs).
void SetFusedHiddenBlocks(int blocks);
int FusedHiddenBlocks();
/// Rows per work chunk: a pass over N rows is cut into ceil(N / rows) equal
/// chunks that at::get_num_threads() threads share (results do not depend on
/// the thread count, only on the chunking).
void SetFusedChunkRows(int64_t rows);
int64_t FusedChunkRows();
/// True when BLAS sgemm_ was found in the process (else at::mm is used).
bool FusedFlowUsesBlas();
/// AVX-512 kernels for the hidden layers (fused bias + tanh, tanh', triangular
/// extents per unit) where the CPU has AVX-512F and H <= 64 (default on); off:
/// BLAS for every GEMM.
void SetFusedWideKernels(bool enabled);
bool FusedWideKernels();  ///< enabled and supported by the CPU
/// With the AVX-512 kernels, also the thin GEMMs of the backward (output layer
/// input gradient and weight gradient, layer-0 weight gradient) by own kernels
/// (default on); off: BLAS for those.
void SetFusedSmallKernels(bool enabled);
bool FusedSmallKernels();
/// The AVX-512 tanh of the fused pass (rational approximation), for tests;
/// false (nothing written) where the CPU lacks AVX-512F.
bool WideTanhKernel(const float* x, float* y, int64_t n);
}  // namespace detail

}  // namespace ivpost::flows
