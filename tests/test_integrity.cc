// Every loaded file is verified (issue 15, item 8): certificates, checkpoints and
// dataset files carry a SHA-256 of their records (io/verified_archive.h), checked
// before torch parses anything; damaged files are refused with one line naming the
// file, never loaded into different numbers; NaN or inf weights are refused at load;
// old files load with one warning and `ivpost upgrade` adds the checksum without
// changing a byte of their records.
#include <caffe2/serialize/inline_container.h>
#include <gtest/gtest.h>
#include <torch/script.h>
#include <torch/serialize.h>

#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <limits>
#include <sstream>
#include <string>
#include <vector>

#include "ivpost/envs/analytic/linear_gaussian.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/inference/dataset.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/inference/sequential.h"
#include "ivpost/io/csv.h"
#include "ivpost/io/verified_archive.h"
#include "ivpost/rl/ddpg.h"
#include "ivpost/rl/normalizer.h"
#include "ivpost/util/sha256.h"
#include "tests/small_certificate.h"
#include "tests/test_support.h"

namespace ivpost {
namespace {
namespace fs = std::filesystem;
using inference::Certificate;
using inference::LoadCertificate;
using inference::SaveCertificate;
using testing::ReadFile;

// FIPS 180-4 / NIST CSRC example values ("SHA256.pdf", "SHA2 additional examples").
TEST(Sha256, MatchesTheFipsExampleVectors) {
  EXPECT_EQ(util::Sha256Hex("abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
  EXPECT_EQ(util::Sha256Hex(""),
            "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
  EXPECT_EQ(util::Sha256Hex("abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq"),
            "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1");
  EXPECT_EQ(util::Sha256Hex(std::string(1000000, 'a')),
            "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0");
  // An empty record's storage can be nullptr (a zero-element tensor, as an
  // NSF with one parameter saves): nothing is read (UBSan checks the memcpy).
  {
    util::Sha256 h;
    h.Update("ab", 2);
    h.Update(nullptr, 0);
    h.Update("c", 1);
    EXPECT_EQ(h.HexDigest(), util::Sha256Hex("abc"));
  }
  // Fed in uneven pieces: the same digest.
  const std::string msg(1000, 'x');
  for (size_t piece : {1, 3, 55, 56, 63, 64, 65, 999}) {
    util::Sha256 h;
    for (size_t at = 0; at < msg.size(); at += piece) h.Update(msg.substr(at, piece));
    EXPECT_EQ(h.HexDigest(), util::Sha256Hex(msg)) << piece;
  }
}

Certificate MakeCertificate() { return ::testing::SmallCertificate(); }

void WriteBytes(const fs::path& p, const std::string& bytes) {
  std::ofstream(p, std::ios::binary) << bytes;
}

std::string Flip(std::string bytes, size_t at, size_t n = 64) {
  for (size_t i = at; i < std::min(bytes.size(), at + n); ++i)
    bytes[i] = static_cast<char>(~bytes[i]);
  return bytes;
}

// The error LoadCertificate throws, or "" when it loads.
std::string LoadError(const fs::path& p) {
  try {
    LoadCertificate(p.string());
  } catch (const std::runtime_error& e) {
    return e.what();
  }
  return "";
}

// `bytes` (a zip) rewritten record by record: `edit(name, data)` may change a
// record's bytes, or return false to drop it.
template <typename Edit>
std::string Rewrite(const std::string& bytes, Edit edit) {
  std::istringstream in(bytes);
  caffe2::serialize::PyTorchStreamReader reader(&in);
  std::string out;
  caffe2::serialize::PyTorchStreamWriter writer([&out](const void* d, size_t n) {
    out.append(static_cast<const char*>(d), n);
    return n;
  });
  writer.setMinVersion(reader.version());
  for (const std::string& name : reader.getAllRecords()) {
    if (name == "version" || name == ".data/version") continue;
    auto [ptr, size] = reader.getRecord(name);
    std::string data(static_cast<const char*>(ptr.get()), size);
    if (!edit(name, data)) continue;
    writer.writeRecord(name, data.data(), data.size());
  }
  writer.writeEndOfFile();
  return out;
}

size_t RecordOffset(const std::string& bytes, const std::string& name) {
  std::istringstream in(bytes);
  caffe2::serialize::PyTorchStreamReader reader(&in);
  return reader.getRecordOffset(name);
}

// A file as ivpost wrote it before integrity records: `path` (an upgraded file
// under results/, which has the record but no data.pkl marker) without its
// record.
std::string Legacy(const fs::path& path) {
  return Rewrite(ReadFile(path), [](const std::string& name, std::string&) {
    return name != io::kIntegrityRecordName;
  });
}

class Integrity : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = testing::TempDir("integrity",
                            ::testing::UnitTest::GetInstance()->current_test_info()->name());
  }
  void TearDown() override { fs::remove_all(dir_); }
  fs::path dir_;
};

TEST_F(Integrity, FlippedBytesInATensorOrTheMetadataAreAChecksumMismatch) {
  const fs::path good = dir_ / "c.pt";
  SaveCertificate(MakeCertificate(), good.string());
  const std::string bytes = ReadFile(good);
  ASSERT_EQ(LoadError(good), "");
  const fs::path bad = dir_ / "bad.pt";
  const std::string mismatch = bad.string() + ": corrupt: checksum mismatch (integrity format 1)";
  WriteBytes(bad, Flip(bytes, bytes.size() / 2));  // 64 bytes in the middle
  EXPECT_EQ(LoadError(bad), mismatch);
  WriteBytes(bad, Flip(bytes, RecordOffset(bytes, "data/0"), 4));  // a tensor
  EXPECT_EQ(LoadError(bad), mismatch);
  WriteBytes(bad, Flip(bytes, RecordOffset(bytes, "data.pkl") + 40, 8));  // keys, shapes, YAML
  EXPECT_EQ(LoadError(bad), mismatch);
}

// Every 64-byte flip anywhere in the file, headers included: a one-line
// "corrupt" error naming the file, or (in the zip's alignment padding, which
// torch never reads) the very same numbers. Never different numbers, never an abort.
TEST_F(Integrity, NoFlipAnywhereLoadsDifferentNumbers) {
  const Certificate c = MakeCertificate();
  const fs::path good = dir_ / "c.pt";
  SaveCertificate(c, good.string());
  const std::string bytes = ReadFile(good);
  const at::Tensor theta =
      c.space.low_tensor() + at::rand({50, 2}) * (c.space.high_tensor() - c.space.low_tensor());
  const at::Tensor want = c.MakePosterior().LogProb(theta, at::ones({1}));
  const fs::path bad = dir_ / "bad.pt";
  int refused = 0, harmless = 0;
  for (size_t at = 0; at < bytes.size(); at += 61) {
    WriteBytes(bad, Flip(bytes, at));
    try {
      const Certificate back = LoadCertificate(bad.string());
      EXPECT_TRUE(at::equal(back.MakePosterior().LogProb(theta, at::ones({1})), want)) << at;
      ++harmless;
    } catch (const std::runtime_error& e) {
      const std::string m = e.what();
      EXPECT_EQ(m.rfind(bad.string() + ": ", 0), 0u) << m;
      EXPECT_NE(m.find("corrupt"), std::string::npos) << at << ": " << m;
      EXPECT_EQ(m.find('\n'), std::string::npos) << m;
      ++refused;
    }
  }
  EXPECT_GT(refused, 10 * std::max(harmless, 1)) << refused << " refused, " << harmless;
  std::printf("%d flips refused, %d in padding loaded the same numbers\n", refused, harmless);
}

// An old file has no digest, so damage to a tensor's bytes goes unseen (the
// warning says so); damage that torch notices is still one line, never an abort.
TEST_F(Integrity, DamagedLegacyFilesGiveOneLineNeverAnAbort) {
  const std::string bytes =
      Legacy(fs::path(IVPOST_SOURCE_DIR) /
             "results/task_selection/certificates/s0_mass_h/push/certificate.pt");
  const fs::path bad = dir_ / "bad.pt";
  int refused = 0, loaded = 0;
  for (size_t at = 0; at < bytes.size(); at += 1021) {
    WriteBytes(bad, Flip(bytes, at));
    const std::string m = LoadError(bad);
    if (m.empty()) {
      ++loaded;
      continue;
    }
    EXPECT_EQ(m.rfind(bad.string() + ": ", 0), 0u) << m;
    EXPECT_EQ(m.find('\n'), std::string::npos) << m;
    ++refused;
  }
  EXPECT_GT(refused, 0);
  std::printf("old file: %d flips refused, %d loaded unchecked\n", refused, loaded);
}

TEST_F(Integrity, TruncatedFilesAndShortenedTensorsAreRefused) {
  const fs::path good = dir_ / "c.pt";
  SaveCertificate(MakeCertificate(), good.string());
  const std::string bytes = ReadFile(good);
  const fs::path bad = dir_ / "bad.pt";
  for (size_t keep : {bytes.size() - 1, bytes.size() - 22, bytes.size() / 2, size_t{100}}) {
    WriteBytes(bad, bytes.substr(0, keep));
    const std::string m = LoadError(bad);
    EXPECT_EQ(m.rfind(bad.string() + ": corrupt: ", 0), 0u) << keep << ": " << m;
  }
  // A tensor record 4 bytes short, the zip itself well-formed.
  WriteBytes(bad, Rewrite(bytes, [](const std::string& name, std::string& data) {
               if (name == "data/3") data.resize(data.size() - 4);
               return true;
             }));
  EXPECT_EQ(LoadError(bad), bad.string() + ": corrupt: checksum mismatch (integrity format 1)");
  // The integrity record removed from a file that says it has one.
  WriteBytes(bad, Rewrite(bytes, [](const std::string& name, std::string&) {
               return name != io::kIntegrityRecordName;
             }));
  EXPECT_EQ(LoadError(bad), bad.string() + ": corrupt: the integrity record is missing");
  // A newer integrity format.
  WriteBytes(bad, Rewrite(bytes, [](const std::string& name, std::string& data) {
               if (name == io::kIntegrityRecordName) data.replace(0, 18, "ivpost-integrity 2");
               return true;
             }));
  EXPECT_EQ(LoadError(bad), bad.string() + ": format 2 is newer than this ivpost reads (max 1)");
}

TEST_F(Integrity, NonFiniteWeightsAreRefusedAtLoad) {
  const fs::path p = dir_ / "nan.pt";
  for (const std::string& which : {"parameter", "buffer"}) {
    Certificate c = MakeCertificate();
    std::string name;
    {
      torch::NoGradGuard no_grad;
      const auto tensors =
          which == "parameter" ? c.flow->named_parameters() : c.flow->named_buffers();
      for (const auto& t : tensors) {
        if (!t.value().is_floating_point()) continue;  // permutations are int64
        name = t.key();
        if (which == "parameter") {
          t.value().view(-1)[0] = NAN;
        } else {
          t.value().fill_(std::numeric_limits<float>::infinity());
        }
        break;
      }
    }
    ASSERT_FALSE(name.empty());
    SaveCertificate(c, p.string());
    EXPECT_EQ(LoadError(p),
              p.string() + ": corrupt: non-finite values in flow " + which + " '" + name + "'");
  }
}

// The lines of `out` that are no log lines ("[time] warning ...").
std::string Csv(const std::string& out) {
  std::istringstream in(out);
  std::string line, csv;
  while (std::getline(in, line)) {
    if (!line.empty() && line[0] != '[') csv += line + "\n";
  }
  return csv;
}

// Old files (no integrity record) load with one warning; `ivpost upgrade` adds
// the record, every other record byte for byte the same, the numbers identical.
TEST_F(Integrity, LegacyFilesLoadWithAWarningAndUpgradeKeepsEveryByte) {
  const fs::path root = IVPOST_SOURCE_DIR;
  const fs::path cert = dir_ / "certificate.pt", ckpt = dir_ / "state.pt";
  const std::string old_cert =
      Legacy(root / "results/task_selection/certificates/s0_mass_h/push/certificate.pt");
  const std::string old_ckpt =
      Legacy(root / "results/task_selection/certificates/s0_mass_h/push/checkpoint/state.pt");
  WriteBytes(cert, old_cert);
  WriteBytes(ckpt, old_ckpt);
  const std::string bin = IVPOST_BINARY;

  testing::ShellResult r = testing::Shell(bin + " sample " + cert.string() + " -n 5 --seed 2");
  ASSERT_EQ(r.code, 0) << r.out;
  const std::string warning =
      cert.string() + ": unverified: written before ivpost checked file integrity";
  EXPECT_NE(r.out.find(warning), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("'ivpost upgrade " + cert.string() + "' adds a checksum"), std::string::npos)
      << r.out;
  const std::string samples = Csv(r.out);
  const Certificate before = LoadCertificate(cert.string());

  r = testing::Shell(bin + " upgrade " + cert.string() + " " + ckpt.string());
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find(cert.string() + ": upgraded"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find(ckpt.string() + ": upgraded"), std::string::npos) << r.out;
  for (const auto& [path, old] : {std::pair{cert, old_cert}, std::pair{ckpt, old_ckpt}}) {
    const std::string now = ReadFile(path);
    std::vector<std::string> kept;
    Rewrite(now, [&](const std::string& name, std::string& data) {
      if (name != io::kIntegrityRecordName) kept.push_back(name + "=" + data);
      return true;
    });
    std::vector<std::string> was;
    Rewrite(old, [&](const std::string& name, std::string& data) {
      was.push_back(name + "=" + data);
      return true;
    });
    std::sort(kept.begin(), kept.end());
    std::sort(was.begin(), was.end());
    EXPECT_TRUE(kept == was) << path;
    EXPECT_TRUE(io::LoadVerifiedArchive(path.string(), "x").verified) << path;
  }
  r = testing::Shell(bin + " sample " + cert.string() + " -n 5 --seed 2");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_EQ(r.out.find("unverified"), std::string::npos) << r.out;
  EXPECT_EQ(Csv(r.out), samples);  // the same draws
  const Certificate after = LoadCertificate(cert.string());
  const at::Tensor theta =
      before.space.low_tensor() + at::rand({100, before.space.dim()}) *
                                      (before.space.high_tensor() - before.space.low_tensor());
  EXPECT_TRUE(at::equal(before.MakePosterior().LogProb(theta, before.condition_tensor()),
                        after.MakePosterior().LogProb(theta, after.condition_tensor())));
  // Again: left as it is.
  const std::string upgraded = ReadFile(cert);
  r = testing::Shell(bin + " upgrade " + cert.string());
  EXPECT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("already verified"), std::string::npos) << r.out;
  EXPECT_EQ(ReadFile(cert), upgraded);
  // A damaged file is refused, not rewritten; a missing one too; exit 1.
  WriteBytes(cert, Flip(upgraded, upgraded.size() / 2));
  r = testing::Shell(bin + " upgrade " + cert.string() + " " + (dir_ / "none.pt").string());
  EXPECT_EQ(r.code, 1) << r.out;
  EXPECT_NE(r.out.find(cert.string() + ": corrupt: checksum mismatch"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find((dir_ / "none.pt").string() + ": cannot read"), std::string::npos) << r.out;
  r = testing::Shell(bin + " upgrade --help");
  EXPECT_EQ(r.code, 0);
  EXPECT_NE(r.out.find("integrity record"), std::string::npos) << r.out;
}

// The commands: one line, exit 1, for a damaged certificate and for NaN weights
// (which used to make sample and explain spin until max_seconds).
TEST_F(Integrity, CommandsRefuseDamagedAndNonFiniteCertificatesWithOneLine) {
  const fs::path good = dir_ / "c.pt", bad = dir_ / "bad.pt", nan = dir_ / "nan.pt";
  SaveCertificate(MakeCertificate(), good.string());
  const std::string bytes = ReadFile(good);
  WriteBytes(bad, Flip(bytes, bytes.size() / 2));
  Certificate c = MakeCertificate();
  {
    torch::NoGradGuard no_grad;
    for (auto& p : c.flow->named_parameters()) p.value().fill_(NAN);
  }
  SaveCertificate(c, nan.string());
  io::WriteCsv((dir_ / "theta.csv").string(), {"mass", "width"}, at::ones({2, 2}));
  const std::string bin = IVPOST_BINARY;
  for (const std::string& cmd :
       {std::string("sample CERT -n 3"), std::string("explain CERT --samples 100"),
        "log-prob CERT --theta " + (dir_ / "theta.csv").string()}) {
    for (const fs::path& f : {bad, nan}) {
      std::string line = cmd;
      line.replace(line.find("CERT"), 4, f.string());
      const testing::ShellResult r = testing::Shell(bin + " " + line);
      EXPECT_EQ(r.code, 1) << line << ": " << r.out;
      EXPECT_EQ(std::count(r.out.begin(), r.out.end(), '\n'), 1) << line << ": " << r.out;
      EXPECT_NE(r.out.find(f.string() + ": corrupt: " +
                           (f == bad ? "checksum mismatch" : "non-finite values in flow")),
                std::string::npos)
          << line << ": " << r.out;
    }
  }
}

TEST_F(Integrity, DatasetAndDdpgArchivesAreVerifiedToo) {
  inference::Dataset d(2, 1);
  d.Append(at::rand({40, 2}), at::rand({40, 1}), 0);
  const fs::path p = dir_ / "data.pt";
  d.Save(p.string());
  const std::string bytes = ReadFile(p);
  WriteBytes(p, Flip(bytes, RecordOffset(bytes, "data/0") + 8, 8));
  try {
    inference::Dataset::Load(p.string());
    ADD_FAILURE() << "loaded";
  } catch (const std::runtime_error& e) {
    EXPECT_EQ(std::string(e.what()),
              p.string() + ": corrupt: checksum mismatch (integrity format 1)");
  }
  // DDPG weights (the HER checkpoint's agent): NaN refused when loaded.
  rl::DdpgOptions o;
  o.hidden = 8;
  o.layers = 1;
  rl::DdpgAgent a(4, 3, 2, o, 1);
  {
    torch::NoGradGuard no_grad;
    a.critic()->named_parameters().begin()->value().view(-1)[0] = NAN;
  }
  torch::serialize::OutputArchive out;
  a.Save(out);
  const fs::path f = dir_ / "agent.pt";
  io::SaveVerifiedArchive(out, f.string());
  io::LoadedArchive in = io::LoadVerifiedArchive(f.string(), "not an agent");
  EXPECT_TRUE(in.verified);
  rl::DdpgAgent b(4, 3, 2, o, 2);
  try {
    b.Load(in.archive);
    ADD_FAILURE() << "loaded";
  } catch (const std::runtime_error& e) {
    EXPECT_EQ(std::string(e.what()), "corrupt: non-finite values in critic parameter '" +
                                         a.critic()->named_parameters().begin()->key() + "'");
  }
}

TEST_F(Integrity, NonFiniteNormaliserStatisticsAreRefused) {
  rl::Normalizer a(3);
  const float rows[] = {1, 2, 3, 4, NAN, 6};
  a.Update(rows, 2);
  torch::serialize::OutputArchive out;
  a.Save(out, "o_norm");
  const fs::path f = dir_ / "norm.pt";
  io::SaveVerifiedArchive(out, f.string());
  io::LoadedArchive in = io::LoadVerifiedArchive(f.string(), "not a normaliser");
  rl::Normalizer b(3);
  try {
    b.Load(in.archive, "o_norm");
    ADD_FAILURE() << "loaded";
  } catch (const std::runtime_error& e) {
    EXPECT_EQ(std::string(e.what()), "corrupt: non-finite values in normaliser o_norm statistics");
  }
}

// Any torch zip (a TorchScript module here) can carry the record; torch.jit.load
// in C++ and Python reads the file as before.
TEST_F(Integrity, TorchScriptModulesCanCarryTheRecordAndStillLoad) {
  torch::jit::Module m("__torch__.Probe");
  m.register_buffer("w", at::arange(6, at::kFloat));
  const fs::path p = dir_ / "module.pt";
  io::SaveVerifiedZip(p.string(), [&](std::ostream& out) { m.save(out); });
  bool verified = false;
  std::istringstream in(io::ReadVerifiedZip(p.string(), "not a module", &verified));
  EXPECT_TRUE(verified);
  EXPECT_TRUE(at::equal(torch::jit::load(in).attr("w").toTensor(), at::arange(6, at::kFloat)));
  if (testing::PythonHasTorch()) {
    const testing::ShellResult r = testing::Shell(
        std::string(testing::kPython) + " -c \"import torch; print(torch.jit.load('" + p.string() +
        "').w.sum().item())\" && " + testing::kPython +
        " " IVPOST_SOURCE_DIR "/tools/archive_integrity.py " + p.string());
    EXPECT_EQ(r.code, 0) << r.out;
    EXPECT_NE(r.out.find("15.0\n" + p.string() + ": ok"), std::string::npos) << r.out;
  }
  const std::string bytes = ReadFile(p);
  WriteBytes(p, Flip(bytes, RecordOffset(bytes, "data/0"), 4));
  try {
    io::ReadVerifiedZip(p.string(), "not a module");
    ADD_FAILURE() << "read";
  } catch (const std::runtime_error& e) {
    EXPECT_EQ(std::string(e.what()),
              p.string() + ": corrupt: checksum mismatch (integrity format 1)");
  }
  if (testing::PythonHasTorch()) {
    const testing::ShellResult r =
        testing::Shell(std::string(testing::kPython) +
                       " " IVPOST_SOURCE_DIR "/tools/archive_integrity.py " + p.string());
    EXPECT_EQ(r.code, 1) << r.out;
    EXPECT_NE(r.out.find(p.string() + ": corrupt"), std::string::npos) << r.out;
  }
}

TEST_F(Integrity, ACheckpointWithNonFiniteWeightsIsRefused) {
  envs::LinearGaussianSpec spec;
  spec.noise_std = 0.3;
  envs::LinearGaussianSimulator sim(spec, 2);
  const inference::ParameterSpace space({"a", "b"}, {-3, -3}, {3, 3});
  const flows::MafOptions fo = flows::MafOptions(2, 2).hidden(8).transforms(1).seed(1);
  inference::SequentialOptions so;
  so.rounds = 1;
  so.simulations_per_round = 50;
  so.condition.kind = inference::ConditionRule::Kind::kFixed;
  so.condition.value = {0.3, -0.4};
  so.training.max_epochs = 2;
  so.seed = 1;
  inference::SequentialInference run(space, sim, fo, so);
  run.Run();
  {
    torch::NoGradGuard no_grad;
    run.flow()->named_parameters().begin()->value().view(-1)[1] = -INFINITY;
  }
  const fs::path p = dir_ / "state.pt";
  run.SaveCheckpoint(p.string());
  inference::SequentialInference fresh(space, sim, fo, so);
  try {
    fresh.LoadCheckpoint(p.string());
    ADD_FAILURE() << "loaded";
  } catch (const std::runtime_error& e) {
    EXPECT_EQ(std::string(e.what()), p.string() +
                                         ": corrupt: non-finite values in flow parameter '" +
                                         run.flow()->named_parameters().begin()->key() + "'");
  }
  EXPECT_EQ(fresh.next_round(), 0);
}

// `run --resume` from a damaged checkpoint: refused with the file's name, the
// run directory untouched; with the good file back the run continues.
TEST_F(Integrity, ResumeFromADamagedCheckpointIsRefusedAndLosesNothing) {
  const fs::path spec = dir_ / "spec.yaml", run = dir_ / "run";
  std::ofstream(spec) << "name: ig\nseed: 3\nparameters:\n  - {name: a, low: -3, high: 3}\n"
                         "simulator: {type: linear_gaussian, workers: 1}\n"
                         "inference:\n  rounds: 1\n  simulations_per_round: 50\n"
                         "  condition: {value: [0.5]}\n"
                         "  flow: {hidden: 8, transforms: 1}\n  training: {max_epochs: 2}\n";
  ::setenv("IVPOST_TOOLS_DIR", (dir_ / "no_tools").c_str(), 1);  // no plots: faster
  const std::string bin = IVPOST_BINARY;
  testing::ShellResult r = testing::Shell(bin + " run " + spec.string() + " --out " + run.string());
  ASSERT_EQ(r.code, 0) << r.out;
  std::string text = ReadFile(run / "spec.yaml");
  text.replace(text.find("rounds: 1"), 9, "rounds: 2");
  std::ofstream(run / "spec.yaml") << text;
  const fs::path state = run / "checkpoint" / "state.pt";
  const std::string good = ReadFile(state), certificate = ReadFile(run / "certificate.pt");
  // 64 bytes in the middle (a zip header here: the data of 50 simulations is
  // small), then 64 bytes of the simulations' theta.
  for (const size_t at : {good.size() / 2, RecordOffset(good, "data/1")}) {
    WriteBytes(state, Flip(good, at));
    const std::string damaged = ReadFile(state);
    r = testing::Shell(bin + " run --resume " + run.string());
    EXPECT_EQ(r.code, 1) << r.out;
    EXPECT_NE(r.out.find("ivpost run: " + state.string() + ": corrupt: "), std::string::npos)
        << r.out;
    if (at != good.size() / 2) {
      EXPECT_NE(r.out.find(state.string() + ": corrupt: checksum mismatch (integrity format 1)"),
                std::string::npos)
          << r.out;
    }
    EXPECT_EQ(ReadFile(state), damaged);
    EXPECT_EQ(ReadFile(run / "certificate.pt"), certificate);
    EXPECT_FALSE(fs::exists(run / "round_1"));
  }
  WriteBytes(state, good);
  r = testing::Shell(bin + " run --resume " + run.string());
  EXPECT_EQ(r.code, 0) << r.out;
  EXPECT_TRUE(fs::exists(run / "round_1"));
  ::unsetenv("IVPOST_TOOLS_DIR");
}

}  // namespace
}  // namespace ivpost
