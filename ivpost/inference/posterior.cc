#include "ivpost/inference/posterior.h"

#include <ATen/CPUGeneratorImpl.h>
#include <spdlog/spdlog.h>
#include <torch/autograd.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>

#include "ivpost/util/random.h"
#include "ivpost/util/timer.h"

namespace ivpost::inference {
namespace {

std::vector<float> Key(const at::Tensor& context) {
  const at::Tensor c = context.detach().to(at::kCPU, at::kFloat).contiguous().flatten();
  return std::vector<float>(c.data_ptr<float>(), c.data_ptr<float>() + c.numel());
}

std::string ContextString(const at::Tensor& context) {
  std::string s;
  for (float v : Key(context)) s += (s.empty() ? "" : ", ") + std::to_string(v);
  return "[" + s + "]";
}

}  // namespace

Posterior::Posterior(flows::Flow flow, BoxUniform prior, PosteriorSamplingOptions options)
    : flow_(std::move(flow)), prior_(std::move(prior)), options_(options) {
  if (!flow_) throw std::invalid_argument("posterior: no flow");
  if (flow_->features() != prior_.space().dim()) {
    throw std::invalid_argument("posterior: flow has " + std::to_string(flow_->features()) +
                                " features but the prior " + std::to_string(prior_.space().dim()));
  }
  flow_->eval();
}

at::Tensor Posterior::Sample(int64_t n, const at::Tensor& context, at::Generator generator) const {
  std::vector<at::Tensor> accepted;
  SampleEach(n, context, std::move(generator),
             [&accepted](const at::Tensor& rows) { accepted.push_back(rows); });
  return accepted.empty() ? at::empty({0, prior_.space().dim()}) : at::cat(accepted);
}

void Posterior::SampleEach(int64_t n, const at::Tensor& context, at::Generator generator,
                           const std::function<void(const at::Tensor&)>& emit) const {
  torch::NoGradGuard no_grad;
  const auto t0 = util::Clock::now();
  int64_t have = 0, proposed = 0, kept = 0;
  bool warned = false;
  int64_t batch = std::min(n, options_.max_batch);
  while (have < n) {
    const at::Tensor draws = flow_->Sample(batch, context, generator).cpu();
    const at::Tensor inside = prior_.space().Contains(draws);
    const at::Tensor good = draws.index({inside});
    proposed += batch;
    kept += good.size(0);
    if (good.size(0) > 0) {
      const at::Tensor rows = good.slice(0, 0, std::min<int64_t>(good.size(0), n - have));
      have += rows.size(0);
      emit(rows);
    }
    const double acceptance = static_cast<double>(kept) / static_cast<double>(proposed);
    if (!warned && acceptance < options_.warn_acceptance && proposed >= 1000) {
      spdlog::warn(
          "posterior sampling: only {:.3g}% of flow samples for x = {} lie inside the "
          "prior (leakage); sampling may be slow",
          100.0 * acceptance, ContextString(context));
      warned = true;
    }
    if (have >= n) break;
    const double seconds = util::SecondsSince(t0);
    if (proposed >= options_.max_proposals ||
        (options_.max_seconds > 0 && seconds > options_.max_seconds)) {
      throw SamplingError("posterior sampling gave up for x = " + ContextString(context) + ": " +
                          std::to_string(have) + " of " + std::to_string(n) +
                          " samples inside the prior after " + std::to_string(proposed) +
                          " flow draws (acceptance " + std::to_string(acceptance) + ") and " +
                          std::to_string(seconds) +
                          " s; the posterior has leaked out of the prior support");
    }
    const double remaining = static_cast<double>(n - have);
    batch = static_cast<int64_t>(std::min<double>(
        options_.max_batch, std::max(1.5 * remaining / std::max(acceptance, 1e-12), 100.0)));
  }
}

double Posterior::Acceptance(const at::Tensor& context, int64_t n) const {
  const std::vector<float> key = Key(context);
  {
    std::lock_guard<std::mutex> lock(cache_mutex_);
    auto it = acceptance_cache_.find(key);
    if (it != acceptance_cache_.end()) return it->second;
  }
  torch::NoGradGuard no_grad;
  uint64_t seed = 0x1f2e3d4c5b6a7988ULL;
  for (float v : key) {
    uint32_t bits;
    std::memcpy(&bits, &v, sizeof bits);
    seed = util::Mix64(seed ^ bits);
  }
  const at::Tensor draws = flow_->Sample(n, context, at::detail::createCPUGenerator(seed)).cpu();
  const double acc = prior_.space().Contains(draws).to(at::kDouble).mean().item<double>();
  std::lock_guard<std::mutex> lock(cache_mutex_);
  acceptance_cache_[key] = acc;
  return acc;
}

at::Tensor Posterior::LogProb(const at::Tensor& theta, const at::Tensor& context, bool normalize,
                              int64_t normalizer_samples) const {
  torch::NoGradGuard no_grad;
  at::Tensor lp = flow_->LogProb(theta, context).cpu();
  const at::Tensor inside = prior_.space().Contains(theta.cpu());
  lp = at::where(inside, lp, at::full({}, -std::numeric_limits<float>::infinity()));
  if (normalize) {
    const at::Tensor c = context.dim() == 1 ? context.unsqueeze(0) : context;
    if (c.size(0) != 1) {
      throw std::invalid_argument("posterior log_prob: normalize needs a single context [1, C]");
    }
    const double acc = Acceptance(c, normalizer_samples);
    if (acc <= 0) {
      throw SamplingError(
          "posterior log_prob: no flow sample of " + std::to_string(normalizer_samples) +
          " lies inside the prior for x = " + ContextString(c) + "; the normaliser is undefined");
    }
    lp = lp - std::log(acc);
  }
  return lp;
}

}  // namespace ivpost::inference
