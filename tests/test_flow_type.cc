// The estimator is selectable (inference.flow.type: maf | nsf): the Flow
// handle over both modules, an NSF run end to end through the CLI (certificate
// written, reloaded, sampled, refused by export-cert), NSF checkpoints and
// resume, NSF certificates (format version 3) and the spec keys.
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <string>

#include "ivpost/envs/analytic/linear_gaussian.h"
#include "ivpost/experiment/spec.h"
#include "ivpost/flows/conditional_flow.h"
#include "ivpost/inference/apt_trainer.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/inference/certificate_export.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/inference/sequential.h"
#include "ivpost/io/verified_archive.h"
#include "tests/test_support.h"

namespace ivpost {
namespace {
namespace fs = std::filesystem;

// Runs ivpost with `args` (no spaces in them) and waits for it.
testing::ShellResult Ivpost(const std::string& args) {
  return testing::Shell(std::string(IVPOST_BINARY) + " " + args);
}

fs::path TempDir(const std::string& name) {
  const fs::path dir =
      fs::temp_directory_path() / ("ivpost_flowtype_" + std::to_string(::getpid()) + "_" + name);
  fs::remove_all(dir);
  fs::create_directories(dir);
  return dir;
}

inference::ParameterSpace Space() {
  return inference::ParameterSpace({"a", "b"}, {-3, -3}, {3, 3});
}

flows::NsfOptions SmallNsf(bool box) {
  flows::NsfOptions o = flows::NsfOptions(2, 2).hidden(8).transforms(2).bins(4).seed(11);
  if (box) o.support_low({-3, -3}).support_high({3, 3});
  return o;
}

TEST(FlowHandle, SharesTheModuleItWrapsAndClonesDeeply) {
  flows::Maf maf(flows::MafOptions(2, 1).hidden(8).transforms(1));
  const flows::Flow handle = maf;
  EXPECT_EQ(handle->type(), flows::FlowType::kMaf);
  EXPECT_EQ(handle.maf().get(), maf.get());
  EXPECT_FALSE(handle.nsf());
  EXPECT_EQ(&handle->module(), static_cast<torch::nn::Module*>(maf.get()));

  const flows::Flow nsf = flows::MakeFlow(SmallNsf(false));
  ASSERT_TRUE(nsf.nsf());
  EXPECT_EQ(nsf->type(), flows::FlowType::kNsf);
  EXPECT_EQ(nsf->features(), 2);
  EXPECT_EQ(nsf->context_features(), 2);
  EXPECT_FALSE(nsf->bounded());
  EXPECT_TRUE(flows::MakeFlow(SmallNsf(true))->bounded());

  const flows::Flow copy = nsf->Clone();
  ASSERT_EQ(copy->type(), flows::FlowType::kNsf);
  const at::Tensor theta = at::randn({5, 2}), x = at::randn({5, 2});
  EXPECT_TRUE(at::equal(copy->LogProb(theta, x), nsf->LogProb(theta, x)));
  {
    torch::NoGradGuard no_grad;
    for (auto& p : copy->parameters()) p.add_(0.5);
  }
  EXPECT_FALSE(at::equal(copy->LogProb(theta, x), nsf->LogProb(theta, x)));
}

TEST(FlowHandle, SeededInitializationOfAnNsfIsAPureFunctionOfTheGenerator) {
  const flows::Flow a = flows::MakeFlow(SmallNsf(false)), b = flows::MakeFlow(SmallNsf(false));
  inference::InitializeFlowParameters(*a, at::detail::createCPUGenerator(3));
  inference::InitializeFlowParameters(*b, at::detail::createCPUGenerator(3));
  const auto pa = a->named_parameters(), pb = b->named_parameters();
  ASSERT_EQ(pa.size(), pb.size());
  for (size_t i = 0; i < pa.size(); ++i) {
    EXPECT_TRUE(at::equal(pa[i].value(), pb[i].value())) << pa[i].key();
    // nflows' near-zero last layer of each residual block, identity LU layers.
    if (pa[i].key().find("_second") != std::string::npos) {
      EXPECT_LE(pa[i].value().abs().max().item<double>(), 1e-3) << pa[i].key();
    }
    if (pa[i].key().find("lu_lower") != std::string::npos) {
      EXPECT_EQ(pa[i].value().abs().max().item<double>(), 0.0) << pa[i].key();
    }
  }
  // The LU layers start at the identity, so with the spline near the identity
  // too the flow is nearly the standard normal on the z-scored theta.
  const at::Tensor theta = at::zeros({1, 2}), x = at::zeros({1, 2});
  EXPECT_TRUE(std::isfinite(a->LogProb(theta, x).item<double>()));
}

envs::LinearGaussianSpec TaskSpec() {
  envs::LinearGaussianSpec s;
  s.matrix = {{1.0, 0.5}, {0.0, 1.0}};
  s.noise_std = 0.3;
  return s;
}

inference::SequentialOptions SmallLoop(int64_t rounds) {
  inference::SequentialOptions o;
  o.rounds = rounds;
  o.simulations_per_round = 150;
  o.condition.kind = inference::ConditionRule::Kind::kFixed;
  o.condition.value = {0.3, -0.4};
  o.training.max_epochs = 4;
  o.seed = 11;
  return o;
}

TEST(NsfSequential, ResumeEqualsUninterruptedAndAMafSpecRefusesTheCheckpoint) {
  envs::LinearGaussianSimulator sim(TaskSpec(), 2);
  const flows::FlowOptions fo = SmallNsf(true);
  inference::SequentialInference a(Space(), sim, fo, SmallLoop(3));
  a.Run();
  ASSERT_EQ(a.flow()->type(), flows::FlowType::kNsf);

  const fs::path dir = TempDir("resume");
  const std::string ckpt = (dir / "state.pt").string();
  inference::SequentialInference first(Space(), sim, fo, SmallLoop(2));
  first.Run();
  first.SaveCheckpoint(ckpt);
  EXPECT_EQ(inference::SequentialInference::SavedRounds(ckpt), 2);
  inference::SequentialInference resumed(Space(), sim, fo, SmallLoop(3));
  resumed.LoadCheckpoint(ckpt);
  EXPECT_EQ(resumed.next_round(), 2);
  resumed.Run();
  const at::Tensor probe = at::rand({64, 2}) * 6 - 3;
  const at::Tensor xo = at::tensor(std::vector<float>{0.3f, -0.4f});
  EXPECT_TRUE(at::equal(a.flow()->LogProb(probe, xo), resumed.flow()->LogProb(probe, xo)));
  EXPECT_TRUE(at::equal(a.data().theta(), resumed.data().theta()));

  // A spec of the other type gets one line naming the key, and nothing changes.
  inference::SequentialInference maf(
      Space(), sim, flows::MafOptions(2, 2).hidden(8).transforms(2).seed(11), SmallLoop(3));
  try {
    maf.LoadCheckpoint(ckpt);
    ADD_FAILURE() << "a MAF run loaded an NSF checkpoint";
  } catch (const std::runtime_error& e) {
    EXPECT_EQ(std::string(e.what()),
              ckpt + ": checkpoint flow is nsf, the spec's maf (inference.flow.type)");
  }
  EXPECT_EQ(maf.next_round(), 0);
  fs::remove_all(dir);
}

inference::Certificate NsfCertificate(bool box) {
  inference::Certificate c;
  c.space = Space();
  c.condition = {0.3, -0.4};
  c.context_names = {"x0", "x1"};
  const flows::Flow flow = flows::MakeFlow(SmallNsf(box));
  inference::InitializeFlowParameters(*flow,
                                      inference::MakeGenerator(4, 0, inference::Stream::kInit));
  flow->FitStandardization(at::rand({50, 2}) * 6 - 3, at::randn({50, 2}));
  flow->eval();
  c.set_estimator(flow);
  return c;
}

int64_t FormatVersion(const std::string& path) {
  torch::serialize::InputArchive archive = io::LoadVerifiedArchive(path, "?").archive;
  c10::IValue version;
  archive.read("format_version", version);
  return version.toInt();
}

TEST(NsfCertificate, RoundTripsAsFormatThreeWithItsOptionsAndBitIdenticalLogProb) {
  const fs::path dir = TempDir("cert");
  for (bool box : {false, true}) {
    const inference::Certificate c = NsfCertificate(box);
    ASSERT_TRUE(c.nsf);
    ASSERT_FALSE(c.flow);
    const std::string path = (dir / (box ? "box.pt" : "free.pt")).string();
    inference::SaveCertificate(c, path);
    EXPECT_EQ(FormatVersion(path), 3);
    const inference::Certificate back = inference::LoadCertificate(path);
    ASSERT_TRUE(back.nsf);
    EXPECT_FALSE(back.flow);
    EXPECT_EQ(back.estimator_options().type, flows::FlowType::kNsf);
    EXPECT_EQ(back.nsf_options.bins(), 4);
    EXPECT_EQ(back.nsf_options.hidden(), 8);
    EXPECT_EQ(back.nsf_options.transforms(), 2);
    EXPECT_EQ(back.nsf_options.tail_bound(), 3.0);
    EXPECT_EQ(back.nsf_options.bounded(), box);
    const at::Tensor theta = at::rand({100, 2}) * 6 - 3;
    const at::Tensor r = c.condition_tensor();
    EXPECT_TRUE(
        at::equal(c.MakePosterior().LogProb(theta, r), back.MakePosterior().LogProb(theta, r)));
  }
  // A MAF certificate keeps the versions older readers read.
  inference::Certificate maf;
  maf.space = Space();
  maf.condition = {0.3};
  maf.context_names = {"reward"};
  maf.flow_options = flows::MafOptions(2, 1).hidden(8).transforms(1);
  maf.flow = flows::Maf(maf.flow_options);
  inference::SaveCertificate(maf, (dir / "maf.pt").string());
  EXPECT_EQ(FormatVersion((dir / "maf.pt").string()), 1);
  EXPECT_EQ(inference::LoadCertificate((dir / "maf.pt").string()).estimator_options().type,
            flows::FlowType::kMaf);

  // An unknown type, and a newer format (what an ivpost before NSF says of an
  // NSF file, with its own number), give one line naming the file.
  const inference::Certificate nsf = NsfCertificate(false);
  inference::SaveCertificate(nsf, (dir / "nsf.pt").string());
  torch::serialize::InputArchive in =
      io::LoadVerifiedArchive((dir / "nsf.pt").string(), "?").archive;
  c10::IValue metadata;
  in.read("metadata", metadata);
  auto rewrite = [&](const std::string& name, int64_t version, const std::string& from,
                     const std::string& to) {
    std::string text = metadata.toStringRef();
    const size_t at = text.find(from);
    EXPECT_NE(at, std::string::npos) << text;
    if (at != std::string::npos) text.replace(at, from.size(), to);
    torch::serialize::OutputArchive out;
    out.write("format", c10::IValue(std::string("ivpost-certificate")));
    out.write("format_version", c10::IValue(version));
    out.write("metadata", c10::IValue(text));
    torch::serialize::OutputArchive flow;
    nsf.nsf->save(flow);
    out.write("flow", flow);
    const std::string path = (dir / name).string();
    io::SaveVerifiedArchive(out, path);
    try {
      inference::LoadCertificate(path);
    } catch (const std::runtime_error& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  EXPECT_EQ(rewrite("gmm.pt", 3, "type: nsf", "type: gmm"),
            (dir / "gmm.pt").string() +
                ": certificate metadata flow.type is 'gmm'; expected maf, nsf or mdn");
  EXPECT_EQ(rewrite("v4.pt", 4, "type: nsf", "type: nsf"),
            (dir / "v4.pt").string() +
                ": certificate format version 4 is newer than this ivpost reads (3)");
  EXPECT_NE(rewrite("bins.pt", 3, "bins: 4", "bins: 0").find("bins 0"), std::string::npos);
  // NSF weights under MAF metadata are refused, not misread.
  const std::string as_maf = rewrite("as_maf.pt", 3, "type: nsf", "type: maf");
  EXPECT_NE(as_maf.find("lacks 'batch_norm'"), std::string::npos) << as_maf;

  // export-cert writes NSF's TorchScript too (tests/test_certificate_export_nsf.cc).
  EXPECT_EQ(
      inference::ExportCertificateModule(NsfCertificate(true)).attr("flow_type").toStringRef(),
      "nsf");
  fs::remove_all(dir);
}

const char* kSpec =
    "name: ft\nseed: 3\nparameters:\n  - {name: a, low: -3, high: 3}\n"
    "  - {name: b, low: -3, high: 3}\n"
    "simulator: {type: linear_gaussian, workers: 1}\n"
    "inference:\n  rounds: 2\n  simulations_per_round: 100\n"
    "  condition: {value: [0.5, -0.5]}\n"
    "  flow: {type: nsf, hidden: 8, transforms: 2, bins: 4}\n  training: {max_epochs: 3}\n"
    "diagnostics: {enabled: false}\n";

TEST(NsfRun, WritesACertificateThatLoadsSamplesInsideTheBoxAndExports) {
  const fs::path dir = TempDir("run");
  ::setenv("IVPOST_TOOLS_DIR", (dir / "no_tools").c_str(), 1);  // no plots: faster
  const fs::path spec = dir / "spec.yaml";
  std::ofstream(spec) << kSpec;
  const fs::path run = dir / "run";
  testing::ShellResult r = Ivpost("run " + spec.string() + " --out " + run.string());
  ASSERT_EQ(r.code, 0) << r.out;
  const std::string cert_path = (run / "certificate.pt").string();
  EXPECT_EQ(FormatVersion(cert_path), 3);
  const inference::Certificate c = inference::LoadCertificate(cert_path);
  ASSERT_TRUE(c.nsf);
  EXPECT_EQ(c.nsf_options.bins(), 4);
  EXPECT_TRUE(c.nsf_options.bounded());  // the default support: the box
  EXPECT_EQ(c.provenance.rounds, 2);
  const inference::Posterior post = c.MakePosterior();
  const at::Tensor samples =
      post.Sample(500, c.condition_tensor(), at::detail::createCPUGenerator(1));
  ASSERT_EQ(samples.size(0), 500);
  EXPECT_TRUE(c.space.Contains(samples).all().item<bool>());
  EXPECT_TRUE(at::isfinite(post.LogProb(samples, c.condition_tensor())).all().item<bool>());

  // The commands that load a certificate take it.
  r = Ivpost("sample " + cert_path + " -n 20 --seed 3");
  EXPECT_EQ(r.code, 0) << r.out;
  std::ofstream(dir / "theta.csv") << "a,b\n0.1,0.2\n-1,2.5\n";
  r = Ivpost("log-prob " + cert_path + " --theta " + (dir / "theta.csv").string());
  EXPECT_EQ(r.code, 0) << r.out;
  EXPECT_EQ(r.out.find("inf"), std::string::npos) << r.out;
  EXPECT_EQ(r.out.find("nan"), std::string::npos) << r.out;
  r = Ivpost("export-cert " + cert_path + " " + (dir / "out.pt").string());
  EXPECT_EQ(r.code, 0) << r.out;
  EXPECT_TRUE(fs::exists(dir / "out.pt"));

  // Resume of a complete run is a no-op that keeps the certificate.
  r = Ivpost("run --resume " + run.string());
  EXPECT_EQ(r.code, 0) << r.out;
  EXPECT_TRUE(at::equal(
      inference::LoadCertificate(cert_path).MakePosterior().LogProb(samples, c.condition_tensor()),
      post.LogProb(samples, c.condition_tensor())));

  // A run stopped after round 1 and resumed to 2 rounds (inference.rounds
  // raised in its spec.yaml) ends with the uninterrupted run's certificate.
  const fs::path part = dir / "part";
  r = Ivpost("run " + spec.string() + " --set inference.rounds=1 --out " + part.string());
  ASSERT_EQ(r.code, 0) << r.out;
  std::string recorded;
  {
    std::ifstream in(part / "spec.yaml");
    recorded.assign(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
  }
  ASSERT_NE(recorded.find("type: nsf"), std::string::npos) << recorded;
  const size_t at = recorded.find("rounds: 1");
  ASSERT_NE(at, std::string::npos) << recorded;
  recorded.replace(at, 9, "rounds: 2");
  std::ofstream(part / "spec.yaml") << recorded;
  r = Ivpost("run --resume " + part.string());
  ASSERT_EQ(r.code, 0) << r.out;
  const inference::Certificate resumed =
      inference::LoadCertificate((part / "certificate.pt").string());
  EXPECT_EQ(resumed.provenance.rounds, 2);
  EXPECT_TRUE(at::equal(resumed.MakePosterior().LogProb(samples, c.condition_tensor()),
                        post.LogProb(samples, c.condition_tensor())));
  ::unsetenv("IVPOST_TOOLS_DIR");
  fs::remove_all(dir);
}

std::string SpecError(const std::string& text) {
  try {
    experiment::ParseSpec(text, "x.yaml");
  } catch (const experiment::SpecError& e) {
    return e.what();
  }
  return "";
}

std::string WithFlow(const std::string& flow) {
  return "name: t\nparameters:\n  - {name: a, low: 0, high: 1}\n"
         "simulator: {type: linear_gaussian}\n"
         "inference:\n  flow: " +
         flow + "\n";
}

TEST(FlowTypeSpec, DefaultsToNsfAndValidatesTheKeysOfEachType) {
  const experiment::ExperimentSpec plain = experiment::ParseSpec(WithFlow("{hidden: 9}"), "x.yaml");
  EXPECT_EQ(plain.flow_type, flows::FlowType::kNsf);
  EXPECT_EQ(experiment::FlowOptionsOf(plain).type, flows::FlowType::kNsf);
  EXPECT_EQ(experiment::FlowOptionsOf(plain).nsf.hidden(), 9);
  EXPECT_NE(plain.resolved_yaml.find("type: nsf"), std::string::npos);  // the record names it

  const experiment::ExperimentSpec nsf = experiment::ParseSpec(
      WithFlow("{type: nsf, hidden: 9, transforms: 3, blocks: 1, bins: 6, tail_bound: 4.5, "
               "context_layers: 2, lu_linear: false}"),
      "x.yaml");
  ASSERT_EQ(nsf.flow_type, flows::FlowType::kNsf);
  const flows::FlowOptions fo = experiment::FlowOptionsOf(nsf);
  ASSERT_EQ(fo.type, flows::FlowType::kNsf);
  EXPECT_EQ(fo.nsf.features(), 1);
  EXPECT_EQ(fo.nsf.context_features(), 1);
  EXPECT_EQ(fo.nsf.hidden(), 9);
  EXPECT_EQ(fo.nsf.transforms(), 3);
  EXPECT_EQ(fo.nsf.blocks(), 1);
  EXPECT_EQ(fo.nsf.bins(), 6);
  EXPECT_EQ(fo.nsf.tail_bound(), 4.5);
  EXPECT_EQ(fo.nsf.context_layers(), 2);
  EXPECT_FALSE(fo.nsf.lu_linear());
  EXPECT_EQ(fo.nsf.seed(), nsf.seed);
  EXPECT_TRUE(fo.nsf.bounded());  // the default support: the box
  EXPECT_EQ(fo.nsf.support_high(), std::vector<double>({1.0}));
  EXPECT_EQ(
      experiment::FlowOptionsOf(experiment::ParseSpec(WithFlow("{type: maf}"), "x.yaml")).type,
      flows::FlowType::kMaf);

  EXPECT_EQ(SpecError(WithFlow("{type: gmm}")),
            "x.yaml:6: inference.flow.type: unknown flow type 'gmm' (expected one of: maf, nsf, "
            "mdn)");
  EXPECT_EQ(SpecError(WithFlow("{type: maf, bins: 8}")),
            "x.yaml:6: inference.flow.bins: only used with type: nsf (the type is maf)");
  EXPECT_EQ(SpecError(WithFlow("{type: nsf, batch_norm: true}")),
            "x.yaml:6: inference.flow.batch_norm: only used with type: maf (the type is nsf)");
  EXPECT_NE(SpecError(WithFlow("{type: nsf, tail_bound: 0}"))
                .find("x.yaml:6: inference.flow.tail_bound: "),
            std::string::npos);
  EXPECT_NE(SpecError(WithFlow("{type: nsf, bins: 1000}")).find("x.yaml:6: inference.flow.bins: "),
            std::string::npos);
  EXPECT_NE(SpecError(WithFlow("{type: nsf, lu_linear: maybe}"))
                .find("x.yaml:6: inference.flow.lu_linear: "),
            std::string::npos);
}

}  // namespace
}  // namespace ivpost
