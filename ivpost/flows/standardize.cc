#include "ivpost/flows/standardize.h"

#include <ATen/ATen.h>

namespace ivpost::flows {

std::pair<at::Tensor, at::Tensor> MeanStd(const at::Tensor& x, double min_std) {
  const at::Tensor xd = x.detach().to(at::kDouble);
  const at::Tensor mean = xd.mean(0);
  at::Tensor std = x.size(0) > 1 ? xd.std(0, /*unbiased=*/true) : at::ones_like(mean);
  std = at::clamp_min(std, min_std);
  return {mean.to(at::kFloat), std.to(at::kFloat)};
}

}  // namespace ivpost::flows
