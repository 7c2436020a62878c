// Internal: the plan of the fused MAF pass (hidden units in order of degree,
// diagonal blocks, the AVX-512 kernels' extents) and the packing of one MADE's
// masked weights into the layout the row passes read.
#pragma once

#include <cstdint>
#include <vector>

namespace ivpost::flows {
struct MadeTensors;  // fused_flow.h
}  // namespace ivpost::flows

namespace ivpost::flows::fused {

/// Where one MADE's parameters lie in its packed block of floats (PackMade),
/// all in sorted-unit order: the input weight transposed [D, H] and its bias
/// [H], per hidden layer j its weight [H, H] ([out, in]) and bias [H], then the
/// output weight [2D, H] and bias [2D] (D scales, then D shifts). The
/// gradients of the backward use the same layout.
struct PackedLayout {
  int64_t d = 0, h = 0, blocks = 0;  // blocks: hidden layers after the first
  /// Offsets in floats.
  int64_t InputWeight() const { return 0; }
  int64_t InputBias() const { return d * h; }
  int64_t HiddenWeight(int64_t j) const { return InputBias() + h + j * (h * h + h); }
  int64_t HiddenBias(int64_t j) const { return HiddenWeight(j) + h * h; }
  int64_t OutputWeight() const { return HiddenWeight(blocks); }
  int64_t OutputBias() const { return OutputWeight() + 2 * d * h; }
  /// Floats per MADE.
  int64_t Size() const { return OutputBias() + 2 * d; }
};

/// The AVX-512 kernels' weight packs of one MADE (PackWide): per hidden layer
/// j the weight transposed [H, hp] (forward) and padded [H, hp] (backward),
/// hp = 16 * groups.
struct WidePackLayout {
  int64_t h = 0, hp = 0, blocks = 0;
  int64_t Transposed(int64_t j) const { return j * 2 * h * hp; }
  int64_t Padded(int64_t j) const { return Transposed(j) + h * hp; }
  int64_t Size() const { return blocks * 2 * h * hp; }
};

struct Plan {
  int64_t d = 0, h = 0, blocks = 0;  // blocks: hidden layers after the first
  std::vector<int64_t> sigma;        // sorted position -> original hidden unit
  std::vector<int64_t> bounds;       // diagonal block boundaries, 0 = b0 < ... < h
  PackedLayout packed;
  // AVX-512 hidden-layer kernels (h <= 64): 16-unit groups, and per group the
  // extent of the lower-triangular structure at unit granularity.
  bool wide = false;
  int groups = 0;
  int64_t hp = 0;                       // 16 * groups, row stride of the kernels' weight packs
  int64_t kext[4] = {0, 0, 0, 0};       // forward: group g reads input positions < kext[g]
  int64_t sstart[5] = {0, 0, 0, 0, 0};  // backward: group g is fed by units >= sstart[g]
  std::vector<int64_t> see_end;         // unit at sorted position i reads positions < see_end[i]
  WidePackLayout wide_pack;             // meaningful when wide
};

/// The plan for D inputs, H hidden units and `blocks` hidden layers after the
/// first, with at most max_diag_blocks diagonal blocks per GEMM; `wide` asks
/// for the AVX-512 kernels (taken only where H <= 64 and they are usable).
Plan MakePlan(int64_t d, int64_t h, int64_t blocks, int max_diag_blocks, bool wide);

/// Packs one MADE's masked weights in sorted-unit order into w
/// [plan.packed.Size()], and the masks in the same layout into mask (biases
/// get mask 1).
void PackMade(const MadeTensors& m, const Plan& p, float* w, float* mask);

/// The wide kernels' weight packs pt [plan.wide_pack.Size()] from the packed
/// sorted masked weights pw.
void PackWide(const Plan& p, const float* pw, float* pt);

/// c[r, i] = t[r, sigma[i]] for rows r < rows: context terms [rows, H] in
/// sorted-unit order.
void SortUnits(const Plan& p, const float* t, int64_t rows, float* c);

}  // namespace ivpost::flows::fused
