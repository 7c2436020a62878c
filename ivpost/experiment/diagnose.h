// `ivpost diagnose RUN_DIR|CERT` (issue 17): can a certificate be trusted?
//
// 1. Simulation-based calibration at r*. A prior draw whose simulation reached
//    r* (x >= r* in every column) is an exact draw of the true posterior
//    p(theta | x >= r*), the distribution the certificate q(theta | r*) claims
//    to be. For each such theta_i, L posterior samples give its rank per
//    dimension and its rank under log q (the fraction of samples with a higher
//    density: expected coverage, as sbi's run_sbc / TARP). Under a correct
//    certificate every rank is uniform (Talts et al. 2018, "Validating Bayesian
//    inference algorithms with simulation-based calibration", arXiv:1804.06788,
//    Sec. 4); the check is a Kolmogorov-Smirnov test per dimension, as sbi's
//    check_sbc (sbi/diagnostics/sbc.py, check_uniformity_frequentist).
// 2. Success calibration against fresh rollouts. Fresh prior draws and draws of
//    the certificate are simulated anew; the certificate's claim
//    P(success | theta) = P0 q(theta | r*) / p(theta) (selection/selection.cc)
//    is compared with the outcome: reliability diagram, expected calibration
//    error (Guo et al. 2017, "On Calibration of Modern Neural Networks", Sec. 2,
//    eq. 3), Brier score (Brier 1950), and all of it split by how many
//    coordinates of theta lie near a face of the prior box.
//
// Every random draw comes from a seeded stream (inference/random_streams.h) and
// the simulators key their noise by (seed, row), so the numbers do not depend
// on the simulator's worker count.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "ivpost/inference/certificate.h"
#include "ivpost/inference/simulator.h"
#include "ivpost/io/json.h"

namespace ivpost::experiment {

/// P(K > t) for Kolmogorov's limiting distribution K = lim sqrt(n) D_n
/// (scipy.special.kolmogorov, scipy.stats.kstwobign.sf). t <= 0 gives 1.
double KolmogorovSurvival(double t);

/// The one-sample KS test of `u` against U(0, 1): D_n = sup |F_n - F| and its
/// p-value from KolmogorovSurvival with Stephens' small-sample correction.
struct KsTest {
  double statistic = 0.0;  ///< D_n
  double p_value = 1.0;
};
/// Throws std::invalid_argument for an empty `u`.
KsTest KsUniform(std::vector<double> u);

/// The target lacks what any check needs (a certificate without a spec or
/// round-0 data): bad usage rather than bad data.
class DiagnoseUsageError : public std::invalid_argument {
 public:
  using std::invalid_argument::invalid_argument;
};

/// What to check and with how much. Defaults are issue 17's.
struct DiagnoseOptions {
  int64_t posterior_samples = 100;      ///< L: posterior samples per SBC draw
  int64_t simulate = 0;                 ///< fresh prior draws for SBC (--simulate)
  bool use_round0 = true;               ///< SBC also takes round_0/simulations.csv
  int64_t prior_rollouts = 1000;        ///< N: fresh prior draws for success calibration
  int64_t certificate_rollouts = 1000;  ///< M: fresh certificate draws for it
  bool calibration = true;              ///< false: SBC only (no success calibration)
  int64_t bins = 10;                    ///< reliability bins and rank-histogram bins
  double near = 0.05;           ///< a coordinate is near a face within this fraction of its range
  uint64_t seed = 1;            ///< every stream of the diagnosis
  int64_t workers = 0;          ///< simulator workers; 0: the spec's
  double ks_threshold = 0.01;   ///< SBC passes when every KS p-value exceeds this
  double ece_threshold = 0.05;  ///< calibration passes when the pooled ECE is at most this
  std::string spec;             ///< --spec: the spec to simulate with (default RUN/spec.yaml)
  std::string prior_data;       ///< --prior-data: round-0 simulations CSV (default RUN's)
};

/// One rank check: the randomized ranks u in (0, 1) of the SBC draws.
struct RankCheck {
  std::string name;                ///< a parameter, or "log_prob" (expected coverage)
  std::vector<int64_t> histogram;  ///< counts of u over `bins` equal bins of [0, 1]
  KsTest ks;
  bool pass = false;
};

struct SbcResult {
  bool ran = false;
  std::string note;  ///< why it did not run, if so
  int64_t round0_draws = 0, round0_successes = 0;
  int64_t fresh_draws = 0, fresh_successes = 0, fresh_invalid = 0;
  int64_t posterior_samples = 0;  ///< L
  std::vector<RankCheck> dims;    ///< one per parameter
  RankCheck coverage;             ///< the rank under log q
  std::vector<double> levels;     ///< credibility levels 0, 0.05, ..., 1
  std::vector<double> empirical;  ///< fraction of draws inside each level's HPD region
  bool pass = false;
};

struct ReliabilityBin {
  double low = 0, high = 0;
  int64_t count = 0;
  double mean_predicted = 0, observed = 0;  ///< NaN for an empty bin
};

/// One set of rollouts scored against the certificate's claim.
struct CalibrationScore {
  std::string name;  ///< "prior", "certificate", "all", "0 near a face", ...
  int64_t rollouts = 0;
  double mean_predicted = 0, observed = 0;
  double ece = 0, brier = 0;
  /// The ECE a perfectly calibrated certificate with these claims would show
  /// from sampling noise: mean and 95% quantile over outcomes drawn from the claims.
  double ece_noise_mean = 0, ece_noise_q95 = 0;
  std::vector<ReliabilityBin> bins;
};

struct SuccessCalibration {
  bool ran = false;
  std::string note;
  double prior_success_rate = -1;  ///< the certificate's P0
  int64_t invalid = 0;             ///< fresh rollouts with NaN, left out
  int64_t clipped = 0;             ///< claims above 1, clipped to 1
  CalibrationScore prior, certificate, all;
  std::vector<CalibrationScore> faces;  ///< all rollouts by 0, 1, 2, 3+ coordinates near a face
  bool pass = false;
};

/// The held-out log-likelihood of successful parameters: the mean of the
/// normalised log q(theta_i | r*) over the *fresh* prior draws that reached r*
/// (exact posterior draws the certificate never trained on; the round-0 draws
/// were its training data and are left out). It is the expected log score of
/// the certificate under the true posterior, -KL(p || q) up to p's entropy, so
/// higher is better and estimators are compared on the same draws.
struct HeldOutLikelihood {
  bool ran = false;
  int64_t draws = 0;          ///< fresh prior draws that reached r*
  double mean = 0;            ///< nats per draw
  double standard_error = 0;  ///< of the mean: sample std / sqrt(draws)
};

struct Diagnostics {
  std::string certificate_path, spec_path;
  std::string spec_note;  ///< set when the spec's hash is not the certificate's
  std::vector<std::string> names;
  DiagnoseOptions options;
  SbcResult sbc;
  HeldOutLikelihood heldout;
  SuccessCalibration calibration;
  double simulate_seconds = 0, seconds = 0;
};

/// The check itself. `round0_theta` [N, D] / `round0_x` [N, C] (undefined for
/// none) are prior draws already simulated; `simulator` (null for none) runs the
/// fresh draws with BatchInfo seed `simulator_seed`. Parts that lack their input
/// are reported as not run, with the reason.
Diagnostics Diagnose(const inference::Certificate& certificate, const at::Tensor& round0_theta,
                     const at::Tensor& round0_x, inference::Simulator* simulator,
                     const DiagnoseOptions& options);

/// `target` is a run directory (certificate.pt, spec.yaml, round_0/simulations.csv)
/// or a certificate file (then options.spec and options.prior_data give the
/// rest). Builds the spec's simulator, relative paths resolved as
/// `ivpost run --resume` does; a non-null `simulator` (the caller's, e.g. the
/// run's own, possibly over MPI ranks) is used instead of building one. Throws
/// DiagnoseUsageError naming what is missing when neither SBC nor calibration
/// can run, std::runtime_error for missing or inconsistent files.
Diagnostics DiagnoseTarget(const std::string& target, const DiagnoseOptions& options,
                           inference::Simulator* simulator = nullptr);

/// diagnostics.md's text and diagnostics.json's value.
std::string DiagnosticsMarkdown(const Diagnostics& d);
io::Json DiagnosticsJson(const Diagnostics& d);

/// What WriteDiagnostics left, for a caller that logs it (TensorBoard).
struct DiagnosticsFiles {
  std::string markdown, json;
  std::vector<std::string> images;  ///< PNGs drawn (absolute); empty when not plotted
  std::string plot_warning;         ///< why not, if so
  /// Headline figures by name ("sbc/ks_p_<name>", "calibration/ece", ...).
  std::vector<std::pair<std::string, double>> scalars;
};

/// Writes <out_dir>/diagnostics.md and diagnostics.json and, with `plot`, the
/// PNGs under `plots_dir` through tools/plot_diagnostics.py (a missing Python or
/// matplotlib is a warning).
DiagnosticsFiles WriteDiagnostics(const Diagnostics& d, const std::string& out_dir,
                                  const std::string& plots_dir, bool plot);

/// For `ivpost run`: DiagnoseTarget(run_dir, options, simulator) then
/// WriteDiagnostics into the run directory and its plots/. With the defaults it
/// simulates 2000 fresh rollouts (1000 prior, 1000 certificate draws).
DiagnosticsFiles DiagnoseRun(const std::string& run_dir, const DiagnoseOptions& options = {},
                             inference::Simulator* simulator = nullptr);

}  // namespace ivpost::experiment
