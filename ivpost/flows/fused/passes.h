// Internal: the row passes of the fused MAF pass. Each runs one block of rows
// through all MADEs on the calling thread (chunks.h spreads the blocks over
// threads); results depend only on the rows given, never on the thread.
#pragma once

#include <cstdint>

#include "ivpost/flows/fused/kernels.h"
#include "ivpost/flows/fused/plan.h"

namespace ivpost::flows::fused {

/// One pass of the fused flow over N rows: the plan, the packed parameters
/// and every buffer the forward fills and the backward reads (not owned; the
/// autograd node holds the tensors).
struct FlowData {
  Plan plan;
  int64_t n = 0, nc = 0, layers = 0;
  ContextRows context_rows = ContextRows::kIndexed;
  const int64_t* ci = nullptr;     // [N] context index (kIndexed only)
  const int64_t* perms = nullptr;  // [L, D]
  const float* pw = nullptr;       // [L, packed.Size()] packed masked weights
  const float* pt = nullptr;       // [L, wide_pack.Size()] wide-kernel weight packs (if wide)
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

/// One MADE over rows r0..r0+rows-1: hidden activations hs[0..blocks] (each
/// [rows, H], row stride H) and the output before its bias, out [rows, 2D],
/// for inputs x [rows, D]. pw: the MADE's packed weights; pt: its wide packs
/// (p.wide only); ctx [Nc, H]: sorted context terms.
void MadeRows(const Plan& p, const float* pw, const float* pt, const float* ctx,
              ContextRows ctx_rows, const int64_t* ci, int64_t r0, const float* x, int64_t rows,
              float* const* hs, float* out);

/// Forward of rows [r0, r1) through all MADEs: fills f.acts, f.yin (from the
/// second MADE on; the first is the caller's), f.s, f.sig, f.z and f.ld.
void ForwardRows(const FlowData& f, int64_t r0, int64_t r1);

/// Gradients for rows [r0, r1) given gz [N, D] and gld [N] (either may be
/// null: zero): weight gradients accumulate into this chunk's gpw
/// [L, packed.Size()] (zeroed by the caller); the rows of g0 [L, N, H]
/// (layer-0 pre-activation gradients, for the context terms) and gy [N, D]
/// are written.
void BackwardRows(const FlowData& f, int64_t r0, int64_t r1, const float* gz, const float* gld,
                  float* gpw, float* g0, float* gy);

}  // namespace ivpost::flows::fused
