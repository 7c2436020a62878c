#include "ivpost/experiment/task_selection.h"

#include <c10/util/Exception.h>
#include <spdlog/spdlog.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <exception>
#include <filesystem>
#include <map>
#include <memory>
#include <sstream>

#include "ivpost/dist/comm.h"
#include "ivpost/envs/fetchbox/fetchbox.h"
#include "ivpost/experiment/distributed.h"
#include "ivpost/experiment/report.h"
#include "ivpost/experiment/run.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/inference/sequential.h"
#include "ivpost/io/csv.h"
#include "ivpost/util/atomic_file.h"
#include "ivpost/util/paths.h"
#include "ivpost/util/signals.h"
#include "ivpost/util/subprocess.h"

namespace ivpost::experiment {
namespace {

namespace fs = std::filesystem;

// The shortest text that reads back exactly (0.008, not 0.0080000000000000002).
std::string Num(double v) { return io::FormatNumber(v); }

/// `parameters=[...]` for the subset: ranges from the policy spec when it has
/// the parameter, else the FetchBox paper ranges.
std::string ParametersOverride(const ExperimentSpec& base, const std::vector<std::string>& names) {
  std::string out = "parameters=[";
  for (size_t i = 0; i < names.size(); ++i) {
    double low = 0, high = 0;
    auto it = std::find_if(base.parameters.begin(), base.parameters.end(),
                           [&](const ParameterSpec& p) { return p.name == names[i]; });
    if (it != base.parameters.end()) {
      low = it->low;
      high = it->high;
    } else {
      const auto r = envs::fetchbox::PaperRange(names[i]);
      low = r[0];
      high = r[1];
    }
    out += (i ? ", " : "") + std::string("{name: ") + names[i] + ", low: " + Num(low) +
           ", high: " + Num(high) + "}";
  }
  return out + "]";
}

/// A markdown table's header: the left columns, then one per subset (with
/// its dimension when asked), and the separator row.
void TableHeader(std::ostringstream& md, const std::vector<std::string>& left,
                 const std::vector<SelectionSubsetSpec>& subsets, bool with_dimension) {
  md << "|";
  for (const auto& l : left) md << " " << l << " |";
  for (const auto& s : subsets) {
    md << " " << s.name;
    if (with_dimension) md << " (D = " << s.parameters.size() << ")";
    md << " |";
  }
  md << "\n|";
  for (size_t i = 0; i < left.size() + subsets.size(); ++i) md << "---|";
  md << "\n";
}

/// How well a certificate knows its policy over the trials' beliefs: its
/// P(success | belief) against the realised reward on the true objects and,
/// when belief_rollouts ran, against the rollouts' estimate of the same number.
struct PolicyCalibration {
  std::string policy;
  double predicted = NAN;       ///< mean over trials of the certificate's P(success | belief)
  double realised = NAN;        ///< mean reward on the true objects
  double rollouts = NAN;        ///< mean of belief_rollouts' estimates
  double mean_abs_error = NAN;  ///< mean over trials of |certificate - rollouts|
};

std::vector<PolicyCalibration> Calibrate(const std::vector<SelectionPolicySpec>& policies,
                                         const selection::TrialsResult& r) {
  std::vector<PolicyCalibration> out;
  for (size_t c = 0; c < policies.size(); ++c) {
    PolicyCalibration k;
    k.policy = policies[c].name;
    const at::Tensor pred = r.predicted_success.select(1, static_cast<int64_t>(c)).to(at::kDouble);
    k.realised = r.rewards.select(1, static_cast<int64_t>(c)).to(at::kDouble).mean().item<double>();
    if (!at::isnan(pred).any().item<bool>()) {
      k.predicted = pred.mean().item<double>();
      if (r.rollout_estimates.defined()) {
        const at::Tensor est =
            r.rollout_estimates.select(1, static_cast<int64_t>(c)).to(at::kDouble);
        k.rollouts = est.mean().item<double>();
        k.mean_abs_error = (pred - est).abs().mean().item<double>();
      }
    }
    out.push_back(k);
  }
  return out;
}

/// One row per trial: the true object, each policy's reward on it, each
/// certificate's P(success | belief), belief_rollouts' estimates (when it
/// ran), and each method's choice by policy name.
void WriteTrialsCsv(const std::string& path, const std::vector<std::string>& names,
                    const std::vector<SelectionPolicySpec>& policies,
                    const selection::TrialsResult& r) {
  const bool reference = r.rollout_estimates.defined();
  std::string text = "trial";
  for (const auto& n : names) text += "," + n;
  for (const auto& p : policies) text += ",reward_" + p.name;
  for (const auto& p : policies) text += ",predicted_success_" + p.name;
  if (reference) {
    for (const auto& p : policies) text += ",rollout_estimate_" + p.name;
  }
  text += ",chosen_logprob,chosen_success";
  if (reference) text += ",chosen_rollouts";
  text += "\n";
  const auto truth = r.truths.accessor<float, 2>();
  const auto reward = r.rewards.accessor<float, 2>();
  const auto predicted = r.predicted_success.accessor<float, 2>();
  const at::Tensor estimates = reference ? r.rollout_estimates.contiguous() : at::Tensor();
  const float* estimate = reference ? estimates.data_ptr<float>() : nullptr;  // [trials, policies]
  const auto name_of = [&](const std::vector<int64_t>& chosen, int64_t i) {
    return static_cast<size_t>(i) < chosen.size() ? policies[chosen[i]].name : std::string();
  };
  for (int64_t i = 0; i < r.truths.size(0); ++i) {
    text += std::to_string(i);
    for (int64_t k = 0; k < r.truths.size(1); ++k) text += "," + Num(truth[i][k]);
    for (size_t c = 0; c < policies.size(); ++c) text += "," + Num(reward[i][c]);
    for (size_t c = 0; c < policies.size(); ++c) text += "," + Num(predicted[i][c]);
    if (reference) {
      for (size_t c = 0; c < policies.size(); ++c)
        text += "," + Num(estimate[i * policies.size() + c]);
    }
    text += "," + name_of(r.chosen_logprob, i) + "," + name_of(r.chosen_success, i);
    if (reference) text += "," + name_of(r.chosen_rollouts, i);
    text += "\n";
  }
  util::AtomicWriteText(path, text);
}

// What differs between a certificate on disk and the run `spec` would train
// ("" when nothing does). Compared: what shapes the model (parameters and
// ranges, flow options, seed, rounds, simulator, r* when fixed), not how it
// is computed (workers and threads give the same numbers) nor the spec hash,
// which covers both.
std::string CertificateMismatch(const inference::Certificate& c, const ExperimentSpec& spec) {
  std::vector<std::string> diffs;
  const inference::ParameterSpace space = SpaceOf(spec);
  if (c.space.names() != space.names() || c.space.low() != space.low() ||
      c.space.high() != space.high()) {
    diffs.push_back("its parameters or their ranges differ");
  }
  const flows::FlowOptions fa = c.estimator_options(), fb = FlowOptionsOf(spec);
  if (fa.type != fb.type) {
    diffs.push_back(std::string("its flow is ") + flows::FlowTypeName(fa.type) + ", the spec's " +
                    flows::FlowTypeName(fb.type));
  } else if (fa.type == flows::FlowType::kNsf) {
    const flows::NsfOptions &a = fa.nsf, &b = fb.nsf;
    if (a.hidden() != b.hidden() || a.transforms() != b.transforms() || a.blocks() != b.blocks() ||
        a.bins() != b.bins() || a.tail_bound() != b.tail_bound() ||
        a.context_layers() != b.context_layers() || a.lu_linear() != b.lu_linear()) {
      diffs.push_back("its flow's shape differs");
    }
  } else if (fa.type == flows::FlowType::kMdn) {
    if (fa.mdn.hidden() != fb.mdn.hidden() || fa.mdn.components() != fb.mdn.components()) {
      diffs.push_back("its flow's shape differs");
    }
  } else {
    const flows::MafOptions &a = fa.maf, &b = fb.maf;
    if (a.hidden() != b.hidden() || a.transforms() != b.transforms() || a.blocks() != b.blocks() ||
        a.batch_norm() != b.batch_norm()) {
      diffs.push_back("its flow's shape differs");
    }
  }
  const bool a_bounded = fa.bounded(), b_bounded = fb.bounded();
  if (a_bounded != b_bounded) {
    diffs.push_back(std::string("its flow is ") + (a_bounded ? "on the box" : "unbounded") +
                    ", the spec's " +
                    (b_bounded ? "on the box (inference.flow.support: box)" : "unbounded"));
  }
  if (c.provenance.seed != spec.seed) diffs.push_back("its seed differs");
  if (c.provenance.rounds != spec.inference.rounds) diffs.push_back("its number of rounds differs");
  if (c.provenance.simulator != spec.simulator.type) diffs.push_back("its simulator differs");
  if (spec.inference.condition.kind == inference::ConditionRule::Kind::kFixed &&
      c.condition != spec.inference.condition.value) {
    diffs.push_back("its r* differs");
  }
  std::string out;
  for (const auto& d : diffs) out += (out.empty() ? "" : ", ") + d;
  return out;
}

/// One certificate of the experiment: a (subset, policy) pair, the spec that
/// trains it and its run directory.
struct CertificateJob {
  size_t subset = 0, policy = 0;
  ExperimentSpec spec;
  fs::path run_dir;
};

fs::path CertificateRoot(const TaskSelectionSpec& t) {
  return t.certificates_dir.empty() ? fs::path(t.output_dir) / "certificates"
                                    : fs::path(t.certificates_dir);
}

/// Every certificate, subset by subset and policy by policy within a subset.
std::vector<CertificateJob> CertificateJobs(const TaskSelectionSpec& t) {
  std::vector<CertificateJob> jobs;
  for (size_t s = 0; s < t.subsets.size(); ++s) {
    for (size_t p = 0; p < t.policies.size(); ++p) {
      const SelectionPolicySpec& policy = t.policies[p];
      const ExperimentSpec base = LoadSpec(policy.spec, policy.overrides);
      std::vector<std::string> overrides = policy.overrides;
      overrides.push_back(ParametersOverride(base, t.subsets[s].parameters));
      jobs.push_back({s, p, LoadSpec(policy.spec, overrides),
                      CertificateRoot(t) / t.subsets[s].name / policy.name});
    }
  }
  return jobs;
}

/// The rounds a certificate's run directory has saved: 0 when it has no
/// checkpoint. Its certificate.pt is rewritten after every round
/// (experiment/run.cc), so a run stopped part way through has one too; only
/// the checkpoint says how far it got.
int64_t SavedRounds(const fs::path& run_dir) {
  const fs::path checkpoint = run_dir / "checkpoint" / "state.pt";
  if (!fs::exists(checkpoint)) return 0;
  return inference::SequentialInference::SavedRounds(checkpoint.string());
}

/// A run that finished: its certificate exists and its checkpoint holds every
/// round its spec asks for.
bool Finished(const CertificateJob& job) {
  return fs::exists(job.run_dir / "certificate.pt") &&
         SavedRounds(job.run_dir) >= job.spec.inference.rounds;
}

/// Trains job's certificate: from round 1, or, where an earlier call stopped
/// part way through (killed, or the job's time ran out), from where its
/// checkpoint left off, provided it is a run of the same spec.
void RunCertificate(const TaskSelectionSpec& t, const CertificateJob& job) {
  const int64_t saved = SavedRounds(job.run_dir);
  if (saved == 0) {
    RunExperiment(job.spec, job.run_dir.string());
    return;
  }
  if (!IsRunOfSpec(job.run_dir.string(), job.spec)) {
    throw std::runtime_error((job.run_dir / "spec.yaml").string() + ": an unfinished run (" +
                             std::to_string(saved) + " of " +
                             std::to_string(job.spec.inference.rounds) +
                             " rounds saved) of another spec than the one this experiment asks "
                             "for " +
                             t.subsets[job.subset].name + " / " + t.policies[job.policy].name +
                             "; remove " + job.run_dir.string() + " to train it again");
  }
  spdlog::info("task selection: {} / {}: continuing {} after round {} of {}",
               t.subsets[job.subset].name, t.policies[job.policy].name, job.run_dir.string(), saved,
               job.spec.inference.rounds);
  ResumeExperiment(job.run_dir.string());
}

/// The one-line text of an exception (c10's without its backtrace).
std::string ErrorText(const std::exception& e) {
  if (const auto* c = dynamic_cast<const c10::Error*>(&e)) return c->what_without_backtrace();
  return e.what();
}

/// Message tag of "this rank's certificates are done" (rank r -> 0: its error,
/// empty when none), apart from the simulation protocol's 101-107
/// (inference/distributed_simulator.cc).
constexpr int kCertificatesDoneTag = 121;

/// The share of a certificate run that does not spread over ranks (rank 0's
/// flow training, proposal and summary between the rounds' simulations):
/// 0.33 over the twelve paper-size certificates of results/task_selection/
/// (their metrics.csv, docs/selection.md, "Over MPI ranks").
constexpr double kSerialShare = 1.0 / 3;

/// Whether `n` certificates of about equal cost t finish sooner whole per rank
/// (round-robin: ceil(n / K) t) than one after the other with each round's
/// rollouts split over the K ranks (Amdahl: n (s + (1 - s) / K) t).
bool WholeCertificatesPerRank(int64_t n, int ranks) {
  if (ranks <= 1 || n < 1) return false;
  const double whole = static_cast<double>((n + ranks - 1) / ranks);
  return whole < static_cast<double>(n) * (kSerialShare + (1 - kSerialShare) / ranks);
}

/// Runs the certificates that have not finished. In a job of K > 1 ranks,
/// either whole certificates per rank (the i-th to run goes to rank i mod K,
/// which simulates its rows itself) or, when WholeCertificatesPerRank says
/// that is slower (one certificate to run, say), every certificate on rank 0
/// with its rollouts split over the ranks while the others go on to serve.
/// Which certificates are to run is decided on rank 0 and broadcast, so that
/// no rank mistakes a run another rank is writing for one to reuse, and so
/// every rank makes the same choice. Every rank must call it, with `jobs`
/// from CertificateJobs or, where that threw, with `failed` (so that no rank
/// waits for one that will never come); ranks 1..K-1 then serve rank 0's
/// simulations. Returns on rank 0 once every rank is done, on the others
/// once their own certificates are. A failure on this rank is rethrown as it
/// was; on rank 0, one on another rank throws "rank R: <its error>".
void RunCertificates(const TaskSelectionSpec& t, const std::vector<CertificateJob>& jobs,
                     std::exception_ptr failed = nullptr) {
  const int ranks = dist::Size(), rank = dist::Rank();
  if (failed && ranks == 1) std::rethrow_exception(failed);
  std::string to_run(jobs.size(), '0');
  if (dist::IsRoot() && !failed) {
    try {
      for (size_t j = 0; j < jobs.size(); ++j) {
        const CertificateJob& job = jobs[j];
        if (Finished(job)) {
          spdlog::info("task selection: {} / {}: reusing {}", t.subsets[job.subset].name,
                       t.policies[job.policy].name, (job.run_dir / "certificate.pt").string());
        } else {
          to_run[j] = '1';
        }
      }
    } catch (const std::exception&) {  // an unreadable checkpoint: run nothing, release the ranks
      if (ranks == 1) throw;
      failed = std::current_exception();
      to_run.assign(jobs.size(), '0');
    }
  }
  dist::Broadcast(&to_run);
  const bool whole = WholeCertificatesPerRank(std::count(to_run.begin(), to_run.end(), '1'), ranks);
  if (ranks > 1 && !whole && rank != 0) return;  // to serve rank 0's rollouts
  if (ranks > 1 && dist::IsRoot()) {
    // Rank 0 names every certificate's rank: the other ranks may log less.
    std::string where;
    int64_t i = 0;
    for (size_t j = 0; j < jobs.size() && to_run.size() == jobs.size() && whole; ++j) {
      if (to_run[j] != '1') continue;
      where += std::string(where.empty() ? " (" : ", ") + t.subsets[jobs[j].subset].name + " / " +
               t.policies[jobs[j].policy].name + " on rank " + std::to_string(i++ % ranks);
    }
    spdlog::info("task selection: {} certificates to run over {} ranks: {}{}",
                 std::count(to_run.begin(), to_run.end(), '1'), ranks,
                 whole ? "whole certificates per rank" : "on rank 0, rollouts split",
                 where.empty() ? "" : where + ")");
  }
  // Whole certificates per rank simulate on their rank alone (active_ranks
  // 1): the other ranks are busy with their own.
  const inference::DistributedOptions shared = GetDistributedOptions();
  inference::DistributedOptions alone = shared;
  alone.active_ranks = 1;
  if (whole) SetDistributedOptions(alone);
  int64_t n = 0;
  for (size_t j = 0; j < jobs.size() && to_run.size() == jobs.size() && !failed; ++j) {
    if (to_run[j] != '1' || (whole && n++ % ranks != rank)) continue;
    const CertificateJob& job = jobs[j];
    const SelectionSubsetSpec& subset = t.subsets[job.subset];
    spdlog::info("task selection: {} / {}: running {} over {} parameters{}", subset.name,
                 t.policies[job.policy].name, t.policies[job.policy].spec, subset.parameters.size(),
                 whole ? " on rank " + std::to_string(rank) + " of " + std::to_string(ranks) : "");
    try {
      RunCertificate(t, job);
    } catch (const std::exception&) {
      failed = std::current_exception();
    }
  }
  SetDistributedOptions(shared);
  if (!whole) {
    if (failed) std::rethrow_exception(failed);
    return;
  }
  std::string error;
  if (failed) {
    try {
      std::rethrow_exception(failed);
    } catch (const std::exception& e) {
      error = ErrorText(e);
    }
  }
  // Each rank's outcome goes to rank 0 as a message that rank 0 waits for
  // sleeping, not through a collective: OpenMPI's collectives poll in a busy
  // loop (dist/comm.h), so a rank done early would take a core from the ranks
  // still training. Rank 0 drains every rank's message before it throws, so
  // none is left for the simulation protocol to trip on.
  if (rank != 0) {
    dist::Send(0, kCertificatesDoneTag, error);
    if (failed) std::rethrow_exception(failed);
    return;
  }
  std::vector<std::string> errors(static_cast<size_t>(ranks));
  for (int r = 1; r < ranks; ++r) errors[r] = dist::Receive(r, kCertificatesDoneTag)->bytes;
  if (failed) std::rethrow_exception(failed);
  for (int r = 1; r < ranks; ++r) {
    if (!errors[r].empty()) {
      throw std::runtime_error("rank " + std::to_string(r) + ": " + errors[r]);
    }
  }
}

/// CertificateJobs, then RunCertificates with what it threw, if anything.
std::vector<CertificateJob> PrepareCertificates(const TaskSelectionSpec& t) {
  std::vector<CertificateJob> jobs;
  std::exception_ptr failed;
  try {
    jobs = CertificateJobs(t);
  } catch (const std::exception&) {
    failed = std::current_exception();
  }
  RunCertificates(t, jobs, failed);
  return jobs;
}

}  // namespace

TaskSelectionOutcome RunTaskSelection(const TaskSelectionSpec& t) {
  const fs::path out_dir = fs::path(t.output_dir);
  const fs::path cert_root = CertificateRoot(t);
  fs::create_directories(out_dir);
  // On SIGINT or SIGTERM (util/signals.h), after the note of the run in
  // progress, if any: a run that finished is reused, one stopped part-way is
  // resumed with the command that its own note names.
  const util::InterruptNote note([spec = t.source_path, root = cert_root.string()] {
    return "ivpost select-experiment " + spec + " reuses the runs finished under " + root;
  });
  std::vector<std::string> csv_lines = {
      "subset,dimension,method,mean_reward,standard_error,trials,failed_rollouts"};
  std::vector<std::string> methods_order;
  std::map<std::string, std::map<std::string, selection::MethodResult>>
      results;  // subset -> method
  std::vector<std::string> comparison_lines = {
      "subset,dimension,method,baseline,difference,paired_standard_error,z,gap_closed,attainable_"
      "gap_closed"};
  std::vector<std::pair<std::string, std::string>> comparison_order;  // (selector, baseline)
  std::map<std::string, std::map<std::pair<std::string, std::string>, selection::Comparison>>
      comparisons;
  std::map<std::string, std::map<std::string, double>> gap_closed;  // subset -> selector -> share
  std::map<std::string, std::map<std::string, double>>
      attainable;  // the same, of the belief_rollouts gap
  std::map<std::string, std::vector<PolicyCalibration>> calibration;  // subset -> per policy

  const std::vector<CertificateJob> jobs = PrepareCertificates(t);

  for (size_t s = 0; s < t.subsets.size(); ++s) {
    const SelectionSubsetSpec& subset = t.subsets[s];
    std::vector<selection::Candidate> candidates;
    std::vector<std::unique_ptr<inference::Simulator>> sims;
    for (const CertificateJob& job : jobs) {
      if (job.subset != s) continue;
      const SelectionPolicySpec& policy = t.policies[job.policy];
      const ExperimentSpec& spec = job.spec;
      const fs::path cert_path = job.run_dir / "certificate.pt";
      inference::Certificate cert = inference::LoadCertificate(cert_path.string());
      // A certificate is reused only for the model it was trained as: one left
      // by other settings (say, an unbounded flow when the policy's set now
      // asks for box support) would silently answer for the wrong model.
      if (const std::string why = CertificateMismatch(cert, spec); !why.empty()) {
        throw std::runtime_error(
            cert_path.string() + ": not the certificate this experiment asks for " + subset.name +
            " / " + policy.name + ": " + why + "; delete " + job.run_dir.string() +
            " to train it again, or point output.certificates elsewhere");
      }
      candidates.emplace_back(policy.name, std::move(cert));
      // The trials' rollouts, over the MPI ranks when there are several
      // (experiment/distributed.h). `spec`'s parameters are the subset's
      // (ParametersOverride), so its simulator maps them already, and with
      // run.cc's spec directory the recipe is the certificate run's own: a
      // rank that served that run's rollouts reuses the simulator it built.
      sims.push_back(
          MakeRankedSimulator(spec, static_cast<int64_t>(subset.parameters.size()),
                              fs::absolute(fs::path(policy.spec)).parent_path().string()));
    }
    std::vector<inference::Simulator*> raw;
    for (auto& s : sims) raw.push_back(s.get());
    spdlog::info("task selection: {}: {} trials, {} rollouts per policy (true objects{})",
                 subset.name, t.trials, t.trials * (1 + t.belief.rollouts),
                 t.belief.rollouts > 0
                     ? " and " + std::to_string(t.belief.rollouts) + " belief draws each"
                     : "");
    const selection::TrialsResult r = selection::RunSelectionTrials(
        candidates, raw, subset.parameters, t.trials, t.belief, t.seed);
    const auto record = [&](const selection::MethodResult& m) {
      if (std::find(methods_order.begin(), methods_order.end(), m.method) == methods_order.end()) {
        methods_order.push_back(m.method);
      }
      results[subset.name][m.method] = m;
      csv_lines.push_back(subset.name + "," + std::to_string(subset.parameters.size()) + "," +
                          m.method + "," + Num(m.mean) + "," + Num(m.se) + "," +
                          std::to_string(t.trials) + "," + std::to_string(r.failed_rollouts));
      spdlog::info("task selection: {}: {} {:.3f} +- {:.3f}", subset.name, m.method, m.mean, m.se);
    };
    for (const auto& m : r.methods) record(m);
    // belief_rollouts on half its draws: a convergence check, listed last.
    if (!r.rollouts_half.method.empty()) record(r.rollouts_half);
    WriteTrialsCsv((out_dir / ("trials_" + subset.name + ".csv")).string(), subset.parameters,
                   t.policies, r);
    calibration[subset.name] = Calibrate(t.policies, r);
    for (const auto& [selector, share] : r.gap_closed) gap_closed[subset.name][selector] = share;
    for (const auto& [selector, share] : r.attainable_gap_closed)
      attainable[subset.name][selector] = share;
    for (const auto& c : r.comparisons) {
      const auto key = std::make_pair(c.method, c.baseline);
      if (std::find(comparison_order.begin(), comparison_order.end(), key) ==
          comparison_order.end()) {
        comparison_order.push_back(key);
      }
      comparisons[subset.name][key] = c;
      comparison_lines.push_back(
          subset.name + "," + std::to_string(subset.parameters.size()) + "," + c.method + "," +
          c.baseline + "," + Num(c.difference) + "," + Num(c.se) + "," + Num(c.z()) + "," +
          Num(gap_closed[subset.name][c.method]) + "," +
          (attainable[subset.name].count(c.method) ? Num(attainable[subset.name][c.method]) : ""));
      spdlog::info("task selection: {}: {} - {} = {:+.3f} +- {:.3f} (paired, z {:.1f})",
                   subset.name, c.method, c.baseline, c.difference, c.se, c.z());
    }
  }

  TaskSelectionOutcome out;
  out.csv_path = (out_dir / "results.csv").string();
  std::string csv;
  for (const auto& l : csv_lines) csv += l + "\n";
  util::AtomicWriteText(out.csv_path, csv);

  std::ostringstream md;
  TableHeader(md, {"method"}, t.subsets, /*with_dimension=*/true);
  for (const auto& m : methods_order) {
    md << "| " << m << " |";
    for (const auto& s : t.subsets) {
      const auto& r = results[s.name][m];
      char cell[64];
      std::snprintf(cell, sizeof(cell), " %.3f ± %.3f |", r.mean, r.se);
      md << cell;
    }
    md << "\n";
  }
  md << "\nMean reward (1 = the puck ends inside the box) over " << t.trials
     << " trials per subset, ± one standard error.\n";

  // Selector - baseline on the same trials (paired SE), and the share of the
  // gap between the best fixed policy and the oracle each selector closes.
  md << "\n";
  TableHeader(md, {"selector", "baseline"}, t.subsets, /*with_dimension=*/false);
  for (const auto& key : comparison_order) {
    md << "| " << key.first << " | " << key.second << " |";
    for (const auto& s : t.subsets) {
      const selection::Comparison& c = comparisons[s.name][key];
      char cell[80];
      std::snprintf(cell, sizeof(cell), " %+.3f ± %.3f (z %.1f) |", c.difference, c.se, c.z());
      md << cell;
    }
    md << "\n";
  }
  std::vector<std::string> selectors;
  for (const auto& key : comparison_order) {
    if (std::find(selectors.begin(), selectors.end(), key.first) == selectors.end())
      selectors.push_back(key.first);
  }
  for (const auto& sel : selectors) {
    md << "| " << sel << " | gap closed |";
    for (const auto& s : t.subsets) {
      char cell[32];
      std::snprintf(cell, sizeof(cell), " %.2f |", gap_closed[s.name][sel]);
      md << cell;
    }
    md << "\n";
  }
  bool any_attainable = false;
  for (const auto& sel : selectors) {
    bool any = false;
    for (const auto& s : t.subsets) any = any || attainable[s.name].count(sel) > 0;
    if (!any) continue;
    any_attainable = true;
    md << "| " << sel << " | attainable gap closed |";
    for (const auto& s : t.subsets) {
      char cell[32];
      std::snprintf(cell, sizeof(cell), " %.2f |",
                    attainable[s.name].count(sel) ? attainable[s.name][sel] : std::nan(""));
      md << cell;
    }
    md << "\n";
  }
  md << "\nDifferences of mean reward on the same trials, ± the paired standard error; gap closed "
        "= "
        "(selector - best always_*) / (oracle - best always_*).";
  if (any_attainable) {
    md << " Attainable gap closed = (selector - best always_*) / (belief_rollouts - best "
          "always_*): belief_rollouts "
          "rolls each policy out on "
       << t.belief.rollouts
       << " draws of the belief per trial and picks the better, the Bayes choice from the belief "
          "alone.";
  }
  md << "\n";
  // Calibration: each certificate's P(success | belief) against what the
  // policy did.
  md << "\n";
  TableHeader(md, {"policy", "P(success)"}, t.subsets, /*with_dimension=*/false);
  bool any_rollouts = false;
  for (size_t c = 0; c < t.policies.size(); ++c) {
    const std::pair<const char*, double PolicyCalibration::*> rows[] = {
        {"certificate, mean over trials", &PolicyCalibration::predicted},
        {"realised on the true objects", &PolicyCalibration::realised},
        {"belief_rollouts' estimate", &PolicyCalibration::rollouts},
        {"mean abs(certificate - belief_rollouts)", &PolicyCalibration::mean_abs_error}};
    for (const auto& [label, field] : rows) {
      bool any = false;
      for (const auto& s : t.subsets) any = any || !std::isnan(calibration[s.name][c].*field);
      if (!any) continue;
      if (field == &PolicyCalibration::rollouts) any_rollouts = true;
      md << "| " << t.policies[c].name << " | " << label << " |";
      for (const auto& s : t.subsets) {
        char cell[32];
        std::snprintf(cell, sizeof(cell), " %.3f |", calibration[s.name][c].*field);
        md << cell;
      }
      md << "\n";
    }
  }
  md << "\nEach certificate's estimate of P(success | belief) (the success criterion's score) "
        "against the "
        "policy's reward on the true objects"
     << (any_rollouts
             ? " and against belief_rollouts' unbiased estimate of the same number, trial by trial"
             : "")
     << ". Per-trial values: `trials_<subset>.csv`.\n";
  out.comparisons_path = (out_dir / "comparisons.csv").string();
  std::string comparisons_csv;
  for (const auto& l : comparison_lines) comparisons_csv += l + "\n";
  util::AtomicWriteText(out.comparisons_path, comparisons_csv);
  out.table = md.str();
  out.table_path = (out_dir / "results.md").string();
  util::AtomicWriteText(out.table_path, out.table);

  // The bar chart (Debian matplotlib); a missing Python is a warning.
  const std::string script = (fs::path(util::ToolsDir()) / "plot_selection.py").string();
  const std::string png = (out_dir / "selection.png").string();
  auto plot = [&] {
    util::RunOptions options;  // the script's stdout is dropped, its stderr shown
    options.stdout_mode = util::Stream::kNull;
    options.stderr_mode = util::Stream::kInherit;
    try {
      return util::RunProcess({"/usr/bin/python3", script, out.csv_path, png}, options).ok();
    } catch (const util::SpawnError&) {
      return false;
    }
  };
  if (fs::exists(script) && fs::exists("/usr/bin/python3") && plot()) {
    out.plot_path = png;
  } else {
    spdlog::warn("task selection: no bar chart ({} or /usr/bin/python3 with matplotlib missing)",
                 script);
  }
  return out;
}

int ServeTaskSelectionRanks(const TaskSelectionSpec& t) {
  try {
    PrepareCertificates(t);
  } catch (const std::exception&) {
    // Rank 0 reports it (the same line) and releases this rank.
  }
  // From here on this rank only simulates: rank 0's line and log say it all.
  util::SetInterruptSilent(true);
  spdlog::set_level(spdlog::level::warn);
  return ServeExperimentRanks();
}

}  // namespace ivpost::experiment
