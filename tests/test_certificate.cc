// Certificates on disk, and the ivpost command line run as a separate process
// (what users do): bit-identical log_prob in a fresh process, clear errors,
// finished rounds kept when a simulator dies, and resume.
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <torch/serialize.h>
#include <unistd.h>

#include <array>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <sstream>

#include "ivpost/flows/nsf.h"
#include "ivpost/inference/apt_trainer.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/io/csv.h"
#include "ivpost/io/verified_archive.h"
#include "tests/small_certificate.h"

namespace ivpost::inference {
namespace {
namespace fs = std::filesystem;

struct Result {
  int code;
  std::string out, err;
};

// Runs the ivpost binary with `args`; stdout and stderr captured separately.
Result Ivpost(const std::string& args) {
  const fs::path err_file =
      fs::temp_directory_path() / ("ivpost_err_" + std::to_string(::getpid()));
  const std::string cmd = std::string(IVPOST_BINARY) + " " + args + " 2>" + err_file.string();
  Result r{};
  FILE* pipe = ::popen(cmd.c_str(), "r");
  std::array<char, 4096> buf{};
  while (size_t n = std::fread(buf.data(), 1, buf.size(), pipe)) r.out.append(buf.data(), n);
  const int status = ::pclose(pipe);
  r.code = WIFEXITED(status) ? WEXITSTATUS(status) : -1;
  std::ifstream in(err_file);
  std::stringstream ss;
  ss << in.rdbuf();
  r.err = ss.str();
  fs::remove(err_file);
  return r;
}

fs::path TempDir(const std::string& name) {
  const fs::path d =
      fs::temp_directory_path() / ("ivpost_" + name + "_" + std::to_string(::getpid()));
  fs::remove_all(d);
  fs::create_directories(d);
  return d;
}

Certificate MakeCertificate(bool box_support = false) {
  return testing::SmallCertificate(box_support);
}

TEST(Certificate, RoundTripKeepsEverythingAndLogProbIsBitIdentical) {
  const fs::path dir = TempDir("cert");
  const Certificate c = MakeCertificate();
  SaveCertificate(c, (dir / "c.pt").string());
  const Certificate back = LoadCertificate((dir / "c.pt").string());
  EXPECT_EQ(back.space.names(), c.space.names());
  EXPECT_EQ(back.space.high(), c.space.high());
  EXPECT_EQ(back.condition, c.condition);
  EXPECT_EQ(back.provenance.spec_hash, "abc");
  EXPECT_EQ(back.flow_options.transforms(), 3);
  const at::Tensor theta = at::rand({100, 2}) * 20;
  const at::Tensor r = at::ones({1});
  EXPECT_TRUE(
      at::equal(c.MakePosterior().LogProb(theta, r), back.MakePosterior().LogProb(theta, r)));
  fs::remove_all(dir);
}

int64_t FormatVersion(const fs::path& path) {
  torch::serialize::InputArchive archive;
  archive.load_from(path.string());
  c10::IValue version;
  archive.read("format_version", version);
  return version.toInt();
}

// Box support survives the file (metadata flow.support: box, bounds from the
// parameters); such a file is format 2, an unbounded one stays format 1 so
// that older readers keep reading it.
TEST(Certificate, BoxSupportRoundTripsAsFormatTwoAndUnboundedStaysFormatOne) {
  const fs::path dir = TempDir("cert_box");
  const Certificate c = MakeCertificate(/*box_support=*/true);
  SaveCertificate(c, (dir / "box.pt").string());
  SaveCertificate(MakeCertificate(), (dir / "free.pt").string());
  EXPECT_EQ(FormatVersion(dir / "box.pt"), 2);
  EXPECT_EQ(FormatVersion(dir / "free.pt"), 1);
  const Certificate back = LoadCertificate((dir / "box.pt").string());
  ASSERT_TRUE(back.flow_options.bounded());
  EXPECT_EQ(back.flow_options.support_low(), c.space.low());
  EXPECT_EQ(back.flow_options.support_high(), c.space.high());
  EXPECT_FALSE(LoadCertificate((dir / "free.pt").string()).flow_options.bounded());
  at::Tensor theta =
      c.space.low_tensor() + at::rand({100, 2}) * (c.space.high_tensor() - c.space.low_tensor());
  theta[0][0] = 25.0f;  // outside
  const at::Tensor r = at::ones({1});
  const at::Tensor lp = back.MakePosterior().LogProb(theta, r);
  EXPECT_TRUE(at::equal(c.MakePosterior().LogProb(theta, r), lp));
  EXPECT_EQ(lp[0].item<float>(), -std::numeric_limits<float>::infinity());
  EXPECT_EQ(back.MakePosterior().Acceptance(r, 2000), 1.0);
  // A flow whose box is not the parameters' box is refused, not written.
  Certificate wrong = MakeCertificate(true);
  wrong.flow_options.support_high({20.0, 0.05});
  wrong.flow = flows::Maf(wrong.flow_options);
  EXPECT_THROW(SaveCertificate(wrong, (dir / "wrong.pt").string()), std::invalid_argument);
  EXPECT_FALSE(fs::exists(dir / "wrong.pt"));
  fs::remove_all(dir);
}

TEST(Certificate, FreshProcessLogProbIsBitIdentical) {
  const fs::path dir = TempDir("cert_cli");
  const Certificate c = MakeCertificate();
  SaveCertificate(c, (dir / "c.pt").string());
  at::Tensor theta =
      c.space.low_tensor() + at::rand({64, 2}) * (c.space.high_tensor() - c.space.low_tensor());
  // Columns in a different order than the certificate's: they are matched by name.
  io::WriteCsv((dir / "theta.csv").string(), {"width", "mass"},
               theta.index_select(1, at::tensor(std::vector<int64_t>{1, 0})));
  const Result r = Ivpost("log-prob " + (dir / "c.pt").string() + " --theta " +
                          (dir / "theta.csv").string() + " --context 1.0");
  ASSERT_EQ(r.code, 0) << r.err;
  const io::CsvTable out = io::ParseCsv(r.out, "stdout");
  ASSERT_EQ(out.header, std::vector<std::string>{"log_prob"});
  const at::Tensor expected = c.MakePosterior().LogProb(theta, at::ones({1}));
  EXPECT_TRUE(at::equal(out.values.select(1, 0).to(at::kFloat), expected));
  fs::remove_all(dir);
}

TEST(Certificate, BadFilesGiveOneClearError) {
  const fs::path dir = TempDir("cert_bad");
  auto message = [](const std::string& path) {
    try {
      LoadCertificate(path);
    } catch (const std::runtime_error& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  EXPECT_EQ(message((dir / "missing.pt").string()),
            (dir / "missing.pt").string() + ": certificate file not found");
  std::ofstream(dir / "text.pt") << "hello";
  EXPECT_NE(message((dir / "text.pt").string()).find("not an ivpost certificate"),
            std::string::npos);
  // A torch archive that is some other file (a dataset).
  torch::serialize::OutputArchive other;
  other.write("theta", at::zeros({2, 2}));
  other.save_to((dir / "other.pt").string());
  EXPECT_NE(message((dir / "other.pt").string()).find("not an ivpost certificate"),
            std::string::npos)
      << message((dir / "other.pt").string());
  // A truncated certificate.
  SaveCertificate(MakeCertificate(), (dir / "c.pt").string());
  const auto size = fs::file_size(dir / "c.pt");
  fs::copy_file(dir / "c.pt", dir / "cut.pt");
  fs::resize_file(dir / "cut.pt", size / 2);
  EXPECT_NE(message((dir / "cut.pt").string()).find((dir / "cut.pt").string()), std::string::npos);
  fs::remove_all(dir);
}

// A certificate whose metadata disagrees with its weights: the same file with
// one option of the metadata changed. Every estimator's tensors are checked
// against the shapes its options give, so the error names the tensor at load,
// instead of a torch shape error (or a silent misreading) at the first log_prob.
std::string LoadWithMetadataEdit(const Certificate& c, const fs::path& path,
                                 const std::string& from, const std::string& to) {
  SaveCertificate(c, path.string());
  torch::serialize::InputArchive in = io::LoadVerifiedArchive(path.string(), "?").archive;
  c10::IValue metadata, version;
  in.read("metadata", metadata);
  in.read("format_version", version);
  std::string text = metadata.toStringRef();
  const size_t at = text.find(from);
  if (at == std::string::npos) return "metadata lacks '" + from + "': " + text;
  text.replace(at, from.size(), to);
  torch::serialize::OutputArchive out;
  out.write("format", c10::IValue(std::string("ivpost-certificate")));
  out.write("format_version", version);
  out.write("metadata", c10::IValue(text));
  torch::serialize::OutputArchive flow;
  c.estimator()->save(flow);
  out.write("flow", flow);
  io::SaveVerifiedArchive(out, path.string());
  try {
    LoadCertificate(path.string());
  } catch (const std::runtime_error& e) {
    return e.what();
  }
  return "no error";
}

TEST(Certificate, WeightsOfOtherShapesThanTheMetadataSaysAreRefusedNamingTheTensor) {
  const fs::path dir = TempDir("cert_shapes");
  const Certificate maf = MakeCertificate();
  const std::string wider = LoadWithMetadataEdit(maf, dir / "maf.pt", "hidden: 16", "hidden: 24");
  EXPECT_EQ(
      wider.rfind(
          (dir / "maf.pt").string() + ": certificate flow weights do not match its options: ", 0),
      0u)
      << wider;
  EXPECT_NE(wider.find("has shape [16"), std::string::npos) << wider;
  EXPECT_NE(wider.find("expected [24"), std::string::npos) << wider;

  Certificate nsf;
  nsf.space = maf.space;
  flows::Nsf flow(flows::NsfOptions(2, 1).hidden(8).transforms(2).bins(4).seed(3));
  InitializeFlowParameters(*flow, MakeGenerator(3, 0, Stream::kInit));
  flow->FitStandardization(at::rand({50, 2}), at::rand({50, 1}));
  nsf.set_estimator(flows::Flow(flow));
  nsf.condition = {1.0};
  nsf.context_names = {"reward"};
  nsf.provenance.name = "unit";
  const std::string bins = LoadWithMetadataEdit(nsf, dir / "nsf.pt", "bins: 4", "bins: 5");
  EXPECT_NE(bins.find("do not match its options: "), std::string::npos) << bins;
  EXPECT_NE(bins.find(", expected ["), std::string::npos) << bins;
  // The files as saved load.
  SaveCertificate(maf, (dir / "maf_as_saved.pt").string());
  SaveCertificate(nsf, (dir / "nsf_as_saved.pt").string());
  EXPECT_NO_THROW(LoadCertificate((dir / "maf_as_saved.pt").string()));
  EXPECT_NO_THROW(LoadCertificate((dir / "nsf_as_saved.pt").string()));
  fs::remove_all(dir);
}

TEST(Cli, SampleWritesNamedColumnsInsideTheSupportAndRefusesBadContexts) {
  const fs::path dir = TempDir("cli_sample");
  SaveCertificate(MakeCertificate(), (dir / "c.pt").string());
  const Result ok =
      Ivpost("sample " + (dir / "c.pt").string() + " -n 500 --out " + (dir / "s.csv").string());
  ASSERT_EQ(ok.code, 0) << ok.err;
  const io::CsvTable t = io::ReadCsv((dir / "s.csv").string());
  EXPECT_EQ(t.header, (std::vector<std::string>{"mass", "width"}));
  EXPECT_EQ(t.values.size(0), 500);
  EXPECT_TRUE(MakeCertificate().space.Contains(t.values.to(at::kFloat)).all().item<bool>());
  // Same seed, same samples; stdout when no --out.
  const Result a = Ivpost("sample " + (dir / "c.pt").string() + " -n 20 --seed 3");
  const Result b = Ivpost("sample " + (dir / "c.pt").string() + " -n 20 --seed 3");
  EXPECT_EQ(a.out, b.out);
  const Result bad = Ivpost("sample " + (dir / "c.pt").string() + " --context 1,2");
  EXPECT_EQ(bad.code, 2);
  EXPECT_EQ(bad.err, "ivpost sample: --context: the certificate takes 1 values, got 2\n");
  const Result missing = Ivpost("sample " + (dir / "nope.pt").string());
  EXPECT_EQ(missing.code, 1);
  EXPECT_EQ(missing.err,
            "ivpost sample: " + (dir / "nope.pt").string() + ": certificate file not found\n");
  fs::remove_all(dir);
}

// Issue 15: a full disk while saving gave SIGABRT (c10::Error thrown from the zip
// writer's destructor) and left the temporary. RLIMIT_FSIZE makes writes fail with EFBIG.
TEST(Certificate, ADiskFullSaveThrowsKeepsTheOldCertificateAndLeavesNoTemporary) {
  const fs::path dir = TempDir("full_disk");
  const std::string path = (dir / "c.pt").string();
  SaveCertificate(MakeCertificate(), path);
  const auto before = fs::file_size(path);
  const pid_t pid = ::fork();
  if (pid == 0) {
    ::signal(SIGXFSZ, SIG_IGN);
    const rlimit r{2048, 2048};
    ::setrlimit(RLIMIT_FSIZE, &r);
    try {
      SaveCertificate(MakeCertificate(true), path);
    } catch (const std::runtime_error& e) {
      const std::string m = e.what();
      ::_exit(m == path + ": cannot write: write: " + std::strerror(EFBIG) ? 0 : 3);
    }
    ::_exit(2);
  }
  int status = 0;
  ::waitpid(pid, &status, 0);
  ASSERT_TRUE(WIFEXITED(status)) << "killed by signal " << WTERMSIG(status);
  EXPECT_EQ(WEXITSTATUS(status), 0);
  EXPECT_EQ(fs::file_size(path), before);
  EXPECT_NO_THROW(LoadCertificate(path));
  for (const auto& e : fs::directory_iterator(dir)) EXPECT_EQ(e.path().filename(), "c.pt");
  fs::remove_all(dir);
}

// Issue 15: the temp-then-rename replaced a symlink with a file and /dev/full with a file.
TEST(Cli, SampleOutFollowsSymlinksAndReportsAFullDevice) {
  const fs::path dir = TempDir("cli_sample_out");
  SaveCertificate(MakeCertificate(), (dir / "c.pt").string());
  std::ofstream(dir / "target.csv") << "old\n";
  fs::create_symlink("target.csv", dir / "link.csv");
  const Result ok =
      Ivpost("sample " + (dir / "c.pt").string() + " -n 2 --out " + (dir / "link.csv").string());
  ASSERT_EQ(ok.code, 0) << ok.err;
  EXPECT_TRUE(fs::is_symlink(fs::symlink_status(dir / "link.csv")));
  EXPECT_EQ(io::ReadCsv((dir / "target.csv").string()).values.size(0), 2);
  fs::remove_all(dir);

  struct stat st {};
  if (::stat("/dev/full", &st) != 0 || !S_ISCHR(st.st_mode)) GTEST_SKIP() << "no /dev/full";
  const fs::path cert = TempDir("cli_sample_full") / "c.pt";
  SaveCertificate(MakeCertificate(), cert.string());
  const Result full = Ivpost("sample " + cert.string() + " -n 2 --out /dev/full");
  EXPECT_EQ(full.code, 1);
  EXPECT_EQ(full.err, std::string("ivpost sample: /dev/full: cannot write: write: ") +
                          std::strerror(ENOSPC) + "\n");
  ASSERT_EQ(::lstat("/dev/full", &st), 0);
  EXPECT_TRUE(S_ISCHR(st.st_mode)) << "/dev/full was replaced";
  fs::remove_all(cert.parent_path());
}

TEST(Cli, ValidateRefusesABadSpecWithFileLineAndKey) {
  const fs::path dir = TempDir("cli_validate");
  std::ofstream(dir / "bad.yaml") << "name: x\nparameters:\n  - {name: a, low: 0, high: 1}\n"
                                     "simulator: {type: linear_gaussian}\n"
                                     "inference: {rounds: zero}\n";
  const Result r = Ivpost("validate " + (dir / "bad.yaml").string());
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.err.find((dir / "bad.yaml").string() + ":5: inference.rounds"), std::string::npos)
      << r.err;
  EXPECT_EQ(std::count(r.err.begin(), r.err.end(), '\n'), 1) << r.err;
  fs::remove_all(dir);
}

TEST(CliSlow, CrashedSimulatorKeepsFinishedRoundsAndResumeCompletesTheRun) {
  const fs::path dir = TempDir("cli_resume");
  const std::string script =
      std::string(IVPOST_SOURCE_DIR) + "/tests/data/cli/crash_on_second_batch.py";
  std::ofstream(dir / "spec.yaml")
      << "name: crash\nseed: 3\nparameters:\n  - {name: a, low: -1, high: 1}\n"
         "  - {name: b, low: -1, high: 1}\n"
         "simulator:\n  type: command\n  command: {argv: ["
      << script
      << "], timeout_s: 20}\n"
         "inference:\n  rounds: 3\n  simulations_per_round: 100\n"
         "  flow: {hidden: 10, transforms: 2}\n  training: {max_epochs: 5}\n";
  const fs::path run = dir / "run";
  const Result first = Ivpost("run " + (dir / "spec.yaml").string() + " --out " + run.string());
  EXPECT_EQ(first.code, 1);
  EXPECT_NE(first.err.find("batch 2"), std::string::npos) << first.err;
  EXPECT_NE(first.err.find("status 7"), std::string::npos) << first.err;
  EXPECT_TRUE(fs::exists(run / "round_0" / "simulations.csv"));
  EXPECT_FALSE(fs::exists(run / "round_1"));
  EXPECT_TRUE(fs::exists(run / "certificate.pt"));
  EXPECT_EQ(io::ReadCsv((run / "metrics.csv").string()).values.size(0), 1);

  const Result resumed = Ivpost("run --resume " + run.string());
  // The restarted program fails again at its second batch (round 2 of 3).
  EXPECT_EQ(resumed.code, 1) << resumed.err;
  EXPECT_TRUE(fs::exists(run / "round_1" / "simulations.csv"));
  const Result last = Ivpost("run --resume " + run.string());
  ASSERT_EQ(last.code, 0) << last.err;
  EXPECT_EQ(io::ReadCsv((run / "metrics.csv").string()).values.size(0), 3);
  EXPECT_EQ(LoadCertificate((run / "certificate.pt").string()).provenance.rounds, 3);
  fs::remove_all(dir);
}

}  // namespace
}  // namespace ivpost::inference
