// Fuzzes the certificate loader (inference::LoadCertificate in
// ivpost/inference/certificate.h), which takes a path, so every input becomes
// a scratch file in memory. Two kinds of input:
//  - raw (first byte not 0): the bytes are the file. Most mutations of a
//    torch zip archive fail in torch's zip reader (not instrumented, so
//    libFuzzer cannot see past its CRCs) and, once certificates carry one, at
//    the content checksum;
//  - structured (first byte 0): byte 1 is the format version, byte 2 holds
//    flags (bit 0: a wrong format tag; bit 1: no flow member), the rest is the
//    metadata YAML; the harness writes the archive with torch's OutputArchive
//    and the flow of fuzz/corpus/certificate/tiny_unbounded.pt, so that the
//    loader's reading of the metadata is what gets fuzzed.
// certificate.h promises a std::runtime_error "<path>: <what is wrong>" for
// any file that is not a usable certificate, so every error must start with
// the path. A certificate that loads also builds its posterior.
//
// Seeds of the structured kind come from the raw seeds: with
// IVPOST_FUZZ_STRUCTURED_SEED=FILE set, a raw input that holds readable
// metadata is written to FILE in the structured form (fuzz/make_seeds.sh).
#include <ATen/Parallel.h>
#include <torch/serialize/input-archive.h>
#include <torch/serialize/output-archive.h>

#include <cstdlib>
#include <fstream>
#include <string>

#include "fuzz/fuzz_config.h"
#include "fuzz/fuzz_support.h"
#include "ivpost/inference/certificate.h"

namespace {

/// The flow of the tiny seed certificate, for structured inputs.
const ivpost::inference::Certificate& SeedCertificate() {
  static const auto* c = new ivpost::inference::Certificate(ivpost::inference::LoadCertificate(
      IVPOST_FUZZ_SOURCE_DIR "/fuzz/corpus/certificate/tiny_unbounded.pt"));
  return *c;
}

void WriteStructured(ivpost::fuzz::ByteReader in, const std::string& path) {
  const int64_t version = static_cast<int8_t>(in.U8());
  const uint8_t flags = in.U8();
  torch::serialize::OutputArchive archive;
  archive.write("format", c10::IValue(std::string(flags & 0x01 ? "ivpost-certificat"
                                                               : "ivpost-certificate")));
  archive.write("format_version", c10::IValue(version));
  archive.write("metadata", c10::IValue(in.Rest()));
  if (!(flags & 0x02)) {
    torch::serialize::OutputArchive flow;
    SeedCertificate().flow->save(flow);
    archive.write("flow", flow);
  }
  archive.save_to(path);
}

/// With IVPOST_FUZZ_STRUCTURED_SEED set: `path`'s version and metadata as a structured input.
void MaybeWriteStructuredSeed(const std::string& path) {
  const char* out = std::getenv("IVPOST_FUZZ_STRUCTURED_SEED");
  if (!out) return;
  try {
    torch::serialize::InputArchive archive;
    c10::IValue version, metadata;
    archive.load_from(path);
    archive.read("format_version", version);
    archive.read("metadata", metadata);
    std::ofstream seed(out, std::ios::binary);
    seed << '\0' << static_cast<char>(version.toInt()) << '\0' << metadata.toStringRef();
  } catch (const std::exception&) {
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  ivpost::fuzz::OneTorchThread();
  std::string path;
  if (size > 0 && data[0] == 0) {
    path = (ivpost::fuzz::Scratch().path() / "structured.pt").string();
    WriteStructured(ivpost::fuzz::ByteReader(data + 1, size - 1), path);
  } else {
    if (!ivpost::fuzz::RawTorchArchives()) return 0;
    path = ivpost::fuzz::Scratch().Write(
        "certificate.pt", std::string_view(reinterpret_cast<const char*>(data), size));
    MaybeWriteStructuredSeed(path);
  }
  ivpost::fuzz::ExpectCleanOutcome({/*one_line=*/false, /*prefixes=*/{path + ": "}}, [&] {
    const ivpost::inference::Certificate c = ivpost::inference::LoadCertificate(path);
    (void)c.MakePosterior();
    (void)c.condition_tensor();
  });
  return 0;
}
