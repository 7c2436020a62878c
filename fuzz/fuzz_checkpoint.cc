// Fuzzes the checkpoint loader (SequentialInference::LoadCheckpoint in
// ivpost/inference/sequential.h), which takes a path: the input is written to
// a scratch file in memory and loaded into a SequentialInference built, as
// `ivpost run --resume` builds it (experiment/run.cc), from
// fuzz/tiny_spec.yaml, the spec the seeds of fuzz/corpus/checkpoint were
// written with. Every error must start with the path (the loader's messages
// all do; `ivpost run --resume` prints them as they are). A checkpoint that
// loads must leave a state the next round can use: next_round >= 0 and, once
// a round is done, r* with C values and every data row from an earlier round.
//
// Most mutations of a torch zip archive fail early (zip headers and, once
// checkpoints carry one, the content checksum); libFuzzer's comparison
// tracing still gets past some.
#include <ATen/ATen.h>

#include <memory>
#include <string>

#include "fuzz/fuzz_config.h"
#include "fuzz/fuzz_support.h"
#include "ivpost/envs/registry.h"
#include "ivpost/experiment/run.h"
#include "ivpost/experiment/spec.h"
#include "ivpost/inference/sequential.h"

namespace {

struct Setup {
  ivpost::experiment::ExperimentSpec spec;
  ivpost::inference::ParameterSpace space;
  std::unique_ptr<ivpost::inference::Simulator> simulator;
};

const Setup& TinySetup() {
  static const Setup* setup = [] {
    at::set_num_threads(1);
    auto* s = new Setup;
    s->spec = ivpost::experiment::LoadSpec(IVPOST_FUZZ_TINY_SPEC);
    s->space = ivpost::experiment::SpaceOf(s->spec);
    s->simulator = ivpost::envs::MakeSimulator(s->spec.simulator, s->space.dim(), "/");
    return s;
  }();
  return *setup;
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const Setup& setup = TinySetup();
  const std::string path = ivpost::fuzz::Scratch().Write(
      "state.pt", std::string_view(reinterpret_cast<const char*>(data), size));
  ivpost::inference::SequentialInference inference(setup.space, *setup.simulator, setup.spec.flow,
                                                   setup.spec.inference);
  const bool loaded = ivpost::fuzz::ExpectCleanOutcome(
      {/*one_line=*/false, /*prefixes=*/{path + ": "}}, [&] { inference.LoadCheckpoint(path); });
  if (!loaded) return 0;
  const int64_t next = inference.next_round();
  if (next < 0) ivpost::fuzz::Broken("a loaded checkpoint has next_round >= 0", "");
  if (next > 0 &&
      static_cast<int64_t>(inference.condition().size()) != setup.simulator->output_dim())
    ivpost::fuzz::Broken("a loaded checkpoint has r* with C values", "");
  const at::Tensor rounds = inference.data().round();
  if (rounds.numel() > 0 && rounds.max().item<int64_t>() >= next)
    ivpost::fuzz::Broken("a loaded checkpoint holds no rows from round >= next_round", "");
  return 0;
}
