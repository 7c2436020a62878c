// Internal: the process-wide switches of the fused MAF pass, set through
// flows::detail (fused_flow.h) by tests and benchmarks. Inline variables, so
// that the kernels read them without a call.
#pragma once

#include <atomic>
#include <cstdint>

namespace ivpost::flows::fused {

/// FusedFlowApplicable answers false when off (the plain autograd path runs).
inline std::atomic<bool> g_enabled{true};
/// At most this many diagonal blocks of hidden units per GEMM (1 = dense).
inline std::atomic<int> g_hidden_blocks{3};
/// Rows per work chunk (chunks.h).
inline std::atomic<int64_t> g_chunk_rows{512};
/// AVX-512 hidden-layer kernels where the CPU has them (false: BLAS for every GEMM).
inline std::atomic<bool> g_wide_kernels{true};
/// With the AVX-512 kernels: also the output layer's backward and the layer-0
/// weight gradient (thin GEMMs) by own kernels instead of BLAS.
inline std::atomic<bool> g_small_kernels{true};

}  // namespace ivpost::flows::fused
