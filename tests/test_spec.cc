// Spec parser: values, defaults, every error class with its file:line and key
// path, base: merging with per-file attribution, --set overrides, and the
// resolved document round trip.
#include <gtest/gtest.h>
#include <stdlib.h>

#include <filesystem>
#include <fstream>
#include <regex>
#include <string>
#include <vector>

#include "ivpost/envs/analytic/linear_gaussian_options.h"
#include "ivpost/envs/command/command_options.h"
#include "ivpost/envs/kitchen2d/kitchen2d_options.h"
#include "ivpost/experiment/her_spec.h"
#include "ivpost/experiment/spec.h"

namespace ivpost::experiment {
namespace {

namespace fs = std::filesystem;

// Line numbers below are asserted in messages; keep them in sync with this text.
const char* const kFull = R"(name: demo
seed: 7
device: cuda:1
threads: 3
parameters:
  - {name: x, low: 1.05, high: 1.45}
  - name: mass
    low: 1
    high: 20
simulator:
  type: linear_gaussian
  workers: 2
  linear_gaussian: {matrix: [[1, 0], [0, 2], [1, 1]], offset: [0, 0.5, -1], noise_std: 0.2}
  command: {argv: [python3, sim.py], timeout_s: 30, outputs: 2}
inference:
  rounds: 4
  simulations_per_round: 50
  condition: {rule: fixed, value: [1.0, 2.0, 3.0]}
  flow: {type: maf, transforms: 3, hidden: 20, blocks: 1, batch_norm: true, support: box}
  training:
    batch_size: 32
    learning_rate: 1.0e-3
    validation_fraction: 0.2
    patience: 5
    max_epochs: 100
    clip_norm: 0
    atoms: 8
    combined_loss: true
    discard_prior_samples: true
    retrain_from_scratch: true
  sampling: {max_batch: 500, warn_acceptance: 0.05, max_proposals: 1e6, max_seconds: 30.5}
output: {dir: out/runs}
)";

const char* const kMin = R"(name: demo
parameters:
  - {name: x, low: 0, high: 1}
simulator:
  type: linear_gaussian
)";

/// `text` with the one occurrence of `from` replaced by `to` (fails the test if absent).
std::string Replace(std::string text, const std::string& from, const std::string& to) {
  const size_t at = text.find(from);
  EXPECT_NE(at, std::string::npos) << "test text lacks: " << from;
  if (at != std::string::npos) text.replace(at, from.size(), to);
  return text;
}

/// The SpecError message, or a marker when parsing succeeds.
std::string ErrorOf(const std::string& text, const std::vector<std::string>& overrides = {},
                    const std::string& path = "x.yaml") {
  try {
    ParseSpec(text, path, overrides);
  } catch (const SpecError& e) {
    return e.what();
  }
  return "<no error>";
}

void ExpectSameSpec(const ExperimentSpec& a, const ExperimentSpec& b) {
  EXPECT_EQ(a.name, b.name);
  EXPECT_EQ(a.seed, b.seed);
  EXPECT_EQ(a.device, b.device);
  EXPECT_EQ(a.threads, b.threads);
  ASSERT_EQ(a.parameters.size(), b.parameters.size());
  for (size_t i = 0; i < a.parameters.size(); ++i) {
    EXPECT_EQ(a.parameters[i].name, b.parameters[i].name);
    EXPECT_EQ(a.parameters[i].low, b.parameters[i].low);
    EXPECT_EQ(a.parameters[i].high, b.parameters[i].high);
  }
  EXPECT_EQ(a.simulator.type, b.simulator.type);
  EXPECT_EQ(a.simulator.workers, b.simulator.workers);
  EXPECT_EQ(a.simulator.policy, b.simulator.policy);
  EXPECT_EQ(a.simulator.options<envs::CommandSimulatorSpec>().argv,
            b.simulator.options<envs::CommandSimulatorSpec>().argv);
  EXPECT_EQ(a.simulator.options<envs::CommandSimulatorSpec>().timeout_s,
            b.simulator.options<envs::CommandSimulatorSpec>().timeout_s);
  EXPECT_EQ(a.simulator.options<envs::CommandSimulatorSpec>().outputs,
            b.simulator.options<envs::CommandSimulatorSpec>().outputs);
  EXPECT_EQ(a.simulator.options<envs::LinearGaussianSpec>().matrix,
            b.simulator.options<envs::LinearGaussianSpec>().matrix);
  EXPECT_EQ(a.simulator.options<envs::LinearGaussianSpec>().offset,
            b.simulator.options<envs::LinearGaussianSpec>().offset);
  EXPECT_EQ(a.simulator.options<envs::LinearGaussianSpec>().noise_std,
            b.simulator.options<envs::LinearGaussianSpec>().noise_std);
  EXPECT_EQ(a.flow.features(), b.flow.features());
  EXPECT_EQ(a.flow.context_features(), b.flow.context_features());
  EXPECT_EQ(a.flow.hidden(), b.flow.hidden());
  EXPECT_EQ(a.flow.transforms(), b.flow.transforms());
  EXPECT_EQ(a.flow.blocks(), b.flow.blocks());
  EXPECT_EQ(a.flow.batch_norm(), b.flow.batch_norm());
  EXPECT_EQ(a.flow.support_low(), b.flow.support_low());
  EXPECT_EQ(a.flow.support_high(), b.flow.support_high());
  EXPECT_EQ(a.flow.seed(), b.flow.seed());
  const inference::SequentialOptions& x = a.inference;
  const inference::SequentialOptions& y = b.inference;
  EXPECT_EQ(x.rounds, y.rounds);
  EXPECT_EQ(x.simulations_per_round, y.simulations_per_round);
  EXPECT_EQ(x.condition.kind, y.condition.kind);
  EXPECT_EQ(x.condition.quantile, y.condition.quantile);
  EXPECT_EQ(x.condition.value, y.condition.value);
  EXPECT_EQ(x.training.batch_size, y.training.batch_size);
  EXPECT_EQ(x.training.learning_rate, y.training.learning_rate);
  EXPECT_EQ(x.training.validation_fraction, y.training.validation_fraction);
  EXPECT_EQ(x.training.patience, y.training.patience);
  EXPECT_EQ(x.training.max_epochs, y.training.max_epochs);
  EXPECT_EQ(x.training.clip_norm, y.training.clip_norm);
  EXPECT_EQ(x.training.atoms, y.training.atoms);
  EXPECT_EQ(x.training.combined_loss, y.training.combined_loss);
  EXPECT_EQ(x.training.discard_prior_samples, y.training.discard_prior_samples);
  EXPECT_EQ(x.training.retrain_from_scratch, y.training.retrain_from_scratch);
  EXPECT_EQ(x.sampling.max_batch, y.sampling.max_batch);
  EXPECT_EQ(x.sampling.warn_acceptance, y.sampling.warn_acceptance);
  EXPECT_EQ(x.sampling.max_proposals, y.sampling.max_proposals);
  EXPECT_EQ(x.sampling.max_seconds, y.sampling.max_seconds);
  EXPECT_EQ(x.seed, y.seed);
  EXPECT_EQ(a.output.dir, b.output.dir);
}

/// A fresh directory per test for base files, policies and round trips.
class SpecFiles : public ::testing::Test {
 protected:
  void SetUp() override {
    std::string tmpl = (fs::temp_directory_path() / "ivpost_spec_XXXXXX").string();
    ASSERT_NE(mkdtemp(tmpl.data()), nullptr);
    dir_ = tmpl;
  }
  void TearDown() override { fs::remove_all(dir_); }
  std::string Write(const std::string& name, const std::string& text) {
    const fs::path p = fs::path(dir_) / name;
    fs::create_directories(p.parent_path());
    std::ofstream(p) << text;
    return p.string();
  }
  std::string Path(const std::string& name) const { return (fs::path(dir_) / name).string(); }
  std::string dir_;
};

// ---------------------------------------------------------------------------
// Values and defaults
// ---------------------------------------------------------------------------

TEST(Spec, FullSpecParsesEveryKey) {
  const ExperimentSpec s = ParseSpec(kFull, "x.yaml");
  EXPECT_EQ(s.name, "demo");
  EXPECT_EQ(s.seed, 7u);
  EXPECT_EQ(s.device, "cuda:1");
  EXPECT_EQ(s.threads, 3);
  ASSERT_EQ(s.parameters.size(), 2u);
  EXPECT_EQ(s.parameters[0].name, "x");
  EXPECT_EQ(s.parameters[0].low, 1.05);
  EXPECT_EQ(s.parameters[0].high, 1.45);
  EXPECT_EQ(s.parameters[1].name, "mass");
  EXPECT_EQ(s.parameters[1].low, 1.0);
  EXPECT_EQ(s.parameters[1].high, 20.0);

  EXPECT_EQ(s.simulator.type, "linear_gaussian");
  EXPECT_EQ(s.simulator.workers, 2);
  EXPECT_EQ(s.simulator.policy, "");
  const std::vector<std::vector<double>> matrix = {{1, 0}, {0, 2}, {1, 1}};
  EXPECT_EQ(s.simulator.options<envs::LinearGaussianSpec>().matrix, matrix);
  EXPECT_EQ(s.simulator.options<envs::LinearGaussianSpec>().offset,
            (std::vector<double>{0, 0.5, -1}));
  EXPECT_EQ(s.simulator.options<envs::LinearGaussianSpec>().noise_std, 0.2);
  EXPECT_EQ(s.simulator.options<envs::CommandSimulatorSpec>().argv,
            (std::vector<std::string>{"python3", "sim.py"}));
  EXPECT_EQ(s.simulator.options<envs::CommandSimulatorSpec>().timeout_s, 30.0);
  EXPECT_EQ(s.simulator.options<envs::CommandSimulatorSpec>().outputs, 2);

  EXPECT_EQ(s.inference.rounds, 4);
  EXPECT_EQ(s.inference.simulations_per_round, 50);
  EXPECT_EQ(s.inference.condition.kind, inference::ConditionRule::Kind::kFixed);
  EXPECT_EQ(s.inference.condition.value, (std::vector<double>{1.0, 2.0, 3.0}));
  EXPECT_EQ(s.flow.transforms(), 3);
  EXPECT_EQ(s.flow.hidden(), 20);
  EXPECT_EQ(s.flow.blocks(), 1);
  EXPECT_TRUE(s.flow.batch_norm());
  // support: box takes the parameters' ranges.
  EXPECT_EQ(s.flow.support_low(), (std::vector<double>{1.05, 1.0}));
  EXPECT_EQ(s.flow.support_high(), (std::vector<double>{1.45, 20.0}));
  const inference::TrainingOptions& t = s.inference.training;
  EXPECT_EQ(t.batch_size, 32);
  EXPECT_EQ(t.learning_rate, 1.0e-3);
  EXPECT_EQ(t.validation_fraction, 0.2);
  EXPECT_EQ(t.patience, 5);
  EXPECT_EQ(t.max_epochs, 100);
  EXPECT_EQ(t.clip_norm, 0.0);
  EXPECT_EQ(t.atoms, 8);
  EXPECT_TRUE(t.combined_loss);
  EXPECT_TRUE(t.discard_prior_samples);
  EXPECT_TRUE(t.retrain_from_scratch);
  EXPECT_EQ(s.inference.sampling.max_batch, 500);
  EXPECT_EQ(s.inference.sampling.warn_acceptance, 0.05);
  EXPECT_EQ(s.inference.sampling.max_proposals, 1000000);  // exponent form accepted for counts
  EXPECT_EQ(s.inference.sampling.max_seconds, 30.5);
  EXPECT_EQ(s.output.dir, "out/runs");

  // Filled from elsewhere in the spec: D, C (3 matrix rows) and the seed.
  EXPECT_EQ(s.flow.features(), 2);
  EXPECT_EQ(s.flow.context_features(), 3);
  EXPECT_EQ(s.flow.seed(), 7u);
  EXPECT_EQ(s.inference.seed, 7u);
  EXPECT_EQ(s.source_path, "x.yaml");
  EXPECT_EQ(s.resolved_yaml.find("base"), std::string::npos);
}

// The end-of-run diagnosis: about two rounds' rollouts unless the spec says
// otherwise; every key is checked.
TEST(Spec, DiagnosticsDefaultToTheRoundSizeAndAreChecked) {
  const ExperimentSpec d =
      ParseSpec(std::string(kMin) + "inference: {simulations_per_round: 40}\n", "x.yaml");
  EXPECT_TRUE(d.diagnostics.enabled);
  EXPECT_EQ(d.diagnostics.prior_rollouts, 40);
  EXPECT_EQ(d.diagnostics.certificate_rollouts, 40);
  EXPECT_EQ(d.diagnostics.posterior_samples, 100);
  const ExperimentSpec s =
      ParseSpec(std::string(kMin) +
                    "diagnostics: {enabled: false, prior_rollouts: 7, certificate_rollouts: 9, "
                    "posterior_samples: 20}\n",
                "x.yaml");
  EXPECT_FALSE(s.diagnostics.enabled);
  EXPECT_EQ(s.diagnostics.prior_rollouts, 7);
  EXPECT_EQ(s.diagnostics.certificate_rollouts, 9);
  EXPECT_EQ(s.diagnostics.posterior_samples, 20);
  EXPECT_NE(ErrorOf(std::string(kMin) + "diagnostics: {rollouts: 7}\n").find("diagnostics"),
            std::string::npos);
  EXPECT_NE(ErrorOf(std::string(kMin) + "diagnostics: {prior_rollouts: 0}\n")
                .find("diagnostics.prior_rollouts"),
            std::string::npos);
  EXPECT_NE(ErrorOf(std::string(kMin) + "diagnostics: {enabled: 1}\n").find("diagnostics.enabled"),
            std::string::npos);
}

TEST(Spec, OmittedKeysTakeTheStructDefaults) {
  const ExperimentSpec s = ParseSpec(kMin, "min.yaml");
  const ExperimentSpec d;
  EXPECT_EQ(s.seed, d.seed);
  EXPECT_EQ(s.device, "cpu");
  EXPECT_EQ(s.threads, 1);
  EXPECT_EQ(s.simulator.workers, 1);
  EXPECT_TRUE(s.simulator.options<envs::LinearGaussianSpec>().matrix.empty());
  EXPECT_EQ(s.simulator.options<envs::LinearGaussianSpec>().noise_std,
            d.simulator.options<envs::LinearGaussianSpec>().noise_std);
  EXPECT_EQ(s.simulator.options<envs::CommandSimulatorSpec>().timeout_s,
            d.simulator.options<envs::CommandSimulatorSpec>().timeout_s);
  EXPECT_EQ(s.output.dir, "runs");
  const inference::SequentialOptions o;
  EXPECT_EQ(s.inference.rounds, o.rounds);
  EXPECT_EQ(s.inference.simulations_per_round, o.simulations_per_round);
  EXPECT_EQ(s.inference.condition.kind, inference::ConditionRule::Kind::kMaxReward);
  EXPECT_EQ(s.inference.training.batch_size, o.training.batch_size);
  EXPECT_EQ(s.inference.training.learning_rate, o.training.learning_rate);
  EXPECT_EQ(s.inference.training.max_epochs, o.training.max_epochs);
  EXPECT_EQ(s.inference.training.atoms, o.training.atoms);
  EXPECT_EQ(s.inference.sampling.max_proposals, o.sampling.max_proposals);
  const flows::MafOptions f;
  EXPECT_EQ(s.flow.transforms(), f.transforms());
  EXPECT_EQ(s.flow.hidden(), f.hidden());
  EXPECT_EQ(s.flow.blocks(), f.blocks());
  EXPECT_EQ(s.flow.batch_norm(), f.batch_norm());
  // Unlike sbi's MAF (and ivpost 0.1), the flow lives on the prior box, and
  // the resolved spec a run records says so.
  ASSERT_TRUE(s.flow.bounded());
  EXPECT_EQ(s.flow.support_low(), std::vector<double>({s.parameters[0].low}));
  EXPECT_EQ(s.flow.support_high(), std::vector<double>({s.parameters[0].high}));
  EXPECT_NE(s.resolved_yaml.find("support: box"), std::string::npos) << s.resolved_yaml;
  EXPECT_EQ(s.flow.features(), 1);
  EXPECT_EQ(s.flow.context_features(), 1);  // identity: C = D
}

// A spec that a run recorded without a flow support is a run of ivpost 0.1,
// whose flows were unbounded; a support it names is kept, and `--set` still
// sets one on a spec file.
TEST(Spec, ARecordedSpecWithoutASupportIsAnUnboundedRunOfIvpost01) {
  const ExperimentSpec old = ParseRunSpec(kMin, "run/spec.yaml");
  EXPECT_FALSE(old.flow.bounded());
  EXPECT_NE(old.resolved_yaml.find("support: unbounded"), std::string::npos) << old.resolved_yaml;
  const ExperimentSpec now = ParseSpec(kMin, "min.yaml");
  EXPECT_TRUE(ParseRunSpec(now.resolved_yaml, "run/spec.yaml").flow.bounded());
  EXPECT_EQ(ParseRunSpec(now.resolved_yaml, "run/spec.yaml").resolved_yaml, now.resolved_yaml);
  EXPECT_FALSE(ParseSpec(kMin, "min.yaml", {"inference.flow.support=unbounded"}).flow.bounded());
  EXPECT_EQ(std::string(kDefaultFlowSupport), "box");
}

TEST(Spec, ASpecWithoutATypeGetsNsfAndARecordedOneWithoutATypeIsAMafRun) {
  const ExperimentSpec now = ParseSpec(kMin, "min.yaml");
  EXPECT_EQ(now.flow_type, flows::FlowType::kNsf);
  EXPECT_EQ(std::string(kDefaultFlowType), "nsf");
  // Written in first, where the experiment files write it: a spec that names
  // its type resolves as one given it.
  EXPECT_NE(now.resolved_yaml.find("flow:\n    type: nsf\n    support: box"), std::string::npos)
      << now.resolved_yaml;
  EXPECT_EQ(
      ParseSpec(std::string(kMin) + "inference: {flow: {type: nsf}}\n", "min.yaml").resolved_yaml,
      now.resolved_yaml);
  // The run's record names the type, so a later default does not change it.
  EXPECT_EQ(ParseRunSpec(now.resolved_yaml, "run/spec.yaml").flow_type, flows::FlowType::kNsf);
  // A spec.yaml of ivpost 0.2 (a support, no type) and of 0.1 (neither): MAF.
  const ExperimentSpec v02 =
      ParseRunSpec(std::string(kMin) + "inference: {flow: {support: box}}\n", "run/spec.yaml");
  EXPECT_EQ(v02.flow_type, flows::FlowType::kMaf);
  EXPECT_TRUE(v02.flow.bounded());
  EXPECT_EQ(ParseRunSpec(kMin, "run/spec.yaml").flow_type, flows::FlowType::kMaf);
  EXPECT_EQ(ParseSpec(kMin, "min.yaml", {"inference.flow.type=maf"}).flow_type,
            flows::FlowType::kMaf);
  // A MAF key in a spec that relied on the old default says what changed.
  EXPECT_EQ(ErrorOf(std::string(kMin) + "inference: {flow: {batch_norm: true}}\n"),
            "x.yaml:6: inference.flow.batch_norm: only used with type: maf (the type is nsf, the "
            "default for a spec that names none since ivpost 0.3; add type: maf for the "
            "estimator of ivpost 0.2)");
  // One --set names is not the default.
  EXPECT_EQ(ErrorOf(std::string(kMin) + "inference: {flow: {batch_norm: true}}\n",
                    {"inference.flow.type=nsf"}),
            "x.yaml:6: inference.flow.batch_norm: only used with type: maf (the type is nsf)");
}

TEST(Spec, ConditionRuleForms) {
  auto condition = [](const std::string& c) {
    return ParseSpec(std::string(kMin) + "inference: {condition: " + c + "}\n", "x.yaml")
        .inference.condition;
  };
  EXPECT_EQ(condition("{rule: max_reward}").kind, inference::ConditionRule::Kind::kMaxReward);
  inference::ConditionRule q = condition("{rule: quantile, quantile: 0.75}");
  EXPECT_EQ(q.kind, inference::ConditionRule::Kind::kQuantile);
  EXPECT_EQ(q.quantile, 0.75);
  EXPECT_EQ(condition("{rule: quantile}").quantile, 0.9);
  EXPECT_EQ(condition("{quantile: 1}").kind, inference::ConditionRule::Kind::kQuantile);
  inference::ConditionRule v = condition("{value: [1.5]}");
  EXPECT_EQ(v.kind, inference::ConditionRule::Kind::kFixed);
  EXPECT_EQ(v.value, std::vector<double>{1.5});
  EXPECT_EQ(condition("{rule: fixed, value: [2]}").value, std::vector<double>{2.0});
}

TEST(Spec, CommandSimulatorOutputsSetTheContextDimension) {
  const std::string text =
      Replace(kMin, "type: linear_gaussian",
              "type: command\n  command: {argv: [python3, sim.py], outputs: 4}");
  const ExperimentSpec s = ParseSpec(text, "x.yaml");
  EXPECT_EQ(s.simulator.options<envs::CommandSimulatorSpec>().outputs, 4);
  EXPECT_EQ(s.flow.context_features(), 4);
}

const char* const kKitchen2d = R"(name: pour
parameters:
  - {name: grasp_ratio, low: 0, high: 1}
  - {name: rel_x, low: -10, high: 10}
  - {name: rel_y, low: 1, high: 10}
  - {name: dangle, low: 1.5707963, high: 3.1415926}
simulator:
  type: kitchen2d_pour
  workers: 2
  kitchen2d: {target_width: 4.5, target_height: 4.2, source_width: 3.9, source_height: 4.8, literal: true, snapshot_png: out.png, snapshot_row: 3}
)";

TEST(Spec, Kitchen2dSectionParsesEveryKeyAndDefaults) {
  const ExperimentSpec s = ParseSpec(kKitchen2d, "k.yaml");
  const envs::Kitchen2dSpec& k = s.simulator.options<envs::Kitchen2dSpec>();
  EXPECT_EQ(s.simulator.type, "kitchen2d_pour");
  EXPECT_EQ(k.target_width, 4.5);
  EXPECT_EQ(k.target_height, 4.2);
  EXPECT_EQ(k.source_width, 3.9);
  EXPECT_EQ(k.source_height, 4.8);
  EXPECT_TRUE(k.literal);
  EXPECT_EQ(k.snapshot_png, "out.png");
  EXPECT_EQ(k.snapshot_row, 3);
  EXPECT_EQ(s.flow.context_features(), 1);  // x = [reward]
  // Without the section: Kitchen2D's stored context, the fast path, no snapshot.
  const std::string text =
      std::string(kKitchen2d).substr(0, std::string(kKitchen2d).find("  kitchen2d:"));
  const envs::Kitchen2dSpec d = ParseSpec(text, "k.yaml").simulator.options<envs::Kitchen2dSpec>();
  EXPECT_EQ(d.target_width, 4.174);
  EXPECT_EQ(d.target_height, 4.060);
  EXPECT_EQ(d.source_width, 3.614);
  EXPECT_EQ(d.source_height, 4.511);
  EXPECT_FALSE(d.literal);
  EXPECT_EQ(d.snapshot_png, "");
}

TEST(SpecErrors, Kitchen2dKeysNameFileLineAndKeyPath) {
  EXPECT_EQ(ErrorOf(Replace(kKitchen2d, "target_width: 4.5", "target_width: 0")),
            "x.yaml:10: simulator.kitchen2d.target_width: expected a number > 0 (metres), got '0'");
  EXPECT_EQ(ErrorOf(Replace(kKitchen2d, "literal: true", "literal: 1")),
            "x.yaml:10: simulator.kitchen2d.literal: expected true or false, got '1'");
  EXPECT_EQ(ErrorOf(Replace(kKitchen2d, "snapshot_row: 3", "snapshot_row: -1")),
            "x.yaml:10: simulator.kitchen2d.snapshot_row: expected an integer >= 0, got '-1'");
  EXPECT_EQ(
      ErrorOf(Replace(kKitchen2d, "literal: true", "literall: true")),
      "x.yaml:10: simulator.kitchen2d.literall: unknown key 'literall'; did you mean 'literal'?");
  // Kitchen2D's liquid fit check refuses a 3 m source cup.
  const std::string narrow = ErrorOf(Replace(kKitchen2d, "source_width: 3.9", "source_width: 3"));
  EXPECT_EQ(
      narrow.rfind("x.yaml:10: simulator.kitchen2d: the source cup cannot hold 500 particles", 0),
      0u)
      << narrow;
  const std::string wide = ErrorOf(Replace(kKitchen2d, "source_width: 3.9", "source_width: 5.5"));
  EXPECT_NE(wide.find("simulator.kitchen2d: the source cup must fit the open gripper"),
            std::string::npos)
      << wide;
  // kitchen2d_pour needs exactly the four action parameters.
  EXPECT_EQ(
      ErrorOf(Replace(kKitchen2d, "  - {name: dangle, low: 1.5707963, high: 3.1415926}\n", "")),
      "x.yaml:7: simulator.type: kitchen2d_pour takes 4 parameters (grasp_ratio, rel_x, rel_y, "
      "dangle), "
      "the spec has 3");
}

TEST(Spec, Kitchen2dExperimentFilesValidate) {
  const std::string dir = std::string(IVPOST_SOURCE_DIR) + "/experiments/";
  const ExperimentSpec full = LoadSpec(dir + "kitchen2d_pour.yaml");
  EXPECT_EQ(full.simulator.type, "kitchen2d_pour");
  EXPECT_EQ(full.inference.rounds, 10);
  EXPECT_EQ(full.inference.simulations_per_round, 300);
  EXPECT_EQ(full.inference.condition.kind, inference::ConditionRule::Kind::kMaxReward);
  ASSERT_EQ(full.parameters.size(), 4u);
  EXPECT_EQ(full.parameters[3].name, "dangle");
  EXPECT_DOUBLE_EQ(full.parameters[3].high, 3.141592653589793);
  const ExperimentSpec small = LoadSpec(dir + "kitchen2d_pour_small.yaml");
  EXPECT_EQ(small.inference.rounds, 3);
  EXPECT_EQ(small.inference.simulations_per_round, 60);
  EXPECT_EQ(small.simulator.options<envs::Kitchen2dSpec>().source_width, 3.614);
}

// ---------------------------------------------------------------------------
// Errors: whole messages
// ---------------------------------------------------------------------------

TEST(SpecErrors, WholeMessages) {
  EXPECT_EQ(ErrorOf(Replace(kFull, "support: box", "support: boxed")),
            "x.yaml:19: inference.flow.support: unknown support 'boxed' (expected one of: "
            "unbounded, box)");
  EXPECT_EQ(ErrorOf(Replace(kFull, "batch_size: 32", "batch_size: abc")),
            "x.yaml:21: inference.training.batch_size: expected an integer >= 2, got 'abc'");
  EXPECT_EQ(ErrorOf(Replace(kFull, "low: 1\n    high: 20", "low: 3\n    high: 2")),
            "x.yaml:7: parameters[1]: low (3) must be < high (2)");
  EXPECT_EQ(ErrorOf(Replace(kFull, "  rounds: 4", "  rouds: 4")),
            "x.yaml:16: inference.rouds: unknown key 'rouds'; did you mean 'rounds'?");
  EXPECT_EQ(ErrorOf(Replace(kFull, "batch_size: 32", "batchsize: 32")),
            "x.yaml:21: inference.training.batchsize: unknown key 'batchsize'; did you mean "
            "'batch_size'?");
  EXPECT_EQ(ErrorOf(std::string(kFull) + "colour: red\n"),
            "x.yaml:33: colour: unknown key 'colour' (known keys: name, seed, device, threads, "
            "parameters, "
            "simulator, inference, output, diagnostics)");
  // A missing key is reported at its parent map: here the root, which starts at `seed`.
  EXPECT_EQ(
      ErrorOf(Replace(kFull, "name: demo", "# unnamed")),
      "x.yaml:2: name: required key is missing; expected a run name matching [A-Za-z0-9_.-]+");
  EXPECT_EQ(ErrorOf(Replace(kFull, "atoms: 8", "atoms: 64")),
            "x.yaml:27: inference.training.atoms: atoms (64) must be <= batch_size (32)");
  EXPECT_EQ(
      ErrorOf(Replace(kFull, "value: [1.0, 2.0, 3.0]", "value: [1.0]")),
      "x.yaml:18: inference.condition.value: expected 3 numbers (one per simulator output), got 1");
  EXPECT_EQ(ErrorOf(Replace(kFull, "patience: 5", "patience: \"5\"")),
            "x.yaml:24: inference.training.patience: expected an integer >= 1, got the quoted "
            "string '5'");
  EXPECT_EQ(ErrorOf(Replace(kFull, "seed: 7", "seed: 7\nseed: 8")),
            "x.yaml:3: seed: duplicate key (first given at line 2)");
}

// ---------------------------------------------------------------------------
// Errors: every class, asserting file:line + key path, and the problem's gist
// ---------------------------------------------------------------------------

struct ErrorCase {
  const char* text;  // kFull or kMin
  const char* from;
  const char* to;
  const char* prefix;  // "<file>:<line>: <key.path>: "
  const char* gist;    // a fragment of the problem
};

TEST(SpecErrors, EveryClassNamesFileLineAndKeyPath) {
  const std::vector<ErrorCase> cases = {
      {kFull, "name: demo", "name: my run", "x.yaml:1: name: ", "expected a run name matching"},
      {kFull, "name: demo", "name: ..", "x.yaml:1: name: ", "not . or .."},
      {kFull, "seed: 7", "seed: -1",
       "x.yaml:2: seed: ", "expected an unsigned 64-bit integer, got '-1'"},
      {kFull, "seed: 7", "seed: 99999999999999999999", "x.yaml:2: seed: ", "unsigned 64-bit"},
      {kFull, "device: cuda:1", "device: gpu",
       "x.yaml:3: device: ", "expected a torch device: cpu, cuda or cuda:N, got 'gpu'"},
      {kFull, "threads: 3", "threads: 0",
       "x.yaml:4: threads: ", "expected an integer >= 1, got '0'"},
      {kFull, "threads: 3", "threads: {a: 1}",
       "x.yaml:4: threads: ", "expected an integer >= 1, got a map"},
      {kFull, "threads: 3", "threads: 2.5", "x.yaml:4: threads: ", "got '2.5'"},
      {kFull, "{name: x,", "{name: 1x,",
       "x.yaml:6: parameters[0].name: ", "expected an identifier"},
      {kFull, "- name: mass", "- name: x",
       "x.yaml:7: parameters[1].name: ", "duplicate parameter name 'x' (also parameters[0])"},
      {kFull, "low: 1.05", "low: .inf",
       "x.yaml:6: parameters[0].low: ", "expected a finite number, got '.inf'"},
      {kFull, "low: 1.05", "low: abc",
       "x.yaml:6: parameters[0].low: ", "expected a finite number, got 'abc'"},
      {kFull, "low: 1.05", "lo: 1.05", "x.yaml:6: parameters[0].lo: ", "did you mean 'low'?"},
      {kMin, "parameters:\n  - {name: x, low: 0, high: 1}", "parameters: {name: x}",
       "x.yaml:2: parameters: ",
       "expected a non-empty sequence of {name, low, high} maps, got a map"},
      {kMin, "parameters:\n  - {name: x, low: 0, high: 1}", "parameters: []",
       "x.yaml:2: parameters: ", "got an empty sequence"},
      {kMin, "{name: x, low: 0, high: 1}", "{name: x, low: 0}",
       "x.yaml:3: parameters[0].high: ", "required key is missing"},
      {kMin, "  - {name: x, low: 0, high: 1}", "  - 5",
       "x.yaml:3: parameters[0]: ", "expected a map"},
      {kMin, "simulator:\n  type: linear_gaussian", "output: {dir: r}",
       "x.yaml:1: simulator: ", "required key is missing"},
      {kMin, "  type: linear_gaussian", "  workers: 2",
       "x.yaml:4: simulator.type: ", "required key is missing"},
      {kMin, "type: linear_gaussian", "type: linear_gausian", "x.yaml:5: simulator.type: ",
       "unknown simulator type 'linear_gausian'; did you mean 'linear_gaussian'?"},
      {kMin, "type: linear_gaussian", "type: command", "x.yaml:4: simulator.command.argv: ",
       "required key is missing when simulator.type is command"},
      {kMin, "type: linear_gaussian", "type: command\n  command: {argv: []}",
       "x.yaml:6: simulator.command.argv: ", "got an empty sequence"},
      {kMin, "type: linear_gaussian", "type: linear_gaussian\n  workers: 0",
       "x.yaml:6: simulator.workers: ", "expected an integer >= 1"},
      {kMin, "type: linear_gaussian", "type: linear_gaussian\n  policy: nope.pt",
       "x.yaml:6: simulator.policy: ", "file not found: 'nope.pt'"},
      {kFull, "noise_std: 0.2", "noise_std: 0",
       "x.yaml:13: simulator.linear_gaussian.noise_std: ", "expected a number > 0, got '0'"},
      {kFull, "[0, 2]", "[0, 2, 5]", "x.yaml:13: simulator.linear_gaussian.matrix[1]: ",
       "expected a row of 2 numbers (one per parameter), got 3"},
      {kFull, "[0, 2]", "[0, x]", "x.yaml:13: simulator.linear_gaussian.matrix[1][1]: ", "got 'x'"},
      {kFull, "offset: [0, 0.5, -1]", "offset: [0, 0.5]",
       "x.yaml:13: simulator.linear_gaussian.offset: ",
       "expected 3 numbers (one per matrix row), got 2"},
      {kFull, "timeout_s: 30", "timeout_s: 0",
       "x.yaml:14: simulator.command.timeout_s: ", "expected a number > 0"},
      {kFull, "outputs: 2", "outputs: 0",
       "x.yaml:14: simulator.command.outputs: ", "expected an integer >= 1"},
      {kFull, "  rounds: 4", "  rounds: 0",
       "x.yaml:16: inference.rounds: ", "expected an integer >= 1, got '0'"},
      {kFull, "simulations_per_round: 50", "simulations_per_round: 1",
       "x.yaml:17: inference.simulations_per_round: ", "expected an integer >= 2"},
      {kFull, "{rule: fixed, value: [1.0, 2.0, 3.0]}", "{rule: quantile, quantile: 1.5}",
       "x.yaml:18: inference.condition.quantile: ", "expected a number in (0, 1], got '1.5'"},
      {kFull, "rule: fixed", "rule: max_rewards", "x.yaml:18: inference.condition.rule: ",
       "unknown rule 'max_rewards'; did you mean 'max_reward'?"},
      {kFull, "rule: fixed", "rule: max_reward",
       "x.yaml:18: inference.condition.value: ", "only used with rule: fixed"},
      {kFull, "{rule: fixed, value: [1.0, 2.0, 3.0]}", "{rule: fixed}",
       "x.yaml:18: inference.condition.value: ", "required key is missing for rule: fixed"},
      {kFull, "{rule: fixed, value: [1.0, 2.0, 3.0]}", "[1]", "x.yaml:18: inference.condition: ",
       "expected a map with keys rule, quantile, value, got a sequence"},
      {kFull, "value: [1.0, 2.0, 3.0]", "value: 1.0",
       "x.yaml:18: inference.condition.value: ", "expected a sequence of 3 numbers"},
      {kFull, "transforms: 3", "transforms: 0",
       "x.yaml:19: inference.flow.transforms: ", "expected an integer >= 1"},
      {kFull, "hidden: 20", "hidden: 0",
       "x.yaml:19: inference.flow.hidden: ", "expected an integer >= 1"},
      {kFull, "blocks: 1", "blocks: -1",
       "x.yaml:19: inference.flow.blocks: ", "expected an integer >= 0"},
      {kFull, "batch_norm: true", "batch_norm: maybe",
       "x.yaml:19: inference.flow.batch_norm: ", "expected true or false, got 'maybe'"},
      {kFull, "learning_rate: 1.0e-3", "learning_rate: -1",
       "x.yaml:22: inference.training.learning_rate: ", "expected a number > 0"},
      {kFull, "validation_fraction: 0.2", "validation_fraction: 1",
       "x.yaml:23: inference.training.validation_fraction: ",
       "expected a number in (0, 1), got '1'"},
      {kFull, "max_epochs: 100", "max_epochs: 1.5",
       "x.yaml:25: inference.training.max_epochs: ", "expected an integer >= 1"},
      {kFull, "clip_norm: 0", "clip_norm: -1",
       "x.yaml:26: inference.training.clip_norm: ", "expected a number >= 0"},
      {kFull, "atoms: 8", "atoms: 1",
       "x.yaml:27: inference.training.atoms: ", "expected an integer >= 2"},
      {kFull, "combined_loss: true", "combined_loss: 1",
       "x.yaml:28: inference.training.combined_loss: ", "expected true or false"},
      {kFull, "batch_size: 32\n", "batch_size: 4\n",
       "x.yaml:27: inference.training.atoms: ", "atoms (8) must be <= batch_size (4)"},
      {kFull, "warn_acceptance: 0.05", "warn_acceptance: 2",
       "x.yaml:31: inference.sampling.warn_acceptance: ", "expected a number in [0, 1]"},
      {kFull, "max_batch: 500", "max_batch: 0",
       "x.yaml:31: inference.sampling.max_batch: ", "expected an integer >= 1"},
      {kFull, "max_proposals: 1e6", "max_proposals: lots",
       "x.yaml:31: inference.sampling.max_proposals: ", "got 'lots'"},
      {kFull, "max_seconds: 30.5", "max_seconds: .nan",
       "x.yaml:31: inference.sampling.max_seconds: ", "expected a finite number"},
      {kFull, "{dir: out/runs}", "{dir: [a]}",
       "x.yaml:32: output.dir: ", "expected a directory path, got a sequence"},
      {kFull, "{dir: out/runs}", "{dri: out/runs}",
       "x.yaml:32: output.dri: ", "did you mean 'dir'?"},
      {kFull, "output: {dir: out/runs}", "output: runs",
       "x.yaml:32: output: ", "expected a map with keys dir"},
  };
  for (const ErrorCase& c : cases) {
    const std::string message = ErrorOf(Replace(c.text, c.from, c.to));
    EXPECT_EQ(message.rfind(c.prefix, 0), 0u) << "case '" << c.to << "': " << message;
    EXPECT_NE(message.find(c.gist), std::string::npos) << "case '" << c.to << "': " << message;
    EXPECT_EQ(message.find('\n'), std::string::npos) << message;
  }
}

TEST(SpecErrors, DefaultAtomsAgainstASmallBatchBlamesBatchSize) {
  const std::string text = std::string(kMin) + "inference:\n  training: {batch_size: 4}\n";
  EXPECT_EQ(
      ErrorOf(text),
      "x.yaml:7: inference.training.atoms: atoms (10, the default) must be <= batch_size (4)");
}

TEST(SpecErrors, DocumentLevelProblems) {
  EXPECT_EQ(
      ErrorOf(""),
      "x.yaml:1: the spec is empty; expected a map with at least name, parameters and simulator");
  EXPECT_EQ(ErrorOf("- a\n- b\n"),
            "x.yaml:1: expected a map of keys at the top level, got a sequence");
  EXPECT_EQ(ErrorOf("name: a\n---\nname: b\n"), "x.yaml:3: expected one YAML document, found 2");
  const std::string syntax = ErrorOf("name: demo\nparameters: [1, 2\nseed: 3\n");
  EXPECT_EQ(syntax.rfind("x.yaml:", 0), 0u) << syntax;
  EXPECT_NE(syntax.find(": YAML syntax error: "), std::string::npos) << syntax;
  EXPECT_EQ(ErrorOf("name: demo\n  bad: indent\n").rfind("x.yaml:2: YAML syntax error:", 0), 0u);
}

TEST(SpecErrors, UnreadableFile) {
  try {
    LoadSpec("/nonexistent/dir/spec.yaml");
    FAIL() << "no error";
  } catch (const SpecError& e) {
    EXPECT_STREQ(e.what(),
                 "/nonexistent/dir/spec.yaml: cannot read spec file: No such file or directory");
  }
}

// ---------------------------------------------------------------------------
// Files: base merging, policy paths, round trip
// ---------------------------------------------------------------------------

TEST_F(SpecFiles, LoadSpecReadsAFile) {
  const std::string path = Write("s.yaml", kFull);
  const ExperimentSpec s = LoadSpec(path);
  EXPECT_EQ(s.source_path, path);
  ExpectSameSpec(s, ParseSpec(kFull, path));
}

TEST_F(SpecFiles, BaseIsDeepMergedUnderTheFile) {
  Write("common.yaml", R"(name: common
seed: 3
parameters:
  - {name: a, low: 0, high: 1}
  - {name: b, low: 0, high: 2}
simulator: {type: linear_gaussian, workers: 4}
inference:
  rounds: 2
  training: {batch_size: 64, patience: 7}
)");
  const std::string path = Write("exp/child.yaml", R"(base: ../common.yaml
name: child
parameters:
  - {name: z, low: -1, high: 1}
inference:
  training: {batch_size: 16}
)");
  const ExperimentSpec s = LoadSpec(path);
  EXPECT_EQ(s.name, "child");
  EXPECT_EQ(s.seed, 3u);               // from the base
  ASSERT_EQ(s.parameters.size(), 1u);  // sequences replace
  EXPECT_EQ(s.parameters[0].name, "z");
  EXPECT_EQ(s.simulator.workers, 4);
  EXPECT_EQ(s.inference.rounds, 2);
  EXPECT_EQ(s.inference.training.batch_size, 16);  // maps merge key by key
  EXPECT_EQ(s.inference.training.patience, 7);
  EXPECT_EQ(s.resolved_yaml.find("base"), std::string::npos);
}

TEST_F(SpecFiles, BasesChainAndNullRemovesAKey) {
  Write("a.yaml",
        "name: a\nparameters: [{name: x, low: 0, high: 1}]\nsimulator: {type: linear_gaussian}\n"
        "inference: {condition: {rule: quantile, quantile: 0.5}}\n");
  Write("b.yaml", "base: a.yaml\nseed: 11\n");
  // Without the null the base's quantile would clash with the fixed value.
  const std::string path =
      Write("c.yaml", "base: b.yaml\ninference: {condition: {rule: ~, quantile: ~, value: [2]}}\n");
  const ExperimentSpec s = LoadSpec(path);
  EXPECT_EQ(s.name, "a");
  EXPECT_EQ(s.seed, 11u);
  EXPECT_EQ(s.inference.condition.kind, inference::ConditionRule::Kind::kFixed);
  EXPECT_EQ(s.inference.condition.value, std::vector<double>{2.0});
}

TEST_F(SpecFiles, ErrorsPointAtTheFileThatWroteTheValue) {
  const std::string common = Path("common.yaml");
  Write("common.yaml", "seed: 3\ninference:\n  rounds: 0\n  trianing: {}\n");
  const std::string child = Write("child.yaml", std::string("base: common.yaml\n") + kMin);
  // The unknown key is checked before values: the typo in the base comes first.
  EXPECT_EQ(ErrorOf(std::string("base: common.yaml\n") + kMin, {}, child),
            common + ":4: inference.trianing: unknown key 'trianing'; did you mean 'training'?");
  Write("common.yaml", "seed: 3\ninference:\n  rounds: 0\n");
  try {
    LoadSpec(child);
    FAIL() << "no error";
  } catch (const SpecError& e) {
    EXPECT_EQ(std::string(e.what()),
              common + ":3: inference.rounds: expected an integer >= 1, got '0'");
  }
  // A value the child overrides is reported in the child.
  const std::string fixed =
      Write("child.yaml", std::string("base: common.yaml\ninference: {rounds: -2}\n") + kMin);
  EXPECT_EQ(ErrorOf(std::string("base: common.yaml\ninference: {rounds: -2}\n") + kMin, {}, fixed),
            fixed + ":2: inference.rounds: expected an integer >= 1, got '-2'");
}

TEST_F(SpecFiles, BaseCycleAndMissingBase) {
  const std::string a = Write("a.yaml", "base: b.yaml\nname: a\n");
  const std::string b = Write("b.yaml", "seed: 2\nbase: a.yaml\n");
  try {
    LoadSpec(a);
    FAIL() << "no error";
  } catch (const SpecError& e) {
    EXPECT_EQ(std::string(e.what()),
              b + ":2: base: cycle in base files: " + a + " -> " + b + " -> " + a);
  }
  const std::string self = Write("self.yaml", "base: ./self.yaml\n");
  EXPECT_NE(ErrorOf("base: ./self.yaml\n", {}, self).find(":1: base: cycle in base files: "),
            std::string::npos);

  const std::string lonely = Write("lonely.yaml", "name: x\nbase: missing.yaml\n");
  try {
    LoadSpec(lonely);
    FAIL() << "no error";
  } catch (const SpecError& e) {
    EXPECT_EQ(std::string(e.what()), lonely + ":2: base: cannot read spec file '" +
                                         Path("missing.yaml") + "': No such file or directory");
  }
  EXPECT_EQ(ErrorOf("base: [a]\n"),
            "x.yaml:1: base: expected the path of a base spec file, got a sequence");
}

TEST_F(SpecFiles, PolicyResolvesAgainstTheSpecFolder) {
  Write("policies/p.pt", "not really torchscript");
  const std::string text =
      Replace(kMin, "type: linear_gaussian", "type: linear_gaussian\n  policy: policies/p.pt");
  const std::string path = Write("s.yaml", text);
  const ExperimentSpec s = LoadSpec(path);
  EXPECT_EQ(fs::path(s.simulator.policy), fs::absolute(Path("policies/p.pt")).lexically_normal());
  // The resolved document keeps what the user wrote.
  EXPECT_NE(s.resolved_yaml.find("policy: policies/p.pt"), std::string::npos) << s.resolved_yaml;
  const std::string message = ErrorOf(text, {}, "elsewhere/s.yaml");
  EXPECT_EQ(
      message.rfind(
          "elsewhere/s.yaml:6: simulator.policy: file not found: 'policies/p.pt' (looked for ", 0),
      0u)
      << message;
}

TEST_F(SpecFiles, ResolvedYamlRoundTripsToAnEqualSpec) {
  Write("common.yaml", kFull);
  const std::string path = Write("child.yaml", "base: common.yaml\nname: \"123\"\nthreads: 2\n");
  const ExperimentSpec first = LoadSpec(
      path,
      {"parameters[0].high=1.5", "inference.condition.value=[4, 5, 6]", "output.dir=\"a, b\""});
  EXPECT_EQ(first.name, "123");
  EXPECT_EQ(first.output.dir, "a, b");
  const std::string resolved = Write("resolved.yaml", first.resolved_yaml);
  const ExperimentSpec second = LoadSpec(resolved);
  ExpectSameSpec(first, second);
  EXPECT_EQ(second.resolved_yaml, first.resolved_yaml);  // a fixed point
  EXPECT_EQ(SpecHash(second), SpecHash(first));
}

// ---------------------------------------------------------------------------
// --set overrides
// ---------------------------------------------------------------------------

TEST(SpecOverrides, ScalarsItemsAndNewValueTypes) {
  const ExperimentSpec s = ParseSpec(
      kFull, "x.yaml",
      {"inference.rounds=9", "parameters[0].high=2", "seed=42",
       "inference.condition={rule: quantile, quantile: 0.5}", "inference.condition.value=~",
       "inference.condition.rule=quantile", "parameters[2]={name: extra, low: 0, high: 1}",
       "simulator.linear_gaussian.matrix=[[1, 1, 1]]", "simulator.linear_gaussian.offset=[0]",
       "inference.training.atoms=3"});
  EXPECT_EQ(s.inference.rounds, 9);
  EXPECT_EQ(s.parameters[0].high, 2.0);
  EXPECT_EQ(s.seed, 42u);
  EXPECT_EQ(s.flow.seed(), 42u);
  EXPECT_EQ(s.inference.condition.kind, inference::ConditionRule::Kind::kQuantile);
  EXPECT_EQ(s.inference.condition.quantile, 0.5);
  ASSERT_EQ(s.parameters.size(), 3u);  // [2] appended an item
  EXPECT_EQ(s.parameters[2].name, "extra");
  EXPECT_EQ(s.flow.features(), 3);
  EXPECT_EQ(s.flow.context_features(), 1);
  EXPECT_EQ(s.inference.training.atoms, 3);
}

TEST(SpecOverrides, CreateMissingSectionsAndSetSequences) {
  const ExperimentSpec s = ParseSpec(
      kMin, "x.yaml", {"inference.training.batch_size=50", "inference.condition.value=[1.0]"});
  EXPECT_EQ(s.inference.training.batch_size, 50);
  EXPECT_EQ(s.inference.condition.kind, inference::ConditionRule::Kind::kFixed);
  EXPECT_EQ(s.inference.condition.value, std::vector<double>{1.0});
  // Overrides can supply everything an empty file lacks.
  const ExperimentSpec t = ParseSpec(
      "", "x.yaml",
      {"name=n", "parameters=[{name: a, low: 0, high: 1}]", "simulator.type=linear_gaussian"});
  EXPECT_EQ(t.name, "n");
}

TEST(SpecOverrides, Errors) {
  EXPECT_EQ(ErrorOf(kMin, {"inference.rounds=abc"}),
            "--set inference.rounds=abc: inference.rounds: expected an integer >= 1, got 'abc'");
  EXPECT_EQ(
      ErrorOf(kMin, {"inference.rouds=3"}),
      "--set inference.rouds=3: inference.rouds: unknown key 'rouds'; did you mean 'rounds'?");
  EXPECT_EQ(ErrorOf(kMin, {"rounds"}),
            "--set rounds: expected key.path=value (e.g. inference.rounds=5)");
  EXPECT_EQ(
      ErrorOf(kMin, {"parameters[3].low=0"}),
      "--set parameters[3].low=0: parameters[3]: index out of range: the sequence has 1 items "
      "(use [1] to append one)");
  EXPECT_EQ(ErrorOf(kMin, {"name.first=a"}),
            "--set name.first=a: name: cannot set key 'first' inside 'demo'; expected a map");
  EXPECT_EQ(ErrorOf(kMin, {"simulator[0]=a"}),
            "--set simulator[0]=a: simulator: cannot index [0] into a map; expected a sequence");
  EXPECT_EQ(ErrorOf(kMin, {"inference..rounds=1"})
                .rfind("--set inference..rounds=1: inference..rounds: bad key path", 0),
            0u);
  EXPECT_EQ(ErrorOf(kMin, {"parameters[x].low=1"})
                .rfind("--set parameters[x].low=1: parameters[x].low: bad key path", 0),
            0u);
  EXPECT_EQ(ErrorOf(kMin, {"inference.condition.value=[1.0"})
                .rfind("--set inference.condition.value=[1.0: inference.condition.value: value is "
                       "not valid YAML: ",
                       0),
            0u);
  EXPECT_EQ(
      ErrorOf(kMin, {"base=other.yaml"}),
      "--set base=other.yaml: base: base: cannot be overridden with --set; edit the spec file");
  // An override of a key in a map the schema lacks is an unknown key like any other.
  EXPECT_EQ(ErrorOf(kMin, {"simulator.fetch.mass=2"})
                .rfind("--set simulator.fetch.mass=2: simulator.fetch: unknown key 'fetch'", 0),
            0u);
  // Removing a required key reports it missing at the map that lost it.
  const std::string missing = ErrorOf(kMin, {"simulator.type=~"});
  EXPECT_EQ(
      missing.rfind("x.yaml:4: simulator.type: required key is missing; expected one of: ", 0), 0u)
      << missing;
  EXPECT_NE(missing.find("linear_gaussian"), std::string::npos) << missing;
}

// ---------------------------------------------------------------------------
// SpecHash
// ---------------------------------------------------------------------------

TEST(SpecHashTest, StableAndSensitive) {
  const std::string h = SpecHash(ParseSpec(kFull, "x.yaml"));
  EXPECT_EQ(h.size(), 16u);
  EXPECT_EQ(h.find_first_not_of("0123456789abcdef"), std::string::npos);
  EXPECT_EQ(SpecHash(ParseSpec(kFull, "other/path.yaml")), h);
  // Comments and layout do not change the resolved document.
  EXPECT_EQ(SpecHash(ParseSpec(Replace(kFull, "seed: 7", "seed:    7   # lucky"), "x.yaml")), h);
  EXPECT_EQ(SpecHash(ParseSpec(kFull, "x.yaml", {"seed=7"})), h);
  EXPECT_NE(SpecHash(ParseSpec(kFull, "x.yaml", {"seed=8"})), h);
  EXPECT_NE(SpecHash(ParseSpec(Replace(kFull, "hidden: 20", "hidden: 21"), "x.yaml")), h);
  // FNV-1a 64 of the empty string, the published offset basis.
  EXPECT_EQ(SpecHash(ExperimentSpec{}), "cbf29ce484222325");
}

}  // namespace
}  // namespace ivpost::experiment

namespace ivpost::experiment {
namespace {

// `ivpost validate` checks all three kinds of spec: the shipped ones are told
// apart by their top-level keys, and anything unclear goes to the experiment
// loader, whose errors name the file and line.
TEST(SpecKindTest, ShippedSpecsAreToldApart) {
  const std::string dir = std::string(IVPOST_SOURCE_DIR) + "/experiments/";
  EXPECT_EQ(DetectSpecKind(dir + "task_selection.yaml"), SpecKind::kTaskSelection);
  EXPECT_EQ(DetectSpecKind(dir + "her_push.yaml"), SpecKind::kHerTraining);
  EXPECT_EQ(DetectSpecKind(dir + "her_pickplace.yaml"), SpecKind::kHerTraining);
  EXPECT_EQ(DetectSpecKind(dir + "fetchbox_push.yaml"), SpecKind::kExperiment);
  EXPECT_EQ(DetectSpecKind(dir + "kitchen2d_pour.yaml"), SpecKind::kExperiment);
  EXPECT_EQ(DetectSpecKind(dir + "no_such_spec.yaml"), SpecKind::kExperiment);
  const std::filesystem::path bad =
      std::filesystem::temp_directory_path() / "ivpost_speckind_bad.yaml";
  std::ofstream(bad) << "name: [unclosed\n";
  EXPECT_EQ(DetectSpecKind(bad.string()), SpecKind::kExperiment);
  std::filesystem::remove(bad);
}

// The puck map has one reader (envs::ReadPuck) for both spec kinds; each keeps
// its wording: the HER spec names the units, the FetchBox section does not.
TEST(PuckKeys, OneReaderBothWordings) {
  const std::string her =
      "name: h\n"
      "task: push\n"
      "puck: {mass: 0, radius: 0.03}\n"
      "output: {training_dir: t}\n";
  try {
    ParseHerSpec(her, "h.yaml");
    ADD_FAILURE() << "parsed";
  } catch (const SpecError& e) {
    EXPECT_STREQ(e.what(), "h.yaml:3: puck.mass: expected a number > 0 (kg), got '0'");
  }
  try {
    ParseHerSpec(Replace(her, "mass: 0", "mas: 1"), "h.yaml");
    ADD_FAILURE() << "parsed";
  } catch (const SpecError& e) {
    EXPECT_STREQ(e.what(), "h.yaml:3: puck.mas: unknown key 'mas'; did you mean 'mass'?");
  }
  EXPECT_DOUBLE_EQ(ParseHerSpec(Replace(her, "mass: 0", "mass: 3"), "h.yaml").puck.radius, 0.03);
  const std::string box = std::string(kMin) + "  fetchbox: {puck: {radius: -1}}\n";
  EXPECT_EQ(ErrorOf(box),
            "x.yaml:6: simulator.fetchbox.puck.radius: expected a number > 0, got '-1'");
}

}  // namespace
}  // namespace ivpost::experiment

// ---------------------------------------------------------------------------
// Input limits (issue 15, items 4, 6 and 9)
// ---------------------------------------------------------------------------

namespace ivpost::experiment {
namespace {

/// The SpecError message of an HER spec text, or a marker when it parses.
std::string HerErrorOf(const std::string& text) {
  try {
    ParseHerSpec(text, "h.yaml");
  } catch (const SpecError& e) {
    return e.what();
  }
  return "<no error>";
}

// A scalar of 30k characters used to overflow the stack in std::regex_match
// (libstdc++'s matcher recurses once per character); now each is refused at
// the tree with the limit named, and a long but valid scalar is checked by
// the hand-written scanners without recursion.
TEST(SpecLimits, LongScalarsAreRefusedWithTheLimit) {
  const std::string long_name(30000, 'a');
  EXPECT_EQ(ErrorOf(Replace(kMin, "name: demo", "name: " + long_name)),
            "x.yaml:1: name: the value is 30000 characters, longer than 4096 characters (the "
            "limit for one scalar)");
  const std::string digits(100000, '7');
  EXPECT_EQ(ErrorOf(Replace(kMin, "high: 1}", "high: " + digits + "}")),
            "x.yaml:3: parameters[0].high: the value is 100000 characters, longer than 4096 "
            "characters (the limit for one scalar)");
  EXPECT_EQ(ErrorOf(kMin, {"name=" + long_name}),
            "--set name=" + std::string(55, 'a') +
                "...: name: the value is 30000 characters, longer than 4096 characters (the "
                "limit for one scalar)");
  EXPECT_EQ(ErrorOf(kMin, {long_name + "=1"}),
            "--set " + std::string(60, 'a') +
                "...: the key path is 30000 characters, longer than 4096 characters (the limit "
                "for one scalar)");
  // An explicit key ("? "): YAML caps implicit keys at 1024 characters.
  EXPECT_EQ(ErrorOf(std::string(kMin) + "? " + long_name + "\n: 1\n"),
            "x.yaml:6: the key '" + std::string(60, 'a') +
                "...' is 30000 characters, longer than 4096 characters (the limit for one "
                "scalar)");
  // At the limit: parsed, and matched by the non-recursive scanners.
  const std::string at_limit(4096, 'b');
  EXPECT_EQ(ParseSpec(Replace(kMin, "name: demo", "name: " + at_limit), "x.yaml").name, at_limit);
  EXPECT_EQ(
      ParseSpec(Replace(kMin, "name: x,", "name: " + at_limit + ","), "x.yaml").parameters[0].name,
      at_limit);
  const std::string number = "0." + std::string(4000, '1') + "e-30";
  EXPECT_EQ(ErrorOf(Replace(kMin, "low: 0,", "low: " + number + ",")), "<no error>");
  const std::string bad_number = std::string(4000, '1') + "x";
  EXPECT_EQ(ErrorOf(Replace(kMin, "low: 0,", "low: " + bad_number + ",")),
            "x.yaml:3: parameters[0].low: expected a finite number, got '" + std::string(60, '1') +
                "...'");
}

// The scanners that replaced std::regex accept exactly the old patterns.
TEST(SpecLimits, ScannersAcceptWhatTheOldPatternsAccepted) {
  const std::regex decimal(R"([-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?)");
  for (const std::string text :
       {"1",    "+1",  "-1",  "0",   ".5",  "-.5", "5.",   "5.25",  "1e3",  "1E+3",  "2.5e-3",
        ".5e2", "1e",  "e3",  ".",   "+.",  "-",   "+",    "1.2.3", "0x10", "1_000", "1e3.5",
        "1ee3", "--1", "+-1", "inf", "nan", ".e3", "5.e3", "1e+",   "１"}) {
    const std::string message =
        ErrorOf(std::string(kMin) + "inference: {sampling: {max_seconds: " + text + "}}\n");
    EXPECT_EQ(message == "<no error>", std::regex_match(text, decimal)) << text << ": " << message;
  }
  const std::regex integer("[-+]?[0-9]+");
  for (const std::string text : {"3", "+3", "03", "3.0", "3e0"}) {
    EXPECT_EQ(ErrorOf(std::string(kMin) + "inference: {rounds: " + text + "}\n"), "<no error>")
        << text;
  }
  for (const std::string text : {"3.5", "x3", "3x", "+-3", "0x3"}) {
    EXPECT_FALSE(std::regex_match(text, integer));
    EXPECT_NE(ErrorOf(std::string(kMin) + "inference: {rounds: " + text + "}\n"), "<no error>")
        << text;
  }
  for (const std::string text : {".inf", "-.Inf", "+.INF", ".nan", ".NaN", ".NAN"}) {
    EXPECT_EQ(ErrorOf(std::string(kMin) + "inference: {sampling: {max_seconds: " + text + "}}\n"),
              "x.yaml:6: inference.sampling.max_seconds: expected a finite number of seconds (<= 0 "
              "disables the limit), got '" +
                  text + "'")
        << text;
  }
  const std::regex name("[A-Za-z0-9_.-]+");
  for (const std::string text : {"a", "A-b_c.9", "run/x", "a b", "é", "a:b", "-", "x~"}) {
    const std::string message = ErrorOf(Replace(kMin, "name: demo", "name: '" + text + "'"));
    EXPECT_EQ(message == "<no error>", std::regex_match(text, name)) << text << ": " << message;
  }
  const std::regex identifier("[A-Za-z_][A-Za-z0-9_]*");
  for (const std::string text : {"x", "_x1", "X_Y", "1x", "x-y", "x.y", "é", "x y"}) {
    const std::string message = ErrorOf(Replace(kMin, "name: x,", "name: '" + text + "',"));
    EXPECT_EQ(message == "<no error>", std::regex_match(text, identifier))
        << text << ": " << message;
  }
  const std::regex device("cpu|cuda(:[0-9]+)?");
  for (const std::string text :
       {"cpu", "cuda", "cuda:0", "cuda:12", "cuda:", "cuda:x", "cuda:1x", "cpu:0", "CPU", "gpu"}) {
    const std::string message = ErrorOf(std::string(kMin) + "device: '" + text + "'\n");
    EXPECT_EQ(message == "<no error>", std::regex_match(text, device)) << text << ": " << message;
  }
}

// A "billion laughs" document is a few hundred bytes; expanded, it grew to
// 3.3 GB. The merged tree now stops at the node and character limits.
TEST(SpecLimits, AliasExpansionIsBounded) {
  std::string laughs = std::string(kMin) + "l0: &l0 [ha, ha, ha, ha, ha, ha, ha, ha, ha, ha]\n";
  for (int i = 1; i < 9; ++i) {
    const std::string prev = "*l" + std::to_string(i - 1);
    laughs += "l" + std::to_string(i) + ": &l" + std::to_string(i) + " [" + prev;
    for (int k = 1; k < 10; ++k) laughs += ", " + prev;
    laughs += "]\n";
  }
  const std::string message = ErrorOf(laughs);
  EXPECT_NE(
      message.find("the spec has more than 100000 YAML nodes once aliases are expanded (the limit "
                   "for one spec)"),
      std::string::npos)
      << message;
  EXPECT_EQ(message.rfind("x.yaml:", 0), 0u) << message;

  // Few nodes, but each a long scalar: the character limit.
  std::string wide = std::string(kMin) + "v: &v " + std::string(4000, 'w') + "\ns: [*v";
  for (int k = 1; k < 1100; ++k) wide += ", *v";
  wide += "]\n";
  const std::string chars = ErrorOf(wide);
  EXPECT_NE(chars.find("the spec holds more than 4194304 characters of text once YAML aliases are "
                       "expanded (the limit for one spec)"),
            std::string::npos)
      << chars;
  // --set values count against the same budget.
  std::string set_value = "[&a [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]";
  for (int k = 0; k < 20000; ++k) set_value += ", *a";
  set_value += "]";
  const std::string from_set = ErrorOf(kMin, {"extra=" + set_value});
  EXPECT_NE(from_set.find("YAML nodes once aliases are expanded"), std::string::npos) << from_set;
}

TEST_F(SpecFiles, SpecFilesAreRegularAndAtMostOneMebibyte) {
  const std::string big = Write("big.yaml", std::string(kMin) + "#" + std::string(1 << 20, 'x'));
  try {
    LoadSpec(big);
    FAIL() << "no error";
  } catch (const SpecError& e) {
    EXPECT_EQ(std::string(e.what()),
              big +
                  ": cannot read spec file: is larger than 1 MiB (1048576 bytes), the limit "
                  "for a spec file");
  }
  const std::string child = Write("child.yaml", "base: /dev/zero\n");
  try {
    LoadSpec(child);
    FAIL() << "no error";
  } catch (const SpecError& e) {
    EXPECT_EQ(std::string(e.what()),
              child + ":1: base: cannot read spec file '/dev/zero': is not a regular file");
  }
  try {
    LoadSpec("/dev/zero");
    FAIL() << "no error";
  } catch (const SpecError& e) {
    EXPECT_STREQ(e.what(), "/dev/zero: cannot read spec file: is not a regular file");
  }
  EXPECT_EQ(ErrorOf(std::string(kMin) + "#" + std::string(1 << 20, 'x')),
            "x.yaml: spec text is larger than 1 MiB (1048576 bytes), the limit for a spec file");
  // Just under the limit still loads.
  const std::string fits = std::string(kMin) + "#";
  const std::string under = Write("under.yaml", fits + std::string((1 << 20) - fits.size(), 'x'));
  EXPECT_EQ(LoadSpec(under).name, "demo");
}

// Bounds beyond float32 became inf parameters; a huge timeout overflowed the
// deadline; a huge thread count started that many threads.
TEST(SpecLimits, Float32BoundsTimeoutsAndThreadCounts) {
  EXPECT_EQ(ErrorOf(Replace(kMin, "high: 1}", "high: 1e39}")),
            "x.yaml:3: parameters[0].high: expected a number within float32's finite range "
            "(magnitude at most 3.4028234663852886e+38), got '1e39'");
  EXPECT_EQ(ErrorOf(Replace(kMin, "low: 0,", "low: -1e39,")),
            "x.yaml:3: parameters[0].low: expected a number within float32's finite range "
            "(magnitude at most 3.4028234663852886e+38), got '-1e39'");
  EXPECT_EQ(ErrorOf(Replace(kMin, "low: 0, high: 1}", "low: 1, high: 1.00000001}")),
            "x.yaml:3: parameters[0]: low (1) and high (1.00000001) are the same number in "
            "float32");
  // The old messages stay: a non-finite bound and low >= high.
  EXPECT_EQ(ErrorOf(Replace(kMin, "high: 1}", "high: .inf}")),
            "x.yaml:3: parameters[0].high: expected a finite number, got '.inf'");
  EXPECT_EQ(ErrorOf(Replace(kMin, "high: 1}", "high: 0}")),
            "x.yaml:3: parameters[0]: low (0) must be < high (0)");
  EXPECT_EQ(ErrorOf(Replace(kMin, "high: 1}", "high: 3.4e38}")), "<no error>");

  const std::string command = std::string(kMin) + "  command: {argv: [sim], timeout_s: ";
  EXPECT_EQ(ErrorOf(command + "1e16}\n"),
            "x.yaml:6: simulator.command.timeout_s: at most 1e6 seconds (the limit for one "
            "batch), got 1e+16");
  EXPECT_EQ(ErrorOf(command + "0}\n"),
            "x.yaml:6: simulator.command.timeout_s: expected a number > 0 (seconds), got '0'");
  EXPECT_EQ(ErrorOf(command + "1e6}\n"), "<no error>");

  EXPECT_EQ(ErrorOf(std::string(kMin) + "threads: 100000\n"),
            "x.yaml:6: threads: at most 1024 threads, got 100000");
  EXPECT_EQ(ErrorOf(std::string(kMin) + "threads: 0\n"),
            "x.yaml:6: threads: expected an integer >= 1, got '0'");
  EXPECT_EQ(ErrorOf(std::string(kMin) + "threads: 1024\n"), "<no error>");
  EXPECT_EQ(ErrorOf(std::string(kMin) + "  workers: 1025\n"),
            "x.yaml:6: simulator.workers: at most 1024 threads, got 1025");
  const std::string her = "name: h\ntask: push\noutput: {training_dir: t}\nworkers: ";
  EXPECT_EQ(HerErrorOf(her + "5000\n"), "h.yaml:4: workers: at most 1024 threads, got 5000");
  EXPECT_EQ(HerErrorOf(her + "8\n"), "<no error>");
}

}  // namespace
}  // namespace ivpost::experiment
