// The fused optimiser step (flows::FusedAdam) against torch::optim::Adam +
// torch::nn::utils::clip_grad_norm_ on the same gradients.
#include <gtest/gtest.h>
#include <torch/nn/utils/clip_grad.h>
#include <torch/optim/adam.h>

#include <vector>

#include "ivpost/flows/fused_adam.h"
#include "ivpost/flows/maf.h"

namespace ivpost::flows {
namespace {

double MaxRelDiff(const at::Tensor& a, const at::Tensor& b) {
  return ((a - b).abs() / (b.abs() + 1e-6)).max().item<double>();
}

// Parameters are O(1) and move by ~lr per step: float rounding is ~1e-7 absolute.
double MaxAbsDiff(const at::Tensor& a, const at::Tensor& b) {
  return (a - b).abs().max().item<double>();
}

std::vector<at::Tensor> Leaves(const std::vector<at::Tensor>& init) {
  std::vector<at::Tensor> out;
  for (const auto& t : init) out.push_back(t.clone().set_requires_grad(true));
  return out;
}

void SetGrads(std::vector<at::Tensor>& params, const std::vector<at::Tensor>& grads) {
  for (size_t i = 0; i < params.size(); ++i) params[i].mutable_grad() = grads[i].clone();
}

// Several steps with gradient scales that clip (norm >> max_norm) and that do
// not (norm << max_norm), lr 5e-4, betas 0.9/0.999, eps 1e-8 (sbi's defaults).
TEST(FusedAdam, ReproducesTorchAdamAndClipGradNorm) {
  torch::manual_seed(7);
  const std::vector<std::vector<int64_t>> shapes{{50, 4}, {50}, {50, 50}, {8, 50}, {8}, {1}};
  std::vector<at::Tensor> init;
  for (const auto& s : shapes) init.push_back(at::randn(s));
  for (double max_norm : {5.0, 0.0}) {
    std::vector<at::Tensor> ref = Leaves(init), mine = Leaves(init);
    torch::optim::Adam adam(ref, torch::optim::AdamOptions(5e-4));
    FusedAdam fused(mine, torch::optim::AdamOptions(5e-4));
    ASSERT_TRUE(fused.fused());
    for (int step = 0; step < 12; ++step) {
      const double scale = (step % 3 == 0) ? 30.0 : (step % 3 == 1 ? 0.01 : 1.0);
      std::vector<at::Tensor> grads;
      for (const auto& s : shapes) grads.push_back(at::randn(s) * scale);
      adam.zero_grad();
      SetGrads(ref, grads);
      double ref_norm = 0.0;
      if (max_norm > 0) ref_norm = torch::nn::utils::clip_grad_norm_(ref, max_norm);
      adam.step();
      fused.ZeroGrad();
      for (const auto& p : mine) EXPECT_FALSE(p.grad().defined());
      SetGrads(mine, grads);
      const double norm = fused.ClipAndStep(max_norm);
      if (max_norm > 0) {
        EXPECT_NEAR(norm, ref_norm, 1e-5 * ref_norm) << "step " << step;
      }
      for (size_t i = 0; i < ref.size(); ++i) {
        EXPECT_LT(MaxAbsDiff(mine[i].detach(), ref[i].detach()), 1e-6)
            << "max_norm " << max_norm << " step " << step << " param " << i;
        EXPECT_LE(MaxAbsDiff(mine[i].grad(), ref[i].grad()),
                  1e-6 * ref[i].grad().abs().max().item<double>())
            << "clipped gradient " << i;
      }
    }
  }
}

// A parameter whose gradient goes missing after it had one is stepped with a
// zero gradient (torch's zero_grad keeps zeros), one that never had one is not.
TEST(FusedAdam, MissingGradientsFollowTorchZeroGrad) {
  torch::manual_seed(8);
  std::vector<at::Tensor> init{at::randn({5, 3}), at::randn({7})};
  std::vector<at::Tensor> ref = Leaves(init), mine = Leaves(init);
  torch::optim::Adam adam(ref, torch::optim::AdamOptions(5e-4));
  FusedAdam fused(mine, torch::optim::AdamOptions(5e-4));
  for (int step = 0; step < 4; ++step) {
    const at::Tensor g0 = at::randn({5, 3});
    adam.zero_grad();
    fused.ZeroGrad();
    if (step < 2) {
      ref[0].mutable_grad() = g0.clone();
      mine[0].mutable_grad() = g0.clone();
    }
    torch::nn::utils::clip_grad_norm_(ref, 1.0);
    adam.step();
    fused.ClipAndStep(1.0);
    EXPECT_LT(MaxAbsDiff(mine[0].detach(), ref[0].detach()), 1e-6) << step;
    EXPECT_TRUE(at::equal(mine[1].detach(), init[1])) << step;
    EXPECT_TRUE(at::equal(ref[1].detach(), init[1])) << step;
  }
}

// Real training steps of a MAF: the same loss sequence and weights as torch's
// optimiser over several steps.
TEST(FusedAdam, MafTrainingStepsMatchTorch) {
  auto make = [] {
    torch::manual_seed(3);
    Maf flow(MafOptions(4, 1).seed(3));
    flow->FitStandardization(at::rand({256, 4}), at::randn({256, 1}));
    return flow;
  };
  Maf a = make(), b = make();
  torch::optim::Adam adam(a->parameters(), torch::optim::AdamOptions(5e-4));
  FusedAdam fused(b->parameters(), torch::optim::AdamOptions(5e-4));
  torch::manual_seed(4);
  for (int step = 0; step < 6; ++step) {
    const at::Tensor theta = at::rand({200, 4});
    const at::Tensor x = at::randn({200, 1});
    adam.zero_grad();
    const at::Tensor la = -a->LogProb(theta, x).mean();
    la.backward();
    torch::nn::utils::clip_grad_norm_(a->parameters(), 5.0);
    adam.step();
    fused.ZeroGrad();
    const at::Tensor lb = -b->LogProb(theta, x).mean();
    lb.backward();
    fused.ClipAndStep(5.0);
    EXPECT_NEAR(lb.item<double>(), la.item<double>(), 1e-5 * std::abs(la.item<double>()));
  }
  const auto pa = a->parameters(), pb = b->parameters();
  ASSERT_EQ(pa.size(), pb.size());
  for (size_t i = 0; i < pa.size(); ++i) {
    EXPECT_LT((pa[i] - pb[i]).abs().max().item<double>(), 1e-5) << "param " << i;
  }
}

}  // namespace
}  // namespace ivpost::flows
