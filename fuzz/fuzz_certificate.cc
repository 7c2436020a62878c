// Fuzzes the certificate loader (inference::LoadCertificate in
// ivpost/inference/certificate.h), which takes a path: the input is written to
// a scratch file in memory and loaded from there. certificate.h promises a
// std::runtime_error "<path>: <what is wrong>" for any file that is not a
// usable certificate, so besides fuzz_support.h's rule every error must start
// with the path. A certificate that loads also builds its posterior.
//
// Most mutations of a torch zip archive fail early (zip headers and, once
// certificates carry one, the content checksum); libFuzzer's comparison
// tracing still gets past some of them, and the small seeds in
// fuzz/corpus/certificate keep the metadata YAML reachable.
#include <ATen/Parallel.h>

#include <string>

#include "fuzz/fuzz_support.h"
#include "ivpost/inference/certificate.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  static const int init = [] {
    at::set_num_threads(1);
    return 0;
  }();
  (void)init;
  const std::string path = ivpost::fuzz::Scratch().Write(
      "certificate.pt", std::string_view(reinterpret_cast<const char*>(data), size));
  ivpost::fuzz::ExpectCleanOutcome({/*one_line=*/false, /*prefixes=*/{path + ": "}}, [&] {
    const ivpost::inference::Certificate c = ivpost::inference::LoadCertificate(path);
    (void)c.MakePosterior();
    (void)c.condition_tensor();
  });
  return 0;
}
