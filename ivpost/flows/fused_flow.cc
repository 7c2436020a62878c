// Fused MAF pass (fused_flow.h): plan, packing, AVX-512/BLAS kernels, the
// chunk pool and the autograd node. The AVX2 primitives it shares with the
// elementwise kernels are in simd_kernels.h.
#include "ivpost/flows/fused_flow.h"

#include "ivpost/flows/fast_math.h"
#include "ivpost/flows/simd_kernels.h"

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#include <immintrin.h>
#endif

#include <ATen/Parallel.h>
#include <ATen/core/grad_mode.h>
#include <dlfcn.h>
#include <torch/csrc/autograd/custom_function.h>

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <exception>
#include <functional>
#include <mutex>
#include <thread>
#include <cfloat>
#include <cmath>
#include <cstring>
#include <numeric>
#include <stdexcept>

namespace ivpost::flows {
namespace {

using namespace simd;  // NOLINT: the AVX2 primitives (simd_kernels.h)

std::atomic<bool> g_fused_enabled{true};
std::atomic<int> g_hidden_blocks{3};
std::atomic<int64_t> g_chunk_rows{512};
std::atomic<int> g_kernels{1};  // 1: AVX-512 hidden layers where available, 0: BLAS
// With the AVX-512 kernels: also the output layer's backward and the layer-0
// weight gradient (thin GEMMs) by own kernels instead of BLAS.
std::atomic<bool> g_small_kernels{true};

// BLAS and OpenMP entry points, looked up in the process (libtorch_cpu links
// both). sgemm_ directly skips ATen's per-call dispatch (~100 GEMMs a step);
// without it the GEMMs go through at::mm.
using SgemmFn = void (*)(const char*, const char*, const int*, const int*, const int*,
                         const float*, const float*, const int*, const float*, const int*,
                         const float*, float*, const int*);
using OmpGetFn = int (*)();
using OmpSetFn = void (*)(int);

struct Runtime {
  SgemmFn sgemm = nullptr;
  OmpGetFn omp_get_max_threads = nullptr;
  OmpSetFn omp_set_num_threads = nullptr;
  Runtime() {
    sgemm = reinterpret_cast<SgemmFn>(dlsym(RTLD_DEFAULT, "sgemm_"));
    omp_get_max_threads = reinterpret_cast<OmpGetFn>(dlsym(RTLD_DEFAULT, "omp_get_max_threads"));
    omp_set_num_threads = reinterpret_cast<OmpSetFn>(dlsym(RTLD_DEFAULT, "omp_set_num_threads"));
  }
};

const Runtime& Rt() {
  static const Runtime runtime;
  return runtime;
}

// On the calling thread, BLAS stays single-threaded while this lives (an
// OpenMP BLAS reads the caller's nthreads ICV; torch restores nothing here).
class SingleThreadedBlas {
 public:
  SingleThreadedBlas() {
    const Runtime& rt = Rt();
    if (rt.omp_get_max_threads != nullptr && rt.omp_set_num_threads != nullptr) {
      saved_ = rt.omp_get_max_threads();
      if (saved_ > 1) rt.omp_set_num_threads(1);
    }
  }
  ~SingleThreadedBlas() {
    if (saved_ > 1) Rt().omp_set_num_threads(saved_);
  }
  SingleThreadedBlas(const SingleThreadedBlas&) = delete;
  SingleThreadedBlas& operator=(const SingleThreadedBlas&) = delete;

 private:
  int saved_ = 0;
};

// Row-major C[m, n] = op(A)[m, k] op(B)[k, n] + beta C, op = transpose when ta/tb.
void Gemm(bool ta, bool tb, int64_t m, int64_t n, int64_t k, const float* a, int64_t lda,
          const float* b, int64_t ldb, float beta, float* c, int64_t ldc) {
  if (m <= 0 || n <= 0) return;
  if (k <= 0) {
    for (int64_t i = 0; i < m; ++i) {
      for (int64_t j = 0; j < n; ++j) c[i * ldc + j] = beta == 0.0f ? 0.0f : beta * c[i * ldc + j];
    }
    return;
  }
  const Runtime& rt = Rt();
  if (rt.sgemm != nullptr) {
    // Row-major C = op(A) op(B) is column-major C^T = op(B)^T op(A)^T.
    const char tra = ta ? 'T' : 'N';
    const char trb = tb ? 'T' : 'N';
    const int im = static_cast<int>(m), in = static_cast<int>(n), ik = static_cast<int>(k);
    const int ilda = static_cast<int>(lda), ildb = static_cast<int>(ldb), ildc = static_cast<int>(ldc);
    const float alpha = 1.0f;
    rt.sgemm(&trb, &tra, &in, &im, &ik, &alpha, b, &ildb, a, &ilda, &beta, c, &ildc);
    return;
  }
  const auto opts = at::TensorOptions().dtype(at::kFloat);
  at::Tensor at_a = ta ? at::from_blob(const_cast<float*>(a), {k, m}, {lda, 1}, opts).t()
                       : at::from_blob(const_cast<float*>(a), {m, k}, {lda, 1}, opts);
  at::Tensor at_b = tb ? at::from_blob(const_cast<float*>(b), {n, k}, {ldb, 1}, opts).t()
                       : at::from_blob(const_cast<float*>(b), {k, n}, {ldb, 1}, opts);
  at::Tensor at_c = at::from_blob(c, {m, n}, {ldc, 1}, opts);
  at::Tensor prod = at::mm(at_a, at_b);
  if (beta == 0.0f) {
    at_c.copy_(prod);
  } else {
    at_c.mul_(beta).add_(prod);
  }
}

// ---- plan: hidden units in order of degree, split into diagonal blocks ----

struct Plan {
  int64_t d = 0, h = 0, blocks = 0;  // blocks: hidden layers after the first
  std::vector<int64_t> sigma;        // sorted position -> original hidden unit
  std::vector<int64_t> bounds;       // diagonal block boundaries, 0 = b0 < ... < h
  // Offsets into one MADE's packed block of floats.
  int64_t off_w0t = 0, off_b0 = 0, off_wf = 0, off_bf = 0, per_made = 0;
  int64_t OffWh(int64_t j) const { return off_b0 + h + j * (h * h + h); }
  int64_t OffBh(int64_t j) const { return OffWh(j) + h * h; }
  // AVX-512 hidden-layer kernels (h <= 64): 16-unit groups, and per group the
  // extent of the lower-triangular structure at unit granularity.
  bool wide = false;
  int groups = 0;
  int64_t hp = 0;                  // 16 * groups, row stride of the kernels' weight packs
  int64_t kext[4] = {0, 0, 0, 0};  // forward: group g reads input positions < kext[g]
  int64_t sstart[5] = {0, 0, 0, 0, 0};  // backward: group g is fed by units >= sstart[g]
  std::vector<int64_t> see_end;    // unit at sorted position i reads positions < see_end[i]
  // Weight packs of hidden layer j: transposed [h, hp] and padded [h, hp].
  int64_t OffWt(int64_t j) const { return j * 2 * h * hp; }
  int64_t OffWp(int64_t j) const { return OffWt(j) + h * hp; }
  int64_t per_made_wide() const { return blocks * 2 * h * hp; }
};

bool Avx512Usable();

Plan MakePlan(int64_t d, int64_t h, int64_t blocks, int max_diag_blocks, bool wide) {
  Plan p;
  p.d = d;
  p.h = h;
  p.blocks = blocks;
  const int64_t mod = std::max<int64_t>(1, d - 1);
  const int64_t offset = std::min<int64_t>(1, d - 1);
  std::vector<int64_t> deg(h);
  for (int64_t k = 0; k < h; ++k) deg[k] = k % mod + offset;  // as made.cc HiddenDegrees
  p.sigma.resize(h);
  std::iota(p.sigma.begin(), p.sigma.end(), 0);
  std::stable_sort(p.sigma.begin(), p.sigma.end(),
                   [&](int64_t a, int64_t b) { return deg[a] < deg[b]; });
  // A diagonal block may end only where the sorted degree changes: a unit of
  // degree g sees units of degree <= g, all of them in blocks up to its own.
  std::vector<int64_t> cuts;
  for (int64_t i = 1; i < h; ++i) {
    if (deg[p.sigma[i]] != deg[p.sigma[i - 1]]) cuts.push_back(i);
  }
  p.bounds = {0};
  const int nb = std::max(1, max_diag_blocks);
  for (int b = 1; b < nb && !cuts.empty(); ++b) {
    const double target = static_cast<double>(b) * static_cast<double>(h) / nb;
    int64_t best = -1;
    for (int64_t c : cuts) {
      if (c <= p.bounds.back()) continue;
      if (best < 0 || std::abs(c - target) < std::abs(best - target)) best = c;
    }
    if (best > 0) p.bounds.push_back(best);
  }
  p.bounds.push_back(h);
  p.wide = wide && h <= 64 && Avx512Usable();
  if (p.wide) {
    p.groups = static_cast<int>((h + 15) / 16);
    p.hp = 16 * p.groups;
    p.see_end.assign(h, h);
    std::vector<int64_t> fed(h, 0);
    if (max_diag_blocks > 1) {
      for (int64_t i = 0; i < h; ++i) {
        const int64_t di = deg[p.sigma[i]];
        int64_t e = i;
        while (e < h && deg[p.sigma[e]] <= di) ++e;
        p.see_end[i] = e;
        int64_t b = i;
        while (b > 0 && deg[p.sigma[b - 1]] >= di) --b;
        fed[i] = b;
      }
    }
    for (int g = 0; g < p.groups; ++g) {
      p.kext[g] = p.see_end[std::min<int64_t>(16 * g + 15, h - 1)];
      p.sstart[g] = fed[16 * g];
    }
    p.sstart[p.groups] = h;
  }
  p.off_w0t = 0;
  p.off_b0 = d * h;
  p.off_wf = p.OffWh(blocks);
  p.off_bf = p.off_wf + 2 * d * h;
  p.per_made = p.off_bf + 2 * d;
  return p;
}

// Packs one MADE's masked weights in sorted-unit order (and the masks in the
// same layout, biases with mask 1): input weight transposed [D, H], hidden
// [H, H] [out, in], output [2D, H].
void PackMade(const MadeTensors& m, const Plan& p, float* w, float* mask) {
  const int64_t d = p.d, h = p.h;
  const float* w0 = m.input_weight.data_ptr<float>();
  const float* m0 = m.input_mask.data_ptr<float>();
  const float* b0 = m.input_bias.data_ptr<float>();
  for (int64_t i = 0; i < h; ++i) {
    const int64_t u = p.sigma[i];
    for (int64_t j = 0; j < d; ++j) {
      mask[p.off_w0t + j * h + i] = m0[u * d + j];
      w[p.off_w0t + j * h + i] = w0[u * d + j] * m0[u * d + j];
    }
    w[p.off_b0 + i] = b0[u];
    mask[p.off_b0 + i] = 1.0f;
  }
  for (int64_t k = 0; k < p.blocks; ++k) {
    const float* wk = m.hidden_weights[k].data_ptr<float>();
    const float* mk = m.hidden_masks[k].data_ptr<float>();
    const float* bk = m.hidden_biases[k].data_ptr<float>();
    float* ow = w + p.OffWh(k);
    float* om = mask + p.OffWh(k);
    for (int64_t i = 0; i < h; ++i) {
      const int64_t u = p.sigma[i];
      for (int64_t l = 0; l < h; ++l) {
        const int64_t v = p.sigma[l];
        om[i * h + l] = mk[u * h + v];
        ow[i * h + l] = wk[u * h + v] * mk[u * h + v];
      }
      w[p.OffBh(k) + i] = bk[u];
      mask[p.OffBh(k) + i] = 1.0f;
    }
  }
  const float* wf = m.output_weight.data_ptr<float>();
  const float* mf = m.output_mask.data_ptr<float>();
  const float* bf = m.output_bias.data_ptr<float>();
  for (int64_t r = 0; r < 2 * d; ++r) {
    for (int64_t l = 0; l < h; ++l) {
      const int64_t v = p.sigma[l];
      mask[p.off_wf + r * h + l] = mf[r * h + v];
      w[p.off_wf + r * h + l] = wf[r * h + v] * mf[r * h + v];
    }
    w[p.off_bf + r] = bf[r];
    mask[p.off_bf + r] = 1.0f;
  }
}

// ---- elementwise kernels (AVX2 bodies are the same code, vectorised) ----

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

void Softplus(const float* a, float* s, float* sig, float* log_s, int64_t n) {
#ifdef IVPOST_HAVE_X86_DISPATCH
  if (kUseAvx2) return SoftplusAvx2(a, s, sig, log_s, n);
#endif
  SoftplusGeneric(a, s, sig, log_s, n);
}

bool Avx512Usable();
void TanhWideDispatch(const float* x, float* y, int64_t n);

// Serial tanh (inside the fused pass the threads are already split by rows).
void TanhSerial(const float* x, float* y, int64_t n) {
  if (Avx512Usable()) return TanhWideDispatch(x, y, n);
#ifdef IVPOST_HAVE_X86_DISPATCH
  if (kUseAvx2) return TanhAvx2(x, y, n);
#endif
  for (int64_t i = 0; i < n; ++i) y[i] = std::tanh(x[i]);
}

// pre[n, i] = b[i] + ctx[c(n), i] + sum_j x[n, j] w0t[j, i]   (then tanh)
__attribute__((always_inline)) inline void Layer0Body(const float* x, int64_t rows, int64_t d,
                                                      int64_t h, const float* w0t,
                                                      const float* b, const float* ctx,
                                                      int mode, const int64_t* ci, int64_t r0,
                                                      float* out) {
  for (int64_t n = 0; n < rows; ++n) {
    const int64_t c = mode == 0 ? ci[r0 + n] : (mode == 1 ? r0 + n : 0);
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
                                                    const float* ctx, int mode, const int64_t* ci,
                                                    int64_t r0, float* out) {
  Layer0Body(x, rows, d, h, w0t, b, ctx, mode, ci, r0, out);
}
__attribute__((target("avx2,fma"))) void TanhGradAvx2(const float* g, const float* hv,
                                                      int64_t rows, int64_t h, float* out,
                                                      float* colsum) {
  TanhGradBody(g, hv, rows, h, out, colsum);
}
__attribute__((target("avx2,fma"))) void AddBiasAvx2(float* x, int64_t rows, int64_t h,
                                                     const float* b) {
  AddBiasBody(x, rows, h, b);
}
#endif

void Layer0WideDispatch(const float* x, int64_t rows, int64_t d, int64_t h, const float* w0t,
                        const float* b, const float* ctx, int mode, const int64_t* ci, int64_t r0,
                        float* out);

void Layer0(const float* x, int64_t rows, int64_t d, int64_t h, const float* w0t, const float* b,
            const float* ctx, int mode, const int64_t* ci, int64_t r0, float* out) {
  if (Avx512Usable()) return Layer0WideDispatch(x, rows, d, h, w0t, b, ctx, mode, ci, r0, out);
#ifdef IVPOST_HAVE_X86_DISPATCH
  if (kUseAvx2) {
    Layer0Avx2(x, rows, d, h, w0t, b, ctx, mode, ci, r0, out);
  } else
#endif
  {
    Layer0Body(x, rows, d, h, w0t, b, ctx, mode, ci, r0, out);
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


// ---- AVX-512 hidden-layer kernels (h <= 64) ----
//
// Row-major activations [rows, h]; 16 hidden units per zmm group, the last
// group masked. The loops over the reduction index stop where the sorted
// masks are zero (kext / sstart / see_end), so the skipped products are exact
// zeros of the masked weights: the same sums in the same order as the dense
// GEMM up to the order of floating-point additions.

#ifdef IVPOST_HAVE_X86_DISPATCH
#define IVPOST_AVX512 __attribute__((target("avx512f")))
#define IVPOST_AVX512_INLINE __attribute__((target("avx512f"), always_inline)) inline
typedef float v16sf __attribute__((vector_size(64)));
typedef int32_t v16si __attribute__((vector_size(64)));

bool DetectAvx512() { return __builtin_cpu_supports("avx512f"); }
const bool kUseAvx512 = DetectAvx512();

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
IVPOST_AVX512 void Layer0Wide(const float* x, int64_t rows, int64_t d, int64_t h,
                              const float* w0t, const float* b, const float* ctx, int mode,
                              const int64_t* ci, int64_t r0, float* out) {
  const int groups = static_cast<int>((h + 15) / 16);
  for (int64_t n = 0; n < rows; ++n) {
    const int64_t c = mode == 0 ? ci[r0 + n] : (mode == 1 ? r0 + n : 0);
    const float* crow = ctx + c * h;
    for (int g = 0; g < groups; ++g) {
      const int64_t lanes = std::min<int64_t>(16, h - 16 * g);
      const __mmask16 m = static_cast<__mmask16>((1u << lanes) - 1u);
      __m512 acc = _mm512_add_ps(_mm512_maskz_loadu_ps(m, b + 16 * g),
                                 _mm512_maskz_loadu_ps(m, crow + 16 * g));
      for (int64_t j = 0; j < d; ++j) {
        acc = _mm512_fmadd_ps(_mm512_set1_ps(x[n * d + j]), _mm512_maskz_loadu_ps(m, w0t + j * h + 16 * g),
                              acc);
      }
      _mm512_mask_storeu_ps(out + n * h + 16 * g, m, (__m512)TanhRational16((v16sf)acc));
    }
  }
}

IVPOST_AVX512 void TanhWide(const float* x, float* y, int64_t n) {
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
    for (int r = 0; r < R; ++r) StoreM(out + r * h + 16 * g, gm.m[g], TanhRational16(acc[r][g] + b));
  }
}

template <int G>
IVPOST_AVX512 void FwdHidden(const float* in, int64_t rows, int64_t h, const float* wt,
                             int64_t hp, const int64_t* kext, const float* bias, float* out) {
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
                                  const int64_t* sstart, const float* hl, float* gl,
                                  v16sf (&cs)[G], const GroupMasks& gm) {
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
IVPOST_AVX512 void BwdHidden(const float* gp, int64_t rows, int64_t h, const float* wp,
                             int64_t hp, const int64_t* sstart, const float* hl, float* gl,
                             float* colsum) {
  const GroupMasks gm(h);
  v16sf cs[G];
#pragma GCC unroll 16
  for (int g = 0; g < G; ++g) cs[g] = v16sf{};
  int64_t n = 0;
  for (; n + 4 <= rows; n += 4) {
    BwdTile<G, 4>(gp + n * h, h, wp, hp, sstart, hl + n * h, gl + n * h, cs, gm);
  }
  for (; n < rows; ++n) BwdTile<G, 1>(gp + n * h, h, wp, hp, sstart, hl + n * h, gl + n * h, cs, gm);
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
    for (int g = 0; g < GA; ++g) StoreM(dst + 16 * g, gm.m[g], LoadM(dst + 16 * g, gm.m[g]) + acc[r][g]);
  }
}

template <int RI>
IVPOST_AVX512 void WgradRows(const float* gp, int64_t ldg, const float* hin, int64_t ldh,
                             int64_t rows, int64_t i0, int64_t ga, float* gw, int64_t ldw,
                             const GroupMasks& gm) {
  switch (ga) {
    case 1: return WgradTile<RI, 1>(gp, ldg, hin, ldh, rows, i0, gw, ldw, gm);
    case 2: return WgradTile<RI, 2>(gp, ldg, hin, ldh, rows, i0, gw, ldw, gm);
    case 3: return WgradTile<RI, 3>(gp, ldg, hin, ldh, rows, i0, gw, ldw, gm);
    default: return WgradTile<RI, 4>(gp, ldg, hin, ldh, rows, i0, gw, ldw, gm);
  }
}

IVPOST_AVX512 void Wgrad(const float* gp, const float* hin, int64_t rows, int64_t h,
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
      case 1: return WgradRows<1>(gp, h, hin, h, rows, i, ga, gw, h, gm);
      case 2: return WgradRows<2>(gp, h, hin, h, rows, i, ga, gw, h, gm);
      case 3: return WgradRows<3>(gp, h, hin, h, rows, i, ga, gw, h, gm);
      case 4: return WgradRows<4>(gp, h, hin, h, rows, i, ga, gw, h, gm);
      default: return WgradRows<5>(gp, h, hin, h, rows, i, ga, gw, h, gm);
    }
  }
}

// Dense gw[i, l] += sum_n a[n, i] b[n, l] for i < m, l < h (h <= 64): the
// weight gradients of the output layer (a = output gradients, m = 2D) and of
// layer 0 (a = inputs, m = D), instead of BLAS's packing for these thin shapes.
IVPOST_AVX512 void WgradDense(const float* a, int64_t lda, int64_t m, const float* b, int64_t ldb,
                              int64_t rows, int64_t h, float* gw, int64_t ldw) {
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

IVPOST_AVX512 void OutBwd(const float* a, int64_t rows, int64_t m, const float* w, int64_t h,
                          float* out) {
  const GroupMasks gm(h);
  switch ((h + 15) / 16) {
    case 1: return OutBwdRows<1>(a, rows, m, w, h, out, gm);
    case 2: return OutBwdRows<2>(a, rows, m, w, h, out, gm);
    case 3: return OutBwdRows<3>(a, rows, m, w, h, out, gm);
    default: return OutBwdRows<4>(a, rows, m, w, h, out, gm);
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

IVPOST_AVX512 void ThinNt(const float* a, int64_t rows, int64_t h, const float* w, int64_t m,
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

void FwdHiddenWide(const Plan& p, const float* in, int64_t rows, const float* wt, const float* bias,
                   float* out) {
  switch (p.groups) {
    case 1: return FwdHidden<1>(in, rows, p.h, wt, p.hp, p.kext, bias, out);
    case 2: return FwdHidden<2>(in, rows, p.h, wt, p.hp, p.kext, bias, out);
    case 3: return FwdHidden<3>(in, rows, p.h, wt, p.hp, p.kext, bias, out);
    default: return FwdHidden<4>(in, rows, p.h, wt, p.hp, p.kext, bias, out);
  }
}

void BwdHiddenWide(const Plan& p, const float* gp, int64_t rows, const float* wp, const float* hl,
                   float* gl, float* colsum) {
  switch (p.groups) {
    case 1: return BwdHidden<1>(gp, rows, p.h, wp, p.hp, p.sstart, hl, gl, colsum);
    case 2: return BwdHidden<2>(gp, rows, p.h, wp, p.hp, p.sstart, hl, gl, colsum);
    case 3: return BwdHidden<3>(gp, rows, p.h, wp, p.hp, p.sstart, hl, gl, colsum);
    default: return BwdHidden<4>(gp, rows, p.h, wp, p.hp, p.sstart, hl, gl, colsum);
  }
}
void TanhWideDispatch(const float* x, float* y, int64_t n) { TanhWide(x, y, n); }
void Layer0WideDispatch(const float* x, int64_t rows, int64_t d, int64_t h, const float* w0t,
                        const float* b, const float* ctx, int mode, const int64_t* ci, int64_t r0,
                        float* out) {
  Layer0Wide(x, rows, d, h, w0t, b, ctx, mode, ci, r0, out);
}
#else
const bool kUseAvx512 = false;
void TanhWideDispatch(const float*, float*, int64_t) {}
void Layer0WideDispatch(const float*, int64_t, int64_t, int64_t, const float*, const float*,
                        const float*, int, const int64_t*, int64_t, float*) {}
void FwdHiddenWide(const Plan&, const float*, int64_t, const float*, const float*, float*) {}
void BwdHiddenWide(const Plan&, const float*, int64_t, const float*, const float*, float*, float*) {}
void Wgrad(const float*, const float*, int64_t, int64_t, const int64_t*, float*) {}
void WgradDense(const float*, int64_t, int64_t, const float*, int64_t, int64_t, int64_t, float*,
                int64_t) {}
void OutBwd(const float*, int64_t, int64_t, const float*, int64_t, float*) {}
void ThinNt(const float*, int64_t, int64_t, const float*, int64_t, float*, bool) {}
#endif

bool Avx512Usable() { return kUseAvx512 && g_kernels.load() == 1; }

// The wide kernels' weight packs of one MADE: per hidden layer the transposed
// [h, hp] (forward) and the padded [h, hp] (backward), from the packed sorted
// masked weights.
void PackWide(const Plan& p, const float* pw, float* pt) {
  const int64_t h = p.h, hp = p.hp;
  std::fill(pt, pt + p.per_made_wide(), 0.0f);
  for (int64_t j = 0; j < p.blocks; ++j) {
    const float* w = pw + p.OffWh(j);
    float* wt = pt + p.OffWt(j);
    float* wpad = pt + p.OffWp(j);
    for (int64_t i = 0; i < h; ++i) {
      for (int64_t l = 0; l < h; ++l) {
        wt[l * hp + i] = w[i * h + l];
        wpad[i * hp + l] = w[i * h + l];
      }
    }
  }
}

// ---- one MADE over a block of rows ----

// Hidden activations hs[0..blocks] (each rows x H, row stride H) and the
// output pre-bias out [rows, 2D] of one MADE for inputs x [rows, D].
void MadeRows(const Plan& p, const float* pw, const float* pt, const float* ctx, int mode,
              const int64_t* ci, int64_t r0, const float* x, int64_t rows, float* const* hs,
              float* out) {
  const int64_t d = p.d, h = p.h;
  Layer0(x, rows, d, h, pw + p.off_w0t, pw + p.off_b0, ctx, mode, ci, r0, hs[0]);
  const int64_t nb = static_cast<int64_t>(p.bounds.size()) - 1;
  for (int64_t j = 0; j < p.blocks; ++j) {
    if (p.wide) {
      FwdHiddenWide(p, hs[j], rows, pt + p.OffWt(j), pw + p.OffBh(j), hs[j + 1]);
      continue;
    }
    const float* w = pw + p.OffWh(j);
    const float* hp = hs[j];
    float* ho = hs[j + 1];
    for (int64_t a = 0; a < nb; ++a) {
      const int64_t ba = p.bounds[a], ea = p.bounds[a + 1];
      // Units of block a see only units before ea (block lower-triangular).
      Gemm(false, true, rows, ea - ba, ea, hp, h, w + ba * h, h, 0.0f, ho + ba, h);
    }
    BiasTanh(ho, rows, h, pw + p.OffBh(j));
  }
  if (p.wide && 2 * d <= 16 && g_small_kernels.load()) {
    ThinNt(hs[p.blocks], rows, h, pw + p.off_wf, 2 * d, out, /*accumulate=*/false);
  } else {
    Gemm(false, true, rows, 2 * d, h, hs[p.blocks], h, pw + p.off_wf, h, 0.0f, out, 2 * d);
  }
}

struct FlowData {
  Plan plan;
  int64_t n = 0, nc = 0, layers = 0;
  int mode = 0;
  const int64_t* ci = nullptr;
  const int64_t* perms = nullptr;  // [L, D]
  const float* pw = nullptr;       // [L, per_made] packed masked weights
  const float* pt = nullptr;       // [L, per_made_wide] wide-kernel weight packs (if wide)
  const float* cs = nullptr;       // [L, Nc, H] sorted context terms
  float* acts = nullptr;           // [L, blocks + 1, N, H]
  float* yin = nullptr;            // [L, N, D] input of each MADE
  float* s = nullptr;              // [L, N, D] scales
  float* sig = nullptr;            // [L, N, D] sigmoid(a)
  float* z = nullptr;              // [N, D]
  float* ld = nullptr;             // [N]
  float* Act(int64_t k, int64_t j, int64_t r0) const {
    return acts + ((k * (plan.blocks + 1) + j) * n + r0) * plan.h;
  }
};

void ForwardRows(const FlowData& f, int64_t r0, int64_t r1) {
  const Plan& p = f.plan;
  const int64_t d = p.d, h = p.h, rows = r1 - r0;
  if (rows <= 0) return;
  std::vector<float> out(rows * 2 * d), a(rows * d), log_s(rows * d), yaff(d);
  std::vector<float*> hs(p.blocks + 1);
  for (int64_t k = 0; k < f.layers; ++k) {
    for (int64_t j = 0; j <= p.blocks; ++j) hs[j] = f.Act(k, j, r0);
    const float* pw = f.pw + k * p.per_made;
    const float* x = f.yin + (k * f.n + r0) * d;
    const float* pt = p.wide ? f.pt + k * p.per_made_wide() : nullptr;
    MadeRows(p, pw, pt, f.cs + k * f.nc * h, f.mode, f.ci, r0, x, rows, hs.data(), out.data());
    const float* bf = pw + p.off_bf;
    for (int64_t n = 0; n < rows; ++n) {
      for (int64_t i = 0; i < d; ++i) a[n * d + i] = out[n * 2 * d + i] + bf[i];
    }
    float* s = f.s + (k * f.n + r0) * d;
    float* sig = f.sig + (k * f.n + r0) * d;
    Softplus(a.data(), s, sig, log_s.data(), rows * d);
    float* next = k + 1 < f.layers ? f.yin + ((k + 1) * f.n + r0) * d : f.z + r0 * d;
    const int64_t* perm = f.perms + k * d;
    for (int64_t n = 0; n < rows; ++n) {
      float ld = 0.0f;
      for (int64_t i = 0; i < d; ++i) ld += log_s[n * d + i];
      f.ld[r0 + n] = k == 0 ? ld : f.ld[r0 + n] + ld;
      for (int64_t i = 0; i < d; ++i) {
        yaff[i] = s[n * d + i] * x[n * d + i] + (out[n * 2 * d + d + i] + bf[d + i]);
      }
      for (int64_t j = 0; j < d; ++j) next[n * d + j] = yaff[perm[j]];
    }
  }
}

// Gradients for rows [r0, r1): weight gradients accumulate into this chunk's
// gpw [L, per_made] (zeroed by the caller); the rows of g0 [L, N, H] (layer-0
// pre-activation gradients, for the context terms) and gy [N, D] are written.
void BackwardRows(const FlowData& f, int64_t r0, int64_t r1, const float* gz, const float* gld,
                  float* gpw, float* g0, float* gy) {
  const Plan& p = f.plan;
  const int64_t d = p.d, h = p.h, rows = r1 - r0;
  if (rows <= 0) return;
  std::vector<float> g(rows * d, 0.0f), gnew(rows * d), gout(rows * 2 * d), gh(rows * h),
      gh2(rows * h), gaff(d);
  if (gz != nullptr) std::memcpy(g.data(), gz + r0 * d, sizeof(float) * rows * d);
  const int64_t nb = static_cast<int64_t>(p.bounds.size()) - 1;
  for (int64_t k = f.layers - 1; k >= 0; --k) {
    const float* pw = f.pw + k * p.per_made;
    float* gk = gpw + k * p.per_made;
    const float* x = f.yin + (k * f.n + r0) * d;
    const float* s = f.s + (k * f.n + r0) * d;
    const float* sig = f.sig + (k * f.n + r0) * d;
    const int64_t* perm = f.perms + k * d;
    float* gbf = gk + p.off_bf;
    for (int64_t n = 0; n < rows; ++n) {
      const float gl = gld != nullptr ? gld[r0 + n] : 0.0f;
      for (int64_t j = 0; j < d; ++j) gaff[perm[j]] = g[n * d + j];
      for (int64_t i = 0; i < d; ++i) {
        const float gv = gaff[i];
        const float sv = s[n * d + i];
        const float ga = (gv * x[n * d + i] + gl / sv) * sig[n * d + i];
        gout[n * 2 * d + i] = ga;
        gout[n * 2 * d + d + i] = gv;
        gbf[i] += ga;
        gbf[d + i] += gv;
        gnew[n * d + i] = gv * sv;
      }
    }
    const float* hl = f.Act(k, p.blocks, r0);
    if (p.wide && g_small_kernels.load()) {
      WgradDense(gout.data(), 2 * d, 2 * d, hl, h, rows, h, gk + p.off_wf, h);
      OutBwd(gout.data(), rows, 2 * d, pw + p.off_wf, h, gh.data());
    } else {
      Gemm(true, false, 2 * d, h, rows, gout.data(), 2 * d, hl, h, 1.0f, gk + p.off_wf, h);
      Gemm(false, false, rows, h, 2 * d, gout.data(), 2 * d, pw + p.off_wf, h, 0.0f, gh.data(), h);
    }
    if (p.wide) {
      // tanh' of the top layer, then per layer the weight gradient and the
      // gradient of the layer below with its tanh' fused.
      const float* pt = f.pt + k * p.per_made_wide();
      TanhGrad(gh.data(), hl, rows, h, gh.data(),
               gk + (p.blocks > 0 ? p.OffBh(p.blocks - 1) : p.off_b0));
      for (int64_t j = p.blocks - 1; j >= 0; --j) {
        const float* hp = f.Act(k, j, r0);
        Wgrad(gh.data(), hp, rows, h, p.see_end.data(), gk + p.OffWh(j));
        BwdHiddenWide(p, gh.data(), rows, pt + p.OffWp(j), hp, gh2.data(),
                      gk + (j > 0 ? p.OffBh(j - 1) : p.off_b0));
        std::swap(gh, gh2);
      }
    }
    for (int64_t j = p.wide ? -1 : p.blocks - 1; j >= 0; --j) {
      const float* ho = f.Act(k, j + 1, r0);
      const float* hp = f.Act(k, j, r0);
      const float* w = pw + p.OffWh(j);
      float* gw = gk + p.OffWh(j);
      TanhGrad(gh.data(), ho, rows, h, gh.data(), gk + p.OffBh(j));
      for (int64_t a = 0; a < nb; ++a) {
        const int64_t ba = p.bounds[a], ea = p.bounds[a + 1];
        Gemm(true, false, ea - ba, ea, rows, gh.data() + ba, h, hp, h, 1.0f, gw + ba * h, h);
      }
      for (int64_t b = 0; b < nb; ++b) {
        const int64_t bb = p.bounds[b], eb = p.bounds[b + 1];
        // Input units of block b feed only units from bb on.
        Gemm(false, false, rows, eb - bb, h - bb, gh.data() + bb, h, w + bb * h + bb, h, 0.0f,
             gh2.data() + bb, h);
      }
      std::swap(gh, gh2);
    }
    if (!p.wide) TanhGrad(gh.data(), f.Act(k, 0, r0), rows, h, gh.data(), gk + p.off_b0);
    if (p.wide && g_small_kernels.load()) {
      WgradDense(x, d, d, gh.data(), h, rows, h, gk + p.off_w0t, h);
    } else {
      Gemm(true, false, d, h, rows, x, d, gh.data(), h, 1.0f, gk + p.off_w0t, h);
    }
    if (p.wide && d <= 16 && g_small_kernels.load()) {
      ThinNt(gh.data(), rows, h, pw + p.off_w0t, d, gnew.data(), /*accumulate=*/true);
    } else {
      Gemm(false, true, rows, d, h, gh.data(), h, pw + p.off_w0t, h, 1.0f, gnew.data(), d);
    }
    std::memcpy(g0 + (k * f.n + r0) * h, gh.data(), sizeof(float) * rows * h);
    std::swap(g, gnew);
  }
  std::memcpy(gy + r0 * d, g.data(), sizeof(float) * rows * d);
}

// Rows are cut into fixed chunks (independent of the thread count) that
// threads take in any order; every chunk writes its own gradient buffers and
// they are reduced in chunk order, so results do not depend on the number of
// threads or on scheduling.
int64_t ChunksFor(int64_t rows) {
  const int64_t per = std::max<int64_t>(1, g_chunk_rows.load());
  return std::max<int64_t>(1, (rows + per - 1) / per);
}

std::pair<int64_t, int64_t> ChunkRange(int64_t rows, int64_t chunks, int64_t c) {
  return {rows * c / chunks, rows * (c + 1) / chunks};
}

// A small pool of worker threads for the fused pass. It does not use OpenMP:
// libgomp's workers spin after every parallel region (GOMP_SPINCOUNT), which on
// a loaded two-core machine starves the main thread (a 2-thread step took 10x
// the 1-thread time). Idle workers here block on a condition variable; one
// job is one fork/join for the whole forward or backward pass.
class ChunkPool {
 public:
  static ChunkPool& Get() {
    static ChunkPool* pool = new ChunkPool();  // never destroyed: workers may outlive main
    return *pool;
  }

  // Runs fn(c) for c < chunks on up to `threads` threads (the caller included).
  void Run(int64_t chunks, int64_t threads, const std::function<void(int64_t)>& fn) {
    threads = std::min(threads, chunks);
    if (threads <= 1) {
      SingleThreadedBlas guard;
      for (int64_t c = 0; c < chunks; ++c) fn(c);
      return;
    }
    std::lock_guard<std::mutex> one_job(run_mu_);
    {
      std::lock_guard<std::mutex> lock(mu_);
      while (static_cast<int64_t>(workers_.size()) < threads - 1) {
        workers_.emplace_back([this] { WorkerLoop(); });
      }
      job_ = &fn;
      chunks_ = chunks;
      next_ = 0;
      finished_ = 0;
      wanted_ = threads - 1;
      error_ = nullptr;
      ++generation_;
    }
    wake_.notify_all();
    {
      SingleThreadedBlas guard;
      Drain(generation_);
    }
    std::unique_lock<std::mutex> lock(mu_);
    done_.wait(lock, [&] { return finished_ == chunks_; });
    job_ = nullptr;
    if (error_) std::rethrow_exception(error_);
  }

 private:
  ChunkPool() = default;

  // Takes chunks of job `generation` until none is left.
  void Drain(int64_t generation) {
    for (;;) {
      const std::function<void(int64_t)>* fn = nullptr;
      int64_t c = 0;
      {
        std::lock_guard<std::mutex> lock(mu_);
        if (generation_ != generation || next_ >= chunks_) return;
        c = next_++;
        fn = job_;
      }
      std::exception_ptr error;
      try {
        (*fn)(c);
      } catch (...) {
        error = std::current_exception();
      }
      std::lock_guard<std::mutex> lock(mu_);
      if (error && !error_) error_ = error;
      if (++finished_ == chunks_) done_.notify_all();
    }
  }

  void WorkerLoop() {
    // BLAS called from this thread stays single-threaded (OpenMP BLAS reads
    // the calling thread's nthreads ICV).
    if (Rt().omp_set_num_threads != nullptr) Rt().omp_set_num_threads(1);
    int64_t seen = 0;
    for (;;) {
      int64_t generation = 0;
      {
        std::unique_lock<std::mutex> lock(mu_);
        wake_.wait(lock, [&] { return generation_ != seen && wanted_ > 0; });
        seen = generation = generation_;
        --wanted_;
      }
      Drain(generation);
    }
  }

  std::mutex run_mu_;  // one job at a time
  std::mutex mu_;
  std::condition_variable wake_, done_;
  std::vector<std::thread> workers_;
  const std::function<void(int64_t)>* job_ = nullptr;
  int64_t chunks_ = 0, next_ = 0, finished_ = 0, wanted_ = 0, generation_ = 0;
  std::exception_ptr error_;
};

thread_local int t_scope_threads = 0;  // set by FusedThreadsScope on this thread

void RunChunks(int64_t chunks, const std::function<void(int64_t)>& fn) {
  const int threads = t_scope_threads > 0 ? t_scope_threads : at::get_num_threads();
  ChunkPool::Get().Run(chunks, threads, fn);
}

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

struct FusedFlowFunction : public torch::autograd::Function<FusedFlowFunction> {
  // params: per MADE w0, b0, (wj, bj) x blocks, wf, bf.
  // aux: context index (or an empty tensor), permutations, then per MADE the masks.
  static variable_list forward(AutogradContext* ctx, const at::Tensor& y, at::TensorList terms,
                               at::TensorList params, at::TensorList aux, int64_t mode,
                               int64_t diag_blocks, int64_t wide_kernels) {
    const int64_t n = y.size(0), d = y.size(1);
    const int64_t layers = static_cast<int64_t>(terms.size());
    const int64_t h = terms[0].size(1), nc = terms[0].size(0);
    const int64_t per = static_cast<int64_t>(params.size()) / layers;
    const int64_t blocks = per / 2 - 2;
    FlowData f;
    f.plan = MakePlan(d, h, blocks, static_cast<int>(diag_blocks), wide_kernels != 0);
    const Plan& p = f.plan;
    f.n = n;
    f.nc = nc;
    f.layers = layers;
    f.mode = static_cast<int>(mode);
    const auto fopt = y.options();
    at::Tensor packed = at::empty({layers, p.per_made}, fopt);
    at::Tensor packed_mask = at::empty({layers, p.per_made}, fopt);
    at::Tensor cs = at::empty({layers, nc, h}, fopt);
    at::Tensor perms = at::empty({layers, d}, at::TensorOptions().dtype(at::kLong));
    for (int64_t k = 0; k < layers; ++k) {
      MadeTensors m;
      const int64_t o = k * per;
      m.input_weight = params[o];
      m.input_bias = params[o + 1];
      for (int64_t j = 0; j < blocks; ++j) {
        m.hidden_weights.push_back(params[o + 2 + 2 * j]);
        m.hidden_biases.push_back(params[o + 3 + 2 * j]);
      }
      m.output_weight = params[o + 2 + 2 * blocks];
      m.output_bias = params[o + 3 + 2 * blocks];
      const int64_t mo = 1 + layers + k * (blocks + 2);
      m.input_mask = aux[mo];
      for (int64_t j = 0; j < blocks; ++j) m.hidden_masks.push_back(aux[mo + 1 + j]);
      m.output_mask = aux[mo + 1 + blocks];
      PackMade(m, p, packed[k].data_ptr<float>(), packed_mask[k].data_ptr<float>());
      const float* t = terms[k].data_ptr<float>();
      float* c = cs[k].data_ptr<float>();
      for (int64_t r = 0; r < nc; ++r) {
        for (int64_t i = 0; i < h; ++i) c[r * h + i] = t[r * h + p.sigma[i]];
      }
      const at::Tensor perm = aux[1 + k].to(at::kLong).contiguous();
      std::memcpy(perms[k].data_ptr<int64_t>(), perm.data_ptr<int64_t>(), sizeof(int64_t) * d);
    }
    at::Tensor packed_wide;
    if (p.wide) {
      packed_wide = at::empty({layers, p.per_made_wide()}, fopt);
      for (int64_t k = 0; k < layers; ++k) {
        PackWide(p, packed[k].data_ptr<float>(), packed_wide[k].data_ptr<float>());
      }
      f.pt = packed_wide.data_ptr<float>();
    }
    at::Tensor acts = at::empty({layers, blocks + 1, n, h}, fopt);
    at::Tensor yin = at::empty({layers, n, d}, fopt);
    at::Tensor s = at::empty({layers, n, d}, fopt);
    at::Tensor sig = at::empty({layers, n, d}, fopt);
    at::Tensor z = at::empty({n, d}, fopt);
    at::Tensor ld = at::empty({n}, fopt);
    at::Tensor ci = mode == 0 ? aux[0].contiguous() : at::Tensor();
    yin[0].copy_(y);
    f.ci = mode == 0 ? ci.data_ptr<int64_t>() : nullptr;
    f.perms = perms.data_ptr<int64_t>();
    f.pw = packed.data_ptr<float>();
    f.cs = cs.data_ptr<float>();
    f.acts = acts.data_ptr<float>();
    f.yin = yin.data_ptr<float>();
    f.s = s.data_ptr<float>();
    f.sig = sig.data_ptr<float>();
    f.z = z.data_ptr<float>();
    f.ld = ld.data_ptr<float>();
    if (n > 0) {
      if (layers == 0) throw std::logic_error("fused MAF: no transforms");
      const int64_t chunks = ChunksFor(n);
      RunChunks(chunks, [&](int64_t c) {
        const auto [r0, r1] = ChunkRange(n, chunks, c);
        ForwardRows(f, r0, r1);
      });
    }
    ctx->set_materialize_grads(false);
    {  // (forward runs with grad mode off; whether a node keeps this is autograd's business)
      ctx->saved_data["acts"] = acts;
      ctx->saved_data["yin"] = yin;
      ctx->saved_data["s"] = s;
      ctx->saved_data["sig"] = sig;
      ctx->saved_data["packed"] = packed;
      ctx->saved_data["packed_mask"] = packed_mask;
      ctx->saved_data["perms"] = perms;
      if (mode == 0) ctx->saved_data["ci"] = ci;
      ctx->saved_data["mode"] = mode;
      ctx->saved_data["diag_blocks"] = diag_blocks;
      ctx->saved_data["wide"] = static_cast<int64_t>(p.wide);
      if (p.wide) ctx->saved_data["packed_wide"] = packed_wide;
      ctx->saved_data["nc"] = nc;
      ctx->saved_data["params"] = static_cast<int64_t>(params.size());
      ctx->saved_data["aux"] = static_cast<int64_t>(aux.size());
    }
    return {z, ld};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const at::Tensor acts = ctx->saved_data["acts"].toTensor();
    const at::Tensor yin = ctx->saved_data["yin"].toTensor();
    const at::Tensor s = ctx->saved_data["s"].toTensor();
    const at::Tensor sig = ctx->saved_data["sig"].toTensor();
    const at::Tensor packed = ctx->saved_data["packed"].toTensor();
    const at::Tensor packed_mask = ctx->saved_data["packed_mask"].toTensor();
    const at::Tensor perms = ctx->saved_data["perms"].toTensor();
    const int64_t mode = ctx->saved_data["mode"].toInt();
    const int64_t diag_blocks = ctx->saved_data["diag_blocks"].toInt();
    const int64_t nc = ctx->saved_data["nc"].toInt();
    const int64_t n_params = ctx->saved_data["params"].toInt();
    const int64_t n_aux = ctx->saved_data["aux"].toInt();
    at::Tensor ci = mode == 0 ? ctx->saved_data["ci"].toTensor() : at::Tensor();
    const int64_t layers = acts.size(0), blocks = acts.size(1) - 1, n = acts.size(2),
                  h = acts.size(3), d = yin.size(2);
    FlowData f;
    const bool wide = ctx->saved_data["wide"].toInt() != 0;
    f.plan = MakePlan(d, h, blocks, static_cast<int>(diag_blocks), wide);
    const Plan& p = f.plan;
    if (p.wide != wide) throw std::logic_error("fused MAF: kernel choice changed between passes");
    at::Tensor packed_wide = wide ? ctx->saved_data["packed_wide"].toTensor() : at::Tensor();
    if (wide) f.pt = packed_wide.data_ptr<float>();
    f.n = n;
    f.nc = nc;
    f.layers = layers;
    f.mode = static_cast<int>(mode);
    f.ci = mode == 0 ? ci.data_ptr<int64_t>() : nullptr;
    f.perms = perms.data_ptr<int64_t>();
    f.pw = packed.data_ptr<float>();
    f.acts = acts.data_ptr<float>();
    f.yin = yin.data_ptr<float>();
    f.s = s.data_ptr<float>();
    f.sig = sig.data_ptr<float>();

    const at::Tensor gz = grads[0].defined() ? grads[0].contiguous() : at::Tensor();
    const at::Tensor gld = grads[1].defined() ? grads[1].contiguous() : at::Tensor();
    const auto fopt = acts.options();
    const int64_t chunks = ChunksFor(n);
    at::Tensor gpw = at::empty({chunks, layers, p.per_made}, fopt);
    at::Tensor g0 = at::empty({layers, n, h}, fopt);  // layer-0 pre-activation gradients per row
    at::Tensor gy = at::empty({n, d}, fopt);
    float* gpw_ptr = gpw.data_ptr<float>();
    float* g0_ptr = g0.data_ptr<float>();
    if (n > 0) {
      const float* gz_ptr = gz.defined() ? gz.data_ptr<float>() : nullptr;
      const float* gld_ptr = gld.defined() ? gld.data_ptr<float>() : nullptr;
      float* gy_ptr = gy.data_ptr<float>();
      RunChunks(chunks, [&](int64_t c) {
        const auto [r0, r1] = ChunkRange(n, chunks, c);
        float* gk = gpw_ptr + c * layers * p.per_made;
        std::fill(gk, gk + layers * p.per_made, 0.0f);
        BackwardRows(f, r0, r1, gz_ptr, gld_ptr, gk, g0_ptr, gy_ptr);
      });
    } else {
      std::fill(gpw_ptr, gpw_ptr + layers * p.per_made, 0.0f);
    }
    // Chunk-order reduction, then the masks (d(W . M)/dW = M). Plain loops:
    // ATen would start an OpenMP region for tensors this size.
    const int64_t total = layers * p.per_made;
    const float* pmask = packed_mask.data_ptr<float>();
    for (int64_t c = 1; c < chunks; ++c) {
      const float* src = gpw_ptr + c * total;
      for (int64_t i = 0; i < total; ++i) gpw_ptr[i] += src[i];
    }
    for (int64_t i = 0; i < total; ++i) gpw_ptr[i] *= pmask[i];
    const float* gws = gpw_ptr;
    // Context-term gradients: rows scattered to their context in row order.
    at::Tensor gc_sorted = at::empty({layers, nc, h}, fopt);
    float* gcsp = gc_sorted.data_ptr<float>();
    std::fill(gcsp, gcsp + layers * nc * h, 0.0f);
    for (int64_t k = 0; k < layers; ++k) {
      float* gc = gcsp + k * nc * h;
      const float* src = g0_ptr + k * n * h;
      for (int64_t r = 0; r < n; ++r) {
        const int64_t c = mode == 0 ? f.ci[r] : (mode == 1 ? r : 0);
        float* dst = gc + c * h;
        const float* row = src + r * h;
        for (int64_t i = 0; i < h; ++i) dst[i] += row[i];
      }
    }

    variable_list out;
    out.reserve(1 + layers + n_params + n_aux + 3);
    out.push_back(gy);
    for (int64_t k = 0; k < layers; ++k) {
      at::Tensor gc = at::empty({nc, h}, fopt);
      float* dst = gc.data_ptr<float>();
      const float* src = gcsp + k * nc * h;
      for (int64_t r = 0; r < nc; ++r) {
        for (int64_t i = 0; i < h; ++i) dst[r * h + p.sigma[i]] = src[r * h + i];
      }
      out.push_back(gc);
    }
    for (int64_t k = 0; k < layers; ++k) {
      const float* g = gws + k * p.per_made;
      at::Tensor gw0 = at::empty({h, d}, fopt), gb0 = at::empty({h}, fopt);
      float* w0 = gw0.data_ptr<float>();
      float* b0 = gb0.data_ptr<float>();
      for (int64_t i = 0; i < h; ++i) {
        const int64_t u = p.sigma[i];
        for (int64_t j = 0; j < d; ++j) w0[u * d + j] = g[p.off_w0t + j * h + i];
        b0[u] = g[p.off_b0 + i];
      }
      out.push_back(gw0);
      out.push_back(gb0);
      for (int64_t j = 0; j < blocks; ++j) {
        at::Tensor gw = at::empty({h, h}, fopt), gb = at::empty({h}, fopt);
        float* w = gw.data_ptr<float>();
        float* b = gb.data_ptr<float>();
        const float* src = g + p.OffWh(j);
        for (int64_t i = 0; i < h; ++i) {
          const int64_t u = p.sigma[i];
          for (int64_t l = 0; l < h; ++l) w[u * h + p.sigma[l]] = src[i * h + l];
          b[u] = g[p.OffBh(j) + i];
        }
        out.push_back(gw);
        out.push_back(gb);
      }
      at::Tensor gwf = at::empty({2 * d, h}, fopt);
      float* wf = gwf.data_ptr<float>();
      for (int64_t r = 0; r < 2 * d; ++r) {
        for (int64_t l = 0; l < h; ++l) wf[r * h + p.sigma[l]] = g[p.off_wf + r * h + l];
      }
      out.push_back(gwf);
      out.push_back(at::from_blob(const_cast<float*>(g + p.off_bf), {2 * d}, fopt).clone());
    }
    for (int64_t i = 0; i < n_aux + 3; ++i) out.emplace_back();
    return out;
  }
};

bool IsCpuFloat(const at::Tensor& t) {
  return t.defined() && t.device().is_cpu() && t.scalar_type() == at::kFloat && t.is_contiguous() &&
         t.layout() == at::kStrided;
}

}  // namespace

namespace detail {
void SetFusedFlowEnabled(bool enabled) { g_fused_enabled = enabled; }
bool FusedFlowEnabled() { return g_fused_enabled; }
void SetFusedHiddenBlocks(int blocks) { g_hidden_blocks = std::max(1, blocks); }
int FusedHiddenBlocks() { return g_hidden_blocks; }
void SetFusedChunkRows(int64_t rows) { g_chunk_rows = std::max<int64_t>(1, rows); }
int64_t FusedChunkRows() { return g_chunk_rows; }
bool FusedFlowUsesBlas() { return Rt().sgemm != nullptr; }
void SetFusedWideKernels(bool enabled) { g_kernels = enabled ? 1 : 0; }
void SetFusedSmallKernels(bool enabled) { g_small_kernels = enabled; }
bool FusedSmallKernels() { return g_small_kernels; }
bool WideTanhKernel(const float* x, float* y, int64_t n) {
  if (!kUseAvx512) return false;
  TanhWideDispatch(x, y, n);
  return true;
}
bool FusedWideKernels() { return Avx512Usable(); }
}  // namespace detail

FusedThreadsScope::FusedThreadsScope(int threads) {
  const Runtime& rt = Rt();
  saved_scope_threads_ = t_scope_threads;
  const int current = t_scope_threads > 0 ? t_scope_threads : at::get_num_threads();
  t_scope_threads = threads > 0 ? threads : current;
  if (rt.omp_get_max_threads != nullptr && rt.omp_set_num_threads != nullptr) {
    saved_omp_threads_ = rt.omp_get_max_threads();
    if (saved_omp_threads_ > 1) rt.omp_set_num_threads(1);
  }
}

FusedThreadsScope::~FusedThreadsScope() {
  if (saved_omp_threads_ > 1) Rt().omp_set_num_threads(saved_omp_threads_);
  t_scope_threads = saved_scope_threads_;
}

bool FusedFlowApplicable(const at::Tensor& y, const std::vector<at::Tensor>& context_terms,
                         const std::vector<MadeTensors>& mades) {
  if (!g_fused_enabled || mades.empty() || context_terms.size() != mades.size()) return false;
  if (!IsCpuFloat(y) || y.dim() != 2) return false;
  for (const auto& t : context_terms) {
    if (!IsCpuFloat(t) || t.dim() != 2) return false;
  }
  for (const auto& m : mades) {
    for (const at::Tensor* t : {&m.input_weight, &m.input_bias, &m.output_weight, &m.output_bias,
                                &m.input_mask, &m.output_mask}) {
      if (!IsCpuFloat(*t)) return false;
    }
    for (const auto& t : m.hidden_weights) if (!IsCpuFloat(t)) return false;
    for (const auto& t : m.hidden_biases) if (!IsCpuFloat(t)) return false;
    for (const auto& t : m.hidden_masks) if (!IsCpuFloat(t)) return false;
  }
  return true;
}

std::pair<at::Tensor, at::Tensor> FusedFlowForward(const at::Tensor& y,
                                                   const std::vector<at::Tensor>& context_terms,
                                                   const at::Tensor& context_index,
                                                   const std::vector<MadeTensors>& mades,
                                                   const std::vector<at::Tensor>& permutations) {
  const int64_t n = y.size(0);
  const int64_t nc = context_terms.at(0).size(0);
  int64_t mode = 0;
  if (!context_index.defined()) {
    if (nc == n) {
      mode = 1;
    } else if (nc == 1) {
      mode = 2;
    } else {
      throw std::invalid_argument("fused MAF: context terms must have 1 or N rows");
    }
  }
  std::vector<at::Tensor> params, aux;
  for (const auto& m : mades) {
    params.push_back(m.input_weight);
    params.push_back(m.input_bias);
    for (size_t j = 0; j < m.hidden_weights.size(); ++j) {
      params.push_back(m.hidden_weights[j]);
      params.push_back(m.hidden_biases[j]);
    }
    params.push_back(m.output_weight);
    params.push_back(m.output_bias);
  }
  aux.push_back(mode == 0 ? context_index.to(at::kLong).contiguous()
                          : at::empty({0}, at::TensorOptions().dtype(at::kLong)));
  for (const auto& perm : permutations) aux.push_back(perm);
  for (const auto& m : mades) {
    aux.push_back(m.input_mask);
    for (const auto& mk : m.hidden_masks) aux.push_back(mk);
    aux.push_back(m.output_mask);
  }
  std::vector<at::Tensor> terms;
  for (const auto& t : context_terms) terms.push_back(t.contiguous());
  variable_list out = FusedFlowFunction::apply(y.contiguous(), at::TensorList(terms),
                                               at::TensorList(params), at::TensorList(aux), mode,
                                               static_cast<int64_t>(g_hidden_blocks.load()),
                                               static_cast<int64_t>(g_kernels.load()));
  return {out[0], out[1]};
}

std::pair<at::Tensor, at::Tensor> FusedMadeScaleShift(const at::Tensor& x,
                                                      const at::Tensor& context_term,
                                                      const MadeTensors& made) {
  at::NoGradGuard no_grad;
  const int64_t n = x.size(0), d = x.size(1), h = context_term.size(1);
  const int64_t blocks = static_cast<int64_t>(made.hidden_weights.size());
  const Plan p = MakePlan(d, h, blocks, g_hidden_blocks.load(), g_kernels.load() != 0);
  const auto fopt = x.options();
  at::Tensor packed = at::empty({p.per_made}, fopt);
  at::Tensor packed_mask = at::empty({p.per_made}, fopt);
  PackMade(made, p, packed.data_ptr<float>(), packed_mask.data_ptr<float>());
  at::Tensor packed_wide;
  if (p.wide) {
    packed_wide = at::empty({p.per_made_wide()}, fopt);
    PackWide(p, packed.data_ptr<float>(), packed_wide.data_ptr<float>());
  }
  const float* pt = p.wide ? packed_wide.data_ptr<float>() : nullptr;
  const at::Tensor term = context_term.contiguous();
  const int64_t nc = term.size(0);
  if (nc != 1 && nc != n) throw std::invalid_argument("fused MADE: context term must have 1 or N rows");
  at::Tensor cs = at::empty({nc, h}, fopt);
  {
    const float* t = term.data_ptr<float>();
    float* c = cs.data_ptr<float>();
    for (int64_t r = 0; r < nc; ++r) {
      for (int64_t i = 0; i < h; ++i) c[r * h + i] = t[r * h + p.sigma[i]];
    }
  }
  const int mode = nc == n ? 1 : 2;
  const at::Tensor xc = x.contiguous();
  at::Tensor out = at::empty({n, 2 * d}, fopt);
  const float* xp = xc.data_ptr<float>();
  const float* pw = packed.data_ptr<float>();
  const float* csp = cs.data_ptr<float>();
  float* op = out.data_ptr<float>();
  // Blocks of rows small enough that the activations stay in cache.
  constexpr int64_t kRowBlock = 256;
  const int64_t chunks = ChunksFor(n);
  RunChunks(chunks, [&](int64_t c) {
    const auto [r0, r1] = ChunkRange(n, chunks, c);
    std::vector<float> buf(2 * kRowBlock * h);
    std::vector<float*> hs(blocks + 1);
    for (int64_t j = 0; j <= blocks; ++j) hs[j] = buf.data() + (j % 2) * kRowBlock * h;
    for (int64_t b = r0; b < r1; b += kRowBlock) {
      const int64_t rows = std::min(kRowBlock, r1 - b);
      MadeRows(p, pw, pt, csp, mode, nullptr, b, xp + b * d, rows, hs.data(), op + b * 2 * d);
      const float* bf = pw + p.off_bf;
      for (int64_t r = b; r < b + rows; ++r) {
        for (int64_t i = 0; i < 2 * d; ++i) op[r * 2 * d + i] += bf[i];
      }
    }
  });
  return {out.narrow(1, 0, d), out.narrow(1, d, d)};
}

}  // namespace ivpost::flows
