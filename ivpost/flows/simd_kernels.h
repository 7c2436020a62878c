// Internal: AVX2 primitives (exp, tanh) shared by the elementwise kernels
// (fast_math.cc) and the fused MAF pass (fused/kernels_avx2.cc). Include only from
// sources compiled with the flags of fast_math.cc (ivpost/CMakeLists.txt); the
// vector code is behind target attributes and a runtime CPU check (kUseAvx2).
#pragma once

#include <cstdint>
#include <cstring>

namespace ivpost::flows::simd {

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#define IVPOST_HAVE_X86_DISPATCH 1
typedef float v8sf __attribute__((vector_size(32)));
typedef int32_t v8si __attribute__((vector_size(32)));

// exp(x) for x in [-87, 0]: x = n ln2 + r with |r| <= ln2/2, exp(r) by its
// degree-7 Taylor polynomial (truncation r^8/8! < 3e-10 relative), 2^n built in
// the exponent bits. ln2 is split in a high part exact in float and a low part
// (Cody & Waite 1980) so that r keeps full precision.
__attribute__((target("avx2,fma"))) inline v8sf ExpNonPositive(v8sf x) {
  const v8sf kRound = v8sf{} + 12582912.0f;  // 1.5 * 2^23: float add rounds to nearest int
  const v8sf t = x * 1.44269504088896341f + kRound;
  const v8sf n = t - kRound;
  v8sf r = x - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  v8sf p = v8sf{} + (1.0f / 5040.0f);
  p = p * r + (1.0f / 720.0f);
  p = p * r + (1.0f / 120.0f);
  p = p * r + (1.0f / 24.0f);
  p = p * r + (1.0f / 6.0f);
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  const v8si ni = __builtin_convertvector(n, v8si);
  const v8si bits = (ni + 127) << 23;
  return p * (v8sf)bits;  // same-size vector casts reinterpret the bits (GCC)
}

// tanh(x) = sign(x) (1 - e) / (1 + e), e = exp(-2|x|) in (0, 1], so nothing
// overflows. Below |x| = 0.1 the quotient loses relative precision (1 - e
// cancels), so there the odd Taylor series x - x^3/3 + 2x^5/15 - 17x^7/315 is
// used (truncation 62 x^9 / 2835 < 3e-11).
__attribute__((target("avx2,fma"))) inline v8sf Tanh8(v8sf x) {
  const v8si xi = (v8si)x;
  const v8si sign = xi & static_cast<int32_t>(0x80000000u);
  const v8si ai = xi & 0x7fffffff;
  const v8sf a = (v8sf)ai;
  const v8sf a_clamped = a < 43.5f ? a : v8sf{} + 43.5f;  // keeps -2a >= -87
  const v8sf e = ExpNonPositive(-2.0f * a_clamped);
  const v8sf big = (1.0f - e) / (1.0f + e);
  const v8sf a2 = a * a;
  v8sf small = v8sf{} + (-17.0f / 315.0f);
  small = small * a2 + (2.0f / 15.0f);
  small = small * a2 + (-1.0f / 3.0f);
  small = small * a2 + 1.0f;
  small = small * a;
  const v8sf y = a < 0.1f ? small : big;
  return (v8sf)((v8si)y | sign);
}

__attribute__((target("avx2,fma"))) inline void TanhAvx2(const float* x, float* y, int64_t n) {
  int64_t i = 0;
  for (; i + 8 <= n; i += 8) {
    v8sf v;
    std::memcpy(&v, x + i, sizeof(v));
    v = Tanh8(v);
    std::memcpy(y + i, &v, sizeof(v));
  }
  if (i < n) {  // the tail goes through the same kernel, so results never depend on chunking
    v8sf v{};
    std::memcpy(&v, x + i, sizeof(float) * (n - i));
    v = Tanh8(v);
    std::memcpy(y + i, &v, sizeof(float) * (n - i));
  }
}

__attribute__((target("avx2,fma"))) inline void TanhBackwardAvx2(const float* g, const float* y,
                                                                 float* gx, int64_t n) {
  for (int64_t i = 0; i < n; ++i) gx[i] = g[i] * (1.0f - y[i] * y[i]);
}

inline bool DetectAvx2() { return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma"); }
#else
inline bool DetectAvx2() { return false; }
#endif

inline const bool kUseAvx2 = DetectAvx2();

}  // namespace ivpost::flows::simd
