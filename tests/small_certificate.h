// A small untrained certificate (two parameters, one context, a 3-transform
// MAF of width 16) for the tests of certificate files: test_certificate and
// test_integrity.
#pragma once

#include <vector>

#include "ivpost/inference/apt_trainer.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/inference/random_streams.h"

namespace testing {

inline ivpost::inference::Certificate SmallCertificate(bool box_support = false) {
  using namespace ivpost::inference;  // NOLINT: a test helper
  Certificate c;
  c.space = ParameterSpace({"mass", "width"}, {1.0, 0.02}, {20.0, 0.045});
  c.flow_options = ivpost::flows::MafOptions(2, 1).hidden(16).transforms(3).seed(4);
  if (box_support) c.flow_options.support_low(c.space.low()).support_high(c.space.high());
  c.flow = ivpost::flows::Maf(c.flow_options);
  InitializeFlowParameters(*c.flow, MakeGenerator(4, 0, Stream::kInit));
  c.flow->FitStandardization(at::rand({50, 2}) * at::tensor(std::vector<float>{19.0f, 0.025f}) +
                                 at::tensor(std::vector<float>{1.0f, 0.02f}),
                             at::rand({50, 1}));
  c.condition = {1.0};
  c.context_names = {"reward"};
  c.provenance.name = "unit";
  c.provenance.spec_hash = "abc";
  c.provenance.seed = 4;
  c.provenance.rounds = 2;
  return c;
}

}  // namespace testing
