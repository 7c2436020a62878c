// The public entry points of the fused MAF pass (fused_flow.h). The pass
// itself lives in fused/: the BLAS lookup (blas), the plan and packing
// (plan), the kernels per instruction set (kernels_avx2, kernels_avx512), the
// row passes (passes), the chunks on a worker pool (chunks) and the autograd
// node (autograd); settings.h holds the switches of flows::detail.
#include "ivpost/flows/fused_flow.h"

#include <ATen/core/grad_mode.h>

#include <algorithm>
#include <stdexcept>

#include "ivpost/flows/fused/autograd.h"
#include "ivpost/flows/fused/chunks.h"
#include "ivpost/flows/fused/kernels.h"
#include "ivpost/flows/fused/passes.h"
#include "ivpost/flows/fused/plan.h"
#include "ivpost/flows/fused/settings.h"

namespace ivpost::flows {
namespace {

bool IsCpuFloat(const at::Tensor& t) {
  return t.defined() && t.device().is_cpu() && t.scalar_type() == at::kFloat && t.is_contiguous() &&
         t.layout() == at::kStrided;
}

}  // namespace

namespace detail {
void SetFusedFlowEnabled(bool enabled) { fused::g_enabled = enabled; }
bool FusedFlowEnabled() { return fused::g_enabled; }
void SetFusedHiddenBlocks(int blocks) { fused::g_hidden_blocks = std::max(1, blocks); }
int FusedHiddenBlocks() { return fused::g_hidden_blocks; }
void SetFusedSmallKernels(bool enabled) { fused::g_small_kernels = enabled; }
bool FusedSmallKernels() { return fused::g_small_kernels; }
}  // namespace detail

bool FusedFlowApplicable(const at::Tensor& y, const std::vector<at::Tensor>& context_terms,
                         const std::vector<MadeTensors>& mades) {
  if (!fused::g_enabled || mades.empty() || context_terms.size() != mades.size()) return false;
  if (!IsCpuFloat(y) || y.dim() != 2) return false;
  for (const auto& t : context_terms) {
    if (!IsCpuFloat(t) || t.dim() != 2) return false;
  }
  for (const auto& m : mades) {
    for (const at::Tensor* t : {&m.input_weight, &m.input_bias, &m.output_weight, &m.output_bias,
                                &m.input_mask, &m.output_mask}) {
      if (!IsCpuFloat(*t)) return false;
    }
    for (const auto& t : m.hidden_weights)
      if (!IsCpuFloat(t)) return false;
    for (const auto& t : m.hidden_biases)
      if (!IsCpuFloat(t)) return false;
    for (const auto& t : m.hidden_masks)
      if (!IsCpuFloat(t)) return false;
  }
  return true;
}

std::pair<at::Tensor, at::Tensor> FusedFlowForward(const at::Tensor& y,
                                                   const std::vector<at::Tensor>& context_terms,
                                                   const at::Tensor& context_index,
                                                   const std::vector<MadeTensors>& mades,
                                                   const std::vector<at::Tensor>& permutations) {
  using fused::ContextRows;
  const int64_t n = y.size(0);
  const int64_t nc = context_terms.at(0).size(0);
  ContextRows context_rows = ContextRows::kIndexed;
  if (!context_index.defined()) {
    if (nc == n) {
      context_rows = ContextRows::kPerRow;
    } else if (nc == 1) {
      context_rows = ContextRows::kBroadcast;
    } else {
      throw std::invalid_argument("fused MAF: context terms must have 1 or N rows");
    }
  }
  std::vector<at::Tensor> params, aux;
  fused::FlattenMades(mades, permutations, context_index, &params, &aux);
  std::vector<at::Tensor> terms;
  for (const auto& t : context_terms) terms.push_back(t.contiguous());
  return fused::ApplyFusedFlow(y.contiguous(), terms, params, aux, context_rows,
                               fused::g_hidden_blocks.load(), fused::g_wide_kernels.load());
}

std::pair<at::Tensor, at::Tensor> FusedMadeScaleShift(const at::Tensor& x,
                                                      const at::Tensor& context_term,
                                                      const MadeTensors& made) {
  using namespace fused;  // NOLINT: the internals of this pass
  at::NoGradGuard no_grad;
  const int64_t n = x.size(0), d = x.size(1), h = context_term.size(1);
  const int64_t blocks = static_cast<int64_t>(made.hidden_weights.size());
  const Plan p = MakePlan(d, h, blocks, g_hidden_blocks.load(), g_wide_kernels.load());
  const auto fopt = x.options();
  at::Tensor packed = at::empty({p.packed.Size()}, fopt);
  at::Tensor packed_mask = at::empty({p.packed.Size()}, fopt);
  PackMade(made, p, packed.data_ptr<float>(), packed_mask.data_ptr<float>());
  at::Tensor packed_wide;
  if (p.wide) {
    packed_wide = at::empty({p.wide_pack.Size()}, fopt);
    PackWide(p, packed.data_ptr<float>(), packed_wide.data_ptr<float>());
  }
  const float* pt = p.wide ? packed_wide.data_ptr<float>() : nullptr;
  const at::Tensor term = context_term.contiguous();
  const int64_t nc = term.size(0);
  if (nc != 1 && nc != n)
    throw std::invalid_argument("fused MADE: context term must have 1 or N rows");
  at::Tensor cs = at::empty({nc, h}, fopt);
  SortUnits(p, term.data_ptr<float>(), nc, cs.data_ptr<float>());
  const ContextRows context_rows = nc == n ? ContextRows::kPerRow : ContextRows::kBroadcast;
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
      MadeRows(p, pw, pt, csp, context_rows, nullptr, b, xp + b * d, rows, hs.data(),
               op + b * 2 * d);
      const float* bf = pw + p.packed.OutputBias();
      for (int64_t r = b; r < b + rows; ++r) {
        for (int64_t i = 0; i < 2 * d; ++i) op[r * 2 * d + i] += bf[i];
      }
    }
  });
  return {out.narrow(1, 0, d), out.narrow(1, d, d)};
}

}  // namespace ivpost::flows
