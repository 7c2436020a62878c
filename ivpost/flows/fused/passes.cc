// The row passes of the fused MAF pass (passes.h): forward and hand-written
// backward of all MADEs over one block of rows, with the GEMMs by BLAS
// (blas.h) or the AVX-512 kernels, the elementwise work by kernels.h.
//
// Compiled with -O3 -fno-math-errno and without the precompiled header
// (ivpost/CMakeLists.txt), as before the split, for the same code.
#include "ivpost/flows/fused/passes.h"

#include <algorithm>
#include <cstring>
#include <utility>
#include <vector>

#include "ivpost/flows/fused/blas.h"
#include "ivpost/flows/fused/settings.h"

namespace ivpost::flows::fused {

void MadeRows(const Plan& p, const float* pw, const float* pt, const float* ctx,
              ContextRows ctx_rows, const int64_t* ci, int64_t r0, const float* x, int64_t rows,
              float* const* hs, float* out) {
  const int64_t d = p.d, h = p.h;
  Layer0(x, rows, d, h, pw + p.packed.InputWeight(), pw + p.packed.InputBias(), ctx, ctx_rows, ci,
         r0, hs[0]);
  const int64_t nb = static_cast<int64_t>(p.bounds.size()) - 1;
  for (int64_t j = 0; j < p.blocks; ++j) {
    if (p.wide) {
      FwdHiddenWide(p, hs[j], rows, pt + p.wide_pack.Transposed(j), pw + p.packed.HiddenBias(j),
                    hs[j + 1]);
      continue;
    }
    const float* w = pw + p.packed.HiddenWeight(j);
    const float* hp = hs[j];
    float* ho = hs[j + 1];
    for (int64_t a = 0; a < nb; ++a) {
      const int64_t ba = p.bounds[a], ea = p.bounds[a + 1];
      // Units of block a see only units before ea (block lower-triangular).
      Gemm(false, true, rows, ea - ba, ea, hp, h, w + ba * h, h, 0.0f, ho + ba, h);
    }
    BiasTanh(ho, rows, h, pw + p.packed.HiddenBias(j));
  }
  if (p.wide && 2 * d <= 16 && g_small_kernels.load()) {
    ThinNt(hs[p.blocks], rows, h, pw + p.packed.OutputWeight(), 2 * d, out, /*accumulate=*/false);
  } else {
    Gemm(false, true, rows, 2 * d, h, hs[p.blocks], h, pw + p.packed.OutputWeight(), h, 0.0f, out,
         2 * d);
  }
}

void ForwardRows(const FlowData& f, int64_t r0, int64_t r1) {
  const Plan& p = f.plan;
  const int64_t d = p.d, h = p.h, rows = r1 - r0;
  if (rows <= 0) return;
  std::vector<float> out(rows * 2 * d), a(rows * d), log_s(rows * d), yaff(d);
  std::vector<float*> hs(p.blocks + 1);
  for (int64_t k = 0; k < f.layers; ++k) {
    for (int64_t j = 0; j <= p.blocks; ++j) hs[j] = f.Act(k, j, r0);
    const float* pw = f.pw + k * p.packed.Size();
    const float* x = f.yin + (k * f.n + r0) * d;
    const float* pt = p.wide ? f.pt + k * p.wide_pack.Size() : nullptr;
    MadeRows(p, pw, pt, f.cs + k * f.nc * h, f.context_rows, f.ci, r0, x, rows, hs.data(),
             out.data());
    const float* bf = pw + p.packed.OutputBias();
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
    const float* pw = f.pw + k * p.packed.Size();
    float* gk = gpw + k * p.packed.Size();
    const float* x = f.yin + (k * f.n + r0) * d;
    const float* s = f.s + (k * f.n + r0) * d;
    const float* sig = f.sig + (k * f.n + r0) * d;
    const int64_t* perm = f.perms + k * d;
    float* gbf = gk + p.packed.OutputBias();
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
      WgradDense(gout.data(), 2 * d, 2 * d, hl, h, rows, h, gk + p.packed.OutputWeight(), h);
      OutBwd(gout.data(), rows, 2 * d, pw + p.packed.OutputWeight(), h, gh.data());
    } else {
      Gemm(true, false, 2 * d, h, rows, gout.data(), 2 * d, hl, h, 1.0f,
           gk + p.packed.OutputWeight(), h);
      Gemm(false, false, rows, h, 2 * d, gout.data(), 2 * d, pw + p.packed.OutputWeight(), h, 0.0f,
           gh.data(), h);
    }
    if (p.wide) {
      // tanh' of the top layer, then per layer the weight gradient and the
      // gradient of the layer below with its tanh' fused.
      const float* pt = f.pt + k * p.wide_pack.Size();
      TanhGrad(gh.data(), hl, rows, h, gh.data(),
               gk + (p.blocks > 0 ? p.packed.HiddenBias(p.blocks - 1) : p.packed.InputBias()));
      for (int64_t j = p.blocks - 1; j >= 0; --j) {
        const float* hp = f.Act(k, j, r0);
        Wgrad(gh.data(), hp, rows, h, p.see_end.data(), gk + p.packed.HiddenWeight(j));
        BwdHiddenWide(p, gh.data(), rows, pt + p.wide_pack.Padded(j), hp, gh2.data(),
                      gk + (j > 0 ? p.packed.HiddenBias(j - 1) : p.packed.InputBias()));
        std::swap(gh, gh2);
      }
    }
    for (int64_t j = p.wide ? -1 : p.blocks - 1; j >= 0; --j) {
      const float* ho = f.Act(k, j + 1, r0);
      const float* hp = f.Act(k, j, r0);
      const float* w = pw + p.packed.HiddenWeight(j);
      float* gw = gk + p.packed.HiddenWeight(j);
      TanhGrad(gh.data(), ho, rows, h, gh.data(), gk + p.packed.HiddenBias(j));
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
    if (!p.wide)
      TanhGrad(gh.data(), f.Act(k, 0, r0), rows, h, gh.data(), gk + p.packed.InputBias());
    if (p.wide && g_small_kernels.load()) {
      WgradDense(x, d, d, gh.data(), h, rows, h, gk + p.packed.InputWeight(), h);
    } else {
      Gemm(true, false, d, h, rows, x, d, gh.data(), h, 1.0f, gk + p.packed.InputWeight(), h);
    }
    if (p.wide && d <= 16 && g_small_kernels.load()) {
      ThinNt(gh.data(), rows, h, pw + p.packed.InputWeight(), d, gnew.data(), /*accumulate=*/true);
    } else {
      Gemm(false, true, rows, d, h, gh.data(), h, pw + p.packed.InputWeight(), h, 1.0f, gnew.data(),
           d);
    }
    std::memcpy(g0 + (k * f.n + r0) * h, gh.data(), sizeof(float) * rows * h);
    std::swap(g, gnew);
  }
  std::memcpy(gy + r0 * d, g.data(), sizeof(float) * rows * d);
}

}  // namespace ivpost::flows::fused
