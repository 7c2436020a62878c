// Reference posterior samplers of the benchmark tasks (benchmark_tasks.h) under
// a uniform prior on a box: exact for two_moons and gaussian_linear_uniform,
// slice-sampling MCMC (validated in tests/test_benchmark_tasks.cc against the
// exact samplers) for slcp. The estimator ablation compares a certificate's
// samples with these by C2ST (inference/c2st.h, docs/estimators.md).
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <functional>
#include <string>
#include <vector>

namespace ivpost::envs {

/// The prior box: low[j] < high[j], one entry per parameter.
struct Box {
  std::vector<double> low, high;
};

/// Coordinate-wise slice sampling with stepping out and shrinkage (Neal 2003,
/// "Slice sampling", Annals of Statistics 31(3), Sec. 4, Figs. 3 and 5),
/// several chains started from the best of `init_draws` prior draws.
struct SliceOptions {
  int64_t chains = 100;
  int64_t burn_in = 1000;  ///< sweeps (every coordinate once) dropped per chain
  int64_t thin = 20;       ///< sweeps between kept draws
  int64_t init_draws = 20000;
  double width = 0.1;  ///< the initial slice interval, as a fraction of each box side
  int64_t max_steps_out = 50;
};

/// log of an unnormalised density on the box (theta holds D values); -inf for
/// zero density.
using LogDensity = std::function<double(const double* theta)>;

/// `n` draws (float64 [n, D]) of the density exp(log_density) restricted to
/// `box` by slice sampling. Row k is draw k / chains of chain k % chains, so
/// the first rows spread over every chain. Deterministic in `seed`. Throws
/// std::runtime_error when fewer than `chains` prior draws have finite density.
at::Tensor SliceSample(const LogDensity& log_density, const Box& box, int64_t n, uint64_t seed,
                       const SliceOptions& options = {});

/// Exact posterior draws of two_moons at x_o ([2] or [1, 2]). Throws
/// std::runtime_error when fewer than 1 in 10^5 proposals are accepted.
at::Tensor TwoMoonsReference(const at::Tensor& x_o, const Box& box, int64_t n, uint64_t seed);

/// Exact posterior draws of gaussian_linear_uniform at x_o ([D]): per
/// dimension N(x_o[j], 0.1) truncated to [low[j], high[j]].
at::Tensor GaussianLinearUniformReference(const at::Tensor& x_o, const Box& box, int64_t n,
                                          uint64_t seed);

/// SLCP posterior draws at x_o ([8]) by SliceSample on the half-box theta3,
/// theta4 >= 0, then independent random signs of theta3 and theta4 (the
/// likelihood depends on them only through their squares). Requires
/// low = -high for those two dimensions (std::invalid_argument otherwise).
at::Tensor SlcpReference(const at::Tensor& x_o, const Box& box, int64_t n, uint64_t seed,
                         const SliceOptions& options = {});

/// The reference sampler of the simulator type `task` (two_moons, slcp,
/// gaussian_linear_uniform); std::invalid_argument for another name.
at::Tensor ReferencePosterior(const std::string& task, const at::Tensor& x_o, const Box& box,
                              int64_t n, uint64_t seed);

}  // namespace ivpost::envs
