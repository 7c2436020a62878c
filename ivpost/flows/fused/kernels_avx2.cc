// The elementwise kernels of the fused MAF pass (kernels.h): AVX2 bodies
// behind target attributes and the runtime check simd::kUseAvx2, the same
// code without them as the portable fallback. Layer 0 and tanh go to the
// AVX-512 kernels where those are usable (kernels_avx512.cc).
//
// Compiled with -O3 -fno-math-errno and without the precompiled header
// (ivpost/CMakeLists.txt), as fast_math.cc. The always_inline bodies must stay
// in this file, with the AVX2 functions that inline them: GCC contracts
// a * b + c into an FMA inside an AVX2 function, so where a body is compiled
// decides its rounding, and the results are kept bit-identical.
#include <algorithm>
#include <cfloat>
#include <cmath>
#include <cstring>

#include "ivpost/flows/fused/kernels.h"
#include "ivpost/flows/simd_kernels.h"

namespace ivpost::flows::fused {
namespace {

using namespace simd;  // NOLINT: the AVX2 primitives (simd_kernels.h)

#ifdef IVPOST_HAVE_X86_DISPATCH
// log(x) for finite normal x > 0 (Cephes logf, as in avx_mathfun): x = m 2^e,
// m in [sqrt(1/2), sqrt(2)), log(1 + (m - 1)) by a degree-9 polynomial.
__attribute__((target("avx2,fma"))) inline v8sf Log8(v8sf x) {
  const v8si xi = (v8si)x;
  v8sf e = __builtin_convertvector(((xi >> 23) & 0xff) - 126, v8sf);
  v8sf m = (v8sf)((xi & 0x007fffff) | 0x3f000000);  // [0.5, 1)
  const v8si small = m < 0.707106781186547524f;
  e = small ? e - 1.0f : e;
  m = small ? m + m - 1.0f : m - 1.0f;
  const v8sf z = m * m;
  v8sf y = v8sf{} + 7.0376836292e-2f;
  y = y * m - 1.1514610310e-1f;
  y = y * m + 1.1676998740e-1f;
  y = y * m - 1.2420140846e-1f;
  y = y * m + 1.4249322787e-1f;
  y = y * m - 1.6668057665e-1f;
  y = y * m + 2.0000714765e-1f;
  y = y * m - 2.4999993993e-1f;
  y = y * m + 3.3333331174e-1f;
  y = y * m * z;
  y = y + e * -2.12194440e-4f;
  y = y - 0.5f * z;
  return m + y + e * 0.693359375f;
}
#endif

inline void SoftplusScalar(float a, float* s, float* sig, float* log_s) {
  // torch softplus (threshold 20 returns a; the same value to float precision).
  const float e = std::exp(-std::fabs(a));
  const float sp = std::max(a, 0.0f) + std::log1p(e);
  *s = sp + static_cast<float>(1e-3);
  *sig = a >= 0.0f ? 1.0f / (1.0f + e) : e / (1.0f + e);
  if (std::isnan(a)) *sig = a;
  *log_s = std::log(*s);
}

// s = softplus(a) + 1e-3, sig = sigmoid(a) = softplus'(a), log_s = log(s).
void SoftplusGeneric(const float* a, float* s, float* sig, float* log_s, int64_t n) {
  for (int64_t i = 0; i < n; ++i) SoftplusScalar(a[i], s + i, sig + i, log_s + i);
}

#ifdef IVPOST_HAVE_X86_DISPATCH
__attribute__((target("avx2,fma"))) inline void Softplus8(v8sf a, v8sf* s, v8sf* sig, v8sf* log_s) {
  const v8sf absa = (v8sf)((v8si)a & 0x7fffffff);
  const v8sf neg = -absa;
  const v8sf e = ExpNonPositive(neg > -87.0f ? neg : v8sf{} - 87.0f);
  const v8sf u = 1.0f + e;
  // log1p(e) = log(u) e / (u - 1): exact u - 1 corrects the rounding of 1 + e.
  const v8sf um1 = u - 1.0f;
  const v8sf l1p = um1 == 0.0f ? e : Log8(u) * e / (um1 == 0.0f ? v8sf{} + 1.0f : um1);
  const v8sf sp = (a > 0.0f ? a : v8sf{}) + l1p;
  *s = sp + 1e-3f;
  const v8sf inv = 1.0f / u;
  *sig = a >= 0.0f ? inv : e * inv;
  *log_s = Log8(*s);
}

__attribute__((target("avx2,fma"))) void SoftplusAvx2(const float* a, float* s, float* sig,
                                                      float* log_s, int64_t n) {
  for (int64_t i = 0; i < n; i += 8) {
    const int64_t len = std::min<int64_t>(8, n - i);
    v8sf v{};
    if (len == 8) {
      std::memcpy(&v, a + i, sizeof(v));  // constant size: a plain vector load
    } else {
      std::memcpy(&v, a + i, sizeof(float) * len);
    }
    const v8sf absv = (v8sf)((v8si)v & 0x7fffffff);
    const v8si finite = absv <= FLT_MAX;
    v8si lanes_ok = finite;
    std::memcpy(&lanes_ok, &finite, sizeof(finite));
    const bool all_finite = __builtin_ia32_movmskps256((v8sf)lanes_ok) == 0xff;
    if (!all_finite) {  // inf / nan: the scalar path propagates them as torch does
      SoftplusGeneric(a + i, s + i, sig + i, log_s + i, len);
      continue;
    }
    v8sf vs, vsig, vl;
    Softplus8(v, &vs, &vsig, &vl);
    if (len == 8) {
      std::memcpy(s + i, &vs, sizeof(vs));
      std::memcpy(sig + i, &vsig, sizeof(vsig));
      std::memcpy(log_s + i, &vl, sizeof(vl));
    } else {
      std::memcpy(s + i, &vs, sizeof(float) * len);
      std::memcpy(sig + i, &vsig, sizeof(float) * len);
      std::memcpy(log_s + i, &vl, sizeof(float) * len);
    }
  }
}
#endif

// pre[n, i] = b[i] + ctx[c(n), i] + sum_j x[n, j] w0t[j, i]   (then tanh)
__attribute__((always_inline)) inline void Layer0Body(const float* x, int64_t rows, int64_t d,
                                                      int64_t h, const float* w0t, const float* b,
                                                      const float* ctx, ContextRows ctx_rows,
                                                      const int64_t* ci, int64_t r0, float* out) {
  for (int64_t n = 0; n < rows; ++n) {
    const int64_t c = ContextRow(ctx_rows, ci, r0 + n);
    const float* crow = ctx + c * h;
    float* o = out + n * h;
    for (int64_t i = 0; i < h; ++i) o[i] = b[i] + crow[i];
    for (int64_t j = 0; j < d; ++j) {
      const float xv = x[n * d + j];
      const float* wr = w0t + j * h;
      for (int64_t i = 0; i < h; ++i) o[i] += xv * wr[i];
    }
  }
}

// out[n, i] = g[n, i] (1 - h[n, i]^2); colsum[i] += out[n, i]. out may alias g.
__attribute__((always_inline)) inline void TanhGradBody(const float* g, const float* hv,
                                                        int64_t rows, int64_t h, float* out,
                                                        float* colsum) {
  for (int64_t n = 0; n < rows; ++n) {
    const float* gr = g + n * h;
    const float* hr = hv + n * h;
    float* o = out + n * h;
    for (int64_t i = 0; i < h; ++i) {
      const float v = gr[i] * (1.0f - hr[i] * hr[i]);
      o[i] = v;
      colsum[i] += v;
    }
  }
}

__attribute__((always_inline)) inline void AddBiasBody(float* x, int64_t rows, int64_t h,
                                                       const float* b) {
  for (int64_t n = 0; n < rows; ++n) {
    float* r = x + n * h;
    for (int64_t i = 0; i < h; ++i) r[i] += b[i];
  }
}

#ifdef IVPOST_HAVE_X86_DISPATCH
__attribute__((target("avx2,fma"))) void Layer0Avx2(const float* x, int64_t rows, int64_t d,
                                                    int64_t h, const float* w0t, const float* b,
                                                    const float* ctx, ContextRows ctx_rows,
                                                    const int64_t* ci, int64_t r0, float* out) {
  Layer0Body(x, rows, d, h, w0t, b, ctx, ctx_rows, ci, r0, out);
}
__attribute__((target("avx2,fma"))) void TanhGradAvx2(const float* g, const float* hv, int64_t rows,
                                                      int64_t h, float* out, float* colsum) {
  TanhGradBody(g, hv, rows, h, out, colsum);
}
__attribute__((target("avx2,fma"))) void AddBiasAvx2(float* x, int64_t rows, int64_t h,
                                                     const float* b) {
  AddBiasBody(x, rows, h, b);
}
#endif

}  // namespace

void Softplus(const float* a, float* s, float* sig, float* log_s, int64_t n) {
#ifdef IVPOST_HAVE_X86_DISPATCH
  if (kUseAvx2) return SoftplusAvx2(a, s, sig, log_s, n);
#endif
  SoftplusGeneric(a, s, sig, log_s, n);
}

// Serial tanh (inside the fused pass the threads are already split by rows).
void TanhSerial(const float* x, float* y, int64_t n) {
  if (Avx512Usable()) return TanhWide(x, y, n);
#ifdef IVPOST_HAVE_X86_DISPATCH
  if (kUseAvx2) return TanhAvx2(x, y, n);
#endif
  for (int64_t i = 0; i < n; ++i) y[i] = std::tanh(x[i]);
}

void Layer0(const float* x, int64_t rows, int64_t d, int64_t h, const float* w0t, const float* b,
            const float* ctx, ContextRows ctx_rows, const int64_t* ci, int64_t r0, float* out) {
  if (Avx512Usable()) return Layer0Wide(x, rows, d, h, w0t, b, ctx, ctx_rows, ci, r0, out);
#ifdef IVPOST_HAVE_X86_DISPATCH
  if (kUseAvx2) {
    Layer0Avx2(x, rows, d, h, w0t, b, ctx, ctx_rows, ci, r0, out);
  } else
#endif
  {
    Layer0Body(x, rows, d, h, w0t, b, ctx, ctx_rows, ci, r0, out);
  }
  TanhSerial(out, out, rows * h);
}

void TanhGrad(const float* g, const float* hv, int64_t rows, int64_t h, float* out, float* colsum) {
#ifdef IVPOST_HAVE_X86_DISPATCH
  if (kUseAvx2) return TanhGradAvx2(g, hv, rows, h, out, colsum);
#endif
  TanhGradBody(g, hv, rows, h, out, colsum);
}

void BiasTanh(float* x, int64_t rows, int64_t h, const float* b) {
#ifdef IVPOST_HAVE_X86_DISPATCH
  if (kUseAvx2) {
    AddBiasAvx2(x, rows, h, b);
  } else
#endif
  {
    AddBiasBody(x, rows, h, b);
  }
  TanhSerial(x, x, rows * h);
}

}  // namespace ivpost::flows::fused
