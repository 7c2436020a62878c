// Fuzzes the checkpoint loader (SequentialInference::LoadCheckpoint in
// ivpost/inference/sequential.h), which takes a path, so every input becomes
// a scratch file in memory that is loaded into a SequentialInference built,
// as `ivpost run --resume` builds it (experiment/run.cc), from
// fuzz/tiny_spec.yaml, the spec the seeds of fuzz/corpus/checkpoint were
// written with. Two kinds of input:
//  - raw (first byte not 0): the bytes are the file. Most mutations of a
//    torch zip archive fail in torch's zip reader (which is not instrumented,
//    so libFuzzer cannot see past its CRCs), and, once checkpoints carry one,
//    at the content checksum;
//  - structured (first byte 0): the bytes choose the archive's members
//    (version, next_round, seed, r*, theta, x, round, valid, flow: their
//    types, shapes and values, below), which the harness writes with torch's
//    own OutputArchive, so that the loader's checks of a well-formed archive
//    are what gets fuzzed.
// Every error must start with the path (the loader's messages all do; `ivpost
// run --resume` prints them as they are). A checkpoint that loads must leave a
// state the next round can use: next_round >= 0 and, once a round is done, r*
// with C values and no data row from round next_round or later.
#include <ATen/ATen.h>
#include <torch/serialize/output-archive.h>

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

/// A [rows, cols] tensor of `dtype` filled from the input.
at::Tensor Matrix(ivpost::fuzz::ByteReader& in, int64_t rows, int64_t cols, at::ScalarType dtype) {
  at::Tensor t = at::empty({rows, cols}, at::kDouble);
  double* p = t.data_ptr<double>();
  for (int64_t i = 0; i < rows * cols; ++i) p[i] = in.F32();
  return t.to(dtype);
}

/// The structured checkpoint of the input after its 0 byte, written to `path`.
/// Byte layout: flags, next_round (8), seed (8), rows, r* length, then the
/// values (float32 each for theta and x, int64 for round, float64 for r*).
void WriteStructured(ivpost::fuzz::ByteReader in, const ivpost::inference::SequentialInference& s,
                     const std::string& path) {
  const uint8_t flags = in.U8();
  const int64_t next_round = in.I64();
  const int64_t seed = in.I64();
  const int64_t rows = in.U8() % 16;
  const int64_t condition_size = in.U8() % 4;
  const int64_t d = s.data().theta_dim() + (flags & 0x80 ? 1 : 0);
  const int64_t c = s.data().x_dim();

  torch::serialize::OutputArchive archive;
  // bit 0: the version as a string; bit 1: the seed from the input, not the spec's.
  archive.write("version", flags & 0x01 ? c10::IValue(std::string("1")) : c10::IValue(int64_t{1}));
  archive.write("next_round", c10::IValue(next_round));
  archive.write("seed", c10::IValue(flags & 0x02 ? seed : static_cast<int64_t>(s.options().seed)));
  at::Tensor condition = at::empty({condition_size}, at::kDouble);
  for (int64_t i = 0; i < condition_size; ++i) condition[i] = in.F64();
  // bit 3: r* float32; bit 4: theta float64; bit 5: round float32; bit 6: x 1-D.
  archive.write("condition", flags & 0x08 ? condition.to(at::kFloat) : condition);
  archive.write("theta", Matrix(in, rows, d, flags & 0x10 ? at::kDouble : at::kFloat));
  at::Tensor x = Matrix(in, rows, c, at::kFloat);
  archive.write("x", flags & 0x40 ? x.flatten() : x);
  at::Tensor round = at::empty({rows}, at::kLong);
  for (int64_t i = 0; i < rows; ++i) round[i] = in.I64();
  archive.write("round", flags & 0x20 ? round.to(at::kFloat) : round);
  archive.write("valid", at::ones({rows}, at::kBool));
  // bit 2: no flow member.
  if (!(flags & 0x04)) {
    torch::serialize::OutputArchive flow;
    s.flow()->save(flow);
    archive.write("flow", flow);
  }
  archive.save_to(path);
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const Setup& setup = TinySetup();
  ivpost::inference::SequentialInference inference(setup.space, *setup.simulator, setup.spec.flow,
                                                   setup.spec.inference);
  std::string path;
  if (size > 0 && data[0] == 0) {
    path = (ivpost::fuzz::Scratch().path() / "structured.pt").string();
    WriteStructured(ivpost::fuzz::ByteReader(data + 1, size - 1), inference, path);
  } else {
    if (!ivpost::fuzz::RawTorchArchives()) return 0;
    path = ivpost::fuzz::Scratch().Write(
        "state.pt", std::string_view(reinterpret_cast<const char*>(data), size));
  }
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
