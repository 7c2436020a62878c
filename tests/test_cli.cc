// The ivpost command line (cli/main.cc): help for every command, --version,
// usage errors (exit 2, naming the command) and JSON output. The binary runs
// as a child process with an argv (no shell), so paths need no quoting.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>
#include <string>
#include <utility>
#include <vector>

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
                                                          {"bench", "rollout"}};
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
  for (const char* c : {"apt", "pour", "her", "rollout"}) {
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

// `policy eval --json`: one JSON object that parses, with the policy path
// (here holding a quote and a backslash) escaped.
TEST(CommandLine, PolicyEvalJsonEscapesThePath) {
  at::Generator gen = at::detail::createCPUGenerator(3);
  ivpost::policies::ActorWeights a;
  a.o_mean = at::zeros({25});
  a.o_std = at::ones({25});
  a.g_mean = at::zeros({3});
  a.g_std = at::ones({3});
  int64_t in = 28;
  for (int64_t out : {16, 4}) {
    a.weights.push_back((2 * at::rand({out, in}, gen) - 1) / std::sqrt(static_cast<double>(in)));
    a.biases.push_back(at::zeros({out}));
    in = out;
  }
  ivpost::policies::PolicyMetadata meta;
  meta.task = "reach";
  const fs::path dir =
      fs::temp_directory_path() / ("ivpost_cli_json_" + std::to_string(::getpid()));
  fs::create_directories(dir);
  const std::string path = (dir / "my \"quoted\\ policy.pt").string();
  ivpost::policies::SavePolicy(a, meta, path);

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

}  // namespace
