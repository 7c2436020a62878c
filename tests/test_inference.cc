// Priors, the pooled dataset, and the support-aware posterior.
#include <ATen/CPUGeneratorImpl.h>
#include <gtest/gtest.h>
#include <spdlog/sinks/ringbuffer_sink.h>
#include <spdlog/spdlog.h>

#include <cmath>
#include <filesystem>
#include <fstream>

#include "ivpost/inference/dataset.h"
#include "ivpost/inference/distributed_simulator.h"
#include "ivpost/inference/parameter_space.h"
#include "ivpost/inference/posterior.h"

namespace ivpost::inference {
namespace {

at::Generator Gen(uint64_t s) { return at::detail::createCPUGenerator(s); }

TEST(ParameterSpace, RejectsBadBoxesAndKeepsFloatBoundsInside) {
  EXPECT_THROW(ParameterSpace({"a", "a"}, {0, 0}, {1, 1}), std::invalid_argument);
  EXPECT_THROW(ParameterSpace({"a"}, {1}, {1}), std::invalid_argument);
  EXPECT_THROW(ParameterSpace({"a"}, {0}, {INFINITY}), std::invalid_argument);
  EXPECT_THROW(ParameterSpace({}, {}, {}), std::invalid_argument);
  ParameterSpace s({"x"}, {1.05}, {1.45});
  // 1.45 rounds up in float32; the float bound itself is inside, the next float is not.
  const float hi = 1.45f;
  const at::Tensor t =
      at::tensor(std::vector<float>{hi, std::nextafter(hi, 2.0f), 1.05f, std::nanf("")})
          .view({4, 1});
  const at::Tensor inside = s.Contains(t);
  EXPECT_TRUE(inside[0].item<bool>());
  EXPECT_FALSE(inside[1].item<bool>());
  EXPECT_TRUE(inside[2].item<bool>());
  EXPECT_FALSE(inside[3].item<bool>());
}

TEST(BoxUniform, LogProbAndSamples) {
  BoxUniform p(ParameterSpace({"a", "b"}, {0, -2}, {2, 2}));
  EXPECT_NEAR(p.log_volume(), std::log(8.0), 1e-12);
  const at::Tensor lp = p.LogProb(at::tensor(std::vector<float>{1, 0, 3, 0}).view({2, 2}));
  EXPECT_NEAR(lp[0].item<double>(), -std::log(8.0), 1e-6);
  EXPECT_TRUE(std::isinf(lp[1].item<float>()) && lp[1].item<float>() < 0);
  const at::Tensor s = p.Sample(20000, Gen(1));
  EXPECT_TRUE(p.space().Contains(s).all().item<bool>());
  EXPECT_NEAR(s.select(1, 0).mean().item<double>(), 1.0, 0.03);
  EXPECT_NEAR(s.select(1, 1).var().item<double>(), 16.0 / 12.0, 0.05);
  EXPECT_TRUE(at::equal(p.Sample(10, Gen(2)), p.Sample(10, Gen(2))));
}

TEST(Dataset, InvalidRowsAreKeptButMaskedAndRoundTripToDisk) {
  Dataset d(2, 1);
  const at::Tensor x0 = at::tensor(std::vector<float>{1, std::nanf(""), INFINITY}).view({3, 1});
  EXPECT_EQ(d.Append(at::zeros({3, 2}), x0, 0), 2);
  EXPECT_EQ(d.Append(at::ones({2, 2}), at::ones({2, 1}), 1), 0);
  EXPECT_EQ(d.size(), 5);
  EXPECT_EQ(d.num_valid(), 3);
  EXPECT_EQ(d.max_round(), 1);
  EXPECT_TRUE(at::equal(d.ValidIndices(0), at::tensor(std::vector<int64_t>{0, 3, 4})));
  EXPECT_TRUE(at::equal(d.ValidIndices(1), at::tensor(std::vector<int64_t>{3, 4})));
  EXPECT_THROW(d.Append(at::zeros({2, 3}), at::zeros({2, 1}), 0), std::invalid_argument);

  const std::string path = (std::filesystem::temp_directory_path() / "ivpost_ds.pt").string();
  d.Save(path);
  const Dataset back = Dataset::Load(path);
  EXPECT_TRUE(at::equal(back.valid(), d.valid()));
  EXPECT_TRUE(at::equal(back.round(), d.round()));
  EXPECT_TRUE(at::equal(back.theta(), d.theta()));
  std::ofstream(path) << "not a dataset";
  try {
    Dataset::Load(path);
    FAIL();
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find(path), std::string::npos);
  }
  std::filesystem::remove(path);
}

// A flow whose mass sits mostly outside the unit box: standardised on data
// centred at 1.5 with std 0.5 in one dimension, so about 16% lands in [0, 1].
flows::Maf LeakyFlow() {
  torch::manual_seed(3);
  flows::Maf f(flows::MafOptions(1, 1).hidden(8).transforms(1));
  f->FitStandardization(at::randn({200, 1}) * 0.5 + 1.5, at::randn({200, 1}));
  return f;
}

TEST(Posterior, SamplesNeverLeaveTheSupport) {
  Posterior post(LeakyFlow(), BoxUniform(ParameterSpace({"a"}, {0}, {1})));
  const at::Tensor s = post.Sample(5000, at::zeros({1}), Gen(4));
  EXPECT_EQ(s.size(0), 5000);
  EXPECT_TRUE(post.prior().space().Contains(s).all().item<bool>());
  const double acc = post.Acceptance(at::zeros({1}));
  EXPECT_GT(acc, 0.01);
  EXPECT_LT(acc, 0.6);
}

// `ivpost sample` streams: SampleEach hands over Sample's rows, in order, one
// proposal batch (at most max_batch rows) at a time.
TEST(Posterior, SampleEachGivesSampleRowsInBatchesOfAtMostMaxBatch) {
  PosteriorSamplingOptions opt;
  opt.max_batch = 700;
  Posterior post(LeakyFlow(), BoxUniform(ParameterSpace({"a"}, {0}, {1})), opt);
  const at::Tensor all = post.Sample(5000, at::zeros({1}), Gen(9));
  std::vector<at::Tensor> parts;
  post.SampleEach(5000, at::zeros({1}), Gen(9), [&parts](const at::Tensor& rows) {
    EXPECT_GE(rows.size(0), 1);
    EXPECT_LE(rows.size(0), 700);
    parts.push_back(rows.clone());
  });
  EXPECT_GT(parts.size(), 7u);
  EXPECT_TRUE(at::equal(at::cat(parts), all));
}

TEST(Posterior, LogProbIsMinusInfOutsideAndTheNormalisedDensityIntegratesToOne) {
  Posterior post(LeakyFlow(), BoxUniform(ParameterSpace({"a"}, {0}, {1})));
  const at::Tensor outside = at::tensor(std::vector<float>{-0.1f, 1.5f}).view({2, 1});
  const at::Tensor lp = post.LogProb(outside, at::zeros({1}));
  EXPECT_TRUE(std::isinf(lp[0].item<float>()) && std::isinf(lp[1].item<float>()));
  const double step = 1e-4;
  const at::Tensor grid = (at::arange(0.0, 1.0, step) + step / 2).to(at::kFloat).unsqueeze(1);
  const double raw = post.LogProb(grid, at::zeros({1})).exp().sum().item<double>() * step;
  const double norm =
      post.LogProb(grid, at::zeros({1}), true, 100000).exp().sum().item<double>() * step;
  EXPECT_LT(raw, 0.7);           // the flow's own mass inside the box
  EXPECT_NEAR(norm, 1.0, 0.03);  // Monte Carlo normaliser from 1e5 draws
  EXPECT_NEAR(raw, post.Acceptance(at::zeros({1}), 100000), 0.01);
}

TEST(Posterior, WarnsAtLowAcceptanceAndGivesUpWithAClearError) {
  auto sink = std::make_shared<spdlog::sinks::ringbuffer_sink_mt>(16);
  auto logger = std::make_shared<spdlog::logger>("posterior_test", sink);
  auto previous = spdlog::default_logger();
  spdlog::set_default_logger(logger);
  // A box far in the flow's tail: acceptance ~1e-4.
  PosteriorSamplingOptions opt;
  opt.max_proposals = 2000000;
  Posterior post(LeakyFlow(), BoxUniform(ParameterSpace({"a"}, {-1.0}, {-0.9})), opt);
  const at::Tensor s = post.Sample(20, at::zeros({1}), Gen(5));
  EXPECT_EQ(s.size(0), 20);
  bool warned = false;
  for (const auto& line : sink->last_formatted())
    warned |= line.find("leakage") != std::string::npos;
  EXPECT_TRUE(warned);
  try {
    post.Sample(1000000, at::zeros({1}), Gen(6));
    FAIL() << "no error";
  } catch (const SamplingError& e) {
    EXPECT_NE(std::string(e.what()).find("gave up"), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find("leaked"), std::string::npos) << e.what();
  }
  spdlog::set_default_logger(previous);
}

// The chunks a DistributedSimulator hands out (docs/distributed.md): they
// cover the batch once, in order; fixed chunks have the asked-for size;
// factoring's stages halve what is left, so chunks shrink to one row.
TEST(ChunkStarts, CoverTheBatchAndFactoringShrinksToOneRow) {
  const auto sizes = [](const std::vector<int64_t>& starts) {
    std::vector<int64_t> out;
    for (size_t i = 0; i + 1 < starts.size(); ++i) out.push_back(starts[i + 1] - starts[i]);
    return out;
  };
  EXPECT_EQ(sizes(ChunkStarts(128, 2)),
            (std::vector<int64_t>{32, 32, 16, 16, 8, 8, 4, 4, 2, 2, 1, 1, 1, 1}));
  EXPECT_EQ(sizes(ChunkStarts(24, 2)), (std::vector<int64_t>{6, 6, 3, 3, 2, 2, 1, 1}));
  EXPECT_EQ(sizes(ChunkStarts(10, 2, 4)), (std::vector<int64_t>{4, 4, 2}));
  EXPECT_EQ(ChunkStarts(0, 2), (std::vector<int64_t>{0}));
  EXPECT_EQ(sizes(ChunkStarts(3, 16)), (std::vector<int64_t>{1, 1, 1}));
  for (int ranks : {1, 2, 3, 16, 256}) {
    for (int64_t rows : {1, 2, 7, 24, 96, 300, 500, 17000}) {
      SCOPED_TRACE(std::to_string(rows) + " rows over " + std::to_string(ranks) + " ranks");
      const std::vector<int64_t> starts = ChunkStarts(rows, ranks);
      ASSERT_GE(starts.size(), 2u);
      EXPECT_EQ(starts.front(), 0);
      EXPECT_EQ(starts.back(), rows);
      const std::vector<int64_t> s = sizes(starts);
      for (size_t i = 0; i < s.size(); ++i) {
        ASSERT_GE(s[i], 1);
        if (i > 0) EXPECT_LE(s[i], s[i - 1]) << "chunks only shrink";
      }
      EXPECT_EQ(s.back(), 1);
      // The first chunk is about half of the batch's share per rank.
      EXPECT_EQ(s.front(), std::max<int64_t>(1, (rows + 2 * ranks - 1) / (2 * ranks)));
      // About K log2(B / K) chunks, far fewer than one per row for large batches.
      const double bound =
          ranks * (std::log2(std::max(1.0, static_cast<double>(rows) / ranks)) + 2) + ranks;
      EXPECT_LE(static_cast<double>(s.size()), std::max(bound, static_cast<double>(rows)));
      if (rows >= 300 && ranks <= 16) EXPECT_LE(static_cast<double>(s.size()), bound);
    }
  }
  EXPECT_THROW(ChunkStarts(10, 0), std::invalid_argument);
  EXPECT_THROW(ChunkStarts(-1, 2), std::invalid_argument);
}

}  // namespace
}  // namespace ivpost::inference
