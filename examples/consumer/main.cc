// What a project of one's own does with an installed ivpost (docs/library.md):
// load a certificate, sample it, evaluate its log density, then run a small
// experiment from a spec and use the certificate it writes.
//
//   consumer CERTIFICATE.pt SPEC.yaml OUT_DIR
//
// Prints one line per step; exits 1 with the error on any failure.
#include <ATen/core/Tensor.h>

#include <cstdio>
#include <exception>
#include <stdexcept>
#include <string>

#include "ivpost/experiment/run.h"
#include "ivpost/experiment/spec.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/inference/posterior.h"
#include "ivpost/inference/random_streams.h"

namespace {

namespace inference = ivpost::inference;

// n draws of q(theta | r*) and their normalised log density; prints the mean of
// each parameter and the mean log q, and checks that every draw is in the box.
void Describe(const std::string& label, const inference::Certificate& cert, int64_t n) {
  const inference::Posterior post = cert.MakePosterior();
  const at::Tensor context = cert.condition_tensor();
  const at::Tensor theta =
      post.Sample(n, context, inference::MakeGenerator(0, 0, inference::Stream::kSampling));
  const at::Tensor log_q = post.LogProb(theta, context, /*normalize=*/true);
  const bool inside = cert.space.Contains(theta).all().item<bool>();
  std::printf("%s: %lld samples of %lld parameters, all inside the prior box: %s\n", label.c_str(),
              static_cast<long long>(theta.size(0)), static_cast<long long>(theta.size(1)),
              inside ? "yes" : "no");
  const at::Tensor mean = theta.mean(0);
  for (int64_t j = 0; j < cert.space.dim(); ++j) {
    std::printf("%s:   %s in [%g, %g], mean %.4f\n", label.c_str(), cert.space.names()[j].c_str(),
                cert.space.low()[j], cert.space.high()[j], mean[j].item<double>());
  }
  std::printf("%s: mean log q(theta | r*) = %.4f\n", label.c_str(), log_q.mean().item<double>());
  if (!inside || !log_q.isfinite().all().item<bool>()) {
    throw std::runtime_error(label + ": a sample outside the box or a non-finite log q");
  }
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 4) {
    std::fprintf(stderr, "usage: %s CERTIFICATE.pt SPEC.yaml OUT_DIR\n", argv[0]);
    return 2;
  }
  try {
    const inference::Certificate cert = inference::LoadCertificate(argv[1]);
    Describe("certificate", cert, 1000);

    const ivpost::experiment::ExperimentSpec spec = ivpost::experiment::LoadSpec(argv[2]);
    const ivpost::experiment::RunOutcome run =
        ivpost::experiment::RunExperiment(spec, std::string(argv[3]) + "/run");
    std::printf("experiment %s: %zu rounds in %s\n", spec.name.c_str(), run.rounds.size(),
                run.run_dir.c_str());
    Describe("experiment", inference::LoadCertificate(run.certificate_path), 1000);
    std::printf("consumer: ok\n");
  } catch (const std::exception& e) {
    std::fprintf(stderr, "consumer: %s\n", e.what());
    return 1;
  }
  return 0;
}
