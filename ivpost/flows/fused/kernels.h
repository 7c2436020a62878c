// Internal: the compute kernels of the fused MAF pass. Two sources, one per
// instruction set, each with the flags of fast_math.cc (ivpost/CMakeLists.txt)
// and its vector code behind target attributes and a runtime CPU check:
//  * kernels_avx2.cc: the elementwise kernels (layer 0, bias + tanh, tanh',
//    softplus) with AVX2 bodies and portable fallbacks;
//  * kernels_avx512.cc: the hidden-layer and thin-GEMM kernels for H <= 64.
// Every function here is plain (no target attribute), so callers compile for
// the baseline ISA. Row-major activations [rows, H] throughout.
#pragma once

#include <cstdint>

#include "ivpost/flows/fused/plan.h"

namespace ivpost::flows::fused {

/// Which row of the context terms [Nc, H] belongs to data row r.
enum class ContextRows : int {
  kIndexed = 0,    // context_index[r] (Nc distinct contexts)
  kPerRow = 1,     // row r (Nc == N)
  kBroadcast = 2,  // row 0 (Nc == 1)
};

inline int64_t ContextRow(ContextRows rows, const int64_t* context_index, int64_t r) {
  return rows == ContextRows::kIndexed ? context_index[r] : (rows == ContextRows::kPerRow ? r : 0);
}

// ---- kernels_avx2.cc ----

/// s = softplus(a) + 1e-3, sig = sigmoid(a) = softplus'(a), log_s = log(s)
/// for n values; inf and NaN propagate as in torch.
void Softplus(const float* a, float* s, float* sig, float* log_s, int64_t n);

/// y = tanh(x) for n values on the calling thread (y may alias x).
void TanhSerial(const float* x, float* y, int64_t n);

/// Layer 0 for rows r0..r0+rows-1: out[n, i] = tanh(b[i] + ctx[c(r0 + n), i]
/// + sum_j x[n, j] w0t[j, i]), x [rows, d], w0t [d, h], c = ContextRow.
void Layer0(const float* x, int64_t rows, int64_t d, int64_t h, const float* w0t, const float* b,
            const float* ctx, ContextRows ctx_rows, const int64_t* ci, int64_t r0, float* out);

/// out[n, i] = g[n, i] (1 - hv[n, i]^2); colsum[i] += out[n, i]. out may alias g.
void TanhGrad(const float* g, const float* hv, int64_t rows, int64_t h, float* out, float* colsum);

/// x[n, i] = tanh(x[n, i] + b[i]).
void BiasTanh(float* x, int64_t rows, int64_t h, const float* b);

// ---- kernels_avx512.cc ----

/// True where the CPU has AVX-512F.
bool Avx512Supported();
/// Supported and enabled (settings.h g_wide_kernels).
bool Avx512Usable();

/// The AVX-512 tanh (rational approximation); only where Avx512Supported().
void TanhWide(const float* x, float* y, int64_t n);
/// Layer0 in one AVX-512 pass (tanh included); only where Avx512Supported().
void Layer0Wide(const float* x, int64_t rows, int64_t d, int64_t h, const float* w0t,
                const float* b, const float* ctx, ContextRows ctx_rows, const int64_t* ci,
                int64_t r0, float* out);

// The rest need a plan with p.wide (H <= 64).

/// out = tanh(in wt + bias) for one hidden layer, wt its transposed pack.
void FwdHiddenWide(const Plan& p, const float* in, int64_t rows, const float* wt, const float* bias,
                   float* out);
/// gl = (gp wp) * (1 - hl^2) through one hidden layer (wp its padded pack);
/// colsum += gl (the bias gradient of the layer below).
void BwdHiddenWide(const Plan& p, const float* gp, int64_t rows, const float* wp, const float* hl,
                   float* gl, float* colsum);
/// Hidden weight gradient gw[i, l] += sum_n gp[n, i] hin[n, l], l < see_end[i].
void Wgrad(const float* gp, const float* hin, int64_t rows, int64_t h, const int64_t* see_end,
           float* gw);
/// Dense gw[i, l] += sum_n a[n, i] b[n, l] for i < m, l < h (h <= 64): the
/// thin weight gradients (output layer: m = 2D; layer 0: m = D).
void WgradDense(const float* a, int64_t lda, int64_t m, const float* b, int64_t ldb, int64_t rows,
                int64_t h, float* gw, int64_t ldw);
/// out[n, l] = sum_o a[n, o] w[o, l] for o < m, l < h: the output layer's
/// input gradient (m = 2D).
void OutBwd(const float* a, int64_t rows, int64_t m, const float* w, int64_t h, float* out);
/// out[n, o] (+)= sum_l a[n, l] w[o, l] for o < m <= 16, l < h <= 64: the
/// output layer (m = 2D) and layer 0's input gradient (m = D).
void ThinNt(const float* a, int64_t rows, int64_t h, const float* w, int64_t m, float* out,
            bool accumulate);

}  // namespace ivpost::flows::fused
