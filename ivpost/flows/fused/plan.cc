#include "ivpost/flows/fused/plan.h"

#include <algorithm>
#include <cmath>
#include <numeric>

#include "ivpost/flows/fused/kernels.h"
#include "ivpost/flows/fused_flow.h"

namespace ivpost::flows::fused {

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
  p.packed = PackedLayout{d, h, blocks};
  p.wide_pack = WidePackLayout{h, p.hp, blocks};
  return p;
}

void PackMade(const MadeTensors& m, const Plan& p, float* w, float* mask) {
  const int64_t d = p.d, h = p.h;
  const PackedLayout& pk = p.packed;
  const float* w0 = m.input_weight.data_ptr<float>();
  const float* m0 = m.input_mask.data_ptr<float>();
  const float* b0 = m.input_bias.data_ptr<float>();
  for (int64_t i = 0; i < h; ++i) {
    const int64_t u = p.sigma[i];
    for (int64_t j = 0; j < d; ++j) {
      mask[pk.InputWeight() + j * h + i] = m0[u * d + j];
      w[pk.InputWeight() + j * h + i] = w0[u * d + j] * m0[u * d + j];
    }
    w[pk.InputBias() + i] = b0[u];
    mask[pk.InputBias() + i] = 1.0f;
  }
  for (int64_t k = 0; k < p.blocks; ++k) {
    const float* wk = m.hidden_weights[k].data_ptr<float>();
    const float* mk = m.hidden_masks[k].data_ptr<float>();
    const float* bk = m.hidden_biases[k].data_ptr<float>();
    float* ow = w + pk.HiddenWeight(k);
    float* om = mask + pk.HiddenWeight(k);
    for (int64_t i = 0; i < h; ++i) {
      const int64_t u = p.sigma[i];
      for (int64_t l = 0; l < h; ++l) {
        const int64_t v = p.sigma[l];
        om[i * h + l] = mk[u * h + v];
        ow[i * h + l] = wk[u * h + v] * mk[u * h + v];
      }
      w[pk.HiddenBias(k) + i] = bk[u];
      mask[pk.HiddenBias(k) + i] = 1.0f;
    }
  }
  const float* wf = m.output_weight.data_ptr<float>();
  const float* mf = m.output_mask.data_ptr<float>();
  const float* bf = m.output_bias.data_ptr<float>();
  for (int64_t r = 0; r < 2 * d; ++r) {
    for (int64_t l = 0; l < h; ++l) {
      const int64_t v = p.sigma[l];
      mask[pk.OutputWeight() + r * h + l] = mf[r * h + v];
      w[pk.OutputWeight() + r * h + l] = wf[r * h + v] * mf[r * h + v];
    }
    w[pk.OutputBias() + r] = bf[r];
    mask[pk.OutputBias() + r] = 1.0f;
  }
}

void PackWide(const Plan& p, const float* pw, float* pt) {
  const int64_t h = p.h, hp = p.hp;
  std::fill(pt, pt + p.wide_pack.Size(), 0.0f);
  for (int64_t j = 0; j < p.blocks; ++j) {
    const float* w = pw + p.packed.HiddenWeight(j);
    float* wt = pt + p.wide_pack.Transposed(j);
    float* wpad = pt + p.wide_pack.Padded(j);
    for (int64_t i = 0; i < h; ++i) {
      for (int64_t l = 0; l < h; ++l) {
        wt[l * hp + i] = w[i * h + l];
        wpad[i * hp + l] = w[i * h + l];
      }
    }
  }
}

void SortUnits(const Plan& p, const float* t, int64_t rows, float* c) {
  const int64_t h = p.h;
  for (int64_t r = 0; r < rows; ++r) {
    for (int64_t i = 0; i < h; ++i) c[r * h + i] = t[r * h + p.sigma[i]];
  }
}

}  // namespace ivpost::flows::fused
