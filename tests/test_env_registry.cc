// The env registry as an extension point: a toy env registered from this file
// alone (its option struct, keys, defaults, a check and a factory) is accepted
// by the spec parser and runs; and docs/specs.md's per-env key tables match
// every registered schema row by row.
#include <ATen/ATen.h>
#include <gtest/gtest.h>

#include <fstream>
#include <sstream>
#include <string>
#include <vector>

#include "ivpost/envs/env_type.h"
#include "ivpost/envs/registry.h"
#include "ivpost/experiment/spec.h"

namespace ivpost {
namespace {

// ---- The toy env: x = scale * sum(theta^2) (+ an optional second column) ----

struct ToyOptions {
  double scale = 2.0;
  bool two_outputs = false;
  std::string label = "toy";
};

class ToySimulator : public inference::Simulator {
 public:
  explicit ToySimulator(ToyOptions o) : o_(std::move(o)) {}
  at::Tensor simulate(const at::Tensor& theta, const inference::BatchInfo&) override {
    at::Tensor y = o_.scale * theta.square().sum(1, /*keepdim=*/true);
    return o_.two_outputs ? at::cat({y, -y}, 1) : y;
  }
  int64_t output_dim() const override { return o_.two_outputs ? 2 : 1; }
  std::string name() const override { return o_.label; }

 private:
  ToyOptions o_;
};

const char* const kToyType = "toy_quadratic";

void RegisterToyOnce() {
  static const bool registered = [] {
    envs::RegisterEnvType(envs::MakeEnvType<ToyOptions>(
        kToyType, "toy",
        {{"scale", "number", "`2`", "`> 0`"},
         {"two_outputs", "bool", "`false`", "C = 2 when true"},
         {"label", "string", "`toy`", "the simulator's name"}},
        [](const envs::SpecSection& s, const envs::EnvContext&) {
          ToyOptions o;
          o.scale = s.Number("scale", o.scale, "a number > 0", [](double v) { return v > 0; });
          o.two_outputs = s.Bool("two_outputs", o.two_outputs);
          o.label = s.String("label", o.label, "a name");
          return o;
        },
        [](const envs::SimulatorSpec&, const ToyOptions&, const envs::SpecSection&,
           const envs::EnvContext& ctx) {
          if (ctx.parameters.size() > 3)
            ctx.simulator.Fail("type", "toy_quadratic takes at most 3 parameters");
        },
        [](const envs::SimulatorSpec& s, int64_t) -> int64_t {
          return s.options<ToyOptions>().two_outputs ? 2 : 1;
        },
        [](const envs::SimulatorSpec& s, int64_t,
           const std::string&) -> std::unique_ptr<inference::Simulator> {
          return std::make_unique<ToySimulator>(s.options<ToyOptions>());
        }));
    return true;
  }();
  (void)registered;
}

std::string ErrorOf(const std::string& text) {
  try {
    experiment::ParseSpec(text, "toy.yaml");
  } catch (const experiment::SpecError& e) {
    return e.what();
  }
  return "(parsed)";
}

const char* const kHead =
    "name: toy\n"
    "parameters:\n"
    "  - {name: a, low: -1, high: 1}\n"
    "  - {name: b, low: -1, high: 1}\n";

TEST(EnvRegistry, ToyEnvFromATestIsParsedAndRuns) {
  RegisterToyOnce();
  const auto types = envs::SimulatorTypes();
  EXPECT_EQ(types.back(), kToyType);

  // Defaults when the section is absent.
  const experiment::ExperimentSpec d =
      experiment::ParseSpec(std::string(kHead) + "simulator: {type: toy_quadratic}\n", "toy.yaml");
  EXPECT_EQ(d.simulator.options<ToyOptions>().scale, 2.0);
  EXPECT_FALSE(d.simulator.options<ToyOptions>().two_outputs);
  EXPECT_EQ(d.flow.context_features(), 1);

  // Values, the output dimension from the options, and the factory.
  const experiment::ExperimentSpec s =
      experiment::ParseSpec(std::string(kHead) +
                                "simulator:\n"
                                "  type: toy_quadratic\n"
                                "  toy: {scale: 0.5, two_outputs: true, label: mytoy}\n",
                            "toy.yaml");
  EXPECT_EQ(s.simulator.options<ToyOptions>().scale, 0.5);
  EXPECT_EQ(s.flow.context_features(), 2);
  auto sim = envs::MakeSimulator(s.simulator, 2, ".");
  EXPECT_EQ(sim->name(), "mytoy");
  const at::Tensor theta = at::tensor({1.0f, 2.0f, 0.0f, -1.0f}).reshape({2, 2});
  const at::Tensor x = sim->simulate(theta, inference::BatchInfo{});
  ASSERT_EQ(x.sizes(), (at::IntArrayRef{2, 2}));
  EXPECT_FLOAT_EQ(x[0][0].item<float>(), 2.5f);
  EXPECT_FLOAT_EQ(x[1][1].item<float>(), -0.5f);

  // Errors in the spec's one-line form, from the toy's own schema and check.
  EXPECT_EQ(ErrorOf(std::string(kHead) + "simulator:\n  type: toy_quadratic\n  toy: {scale: 0}\n"),
            "toy.yaml:7: simulator.toy.scale: expected a number > 0, got '0'");
  EXPECT_EQ(ErrorOf(std::string(kHead) + "simulator:\n  type: toy_quadratic\n  toy: {scal: 1}\n"),
            "toy.yaml:7: simulator.toy.scal: unknown key 'scal'; did you mean 'scale'?");
  EXPECT_EQ(ErrorOf(std::string(kHead) +
                    "  - {name: c, low: 0, high: 1}\n  - {name: e, low: 0, high: 1}\n"
                    "simulator: {type: toy_quadratic}\n"),
            "toy.yaml:7: simulator.type: toy_quadratic takes at most 3 parameters");
  // The simulator map now accepts the toy section; other types still validate it.
  EXPECT_EQ(
      ErrorOf(std::string(kHead) + "simulator:\n  type: linear_gaussian\n  toy: {label: 3}\n"),
      "(parsed)");
  EXPECT_EQ(ErrorOf(std::string(kHead) +
                    "simulator:\n  type: linear_gaussian\n  toy: {two_outputs: 1}\n"),
            "toy.yaml:7: simulator.toy.two_outputs: expected true or false, got '1'");
}

TEST(EnvRegistry, RegisterRefusesClashes) {
  RegisterToyOnce();
  envs::EnvType dup = envs::FindEnvType(kToyType);
  EXPECT_THROW(envs::RegisterEnvType(dup), std::invalid_argument);
  dup.type = "toy2";
  EXPECT_THROW(envs::RegisterEnvType(dup), std::invalid_argument);  // section key "toy" is taken
  dup.section_key = "workers";
  EXPECT_THROW(envs::RegisterEnvType(dup), std::invalid_argument);  // a simulator key
  EXPECT_THROW(envs::FindEnvType("nope"), std::invalid_argument);
}

TEST(EnvRegistry, ReadingAnUndocumentedKeyIsAProgrammingError) {
  // A reader that asks for a key its KeyDoc rows do not name would let the
  // docs miss it: refused with std::logic_error, not as a spec error.
  static const bool registered = [] {
    envs::RegisterEnvType(envs::MakeEnvType<ToyOptions>(
        "toy_undocumented", "toy_undocumented", {{"scale", "number", "`2`", "`> 0`"}},
        [](const envs::SpecSection& s, const envs::EnvContext&) {
          ToyOptions o;
          o.label = s.String("label", o.label, "a name");
          return o;
        },
        nullptr, [](const envs::SimulatorSpec&, int64_t) -> int64_t { return 1; },
        [](const envs::SimulatorSpec&, int64_t,
           const std::string&) -> std::unique_ptr<inference::Simulator> { return nullptr; }));
    return true;
  }();
  (void)registered;
  const std::string text =
      std::string(kHead) + "simulator:\n  type: toy_undocumented\n  toy_undocumented: {scale: 1}\n";
  EXPECT_THROW(experiment::ParseSpec(text, "toy.yaml"), std::logic_error);
}

// ---- docs/specs.md against the schemas ---------------------------------------

/// The cells of a markdown table row "| a | b | c |".
std::vector<std::string> Cells(const std::string& line) {
  std::vector<std::string> out;
  const std::string inner = line.substr(2, line.size() - 4);  // drop "| " and " |"
  size_t at = 0;
  while (true) {
    const size_t bar = inner.find(" | ", at);
    out.push_back(inner.substr(at, bar == std::string::npos ? std::string::npos : bar - at));
    if (bar == std::string::npos) break;
    at = bar + 3;
  }
  return out;
}

/// The key table under the heading "#### `simulator.<section>` (type `<type>`)",
/// one vector of cells per row; empty when the heading is missing.
std::vector<std::vector<std::string>> DocTable(const std::string& doc, const std::string& section,
                                               const std::string& type) {
  const std::string heading = "#### `simulator." + section + "` (type `" + type + "`)\n";
  std::vector<std::vector<std::string>> rows;
  const size_t at = doc.find(heading);
  if (at == std::string::npos) return rows;
  std::istringstream in(doc.substr(at + heading.size()));
  std::string line;
  bool in_table = false;
  while (std::getline(in, line)) {
    const bool table_line = line.size() >= 4 && line.front() == '|' && line.back() == '|';
    if (!table_line) {
      if (in_table) break;
      if (line.rfind("#", 0) == 0) break;
      continue;
    }
    in_table = true;
    if (line.rfind("| key |", 0) == 0 || line.rfind("|---", 0) == 0) continue;
    rows.push_back(Cells(line));
  }
  return rows;
}

TEST(EnvRegistry, DocsTablesMatchEverySchema) {
  std::ifstream file(std::string(IVPOST_SOURCE_DIR) + "/docs/specs.md");
  ASSERT_TRUE(file) << "cannot read docs/specs.md";
  std::stringstream buffer;
  buffer << file.rdbuf();
  const std::string doc = buffer.str();
  int checked = 0;
  for (const envs::EnvType& env : envs::EnvTypes()) {
    if (env.type.rfind("toy_", 0) == 0) continue;  // this test's own toys are not documented envs
    SCOPED_TRACE(env.type);
    const auto rows = DocTable(doc, env.section_key, env.type);
    ASSERT_EQ(rows.size(), env.keys.size())
        << "docs/specs.md needs a table under \"#### `simulator." << env.section_key << "` (type `"
        << env.type << "`)\" with one row per EnvType key";
    for (size_t i = 0; i < rows.size(); ++i) {
      const envs::KeyDoc& k = env.keys[i];
      const std::vector<std::string> want = {"`" + k.name + "`", k.type, k.default_text,
                                             k.description};
      EXPECT_EQ(rows[i], want) << "row " << i << " of simulator." << env.section_key;
    }
    ++checked;
  }
  EXPECT_GE(checked, 4);  // command, linear_gaussian, kitchen2d_pour, fetchbox
}

}  // namespace
}  // namespace ivpost
