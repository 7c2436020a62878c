// The AVX-512 kernels of the fused MAF pass for H <= 64 (kernels.h): hidden
// layers with fused bias + tanh and tanh', and the thin GEMMs of the output
// layer and layer 0, instead of BLAS's packing for these shapes.
//
// Row-major activations [rows, h]; 16 hidden units per zmm group, the last
// group masked. The loops over the reduction index stop where the sorted
// masks are zero (kext / sstart / see_end), so the skipped products are exact
// zeros of the masked weights: the same sums in the same order as the dense
// GEMM up to the order of floating-point additions.
//
// Compiled with -O3 -fno-math-errno and without the precompiled header
// (ivpost/CMakeLists.txt); the vector code is behind target("avx512f")
// attributes and the runtime check Avx512Supported(), and reached only through
// the plain wrappers at the end, so no other source needs AVX-512 flags.
#include <algorithm>
#include <cstdint>

#include "ivpost/flows/fused/kernels.h"
#include "ivpost/flows/fused/settings.h"

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#include <immintrin.h>
#define IVPOST_HAVE_AVX512_DISPATCH 1
#endif

namespace ivpost::flows::fused {

#ifdef IVPOST_HAVE_AVX512_DISPATCH
namespace {

#define IVPOST_AVX512 __attribute__((target("avx512f")))
#define IVPOST_AVX512_INLINE __attribute__((target("avx512f"), always_inline)) inline
typedef float v16sf __attribute__((vector_size(64)));
typedef int32_t v16si __attribute__((vector_size(64)));

// tanh by Eigen's rational approximation (generic_fast_tanh_float): odd
// degree-13 / even degree-6 polynomials on [-7.9053, 7.9053], x itself below
// |x| = 4e-4. About half the work of the exp-based
// simd::Tanh8 at twice its width (no exp); same accuracy bound in
// the tests (abs error < 3e-7, relative < 1e-6 near 0).
IVPOST_AVX512_INLINE v16sf TanhRational16(v16sf a) {
  // Clamp with comparisons that are false for NaN: a NaN input stays NaN.
  constexpr float kClamp = 7.90531110763549805f;
  v16sf x = a > kClamp ? v16sf{} + kClamp : a;
  x = x < -kClamp ? v16sf{} - kClamp : x;
  const v16sf x2 = x * x;
  v16sf p = x2 * -2.76076847742355e-16f + 2.00018790482477e-13f;
  p = x2 * p + -8.60467152213735e-11f;
  p = x2 * p + 5.12229709037114e-08f;
  p = x2 * p + 1.48572235717979e-05f;
  p = x2 * p + 6.37261928875436e-04f;
  p = x2 * p + 4.89352455891786e-03f;
  p = x * p;
  v16sf q = x2 * 1.19825839466702e-06f + 1.18534705686654e-04f;
  q = x2 * q + 2.26843463243900e-03f;
  q = x2 * q + 4.89352518554385e-03f;
  const v16sf y = p / q;
  const v16sf abs_a = (v16sf)((v16si)a & 0x7fffffff);
  return abs_a < 0.0004f ? a : y;
}

// Layer 0 of the wide path: tanh(b + ctx[c(n)] + x[n] w0t), one pass.
IVPOST_AVX512 void Layer0Avx512(const float* x, int64_t rows, int64_t d, int64_t h,
                                const float* w0t, const float* b, const float* ctx,
                                ContextRows ctx_rows, const int64_t* ci, int64_t r0, float* out) {
  const int groups = static_cast<int>((h + 15) / 16);
  for (int64_t n = 0; n < rows; ++n) {
    const int64_t c = ContextRow(ctx_rows, ci, r0 + n);
    const float* crow = ctx + c * h;
    for (int g = 0; g < groups; ++g) {
      const int64_t lanes = std::min<int64_t>(16, h - 16 * g);
      const __mmask16 m = static_cast<__mmask16>((1u << lanes) - 1u);
      __m512 acc = _mm512_add_ps(_mm512_maskz_loadu_ps(m, b + 16 * g),
                                 _mm512_maskz_loadu_ps(m, crow + 16 * g));
      for (int64_t j = 0; j < d; ++j) {
        acc = _mm512_fmadd_ps(_mm512_set1_ps(x[n * d + j]),
                              _mm512_maskz_loadu_ps(m, w0t + j * h + 16 * g), acc);
      }
      _mm512_mask_storeu_ps(out + n * h + 16 * g, m, (__m512)TanhRational16((v16sf)acc));
    }
  }
}

IVPOST_AVX512 void TanhAvx512(const float* x, float* y, int64_t n) {
  int64_t i = 0;
  for (; i + 16 <= n; i += 16) {
    _mm512_storeu_ps(y + i, (__m512)TanhRational16((v16sf)_mm512_loadu_ps(x + i)));
  }
  if (i < n) {
    const __mmask16 m = static_cast<__mmask16>((1u << (n - i)) - 1u);
    _mm512_mask_storeu_ps(y + i, m, (__m512)TanhRational16((v16sf)_mm512_maskz_loadu_ps(m, x + i)));
  }
}

IVPOST_AVX512_INLINE v16sf LoadM(const float* p, __mmask16 m) {
  return (v16sf)_mm512_maskz_loadu_ps(m, p);
}
IVPOST_AVX512_INLINE void StoreM(float* p, __mmask16 m, v16sf v) {
  _mm512_mask_storeu_ps(p, m, (__m512)v);
}
IVPOST_AVX512_INLINE v16sf Load16(const float* p) { return (v16sf)_mm512_loadu_ps(p); }

struct GroupMasks {
  __mmask16 m[4];
  explicit GroupMasks(int64_t h) {
    for (int g = 0; g < 4; ++g) {
      const int64_t lanes = std::clamp<int64_t>(h - 16 * g, 0, 16);
      m[g] = static_cast<__mmask16>((1u << lanes) - 1u);
    }
  }
};

// Forward: acc[r][g] += in[r, l] * wt[l, 16g..] for l in [l0, l1), groups GS..G-1.
template <int G, int R, int GS>
IVPOST_AVX512_INLINE void FwdSeg(v16sf (&acc)[R][G], const float* in, int64_t h, const float* wt,
                                 int64_t hp, int64_t l0, int64_t l1) {
  for (int64_t l = l0; l < l1; ++l) {
    const float* w = wt + l * hp;
    v16sf wv[G];
#pragma GCC unroll 16
    for (int g = GS; g < G; ++g) wv[g] = Load16(w + 16 * g);
#pragma GCC unroll 16
    for (int r = 0; r < R; ++r) {
      const v16sf b = (v16sf)_mm512_set1_ps(in[r * h + l]);
#pragma GCC unroll 16
      for (int g = GS; g < G; ++g) acc[r][g] += b * wv[g];
    }
  }
}

// out = tanh(in wt + bias) for R rows.
template <int G, int R>
IVPOST_AVX512_INLINE void FwdTile(const float* in, int64_t h, const float* wt, int64_t hp,
                                  const int64_t* kext, const float* bias, float* out,
                                  const GroupMasks& gm) {
  v16sf acc[R][G];
#pragma GCC unroll 16
  for (int r = 0; r < R; ++r) {
#pragma GCC unroll 16
    for (int g = 0; g < G; ++g) acc[r][g] = v16sf{};
  }
  FwdSeg<G, R, 0>(acc, in, h, wt, hp, 0, kext[0]);
  if constexpr (G > 1) FwdSeg<G, R, (G > 1 ? 1 : 0)>(acc, in, h, wt, hp, kext[0], kext[1]);
  if constexpr (G > 2) FwdSeg<G, R, (G > 2 ? 2 : 0)>(acc, in, h, wt, hp, kext[1], kext[2]);
  if constexpr (G > 3) FwdSeg<G, R, (G > 3 ? 3 : 0)>(acc, in, h, wt, hp, kext[2], kext[3]);
#pragma GCC unroll 16
  for (int g = 0; g < G; ++g) {
    const v16sf b = LoadM(bias + 16 * g, gm.m[g]);
#pragma GCC unroll 16
    for (int r = 0; r < R; ++r)
      StoreM(out + r * h + 16 * g, gm.m[g], TanhRational16(acc[r][g] + b));
  }
}

template <int G>
IVPOST_AVX512 void FwdHidden(const float* in, int64_t rows, int64_t h, const float* wt, int64_t hp,
                             const int64_t* kext, const float* bias, float* out) {
  const GroupMasks gm(h);
  int64_t n = 0;
  for (; n + 4 <= rows; n += 4) FwdTile<G, 4>(in + n * h, h, wt, hp, kext, bias, out + n * h, gm);
  for (; n < rows; ++n) FwdTile<G, 1>(in + n * h, h, wt, hp, kext, bias, out + n * h, gm);
}

// Backward through a hidden layer's weights and the tanh below it:
// acc[r][g] += gp[r, i] * wp[i, 16g..] for i in [i0, i1), groups 0..GE.
template <int G, int R, int GE>
IVPOST_AVX512_INLINE void BwdSeg(v16sf (&acc)[R][G], const float* gp, int64_t h, const float* wp,
                                 int64_t hp, int64_t i0, int64_t i1) {
  for (int64_t i = i0; i < i1; ++i) {
    const float* w = wp + i * hp;
    v16sf wv[GE + 1];
#pragma GCC unroll 16
    for (int g = 0; g <= GE; ++g) wv[g] = Load16(w + 16 * g);
#pragma GCC unroll 16
    for (int r = 0; r < R; ++r) {
      const v16sf b = (v16sf)_mm512_set1_ps(gp[r * h + i]);
#pragma GCC unroll 16
      for (int g = 0; g <= GE; ++g) acc[r][g] += b * wv[g];
    }
  }
}

// gl = (gp wp) * (1 - hl^2) for R rows; cs += gl (bias gradient of the layer below).
template <int G, int R>
IVPOST_AVX512_INLINE void BwdTile(const float* gp, int64_t h, const float* wp, int64_t hp,
                                  const int64_t* sstart, const float* hl, float* gl, v16sf (&cs)[G],
                                  const GroupMasks& gm) {
  v16sf acc[R][G];
#pragma GCC unroll 16
  for (int r = 0; r < R; ++r) {
#pragma GCC unroll 16
    for (int g = 0; g < G; ++g) acc[r][g] = v16sf{};
  }
  BwdSeg<G, R, 0>(acc, gp, h, wp, hp, sstart[0], sstart[1]);
  if constexpr (G > 1) BwdSeg<G, R, (G > 1 ? 1 : 0)>(acc, gp, h, wp, hp, sstart[1], sstart[2]);
  if constexpr (G > 2) BwdSeg<G, R, (G > 2 ? 2 : 0)>(acc, gp, h, wp, hp, sstart[2], sstart[3]);
  if constexpr (G > 3) BwdSeg<G, R, (G > 3 ? 3 : 0)>(acc, gp, h, wp, hp, sstart[3], sstart[4]);
#pragma GCC unroll 16
  for (int g = 0; g < G; ++g) {
#pragma GCC unroll 16
    for (int r = 0; r < R; ++r) {
      const v16sf hv = LoadM(hl + r * h + 16 * g, gm.m[g]);
      const v16sf v = acc[r][g] * (1.0f - hv * hv);
      StoreM(gl + r * h + 16 * g, gm.m[g], v);
      cs[g] += v;
    }
  }
}

template <int G>
IVPOST_AVX512 void BwdHidden(const float* gp, int64_t rows, int64_t h, const float* wp, int64_t hp,
                             const int64_t* sstart, const float* hl, float* gl, float* colsum) {
  const GroupMasks gm(h);
  v16sf cs[G];
#pragma GCC unroll 16
  for (int g = 0; g < G; ++g) cs[g] = v16sf{};
  int64_t n = 0;
  for (; n + 4 <= rows; n += 4) {
    BwdTile<G, 4>(gp + n * h, h, wp, hp, sstart, hl + n * h, gl + n * h, cs, gm);
  }
  for (; n < rows; ++n)
    BwdTile<G, 1>(gp + n * h, h, wp, hp, sstart, hl + n * h, gl + n * h, cs, gm);
#pragma GCC unroll 16
  for (int g = 0; g < G; ++g) {
    StoreM(colsum + 16 * g, gm.m[g], LoadM(colsum + 16 * g, gm.m[g]) + cs[g]);
  }
}

// Weight gradient rows i0..i0+RI-1: gw[i, l] += sum_n gp[n, i] hin[n, l], l-groups < GA
// (row strides ldg, ldh, ldw).
template <int RI, int GA>
IVPOST_AVX512_INLINE void WgradTile(const float* gp, int64_t ldg, const float* hin, int64_t ldh,
                                    int64_t rows, int64_t i0, float* gw, int64_t ldw,
                                    const GroupMasks& gm) {
  v16sf acc[RI][GA];
#pragma GCC unroll 16
  for (int r = 0; r < RI; ++r) {
#pragma GCC unroll 16
    for (int g = 0; g < GA; ++g) acc[r][g] = v16sf{};
  }
  for (int64_t n = 0; n < rows; ++n) {
    v16sf hv[GA];
#pragma GCC unroll 16
    for (int g = 0; g < GA; ++g) hv[g] = LoadM(hin + n * ldh + 16 * g, gm.m[g]);
#pragma GCC unroll 16
    for (int r = 0; r < RI; ++r) {
      const v16sf b = (v16sf)_mm512_set1_ps(gp[n * ldg + i0 + r]);
#pragma GCC unroll 16
      for (int g = 0; g < GA; ++g) acc[r][g] += b * hv[g];
    }
  }
#pragma GCC unroll 16
  for (int r = 0; r < RI; ++r) {
    float* dst = gw + (i0 + r) * ldw;
#pragma GCC unroll 16
    for (int g = 0; g < GA; ++g)
      StoreM(dst + 16 * g, gm.m[g], LoadM(dst + 16 * g, gm.m[g]) + acc[r][g]);
  }
}

template <int RI>
IVPOST_AVX512 void WgradRows(const float* gp, int64_t ldg, const float* hin, int64_t ldh,
                             int64_t rows, int64_t i0, int64_t ga, float* gw, int64_t ldw,
                             const GroupMasks& gm) {
  switch (ga) {
    case 1:
      return WgradTile<RI, 1>(gp, ldg, hin, ldh, rows, i0, gw, ldw, gm);
    case 2:
      return WgradTile<RI, 2>(gp, ldg, hin, ldh, rows, i0, gw, ldw, gm);
    case 3:
      return WgradTile<RI, 3>(gp, ldg, hin, ldh, rows, i0, gw, ldw, gm);
    default:
      return WgradTile<RI, 4>(gp, ldg, hin, ldh, rows, i0, gw, ldw, gm);
  }
}

IVPOST_AVX512 void WgradAvx512(const float* gp, const float* hin, int64_t rows, int64_t h,
                               const int64_t* see_end, float* gw) {
  const GroupMasks gm(h);
  // Tiles of kTile output units (24 accumulators); the remainder in one tile
  // of its own size (not unit by unit: each pass re-reads every input row).
  constexpr int64_t kTile = 6;
  int64_t i = 0;
  for (; i + kTile <= h; i += kTile) {
    WgradRows<kTile>(gp, h, hin, h, rows, i, (see_end[i + kTile - 1] + 15) / 16, gw, h, gm);
  }
  if (i < h) {
    const int64_t ga = (see_end[h - 1] + 15) / 16;
    switch (h - i) {
      case 1:
        return WgradRows<1>(gp, h, hin, h, rows, i, ga, gw, h, gm);
      case 2:
        return WgradRows<2>(gp, h, hin, h, rows, i, ga, gw, h, gm);
      case 3:
        return WgradRows<3>(gp, h, hin, h, rows, i, ga, gw, h, gm);
      case 4:
        return WgradRows<4>(gp, h, hin, h, rows, i, ga, gw, h, gm);
      default:
        return WgradRows<5>(gp, h, hin, h, rows, i, ga, gw, h, gm);
    }
  }
}

// Dense gw[i, l] += sum_n a[n, i] b[n, l] for i < m, l < h (h <= 64): the
// weight gradients of the output layer (a = output gradients, m = 2D) and of
// layer 0 (a = inputs, m = D), instead of BLAS's packing for these thin shapes.
IVPOST_AVX512 void WgradDenseAvx512(const float* a, int64_t lda, int64_t m, const float* b,
                                    int64_t ldb, int64_t rows, int64_t h, float* gw, int64_t ldw) {
  const GroupMasks gm(h);
  const int64_t ga = (h + 15) / 16;
  int64_t i = 0;
  for (; i + 4 <= m; i += 4) WgradRows<4>(a, lda, b, ldb, rows, i, ga, gw, ldw, gm);
  for (; i < m; ++i) WgradRows<1>(a, lda, b, ldb, rows, i, ga, gw, ldw, gm);
}

// out[n, l] = sum_o a[n, o] w[o, l] for o < m, l < h (h <= 64): the gradient
// of the output layer's input (m = 2D), instead of BLAS for k = 2D.
template <int R, int G>
IVPOST_AVX512_INLINE void OutBwdTile(const float* a, int64_t m, const float* w, int64_t h,
                                     float* out, const GroupMasks& gm) {
  v16sf acc[R][G];
#pragma GCC unroll 16
  for (int r = 0; r < R; ++r) {
#pragma GCC unroll 16
    for (int g = 0; g < G; ++g) acc[r][g] = v16sf{};
  }
  for (int64_t o = 0; o < m; ++o) {
    v16sf wv[G];
#pragma GCC unroll 16
    for (int g = 0; g < G; ++g) wv[g] = LoadM(w + o * h + 16 * g, gm.m[g]);
#pragma GCC unroll 16
    for (int r = 0; r < R; ++r) {
      const v16sf b = (v16sf)_mm512_set1_ps(a[r * m + o]);
#pragma GCC unroll 16
      for (int g = 0; g < G; ++g) acc[r][g] += b * wv[g];
    }
  }
#pragma GCC unroll 16
  for (int r = 0; r < R; ++r) {
#pragma GCC unroll 16
    for (int g = 0; g < G; ++g) StoreM(out + r * h + 16 * g, gm.m[g], acc[r][g]);
  }
}

template <int G>
IVPOST_AVX512 void OutBwdRows(const float* a, int64_t rows, int64_t m, const float* w, int64_t h,
                              float* out, const GroupMasks& gm) {
  int64_t n = 0;
  for (; n + 6 <= rows; n += 6) OutBwdTile<6, G>(a + n * m, m, w, h, out + n * h, gm);
  for (; n < rows; ++n) OutBwdTile<1, G>(a + n * m, m, w, h, out + n * h, gm);
}

IVPOST_AVX512 void OutBwdAvx512(const float* a, int64_t rows, int64_t m, const float* w, int64_t h,
                                float* out) {
  const GroupMasks gm(h);
  switch ((h + 15) / 16) {
    case 1:
      return OutBwdRows<1>(a, rows, m, w, h, out, gm);
    case 2:
      return OutBwdRows<2>(a, rows, m, w, h, out, gm);
    case 3:
      return OutBwdRows<3>(a, rows, m, w, h, out, gm);
    default:
      return OutBwdRows<4>(a, rows, m, w, h, out, gm);
  }
}

// out[n, o] (+)= sum_l a[n, l] w[o, l] for o < m <= 16, l < h <= 64: the output
// layer (m = 2D) and layer 0's input gradient (m = D). One zmm of outputs per
// row, the weights transposed once per call.
template <int R>
IVPOST_AVX512_INLINE void ThinNtTile(const float* a, int64_t h, const float* wt16, int64_t m,
                                     float* out, bool accumulate, __mmask16 om) {
  v16sf acc[R];
#pragma GCC unroll 16
  for (int r = 0; r < R; ++r) acc[r] = accumulate ? LoadM(out + r * m, om) : v16sf{};
  for (int64_t l = 0; l < h; ++l) {
    const v16sf w = Load16(wt16 + l * 16);
#pragma GCC unroll 16
    for (int r = 0; r < R; ++r) acc[r] += (v16sf)_mm512_set1_ps(a[r * h + l]) * w;
  }
#pragma GCC unroll 16
  for (int r = 0; r < R; ++r) StoreM(out + r * m, om, acc[r]);
}

IVPOST_AVX512 void ThinNtAvx512(const float* a, int64_t rows, int64_t h, const float* w, int64_t m,
                                float* out, bool accumulate) {
  alignas(64) float wt[64 * 16];
  for (int64_t l = 0; l < h; ++l) {
    for (int64_t o = 0; o < 16; ++o) wt[l * 16 + o] = o < m ? w[o * h + l] : 0.0f;
  }
  const __mmask16 om = static_cast<__mmask16>((1u << m) - 1u);
  int64_t n = 0;
  for (; n + 8 <= rows; n += 8) ThinNtTile<8>(a + n * h, h, wt, m, out + n * m, accumulate, om);
  for (; n < rows; ++n) ThinNtTile<1>(a + n * h, h, wt, m, out + n * m, accumulate, om);
}

const bool kUseAvx512 = __builtin_cpu_supports("avx512f");

}  // namespace

bool Avx512Supported() { return kUseAvx512; }

void TanhWide(const float* x, float* y, int64_t n) { TanhAvx512(x, y, n); }

void Layer0Wide(const float* x, int64_t rows, int64_t d, int64_t h, const float* w0t,
                const float* b, const float* ctx, ContextRows ctx_rows, const int64_t* ci,
                int64_t r0, float* out) {
  Layer0Avx512(x, rows, d, h, w0t, b, ctx, ctx_rows, ci, r0, out);
}

void FwdHiddenWide(const Plan& p, const float* in, int64_t rows, const float* wt, const float* bias,
                   float* out) {
  switch (p.groups) {
    case 1:
      return FwdHidden<1>(in, rows, p.h, wt, p.hp, p.kext, bias, out);
    case 2:
      return FwdHidden<2>(in, rows, p.h, wt, p.hp, p.kext, bias, out);
    case 3:
      return FwdHidden<3>(in, rows, p.h, wt, p.hp, p.kext, bias, out);
    default:
      return FwdHidden<4>(in, rows, p.h, wt, p.hp, p.kext, bias, out);
  }
}

void BwdHiddenWide(const Plan& p, const float* gp, int64_t rows, const float* wp, const float* hl,
                   float* gl, float* colsum) {
  switch (p.groups) {
    case 1:
      return BwdHidden<1>(gp, rows, p.h, wp, p.hp, p.sstart, hl, gl, colsum);
    case 2:
      return BwdHidden<2>(gp, rows, p.h, wp, p.hp, p.sstart, hl, gl, colsum);
    case 3:
      return BwdHidden<3>(gp, rows, p.h, wp, p.hp, p.sstart, hl, gl, colsum);
    default:
      return BwdHidden<4>(gp, rows, p.h, wp, p.hp, p.sstart, hl, gl, colsum);
  }
}

void Wgrad(const float* gp, const float* hin, int64_t rows, int64_t h, const int64_t* see_end,
           float* gw) {
  WgradAvx512(gp, hin, rows, h, see_end, gw);
}

void WgradDense(const float* a, int64_t lda, int64_t m, const float* b, int64_t ldb, int64_t rows,
                int64_t h, float* gw, int64_t ldw) {
  WgradDenseAvx512(a, lda, m, b, ldb, rows, h, gw, ldw);
}

void OutBwd(const float* a, int64_t rows, int64_t m, const float* w, int64_t h, float* out) {
  OutBwdAvx512(a, rows, m, w, h, out);
}

void ThinNt(const float* a, int64_t rows, int64_t h, const float* w, int64_t m, float* out,
            bool accumulate) {
  ThinNtAvx512(a, rows, h, w, m, out, accumulate);
}

#else  // no x86 GCC: nothing is AVX-512, and the callers check Avx512Usable() first
bool Avx512Supported() { return false; }
void TanhWide(const float*, float*, int64_t) {}
void Layer0Wide(const float*, int64_t, int64_t, int64_t, const float*, const float*, const float*,
                ContextRows, const int64_t*, int64_t, float*) {}
void FwdHiddenWide(const Plan&, const float*, int64_t, const float*, const float*, float*) {}
void BwdHiddenWide(const Plan&, const float*, int64_t, const float*, const float*, float*, float*) {
}
void Wgrad(const float*, const float*, int64_t, int64_t, const int64_t*, float*) {}
void WgradDense(const float*, int64_t, int64_t, const float*, int64_t, int64_t, int64_t, float*,
                int64_t) {}
void OutBwd(const float*, int64_t, int64_t, const float*, int64_t, float*) {}
void ThinNt(const float*, int64_t, int64_t, const float*, int64_t, float*, bool) {}
#endif

bool Avx512Usable() { return Avx512Supported() && g_wide_kernels.load(); }

}  // namespace ivpost::flows::fused

namespace ivpost::flows::detail {
bool WideTanhKernel(const float* x, float* y, int64_t n) {
  if (!fused::Avx512Supported()) return false;
  fused::TanhWide(x, y, n);
  return true;
}
bool FusedWideKernels() { return fused::Avx512Usable(); }
void SetFusedWideKernels(bool enabled) { fused::g_wide_kernels = enabled; }
}  // namespace ivpost::flows::detail
