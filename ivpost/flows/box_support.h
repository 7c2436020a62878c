// Box support, shared by every flow (docs/certificates.md, "Box support"): a
// fixed elementwise logit from the prior box [low, high] onto R^D in front of
// the z-scoring, so that a density that lives on the box has no mass to leak.
//   u = (theta - low) / (high - low),  theta' = log u - log(1 - u),
//   log|d theta' / d theta| = sum_i [-log(high_i - low_i) - log u_i - log(1 - u_i)],
// and back: theta = low + (high - low) sigmoid(theta').
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <utility>
#include <vector>

namespace ivpost::flows {

/// u is kept this far from 0 and 1, so that a float32 theta on a face (u
/// exactly 0 or 1: a prior draw, or a sample whose logistic rounds to 1) gets a
/// finite theta' (|theta'| <= 20.7) rather than an infinity. The smallest u > 0
/// a float32 theta reaches on FetchBox's ranges is ~6e-9 (mass one float step
/// above 1 kg in [1, 20]), so no interior point is clamped.
constexpr double kSupportEpsilon = 1e-9;

/// The bounds as float32 [d] tensors {low, high}, after checking that there are
/// d of each, finite, with low < high. Throws std::invalid_argument starting
/// with `flow` ("MAF", "NSF"): "<flow>: box support needs ..." or "<flow>: box
/// support dimension i is [lo, hi]; expected finite low < high".
std::pair<at::Tensor, at::Tensor> BoxSupportBounds(const char* flow, int64_t d,
                                                   const std::vector<double>& low,
                                                   const std::vector<double>& high);

/// theta [N, D] -> {theta' [N, D], log|d theta' / d theta| [N]}, float32, from
/// float32 bounds [D]. Computed in float64 (log u and log(1 - u) near a face
/// lose nothing to rounding). A row outside the box (or with a NaN) gets u = 1/2,
/// so that no NaN or infinity reaches the flow, and a log-determinant of -inf.
std::pair<at::Tensor, at::Tensor> BoxToUnbounded(const at::Tensor& theta, const at::Tensor& low,
                                                 const at::Tensor& high);

/// theta' [N, D] -> theta = low + (high - low) sigmoid(theta'), float32 (in float64).
at::Tensor BoxFromUnbounded(const at::Tensor& unbounded, const at::Tensor& low,
                            const at::Tensor& high);

}  // namespace ivpost::flows
