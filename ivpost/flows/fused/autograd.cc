// The autograd node of the fused MAF pass (autograd.h): packs the MADEs
// (plan.h), runs the row passes over chunks of rows, and turns the packed
// gradients back into MadeTensors' layout.
#include "ivpost/flows/fused/autograd.h"

#include <torch/csrc/autograd/custom_function.h>

#include <algorithm>
#include <cstring>
#include <stdexcept>

#include "ivpost/flows/fused/chunks.h"
#include "ivpost/flows/fused/passes.h"
#include "ivpost/flows/fused/plan.h"

namespace ivpost::flows::fused {

MadeTensors NodeLayout::Made(at::TensorList params, at::TensorList aux, int64_t k) const {
  MadeTensors m;
  m.input_weight = params[InputWeight(k)];
  m.input_bias = params[InputBias(k)];
  for (int64_t j = 0; j < blocks; ++j) {
    m.hidden_weights.push_back(params[HiddenWeight(k, j)]);
    m.hidden_biases.push_back(params[HiddenBias(k, j)]);
  }
  m.output_weight = params[OutputWeight(k)];
  m.output_bias = params[OutputBias(k)];
  m.input_mask = aux[InputMask(k)];
  for (int64_t j = 0; j < blocks; ++j) m.hidden_masks.push_back(aux[HiddenMask(k, j)]);
  m.output_mask = aux[OutputMask(k)];
  return m;
}

void FlattenMades(const std::vector<MadeTensors>& mades,
                  const std::vector<at::Tensor>& permutations, const at::Tensor& context_index,
                  std::vector<at::Tensor>* params, std::vector<at::Tensor>* aux) {
  for (const auto& m : mades) {
    params->push_back(m.input_weight);
    params->push_back(m.input_bias);
    for (size_t j = 0; j < m.hidden_weights.size(); ++j) {
      params->push_back(m.hidden_weights[j]);
      params->push_back(m.hidden_biases[j]);
    }
    params->push_back(m.output_weight);
    params->push_back(m.output_bias);
  }
  aux->push_back(context_index.defined() ? context_index.to(at::kLong).contiguous()
                                         : at::empty({0}, at::TensorOptions().dtype(at::kLong)));
  for (const auto& perm : permutations) aux->push_back(perm);
  for (const auto& m : mades) {
    aux->push_back(m.input_mask);
    for (const auto& mk : m.hidden_masks) aux->push_back(mk);
    aux->push_back(m.output_mask);
  }
}

namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

struct FusedFlowFunction : public torch::autograd::Function<FusedFlowFunction> {
  // params and aux as NodeLayout says; terms: one context term per MADE.
  static variable_list forward(AutogradContext* ctx, const at::Tensor& y, at::TensorList terms,
                               at::TensorList params, at::TensorList aux, ContextRows context_rows,
                               int64_t diag_blocks, int64_t wide_kernels) {
    const int64_t n = y.size(0), d = y.size(1);
    const int64_t layers = static_cast<int64_t>(terms.size());
    const int64_t h = terms[0].size(1), nc = terms[0].size(0);
    const NodeLayout in = NodeLayout::Of(static_cast<int64_t>(params.size()), layers);
    const int64_t blocks = in.blocks;
    FlowData f;
    f.plan = MakePlan(d, h, blocks, static_cast<int>(diag_blocks), wide_kernels != 0);
    const Plan& p = f.plan;
    f.n = n;
    f.nc = nc;
    f.layers = layers;
    f.context_rows = context_rows;
    const auto fopt = y.options();
    at::Tensor packed = at::empty({layers, p.packed.Size()}, fopt);
    at::Tensor packed_mask = at::empty({layers, p.packed.Size()}, fopt);
    at::Tensor cs = at::empty({layers, nc, h}, fopt);
    at::Tensor perms = at::empty({layers, d}, at::TensorOptions().dtype(at::kLong));
    for (int64_t k = 0; k < layers; ++k) {
      const MadeTensors m = in.Made(params, aux, k);
      PackMade(m, p, packed[k].data_ptr<float>(), packed_mask[k].data_ptr<float>());
      SortUnits(p, terms[k].data_ptr<float>(), nc, cs[k].data_ptr<float>());
      const at::Tensor perm = aux[in.Permutation(k)].to(at::kLong).contiguous();
      std::memcpy(perms[k].data_ptr<int64_t>(), perm.data_ptr<int64_t>(), sizeof(int64_t) * d);
    }
    at::Tensor packed_wide;
    if (p.wide) {
      packed_wide = at::empty({layers, p.wide_pack.Size()}, fopt);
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
    const bool indexed = context_rows == ContextRows::kIndexed;
    at::Tensor ci = indexed ? aux[NodeLayout::kContextIndex].contiguous() : at::Tensor();
    yin[0].copy_(y);
    f.ci = indexed ? ci.data_ptr<int64_t>() : nullptr;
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
      if (indexed) ctx->saved_data["ci"] = ci;
      ctx->saved_data["context_rows"] = static_cast<int64_t>(context_rows);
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
    const auto context_rows = static_cast<ContextRows>(ctx->saved_data["context_rows"].toInt());
    const bool indexed = context_rows == ContextRows::kIndexed;
    const int64_t diag_blocks = ctx->saved_data["diag_blocks"].toInt();
    const int64_t nc = ctx->saved_data["nc"].toInt();
    const int64_t n_params = ctx->saved_data["params"].toInt();
    const int64_t n_aux = ctx->saved_data["aux"].toInt();
    at::Tensor ci = indexed ? ctx->saved_data["ci"].toTensor() : at::Tensor();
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
    f.context_rows = context_rows;
    f.ci = indexed ? ci.data_ptr<int64_t>() : nullptr;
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
    at::Tensor gpw = at::empty({chunks, layers, p.packed.Size()}, fopt);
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
        float* gk = gpw_ptr + c * layers * p.packed.Size();
        std::fill(gk, gk + layers * p.packed.Size(), 0.0f);
        BackwardRows(f, r0, r1, gz_ptr, gld_ptr, gk, g0_ptr, gy_ptr);
      });
    } else {
      std::fill(gpw_ptr, gpw_ptr + layers * p.packed.Size(), 0.0f);
    }
    // Chunk-order reduction, then the masks (d(W . M)/dW = M). Plain loops:
    // ATen would start an OpenMP region for tensors this size.
    const int64_t total = layers * p.packed.Size();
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
        const int64_t c = ContextRow(context_rows, f.ci, r);
        float* dst = gc + c * h;
        const float* row = src + r * h;
        for (int64_t i = 0; i < h; ++i) dst[i] += row[i];
      }
    }

    // One gradient per input of forward: y, the terms, every param (in
    // NodeLayout order), then none for aux and the three non-tensor arguments.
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
      const float* g = gws + k * p.packed.Size();
      at::Tensor gw0 = at::empty({h, d}, fopt), gb0 = at::empty({h}, fopt);
      float* w0 = gw0.data_ptr<float>();
      float* b0 = gb0.data_ptr<float>();
      for (int64_t i = 0; i < h; ++i) {
        const int64_t u = p.sigma[i];
        for (int64_t j = 0; j < d; ++j) w0[u * d + j] = g[p.packed.InputWeight() + j * h + i];
        b0[u] = g[p.packed.InputBias() + i];
      }
      out.push_back(gw0);
      out.push_back(gb0);
      for (int64_t j = 0; j < blocks; ++j) {
        at::Tensor gw = at::empty({h, h}, fopt), gb = at::empty({h}, fopt);
        float* w = gw.data_ptr<float>();
        float* b = gb.data_ptr<float>();
        const float* src = g + p.packed.HiddenWeight(j);
        for (int64_t i = 0; i < h; ++i) {
          const int64_t u = p.sigma[i];
          for (int64_t l = 0; l < h; ++l) w[u * h + p.sigma[l]] = src[i * h + l];
          b[u] = g[p.packed.HiddenBias(j) + i];
        }
        out.push_back(gw);
        out.push_back(gb);
      }
      at::Tensor gwf = at::empty({2 * d, h}, fopt);
      float* wf = gwf.data_ptr<float>();
      for (int64_t r = 0; r < 2 * d; ++r) {
        for (int64_t l = 0; l < h; ++l)
          wf[r * h + p.sigma[l]] = g[p.packed.OutputWeight() + r * h + l];
      }
      out.push_back(gwf);
      out.push_back(
          at::from_blob(const_cast<float*>(g + p.packed.OutputBias()), {2 * d}, fopt).clone());
    }
    for (int64_t i = 0; i < n_aux + 3; ++i) out.emplace_back();
    return out;
  }
};

}  // namespace

std::pair<at::Tensor, at::Tensor> ApplyFusedFlow(const at::Tensor& y,
                                                 const std::vector<at::Tensor>& terms,
                                                 const std::vector<at::Tensor>& params,
                                                 const std::vector<at::Tensor>& aux,
                                                 ContextRows context_rows, int diag_blocks,
                                                 bool wide_kernels) {
  variable_list out = FusedFlowFunction::apply(
      y, at::TensorList(terms), at::TensorList(params), at::TensorList(aux), context_rows,
      static_cast<int64_t>(diag_blocks), static_cast<int64_t>(wide_kernels));
  return {out[0], out[1]};
}

}  // namespace ivpost::flows::fused
