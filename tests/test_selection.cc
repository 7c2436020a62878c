// selection/: beliefs (parsing, truncation), the paper's log-prob criterion
// and the calibrated expected-success criterion on certificates trained on
// known distributions, the law-of-total-probability check of the calibration,
// and the `ivpost select` command.
#include <gtest/gtest.h>
#include <torch/optim/adam.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <sstream>

#include "ivpost/experiment/spec.h"
#include "ivpost/experiment/task_selection.h"
#include "ivpost/inference/apt_trainer.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/inference/sequential.h"
#include "ivpost/selection/explain.h"
#include "ivpost/selection/selection.h"
#include "ivpost/selection/trials.h"
#include "tests/test_support.h"

namespace ivpost::selection {
namespace {

namespace fs = std::filesystem;

fs::path TempDir(const std::string& name) { return testing::TempDir("sel", name); }

// A certificate whose q(theta | r*) is fitted by maximum likelihood to
// N(mean, sd^2 I) samples inside the unit box: a stand-in for a policy that
// succeeds around `mean`.
inference::Certificate TrainedCertificate(double mx, double my, double sd, double prior_success,
                                          uint64_t seed) {
  inference::Certificate c;
  c.space = inference::ParameterSpace({"x", "mass"}, {0.0, 0.0}, {1.0, 1.0});
  c.flow_options = flows::MafOptions(2, 1).hidden(16).transforms(2).seed(seed);
  c.flow = flows::Maf(c.flow_options);
  inference::InitializeFlowParameters(*c.flow,
                                      inference::MakeGenerator(seed, 0, inference::Stream::kInit));
  at::Generator gen = inference::MakeGenerator(seed, 0, inference::Stream::kSampling);
  at::Tensor theta =
      at::randn({3000, 2}, gen) * sd + at::tensor(std::vector<float>{float(mx), float(my)});
  theta = theta.index({(theta >= 0).all(1).logical_and((theta <= 1).all(1))});
  const at::Tensor ctx = at::ones({theta.size(0), 1});
  c.flow->FitStandardization(theta, ctx);
  torch::optim::Adam opt(c.flow->parameters(), torch::optim::AdamOptions(1e-2));
  for (int step = 0; step < 300; ++step) {
    opt.zero_grad();
    const at::Tensor loss = -c.flow->LogProb(theta, ctx).mean();
    loss.backward();
    opt.step();
  }
  c.flow->eval();
  c.condition = {1.0};
  c.context_names = {"reward"};
  c.provenance.name = "unit";
  c.calibration.prior_success_rate = prior_success;
  c.calibration.prior_simulations = 1000;
  return c;
}

const std::vector<Candidate>& Candidates() {
  static const std::vector<Candidate> c = {
      {"left", TrainedCertificate(0.25, 0.5, 0.08, 0.2, 1)},
      {"right", TrainedCertificate(0.75, 0.5, 0.08, 0.2, 2)},
  };
  return c;
}

TEST(Belief, SamplesStayInTheBoxAndFollowTheGaussian) {
  Belief b{{"x", "mass"}, {0.5, 0.95}, {0.1, 0.2}};
  const at::Tensor s = b.Sample(20000, {0, 0}, {1, 1}, 3);
  EXPECT_TRUE((s >= 0).all().item<bool>());
  EXPECT_TRUE((s <= 1).all().item<bool>());
  EXPECT_NEAR(s.select(1, 0).mean().item<float>(), 0.5, 0.005);
  EXPECT_NEAR(s.select(1, 0).std().item<float>(), 0.1, 0.005);
  // Truncated at 1: the mean moves below 0.95.
  EXPECT_LT(s.select(1, 1).mean().item<float>(), 0.9);
  EXPECT_TRUE(at::equal(s, b.Sample(20000, {0, 0}, {1, 1}, 3)));
  Belief far{{"x"}, {5.0}, {0.01}};
  EXPECT_THROW(far.Sample(10, {0}, {1}, 1), std::runtime_error);
}

TEST(Belief, FileErrorsNameTheFileAndLine) {
  const fs::path d = TempDir("belief");
  auto write = [&](const std::string& text) {
    std::ofstream(d / "b.yaml") << text;
    return (d / "b.yaml").string();
  };
  int64_t n = 0;
  const Belief ok =
      LoadBelief(write("parameters:\n  - {name: x, mean: 0.3, std: 0.1}\nsamples: 50\n"), &n);
  EXPECT_EQ(ok.names, std::vector<std::string>{"x"});
  EXPECT_EQ(n, 50);
  try {
    LoadBelief(write("parameters:\n  - {name: x, mean: 0.3, std: -1}\n"));
    FAIL();
  } catch (const std::runtime_error& e) {
    EXPECT_EQ(std::string(e.what()),
              (d / "b.yaml").string() + ":2: x: need a finite mean and a std >= 0");
  }
  EXPECT_THROW(LoadBelief(write("parameters: []\n")), std::runtime_error);
  EXPECT_THROW(LoadBelief(write("params: []\n")), std::runtime_error);
  EXPECT_THROW(LoadBelief((d / "missing.yaml").string()), std::runtime_error);
}

TEST(Select, PicksThePolicyWhoseCertificateCoversTheBelief) {
  const std::vector<std::string> names = {"x", "mass"};
  for (Criterion c : {Criterion::kLogProb, Criterion::kExpectedSuccess}) {
    const at::Tensor near_left =
        Belief{names, {0.25, 0.5}, {0.05, 0.1}}.Sample(500, {0, 0}, {1, 1}, 1);
    const at::Tensor near_right =
        Belief{names, {0.8, 0.5}, {0.05, 0.1}}.Sample(500, {0, 0}, {1, 1}, 2);
    const Selection a = Select(Candidates(), near_left, names, c);
    const Selection b = Select(Candidates(), near_right, names, c);
    EXPECT_EQ(a.chosen, 0) << CriterionName(c);
    EXPECT_EQ(b.chosen, 1) << CriterionName(c);
    EXPECT_GT(a.scores[0].expected_success, a.scores[1].expected_success);
  }
  // Columns are matched by name, not position.
  const at::Tensor swapped =
      Belief{{"mass", "x"}, {0.5, 0.25}, {0.1, 0.05}}.Sample(500, {0, 0}, {1, 1}, 1);
  EXPECT_EQ(Select(Candidates(), swapped, {"mass", "x"}, Criterion::kLogProb).chosen, 0);
  EXPECT_THROW(Select(Candidates(), swapped.narrow(1, 0, 1), {"mass"}, Criterion::kLogProb),
               std::invalid_argument);
}

// Law of total probability: under the prior, E[P(success | theta)] = P(success).
// This checks the whole chain: the leakage normaliser, the box volume and the
// prior success rate (no clamping at these values: 0.2 q vol stays below 1).
TEST(Select, CalibratedSuccessAveragesToThePriorRateUnderThePrior) {
  const Candidate wide{"wide", TrainedCertificate(0.5, 0.5, 0.25, 0.2, 5)};
  const at::Tensor uniform =
      at::rand({40000, 2}, inference::MakeGenerator(9, 0, inference::Stream::kSampling));
  const at::Tensor p = SuccessProbability(wide, uniform, {"x", "mass"});
  EXPECT_LE(p.max().item<double>(), 1.0);
  EXPECT_NEAR(p.mean().item<double>(), 0.2, 0.01);
}

TEST(Select, SuccessCriterionNeedsCalibration) {
  std::vector<Candidate> c = Candidates();
  c[1].certificate.calibration.prior_success_rate = -1;
  const at::Tensor s = Belief{{"x", "mass"}, {0.5, 0.5}, {0.1, 0.1}}.Sample(100, {0, 0}, {1, 1}, 1);
  EXPECT_THROW(Select(c, s, {"x", "mass"}, Criterion::kExpectedSuccess), std::invalid_argument);
  const Selection lp = Select(c, s, {"x", "mass"}, Criterion::kLogProb);
  EXPECT_LT(lp.scores[1].expected_success, 0);  // reported as n/a
  EXPECT_NE(FormatSelectionTable(lp).find("n/a"), std::string::npos);
  EXPECT_NE(FormatSelectionJson(lp).find("\"expected_success\": null"), std::string::npos);
}

TEST(Select, CommandPrintsTheChoiceAsTableAndJson) {
  const fs::path d = TempDir("cli");
  inference::SaveCertificate(Candidates()[0].certificate, (d / "left.pt").string());
  inference::SaveCertificate(Candidates()[1].certificate, (d / "right.pt").string());
  std::ofstream(d / "belief.yaml") << "parameters:\n  - {name: x, mean: 0.8, std: 0.05}\n"
                                      "  - {name: mass, mean: 0.5, std: 0.1}\nsamples: 300\n";
  auto run = [&](const std::string& extra) {
    const std::string cmd = std::string(IVPOST_BINARY) + " select " + (d / "left.pt").string() +
                            " " + (d / "right.pt").string() + " --belief " +
                            (d / "belief.yaml").string() + extra + " 2>/dev/null";
    std::string out;
    FILE* f = popen(cmd.c_str(), "r");
    char buf[512];
    while (f && fgets(buf, sizeof(buf), f)) out += buf;
    const int rc = f ? pclose(f) : -1;
    return std::make_pair(rc, out);
  };
  auto [rc, table] = run("");
  EXPECT_EQ(rc, 0);
  EXPECT_NE(table.find("chosen by logprob: right"), std::string::npos) << table;
  auto [rc2, json] = run(" --json --criterion success");
  EXPECT_EQ(rc2, 0);
  EXPECT_NE(json.find("\"criterion\": \"success\", \"chosen\": \"right\""), std::string::npos)
      << json;
  auto [rc3, bad] = run(" --criterion best");
  EXPECT_EQ(WEXITSTATUS(rc3), 2);
}

TEST(Explain, FindsWhereTheCertificateConcentrates) {
  const Candidate& left =
      Candidates()[0];  // q concentrated at x = 0.25 (sd 0.08), flat-ish in mass around 0.5
  const auto regions = ExplainCertificate(left.certificate, 4000, 10, 1);
  ASSERT_EQ(regions.size(), 2u);
  EXPECT_EQ(regions[0].name, "x");
  EXPECT_EQ(regions[0].most, 2);   // [0.2, 0.3)
  EXPECT_GE(regions[0].least, 6);  // far right
  double mass = 0, mean_ratio = 0;
  for (size_t b = 0; b < regions[0].ratio.size(); ++b) {
    mass += regions[0].posterior_mass[b];
    mean_ratio += regions[0].ratio[b] / regions[0].ratio.size();
  }
  EXPECT_NEAR(mass, 1.0, 1e-9);
  EXPECT_NEAR(mean_ratio, 1.0, 1e-9);
  // Calibrated: P(success | bin) = ratio * P(success), capped at 1.
  ASSERT_EQ(regions[0].success.size(), 10u);
  EXPECT_NEAR(regions[0].success[9], std::min(1.0, regions[0].ratio[9] * 0.2), 1e-12);
  const std::string text = FormatRegions(regions, 0.2);
  EXPECT_NE(text.find("most favourable [0.2, 0.3]"), std::string::npos) << text;
  const std::string csv = RegionsCsv(regions);
  EXPECT_NE(csv.find("parameter,bin,low,high,posterior_mass,ratio,success\nx,0,"),
            std::string::npos);
  // Every number as the shortest text that reads back exactly: bin 1's
  // edges are the doubles nearest 0.1 and 0.2, written "0.1,0.2", not
  // 0.10000000000000001,0.20000000000000001.
  EXPECT_NE(csv.find("\nx,1,0.1,0.2,"), std::string::npos) << csv;
  std::istringstream lines(csv);
  std::string line;
  std::getline(lines, line);
  for (int64_t n = 0; std::getline(lines, line); ++n) {
    SCOPED_TRACE(line);
    std::vector<std::string> fields;
    std::stringstream fs(line);
    for (std::string f; std::getline(fs, f, ',');) fields.push_back(f);
    ASSERT_EQ(fields.size(), 7u);
    const ParameterRegions& r = regions[static_cast<size_t>(n / 10)];
    const size_t b = static_cast<size_t>(n % 10);
    EXPECT_EQ(std::stod(fields[2]), r.edges[b]);
    EXPECT_EQ(std::stod(fields[4]), r.posterior_mass[b]);
    EXPECT_EQ(std::stod(fields[6]), r.success[b]);
  }
}

// A policy that succeeds exactly where x is on its side of 0.5: the
// certificates of Candidates() describe these two policies.
class SideSimulator : public inference::Simulator {
 public:
  explicit SideSimulator(bool left) : left_(left) {}
  at::Tensor simulate(const at::Tensor& theta, const inference::BatchInfo&) override {
    const at::Tensor x = theta.select(1, 0);
    return (left_ ? x.lt(0.5) : x.gt(0.5)).to(at::kFloat).unsqueeze(1);
  }
  int64_t output_dim() const override { return 1; }
  std::string name() const override { return "side"; }

 private:
  bool left_;
};

TEST(SelectionTrials, SelectorsBeatTheBaselinesAndTheOracleBoundsThem) {
  SideSimulator left(true), right(false);
  BeliefProtocol protocol;
  protocol.samples = 200;
  const TrialsResult r =
      RunSelectionTrials(Candidates(), {&left, &right}, {"x", "mass"}, 300, protocol, 7);
  std::map<std::string, MethodResult> m;
  for (const auto& x : r.methods) m[x.method] = x;
  ASSERT_EQ(m.size(), 6u);  // logprob, success, random, always_left, always_right, oracle
  EXPECT_NEAR(m["oracle"].mean, 1.0, 1e-9);  // one of the two always succeeds
  EXPECT_NEAR(m["always_left"].mean + m["always_right"].mean, 1.0, 1e-9);
  for (const char* selector : {"logprob", "success"}) {
    EXPECT_GT(m[selector].mean, m["random"].mean + 2 * m["random"].se) << selector;
    EXPECT_GT(m[selector].mean, std::max(m["always_left"].mean, m["always_right"].mean))
        << selector;
    EXPECT_LE(m[selector].mean, m["oracle"].mean) << selector;
    EXPECT_GT(m[selector].mean, 0.8) << selector;
  }
  EXPECT_EQ(r.failed_rollouts, 0);
  // Paired comparisons: each selector against random and both fixed policies,
  // the differences equal the differences of the means.
  ASSERT_EQ(r.comparisons.size(), 6u);
  for (const Comparison& c : r.comparisons) {
    EXPECT_NEAR(c.difference, m[c.method].mean - m[c.baseline].mean, 1e-12)
        << c.method << " - " << c.baseline;
    EXPECT_GT(c.z(), 2.0) << c.method << " - " << c.baseline;
    EXPECT_GT(c.se, 0.0);
  }
  // Here the oracle scores 1 and the best fixed policy ~0.5: gap closed = (s - best) / (1 - best).
  ASSERT_EQ(r.gap_closed.size(), 2u);
  const double best = std::max(m["always_left"].mean, m["always_right"].mean);
  for (const auto& [method, share] : r.gap_closed) {
    EXPECT_NEAR(share, (m[method].mean - best) / (1.0 - best), 1e-12) << method;
    EXPECT_GT(share, 0.5) << method;
  }
  // Deterministic given the seed.
  const TrialsResult again =
      RunSelectionTrials(Candidates(), {&left, &right}, {"x", "mass"}, 300, protocol, 7);
  EXPECT_TRUE(at::equal(r.truths, again.truths));
  EXPECT_EQ(r.chosen_logprob, again.chosen_logprob);
}

// belief_rollouts rolls each policy out on draws of the belief: with the
// side policies its choice is the side the belief mostly covers, the same one
// the calibrated certificates pick, and it sits between the best fixed policy
// and the oracle.
TEST(SelectionTrials, BeliefRolloutsIsTheBayesChoiceFromTheBelief) {
  SideSimulator left(true), right(false);
  BeliefProtocol protocol;
  protocol.samples = 200;
  protocol.rollouts = 32;
  const TrialsResult r =
      RunSelectionTrials(Candidates(), {&left, &right}, {"x", "mass"}, 300, protocol, 7);
  std::map<std::string, MethodResult> m;
  std::vector<std::string> order;
  for (const auto& x : r.methods) {
    m[x.method] = x;
    order.push_back(x.method);
  }
  ASSERT_EQ(order, (std::vector<std::string>{"logprob", "success", "random", "always_left",
                                             "always_right", "belief_rollouts", "oracle"}));
  const double best = std::max(m["always_left"].mean, m["always_right"].mean);
  EXPECT_GT(m["belief_rollouts"].mean, best + 0.3);
  EXPECT_LE(m["belief_rollouts"].mean, m["oracle"].mean);
  ASSERT_EQ(r.chosen_rollouts.size(), 300u);
  int agree = 0;
  for (size_t i = 0; i < r.chosen_rollouts.size(); ++i)
    agree += r.chosen_rollouts[i] == r.chosen_success[i];
  EXPECT_GT(agree, 270) << "belief_rollouts and the calibrated selector should mostly agree";
  // Each selector is also compared with belief_rollouts, and the share of the
  // attainable gap uses it as the ceiling.
  // belief_rollouts is compared with random and both fixed policies too, and
  // has its own share of the oracle gap.
  ASSERT_EQ(r.comparisons.size(), 11u);
  EXPECT_EQ(r.comparisons.back().method, "belief_rollouts");
  EXPECT_EQ(r.comparisons.back().baseline, "always_right");
  EXPECT_NEAR(r.comparisons.back().difference, m["belief_rollouts"].mean - m["always_right"].mean,
              1e-12);
  ASSERT_EQ(r.gap_closed.size(), 3u);
  EXPECT_EQ(r.gap_closed.back().first, "belief_rollouts");
  EXPECT_NEAR(r.gap_closed.back().second,
              (m["belief_rollouts"].mean - best) / (m["oracle"].mean - best), 1e-12);
  ASSERT_EQ(r.attainable_gap_closed.size(), 2u);
  for (const auto& [method, share] : r.attainable_gap_closed) {
    EXPECT_NEAR(share, (m[method].mean - best) / (m["belief_rollouts"].mean - best), 1e-12)
        << method;
  }
  // Its convergence check on half the draws, and the per-trial estimates:
  // the true objects come from the same beliefs as the draws, so averaged over
  // trials a policy's estimate is its mean reward on the true objects.
  EXPECT_EQ(r.rollouts_half.method, "belief_rollouts_half");
  EXPECT_NEAR(r.rollouts_half.mean, m["belief_rollouts"].mean, 0.05);
  ASSERT_EQ(r.rollout_estimates.sizes(), (at::IntArrayRef{300, 2}));
  EXPECT_NEAR(r.rollout_estimates.select(1, 0).mean().item<float>(), m["always_left"].mean, 0.05);
  EXPECT_NEAR(r.rollout_estimates.select(1, 1).mean().item<float>(), m["always_right"].mean, 0.05);
  ASSERT_EQ(r.predicted_success.sizes(), (at::IntArrayRef{300, 2}));
  EXPECT_FALSE(at::isnan(r.predicted_success).any().item<bool>());
  // The truths and the selectors do not change when the reference runs.
  BeliefProtocol off = protocol;
  off.rollouts = 0;
  const TrialsResult without =
      RunSelectionTrials(Candidates(), {&left, &right}, {"x", "mass"}, 300, off, 7);
  EXPECT_TRUE(at::equal(r.truths, without.truths));
  EXPECT_EQ(r.chosen_success, without.chosen_success);
  EXPECT_TRUE(without.chosen_rollouts.empty());
  EXPECT_TRUE(without.attainable_gap_closed.empty());
  EXPECT_FALSE(without.rollout_estimates.defined());
  EXPECT_TRUE(without.rollouts_half.method.empty());
}

}  // namespace
}  // namespace ivpost::selection

namespace ivpost::experiment {
namespace {

// <d>/ts.yaml: a task-selection spec at toy size, two push certificates (the
// same policy, two seeds) of one round of 30 simulations over one subset.
void WriteToySpec(const std::filesystem::path& d, int trials, int samples,
                  const std::string& subset, const std::filesystem::path& out, int rounds = 1) {
  const std::string fetchbox = std::string(IVPOST_SOURCE_DIR) + "/experiments/fetchbox_push.yaml";
  const std::string small = "inference.rounds=" + std::to_string(rounds) +
                            ", inference.simulations_per_round=30, "
                            "\"inference.training={max_epochs: 20, combined_loss: true}\", "
                            // The end-of-run diagnosis has tests of its own (test_diagnose,
                            // RunDir); here it would only add rollouts per certificate.
                            "diagnostics.enabled=false";
  std::ofstream(d / "ts.yaml") << "name: ts\nseed: 3\ntrials: " << trials
                               << "\nbelief: {samples: " << samples << "}\npolicies:\n"
                               << "  - {name: a, spec: " << fetchbox << ", set: [" << small
                               << "]}\n"
                               << "  - {name: b, spec: " << fetchbox << ", set: [seed=5, " << small
                               << "]}\n"
                               << "subsets:\n  - " << subset << "\noutput: {dir: " << out.string()
                               << "}\n";
}

// The experiment command end to end at toy size: two push certificates (the
// same policy, two seeds) over one subset, trials, CSV and table; a second
// call reuses the certificates instead of running them again.
TEST(TaskSelectionExperiment, RunsThenReusesCertificatesAndWritesTheTable) {
  const std::filesystem::path d = testing::TempDir("sel", "experiment");
  WriteToySpec(d, 12, 50, "{name: s0_h, parameters: [x, y, half_height]}", d / "out");
  const TaskSelectionSpec spec = LoadTaskSelectionSpec((d / "ts.yaml").string());
  ASSERT_EQ(spec.policies.size(), 2u);
  EXPECT_EQ(spec.policies[0].overrides.size(), 4u);  // WriteToySpec's `small`
  EXPECT_EQ(spec.policies[1].overrides.size(), 5u);  // and seed=5
  const TaskSelectionOutcome first = RunTaskSelection(spec);
  EXPECT_NE(first.table.find("| oracle |"), std::string::npos) << first.table;
  EXPECT_NE(first.table.find("s0_h (D = 3)"), std::string::npos);
  const auto cert = d / "out" / "certificates" / "s0_h" / "a" / "certificate.pt";
  ASSERT_TRUE(std::filesystem::exists(cert));
  const auto stamp = std::filesystem::last_write_time(cert);
  const TaskSelectionOutcome second = RunTaskSelection(spec);
  EXPECT_EQ(std::filesystem::last_write_time(cert), stamp);  // reused, not rerun
  EXPECT_EQ(first.table, second.table);                      // same seed, same numbers
  std::ifstream csv(first.csv_path);
  std::string header;
  std::getline(csv, header);
  EXPECT_EQ(header, "subset,dimension,method,mean_reward,standard_error,trials,failed_rollouts");
  std::ifstream comparisons(first.comparisons_path);
  std::getline(comparisons, header);
  EXPECT_EQ(header,
            "subset,dimension,method,baseline,difference,paired_standard_error,z,gap_closed,"
            "attainable_gap_closed");
  EXPECT_NE(first.table.find("| selector | baseline |"), std::string::npos) << first.table;
  EXPECT_EQ(first.table.find("belief_rollouts"), std::string::npos)
      << "off unless belief.rollouts is set";

  // Another output dir that points at the same certificates reuses them; with
  // belief.rollouts the reference and the attainable share appear.
  const TaskSelectionSpec sweep = LoadTaskSelectionSpec(
      (d / "ts.yaml").string(),
      {"belief.width=0.05", "belief.rollouts=2", "output.dir=" + (d / "narrow").string(),
       "output.certificates=" + (d / "out" / "certificates").string()});
  const TaskSelectionOutcome narrow = RunTaskSelection(sweep);
  EXPECT_EQ(std::filesystem::last_write_time(cert), stamp);
  EXPECT_FALSE(std::filesystem::exists(d / "narrow" / "certificates"));
  EXPECT_NE(narrow.table.find("| belief_rollouts |"), std::string::npos) << narrow.table;
  EXPECT_NE(narrow.table.find("| success | attainable gap closed |"), std::string::npos)
      << narrow.table;
  EXPECT_NE(narrow.table.find("| belief_rollouts_half |"), std::string::npos) << narrow.table;
  EXPECT_NE(narrow.table.find("| a | mean abs(certificate - belief_rollouts) |"), std::string::npos)
      << narrow.table;
  // The per-trial CSV: one row per trial, the columns named after the parameters and policies.
  std::ifstream trials_csv(d / "narrow" / "trials_s0_h.csv");
  std::getline(trials_csv, header);
  EXPECT_EQ(header,
            "trial,x,y,half_height,reward_a,reward_b,predicted_success_a,predicted_success_b,"
            "rollout_estimate_a,rollout_estimate_b,chosen_logprob,chosen_success,chosen_rollouts");
  int rows = 0;
  for (std::string line; std::getline(trials_csv, line);) ++rows;
  EXPECT_EQ(rows, 12);

  // Certificates of another model are refused, not reused: here the policies
  // now ask for an unbounded flow, and the ones on disk are on the box (the
  // default).
  const std::string fetchbox = std::string(IVPOST_SOURCE_DIR) + "/experiments/fetchbox_push.yaml";
  const TaskSelectionSpec unbounded = LoadTaskSelectionSpec(
      (d / "ts.yaml").string(),
      {"policies=[{name: a, spec: " + fetchbox +
           ", set: [inference.rounds=1, inference.flow.support=unbounded, "
           "diagnostics.enabled=false]}, "
           "{name: b, spec: " +
           fetchbox +
           ", set: [seed=5, inference.rounds=1, inference.flow.support=unbounded, "
           "diagnostics.enabled=false]}]",
       "output.dir=" + (d / "unbounded").string(),
       "output.certificates=" + (d / "out" / "certificates").string()});
  try {
    RunTaskSelection(unbounded);
    ADD_FAILURE() << "reused certificates of another model";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find(
                  "s0_h/a/certificate.pt: not the certificate this experiment asks for s0_h / a: "
                  "its flow is on the box, the spec's unbounded"),
              std::string::npos)
        << e.what();
  }
  EXPECT_EQ(std::filesystem::last_write_time(cert), stamp);

  // tools/certificate_calibration.py checks P(success | theta) on the run's own simulations.
  if (testing::Shell(std::string(testing::kPython) + " -c 'import yaml'").code == 0) {
    const std::string tool = std::string(testing::kPython) + " " + IVPOST_SOURCE_DIR +
                             "/tools/certificate_calibration.py --ivpost " + IVPOST_BINARY + " ";
    const auto run_a = d / "out" / "certificates" / "s0_h" / "a";
    const testing::ShellResult ok =
        testing::Shell(tool + run_a.string() + " --out " + (d / "cal.csv").string());
    ASSERT_EQ(ok.code, 0) << ok.out;
    EXPECT_NE(ok.out.find("| " + run_a.string() + " | 3 | "), std::string::npos) << ok.out;
    std::ifstream cal(d / "cal.csv");
    std::getline(cal, header);
    EXPECT_EQ(header,
              "run,dimension,prior_success_rate,prior_mean_claim,prior_mean_claim_capped,prior_"
              "share_above_1,"
              "band,mean_claim,success_rate,simulations");
    int lines = 0;
    for (std::string line; std::getline(cal, line);) ++lines;
    EXPECT_EQ(lines, 5);  // all, then 0, 1, 2, 3+ coordinates at a face
    const testing::ShellResult bad = testing::Shell(tool + (d / "out").string());
    EXPECT_NE(bad.code, 0);
    EXPECT_NE(bad.out.find((d / "out" / "spec.yaml").string() + ": missing"), std::string::npos)
        << bad.out;
  }

  // tools/selection_reference_join.py: the first run (no reference) against a
  // run of the same trials with the reference; refused against other trials.
  if (std::filesystem::exists(testing::kPython)) {
    const TaskSelectionSpec with_ref = LoadTaskSelectionSpec(
        (d / "ts.yaml").string(), {"belief.rollouts=2", "output.dir=" + (d / "ref").string(),
                                   "output.certificates=" + (d / "out" / "certificates").string()});
    RunTaskSelection(with_ref);
    const std::string join = std::string(testing::kPython) + " " + IVPOST_SOURCE_DIR +
                             "/tools/selection_reference_join.py " + (d / "out").string() +
                             " --reference ";
    const testing::ShellResult joined = testing::Shell(join + (d / "ref").string());
    ASSERT_EQ(joined.code, 0) << joined.out;
    EXPECT_NE(joined.out.find("| belief_rollouts (from the reference) | "), std::string::npos)
        << joined.out;
    EXPECT_NE(joined.out.find("| success - belief_rollouts | "), std::string::npos) << joined.out;
    const testing::ShellResult other = testing::Shell(join + (d / "narrow").string());
    EXPECT_NE(other.code, 0);
    EXPECT_NE(other.out.find("not the same trials"), std::string::npos) << other.out;
  }
}

// tools/selection_width_sweep.py: one run per width on one set of
// certificates (trained once, into the spec's own output dir), then the sweep
// table and plot; a second call reuses every width.
void WriteFile(const std::filesystem::path& p, const std::string& text) {
  std::ofstream(p, std::ios::binary) << text;
}

// A certificate run that stopped part way through (the job was killed, or its
// time ran out) has a certificate.pt too, rewritten after every round: a
// second call continues it from its checkpoint instead of taking it for
// finished, and the table is the one of an uninterrupted call.
TEST(TaskSelectionExperiment, ContinuesACertificateRunThatStoppedPartWay) {
  const std::filesystem::path d = testing::TempDir("sel", "continue");
  const std::string subset = "{name: s0, parameters: [x, y]}";
  std::filesystem::create_directories(d / "whole");
  WriteToySpec(d / "whole", 6, 30, subset, d / "whole" / "out", /*rounds=*/2);
  const TaskSelectionOutcome whole =
      RunTaskSelection(LoadTaskSelectionSpec((d / "whole" / "ts.yaml").string()));

  // Round 1 of 2 saved: a 1-round run whose spec.yaml and run.yaml then say
  // 2 rounds is, file for file, a 2-round run stopped after its first round.
  WriteToySpec(d, 6, 30, subset, d / "out", /*rounds=*/1);
  RunTaskSelection(LoadTaskSelectionSpec((d / "ts.yaml").string()));
  for (const char* policy : {"a", "b"}) {
    const auto run = d / "out" / "certificates" / "s0" / policy;
    for (const char* f : {"spec.yaml", "run.yaml"}) {
      std::string text = testing::ReadFile(run / f);
      const std::string one = "rounds: 1\n";
      for (size_t at = text.find(one); at != std::string::npos; at = text.find(one, at + 1))
        text.replace(at, one.size(), "rounds: 2\n");
      WriteFile(run / f, text);
    }
    ASSERT_EQ(
        testing::ReadFile(run / "spec.yaml"),
        testing::ReadFile(d / "whole" / "out" / "certificates" / "s0" / policy / "spec.yaml"));
    EXPECT_EQ(inference::SequentialInference::SavedRounds((run / "checkpoint/state.pt").string()),
              1);
  }
  WriteToySpec(d, 6, 30, subset, d / "out", /*rounds=*/2);
  const TaskSelectionSpec spec = LoadTaskSelectionSpec((d / "ts.yaml").string());

  // An unfinished run of another spec is refused, not continued or redone.
  const auto b_spec = d / "out" / "certificates" / "s0" / "b" / "spec.yaml";
  const std::string b_text = testing::ReadFile(b_spec);
  WriteFile(b_spec, "name: another\n" + b_text);
  try {
    RunTaskSelection(spec);
    ADD_FAILURE() << "continued a run of another spec";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("s0/b/spec.yaml: an unfinished run (1 of 2 rounds saved) "
                                         "of another spec than the one this experiment asks for "
                                         "s0 / b"),
              std::string::npos)
        << e.what();
  }
  WriteFile(b_spec, b_text);

  const TaskSelectionOutcome continued = RunTaskSelection(spec);
  for (const char* policy : {"a", "b"}) {
    const auto run = d / "out" / "certificates" / "s0" / policy;
    EXPECT_EQ(inference::SequentialInference::SavedRounds((run / "checkpoint/state.pt").string()),
              2);
    // The same flow, weight for weight, as the uninterrupted run's.
    const inference::Certificate got =
        inference::LoadCertificate((run / "certificate.pt").string());
    const inference::Certificate want = inference::LoadCertificate(
        (d / "whole" / "out" / "certificates" / "s0" / policy / "certificate.pt").string());
    EXPECT_EQ(got.provenance.simulations, want.provenance.simulations);
    const auto got_p = got.flow->parameters(), want_p = want.flow->parameters();
    ASSERT_EQ(got_p.size(), want_p.size());
    for (size_t i = 0; i < got_p.size(); ++i) EXPECT_TRUE(at::equal(got_p[i], want_p[i])) << i;
  }
  EXPECT_EQ(continued.table, whole.table);
}

// tools/compare_policies.py: two runs of one spec and seed that differ in
// their policy, compared object by object on the prior round.
TEST(ComparePoliciesTool, PairsTheObjectsAndRefusesRunsOfOtherObjects) {
  if (!std::filesystem::exists(testing::kPython) ||
      testing::Shell(std::string(testing::kPython) + " -c 'import yaml'").code != 0) {
    GTEST_SKIP() << "needs /usr/bin/python3 with python3-yaml";
  }
  const std::filesystem::path d = testing::TempDir("sel", "compare_policies");
  const std::string spec =
      "name: t\nparameters:\n  - {name: x, low: 0, high: 1}\n  - {name: m, low: 1, high: 3}\n"
      "inference:\n  condition: {value: [1.0]}\n";
  // Eight objects; A succeeds on rows 0-4, B on rows 3-7: both 2, A only 3, B only 3.
  const auto write_run = [&](const std::string& name, int from, int to, double shift) {
    std::filesystem::create_directories(d / name / "round_0");
    WriteFile(d / name / "spec.yaml", spec);
    std::string csv = "x,m,reward\n";
    for (int i = 0; i < 8; ++i) {
      csv += std::to_string(i / 8.0 + shift) + "," + std::to_string(1 + i / 4.0) + "," +
             (i >= from && i <= to ? "1" : "0") + "\n";
    }
    WriteFile(d / name / "round_0" / "simulations.csv", csv);
  };
  write_run("a", 0, 4, 0);
  write_run("b", 3, 7, 0);
  write_run("other", 3, 7, 0.01);
  const std::string tool =
      std::string(testing::kPython) + " " + IVPOST_SOURCE_DIR + "/tools/compare_policies.py ";
  const testing::ShellResult r =
      testing::Shell(tool + (d / "a").string() + " " + (d / "b").string() + " --bins 2");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("8 objects"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("both 2, A only 3, B only 3, neither 0"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("McNemar z = (A only - B only) / sqrt(A only + B only) = 0.00"),
            std::string::npos)
      << r.out;
  // x in [0, 0.5): rows 0-3, A 4 of 4, B 1 of 4; [0.5, 1]: rows 4-7, A 1, B 4.
  EXPECT_NE(r.out.find("| x | [0, 0.5], [0.5, 1] | 1.00, 0.25 | 0.25, 1.00 | 4, 4 |"),
            std::string::npos)
      << r.out;
  const testing::ShellResult bad =
      testing::Shell(tool + (d / "a").string() + " " + (d / "other").string());
  EXPECT_EQ(bad.code, 1) << bad.out;
  EXPECT_NE(bad.out.find("row 0: x is 0.0 in"), std::string::npos) << bad.out;
  EXPECT_NE(bad.out.find("not the same objects"), std::string::npos) << bad.out;
}

TEST(TaskSelectionExperiment, WidthSweepToolRunsEachWidthOnTheSameCertificates) {
  if (!std::filesystem::exists(testing::kPython) ||
      testing::Shell(std::string(testing::kPython) + " -c 'import yaml, matplotlib'").code != 0) {
    GTEST_SKIP() << "needs /usr/bin/python3 with python3-yaml and python3-matplotlib";
  }
  const std::filesystem::path d = testing::TempDir("sel", "sweep");
  WriteToySpec(d, 10, 40, "{name: s0, parameters: [x, y]}", d / "main");
  const std::string cmd = std::string(testing::kPython) + " " + IVPOST_SOURCE_DIR +
                          "/tools/selection_width_sweep.py " + (d / "ts.yaml").string() +
                          " --widths 0.05,0.2 --rollouts 2 --ivpost " + IVPOST_BINARY + " --out " +
                          (d / "sweep").string();
  const testing::ShellResult first = testing::Shell(cmd);
  ASSERT_EQ(first.code, 0) << first.out;
  EXPECT_TRUE(std::filesystem::exists(d / "main" / "certificates" / "s0" / "a" / "certificate.pt"));
  EXPECT_FALSE(std::filesystem::exists(d / "sweep" / "width_0.05" / "certificates"));
  for (const char* f :
       {"width_0.05/results.md", "width_0.2/results.md", "sweep.csv", "sweep.md", "sweep.png"}) {
    EXPECT_TRUE(std::filesystem::exists(d / "sweep" / f)) << f;
  }
  std::ifstream md(d / "sweep" / "sweep.md");
  const std::string table((std::istreambuf_iterator<char>(md)), std::istreambuf_iterator<char>());
  EXPECT_NE(table.find("| success | 0.05 |"), std::string::npos) << table;
  EXPECT_NE(table.find("| logprob | 0.2 |"), std::string::npos) << table;
  const testing::ShellResult second = testing::Shell(cmd);
  ASSERT_EQ(second.code, 0) << second.out;
  EXPECT_EQ(second.out.find("select-experiment"), std::string::npos)
      << "every width should be reused";
  const testing::ShellResult bad = testing::Shell(
      std::string(testing::kPython) + " " + IVPOST_SOURCE_DIR + "/tools/selection_width_sweep.py " +
      (d / "ts.yaml").string() + " --widths 0.1,-1 --out " + (d / "bad").string());
  EXPECT_EQ(bad.code, 2);
  EXPECT_NE(bad.out.find("--widths: expected numbers > 0"), std::string::npos) << bad.out;
}

TEST(TaskSelectionExperiment, SpecErrorsNameTheKey) {
  const std::filesystem::path d = testing::TempDir("sel", "spec");
  std::ofstream(d / "bad.yaml") << "name: ts\npolicies:\n  - {name: a, spec: missing.yaml}\n  - "
                                   "{name: b, spec: missing.yaml}\n"
                                   "subsets: [{name: s, parameters: [x]}]\n";
  try {
    LoadTaskSelectionSpec((d / "bad.yaml").string());
    FAIL();
  } catch (const SpecError& e) {
    EXPECT_NE(std::string(e.what()).find("bad.yaml:3: policies[0].spec: file not found"),
              std::string::npos)
        << e.what();
  }
}

}  // namespace
}  // namespace ivpost::experiment
