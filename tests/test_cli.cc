// The ivpost command line (cli/main.cc): help for every command, --version,
// usage errors (exit 2, naming the command) and JSON output. The binary runs
// as a child process with an argv (no shell), so paths need no quoting.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>
#include <string>
#include <utility>
#include <vector>

#include "ivpost/inference/apt_trainer.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/io/csv.h"
#include "ivpost/policies/torchscript_policy.h"

extern char** environ;

namespace {

namespace fs = std::filesystem;

struct Result {
  int code = -1;  ///< exit status, -1 if it did not exit normally
  std::string out, err;
};

std::string ReadFile(const fs::path& p) {
  std::ifstream in(p);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

/// Runs IVPOST_BINARY with `args`; stdout and stderr through temporary files.
Result Ivpost(const std::vector<std::string>& args) {
  const fs::path dir =
      fs::temp_directory_path() / ("ivpost_test_cli_" + std::to_string(::getpid()));
  fs::create_directories(dir);
  const std::string out_path = (dir / "stdout").string(), err_path = (dir / "stderr").string();
  std::vector<std::string> argv_text{IVPOST_BINARY};
  argv_text.insert(argv_text.end(), args.begin(), args.end());
  std::vector<char*> argv;
  for (auto& a : argv_text) argv.push_back(a.data());
  argv.push_back(nullptr);
  posix_spawn_file_actions_t actions;
  posix_spawn_file_actions_init(&actions);
  posix_spawn_file_actions_addopen(&actions, 1, out_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC,
                                   0644);
  posix_spawn_file_actions_addopen(&actions, 2, err_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC,
                                   0644);
  Result r;
  pid_t pid = 0;
  const int spawned = posix_spawn(&pid, argv[0], &actions, nullptr, argv.data(), environ);
  posix_spawn_file_actions_destroy(&actions);
  if (spawned != 0) return r;
  int status = 0;
  waitpid(pid, &status, 0);
  r.code = WIFEXITED(status) ? WEXITSTATUS(status) : -1;
  r.out = ReadFile(out_path);
  r.err = ReadFile(err_path);
  fs::remove_all(dir);
  return r;
}

TEST(CommandLine, HelpExitsZeroForEveryCommand) {
  const std::vector<std::vector<std::string>> commands = {{},
                                                          {"run"},
                                                          {"validate"},
                                                          {"sample"},
                                                          {"log-prob"},
                                                          {"export-cert"},
                                                          {"simulate"},
                                                          {"report"},
                                                          {"select"},
                                                          {"explain"},
                                                          {"select-experiment"},
                                                          {"her"},
                                                          {"her", "train"},
                                                          {"policy"},
                                                          {"policy", "eval"},
                                                          {"bench"},
                                                          {"bench", "apt"},
                                                          {"bench", "pour"},
                                                          {"bench", "her"},
                                                          {"bench", "rollout"},
                                                          {"bench", "mpi"}};
  for (std::vector<std::string> args : commands) {
    std::string name = "ivpost";
    for (const auto& a : args) name += " " + a;
    args.push_back("--help");
    const Result r = Ivpost(args);
    EXPECT_EQ(r.code, 0) << name << "\n" << r.err;
    EXPECT_NE(r.out.find("Usage:"), std::string::npos) << name << "\n" << r.out;
  }
  // The top-level help lists every command.
  const Result top = Ivpost({"--help"});
  for (const char* c :
       {"run", "validate", "sample", "log-prob", "export-cert", "simulate", "report", "select",
        "explain", "select-experiment", "her", "policy", "bench"}) {
    EXPECT_NE(top.out.find(std::string("  ") + c + " "), std::string::npos) << c << "\n" << top.out;
  }
  const Result bench = Ivpost({"bench", "--help"});
  for (const char* c : {"apt", "pour", "her", "rollout", "mpi"}) {
    EXPECT_NE(bench.out.find(std::string("  ") + c + " "), std::string::npos) << c << "\n"
                                                                              << bench.out;
  }
}

TEST(CommandLine, VersionListsTheLibraries) {
  const Result r = Ivpost({"--version"});
  EXPECT_EQ(r.code, 0) << r.err;
  for (const char* part : {"ivpost 0.", "(git ", "LibTorch 1.", "MuJoCo 2.", "Box2D 2."}) {
    EXPECT_NE(r.out.find(part), std::string::npos) << part << "\n" << r.out;
  }
}

TEST(CommandLine, UsageErrorsExitTwoNamingTheCommand) {
  struct Case {
    std::vector<std::string> args;
    std::string prefix;  ///< stderr starts with this
  };
  const std::vector<Case> cases = {
      {{"bench", "apt", "--rows", "x"}, "ivpost bench apt: --rows"},
      {{"bench", "apt", "--threads", "1,0"}, "ivpost bench apt: --threads"},
      {{"bench", "pour", "--n", "0"}, "ivpost bench pour: --n"},
      // Issue 15 item 9: thread and worker counts on the command line have the
      // spec's limit, named in the message.
      {{"bench", "apt", "--threads", "1,5000"}, "ivpost bench apt: --threads"},
      {{"bench", "pour", "--workers", "100000"}, "ivpost bench pour: --workers"},
      {{"bench", "rollout", "--workers", "2000"}, "ivpost bench rollout: --workers"},
      {{"bench", "her", "--threads", "1025"}, "ivpost bench her: --threads"},
      {{"policy", "eval", "p.pt", "--task", "push", "--workers", "100000"},
       "ivpost policy eval: --workers"},
      {{"sample", "c.pt", "--bogus"}, "ivpost sample: unknown option '--bogus'"},
      {{"export-cert", "c.pt"}, "ivpost export-cert: export-cert needs CERT and OUT.pt"},
      {{"sample", "c.pt", "-n", "0"}, "ivpost sample: -n"},
      {{"explain", "c.pt", "--bins", "1"}, "ivpost explain: --bins"},
      {{"policy", "eval", "p.pt", "--task", "push", "--episodes", "2.5"},
       "ivpost policy eval: --episodes"},
      {{"log-prob", "c.pt"}, "ivpost log-prob: "},
      {{"her"}, "ivpost her: "},
      {{"bench"}, "ivpost bench: "},
      {{"no-such-command"}, "ivpost: unknown command 'no-such-command'"},
      {{"--no-such-option"}, "ivpost: "},
  };
  for (const Case& c : cases) {
    const Result r = Ivpost(c.args);
    std::string name;
    for (const auto& a : c.args) name += " " + a;
    EXPECT_EQ(r.code, 2) << name << "\n" << r.err;
    EXPECT_EQ(r.err.rfind(c.prefix, 0), 0u) << name << "\n" << r.err;
    if (c.prefix.find("--workers") != std::string::npos ||
        (c.prefix.find("--threads") != std::string::npos && name.find(",0") == std::string::npos)) {
      EXPECT_NE(r.err.find("must be <= 1024"), std::string::npos) << name << "\n" << r.err;
    }
  }
  // No command at all: the help on stderr, exit 2.
  const Result none = Ivpost({});
  EXPECT_EQ(none.code, 2);
  EXPECT_NE(none.err.find("Usage:"), std::string::npos) << none.err;
  // Bad data, not bad usage: exit 1.
  const Result missing = Ivpost({"sample", "/nonexistent/cert.yaml"});
  EXPECT_EQ(missing.code, 1) << missing.err;
  EXPECT_EQ(missing.err.rfind("ivpost sample: ", 0), 0u) << missing.err;
}

// The flow conditions in float32: nan, inf, or a value that overflows float
// gave nan samples and log-probs. Refused while the command line is parsed
// (exit 2), before the certificate is read.
TEST(CommandLine, NonFiniteContextIsAUsageError) {
  // Each run starts the binary (about a second): three values per command.
  const std::vector<std::pair<std::string, std::string>> cases = {
      {"sample", "nan"},    {"sample", "1,inf"},   {"sample", "0.5,1e39"},
      {"log-prob", "-inf"}, {"log-prob", "NaN,2"}, {"log-prob", "1,-1e39"}};
  for (const auto& [command, value] : cases) {
    std::vector<std::string> args{command, "c.pt", "--context", value};
    if (command == "log-prob") args.insert(args.begin() + 2, {"--theta", "theta.csv"});
    const Result r = Ivpost(args);
    EXPECT_EQ(r.code, 2) << command << " " << value << "\n" << r.err;
    EXPECT_EQ(r.err.rfind("ivpost " + command + ": --context", 0), 0u)
        << command << " " << value << "\n"
        << r.err;
    EXPECT_NE(r.err.find("finite float32"), std::string::npos) << r.err;
  }
  // A finite context passes the parser and fails on the missing certificate (exit 1).
  const Result finite = Ivpost({"sample", "/nonexistent/c.pt", "--context", "1,2.5"});
  EXPECT_EQ(finite.code, 1) << finite.err;
}

// A policy file with random weights: obs 25 + goal 3 in, the given
// layer widths (the last is the action's 4), metadata naming `task`.
void SaveRandomPolicy(const std::string& path, const std::string& task,
                      const std::vector<int64_t>& widths) {
  at::Generator gen = at::detail::createCPUGenerator(3);
  ivpost::policies::ActorWeights a;
  a.o_mean = at::zeros({25});
  a.o_std = at::ones({25});
  a.g_mean = at::zeros({3});
  a.g_std = at::ones({3});
  int64_t in = 28;
  for (int64_t out : widths) {
    a.weights.push_back((2 * at::rand({out, in}, gen) - 1) / std::sqrt(static_cast<double>(in)));
    a.biases.push_back(at::zeros({out}));
    in = out;
  }
  ivpost::policies::PolicyMetadata meta;
  meta.task = task;
  ivpost::policies::SavePolicy(a, meta, path);
}

// `policy eval --json`: one JSON object that parses, with the policy path
// (here holding a quote and a backslash) escaped.
TEST(CommandLine, PolicyEvalJsonEscapesThePath) {
  const fs::path dir =
      fs::temp_directory_path() / ("ivpost_cli_json_" + std::to_string(::getpid()));
  fs::create_directories(dir);
  const std::string path = (dir / "my \"quoted\\ policy.pt").string();
  SaveRandomPolicy(path, "reach", {16, 4});

  const Result r = Ivpost(
      {"policy", "eval", path, "--task", "reach", "--episodes", "2", "--workers", "1", "--json"});
  ASSERT_EQ(r.code, 0) << r.err;
  nlohmann::json j;
  ASSERT_NO_THROW(j = nlohmann::json::parse(r.out)) << r.out;
  EXPECT_EQ(j.at("policy").get<std::string>(), path);
  EXPECT_EQ(j.at("task").get<std::string>(), "reach");
  EXPECT_EQ(j.at("episodes").get<int64_t>(), 2);
  ASSERT_EQ(j.at("ci95").size(), 2u);
  EXPECT_LE(j.at("ci95")[0].get<double>(), j.at("success_rate").get<double>());
  EXPECT_GE(j.at("ci95")[1].get<double>(), j.at("success_rate").get<double>());
  // Keys in the documented order, on one line with ", " and ": " separators.
  EXPECT_EQ(r.out.rfind("{\"policy\": \"", 0), 0u) << r.out;
  EXPECT_NE(r.out.find("\\\"quoted\\\\ policy.pt\", \"task\": \"reach\", \"episodes\": 2, "),
            std::string::npos)
      << r.out;
  fs::remove_all(dir);
}

/// A random 2-parameter, 1-context certificate (box [-2, 2]^2), saved to `path`.
ivpost::inference::Certificate SaveSmallCertificate(const std::string& path) {
  namespace inf = ivpost::inference;
  inf::Certificate cert;
  cert.space = inf::ParameterSpace({"a", "b"}, {-2.0, -2.0}, {2.0, 2.0});
  cert.flow_options = ivpost::flows::MafOptions(2, 1).hidden(8).transforms(2).blocks(1).seed(5);
  cert.flow = ivpost::flows::Maf(cert.flow_options);
  inf::InitializeFlowParameters(*cert.flow, inf::MakeGenerator(5, 0, inf::Stream::kInit));
  at::Generator gen = at::detail::createCPUGenerator(6);
  cert.flow->FitStandardization(4 * at::rand({100, 2}, gen) - 2, at::randn({100, 1}, gen));
  cert.condition = {0.3};
  cert.context_names = {"reward"};
  cert.provenance.name = "cli_chunks";
  ivpost::inference::SaveCertificate(cert, path);
  return cert;
}

// a == b for texts of 1e5 lines, reported as the first line that differs:
// GoogleTest's EXPECT_EQ diff of such strings takes memory quadratic in the
// lines (it was killed at 24 GB).
::testing::AssertionResult SameText(const std::string& a, const std::string& b) {
  if (a == b) return ::testing::AssertionSuccess();
  std::istringstream ia(a), ib(b);
  std::string la, lb;
  for (int64_t line = 1;; ++line) {
    const bool ga = static_cast<bool>(std::getline(ia, la));
    const bool gb = static_cast<bool>(std::getline(ib, lb));
    if (!ga || !gb || la != lb) {
      return ::testing::AssertionFailure()
             << "line " << line << ": '" << (ga ? la : "<end>") << "' vs '" << (gb ? lb : "<end>")
             << "' (" << a.size() << " vs " << b.size() << " bytes)";
    }
  }
}

// Issue 15 item 12: log-prob reads and writes in chunks (of 16384 rows), and
// sample writes in chunks; both give the numbers of one batch, on stdout and
// in --out alike. The row counts span several chunks and end inside one.
TEST(CommandLine, LogProbAndSampleStreamInChunks) {
  const fs::path dir =
      fs::temp_directory_path() / ("ivpost_cli_chunks_" + std::to_string(::getpid()));
  fs::create_directories(dir);
  const std::string cert_path = (dir / "c.pt").string();
  const ivpost::inference::Certificate cert = SaveSmallCertificate(cert_path);
  const ivpost::inference::Posterior posterior = cert.MakePosterior();

  // More than two chunks, some rows outside the box (-inf), columns reordered.
  const int64_t n = 2 * 65536 + 123;
  at::Generator gen = at::detail::createCPUGenerator(8);
  const at::Tensor theta = (5 * at::rand({n, 2}, gen) - 2.5).to(at::kFloat);
  const std::string theta_path = (dir / "theta.csv").string();
  ivpost::io::WriteCsv(theta_path, {"b", "x", "a"},
                       at::stack({theta.select(1, 1), at::zeros({n}), theta.select(1, 0)}, 1));
  for (bool normalize : {false, true}) {
    SCOPED_TRACE(normalize ? "--normalize" : "");
    const at::Tensor want =
        posterior.LogProb(theta, cert.condition_tensor(), normalize).unsqueeze(1);
    const std::string out_path = (dir / "lp.csv").string();
    std::vector<std::string> args = {"log-prob", cert_path, "--theta", theta_path};
    if (normalize) args.push_back("--normalize");
    const Result to_stdout = Ivpost(args);
    ASSERT_EQ(to_stdout.code, 0) << to_stdout.err;
    EXPECT_TRUE(SameText(to_stdout.out, ivpost::io::FormatCsv({"log_prob"}, want)));
    args.insert(args.end(), {"--out", out_path});
    const Result to_file = Ivpost(args);
    ASSERT_EQ(to_file.code, 0) << to_file.err;
    EXPECT_TRUE(SameText(ReadFile(out_path), to_stdout.out));
    EXPECT_NE(to_file.err.find("wrote " + std::to_string(n) + " rows to " + out_path),
              std::string::npos)
        << to_file.err;
  }
  // A header alone: the header alone out; a bad row in the third chunk: the
  // file:line error, exit 1, and no --out file.
  std::ofstream(dir / "empty.csv") << "a,b\n";
  const Result empty = Ivpost({"log-prob", cert_path, "--theta", (dir / "empty.csv").string()});
  EXPECT_EQ(empty.code, 0) << empty.err;
  EXPECT_EQ(empty.out, "log_prob\n");
  {
    std::ofstream bad(dir / "bad.csv");
    bad << "a,b\n";
    for (int64_t i = 0; i < 2 * 65536 + 5; ++i) bad << "0.5,0.25\n";
    bad << "0.5,oops\n";
  }
  const std::string bad_out = (dir / "bad_out.csv").string();
  const Result bad =
      Ivpost({"log-prob", cert_path, "--theta", (dir / "bad.csv").string(), "--out", bad_out});
  EXPECT_EQ(bad.code, 1);
  EXPECT_EQ(bad.err, "ivpost log-prob: " + (dir / "bad.csv").string() + ":" +
                         std::to_string(2 * 65536 + 7) +
                         ": column 'b': expected a number, got 'oops'\n");
  EXPECT_FALSE(fs::exists(bad_out));
  EXPECT_FALSE(fs::exists(bad_out + ".tmp"));

  // sample: the draws of one Sample call for the same seed and n.
  const int64_t m = 65536 + 1000;
  const at::Tensor draws = posterior.Sample(
      m, cert.condition_tensor(),
      ivpost::inference::MakeGenerator(4, 0, ivpost::inference::Stream::kSampling));
  const Result sampled = Ivpost({"sample", cert_path, "-n", std::to_string(m), "--seed", "4"});
  ASSERT_EQ(sampled.code, 0) << sampled.err;
  EXPECT_TRUE(SameText(sampled.out, ivpost::io::FormatCsv({"a", "b"}, draws)));
  fs::remove_all(dir);
}

// Issue 15 item 13: theta outside a spec's prior box is simulated, with one
// warning naming how many rows and the first.
TEST(CommandLine, SimulateWarnsOnceAboutThetaOutsideThePrior) {
  const fs::path dir = fs::temp_directory_path() / ("ivpost_cli_box_" + std::to_string(::getpid()));
  fs::create_directories(dir);
  const std::string spec = std::string(IVPOST_SOURCE_DIR) + "/experiments/linear_gaussian.yaml";
  std::ofstream(dir / "inside.csv") << "a,b\n0.5,-0.4\n-3,3\n";
  std::ofstream(dir / "outside.csv") << "b,a\n0,0\n0,5\n-7,0\n0,nan\n";
  const Result inside = Ivpost({"simulate", spec, "--theta", (dir / "inside.csv").string()});
  ASSERT_EQ(inside.code, 0) << inside.err;
  EXPECT_EQ(inside.err.find("outside the prior"), std::string::npos) << inside.err;
  const Result outside = Ivpost({"simulate", spec, "--theta", (dir / "outside.csv").string()});
  ASSERT_EQ(outside.code, 0) << outside.err;
  EXPECT_NE(outside.err.find("simulate: 3 of 4 theta rows lie outside the prior box of " + spec +
                             "; the first is data row 2, column 'a' = 5 (box [-3, 3])"),
            std::string::npos)
      << outside.err;
  size_t count = 0;
  for (size_t at = outside.err.find("outside the prior"); at != std::string::npos;
       at = outside.err.find("outside the prior", at + 1))
    ++count;
  EXPECT_EQ(count, 1u) << outside.err;
  // Still simulated: one output row per theta row (and the header).
  EXPECT_EQ(std::count(outside.out.begin(), outside.out.end(), '\n'), 5) << outside.out;
  // An env type has no prior box: no warning.
  const Result type =
      Ivpost({"simulate", "linear_gaussian", "--theta", (dir / "outside.csv").string()});
  ASSERT_EQ(type.code, 0) << type.err;
  EXPECT_EQ(type.err.find("outside the prior"), std::string::npos) << type.err;
  fs::remove_all(dir);
}

// Issue 15 item 13: a policy whose metadata names another task is evaluated,
// with one warning line naming the file and both tasks.
TEST(CommandLine, PolicyEvalWarnsAboutAnotherTasksPolicy) {
  const fs::path dir =
      fs::temp_directory_path() / ("ivpost_cli_task_" + std::to_string(::getpid()));
  fs::create_directories(dir);
  const std::string path = (dir / "push.pt").string();
  SaveRandomPolicy(path, "push", {4});
  const std::string warning = "policy eval: " + path +
                              " was trained for task 'push' (its metadata " + path +
                              ".yaml) but is evaluated on 'pickplace'";
  const Result other =
      Ivpost({"policy", "eval", path, "--task", "pickplace", "--episodes", "1", "--workers", "1"});
  ASSERT_EQ(other.code, 0) << other.err;
  EXPECT_NE(other.err.find(warning), std::string::npos) << other.err;
  EXPECT_EQ(std::count(other.err.begin(), other.err.end(), '\n'), 1) << other.err;
  const Result same =
      Ivpost({"policy", "eval", path, "--task", "push", "--episodes", "1", "--workers", "1"});
  ASSERT_EQ(same.code, 0) << same.err;
  EXPECT_EQ(same.err.find("was trained for task"), std::string::npos) << same.err;
  fs::remove_all(dir);
}

}  // namespace
