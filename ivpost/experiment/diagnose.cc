#include "ivpost/experiment/diagnose.h"

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <spdlog/spdlog.h>
#include <yaml-cpp/yaml.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <sstream>
#include <stdexcept>

#include "ivpost/envs/registry.h"
#include "ivpost/experiment/run.h"
#include "ivpost/experiment/spec.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/io/csv.h"
#include "ivpost/util/atomic_file.h"
#include "ivpost/util/python_tool.h"
#include "ivpost/util/random.h"

namespace ivpost::experiment {

namespace fs = std::filesystem;

namespace {

// The diagnosis draws from the run's own streams (inference/random_streams.h)
// at a "round" no run reaches, so that none of its draws repeats a run's.
constexpr int64_t kDiagnoseRound = int64_t{1} << 40;
constexpr uint64_t kJitterStream = 15;  // beside random_streams.h's Stream values
constexpr uint64_t kNoiseStream = 14;
constexpr int64_t kNoiseReplicas = 200;

using Clock = std::chrono::steady_clock;
double SecondsSince(Clock::time_point t) {
  return std::chrono::duration<double>(Clock::now() - t).count();
}

std::string Num(double v, const char* format = "%.3g") {
  if (!std::isfinite(v)) return "-";
  char s[64];
  std::snprintf(s, sizeof(s), format, v);
  return s;
}

// [N] bool: every column finite and >= r* (compared in float32, as the run's
// prior success rate is, experiment/run.cc), and [N] bool: every column finite.
std::pair<std::vector<bool>, std::vector<bool>> Outcomes(const at::Tensor& x,
                                                         const std::vector<double>& r_star) {
  const at::Tensor xf = x.to(at::kFloat).contiguous();
  const int64_t n = xf.size(0), c = xf.size(1);
  const float* v = xf.data_ptr<float>();
  std::vector<bool> success(n, false), valid(n, true);
  for (int64_t i = 0; i < n; ++i) {
    bool ok = true;
    for (int64_t j = 0; j < c; ++j) {
      const float xv = v[i * c + j];
      if (!std::isfinite(xv)) valid[i] = false;
      if (!(xv >= static_cast<float>(r_star[j]))) ok = false;
    }
    success[i] = valid[i] && ok;
  }
  return {success, valid};
}

RankCheck MakeRankCheck(const std::string& name, std::vector<double> u, int64_t bins,
                        double threshold) {
  RankCheck r;
  r.name = name;
  r.histogram.assign(bins, 0);
  for (double v : u) {
    ++r.histogram[std::clamp<int64_t>(static_cast<int64_t>(v * bins), 0, bins - 1)];
  }
  r.ks = KsUniform(std::move(u));
  r.pass = r.ks.p_value > threshold;
  return r;
}

SbcResult RunSbc(const inference::Certificate& cert, const inference::Posterior& post,
                 const at::Tensor& draws, const DiagnoseOptions& o) {
  SbcResult s;
  const int64_t n = draws.size(0), d = cert.space.dim(), l = o.posterior_samples;
  s.posterior_samples = l;
  if (n == 0) {
    s.note = "no prior draw reached r*";
    return s;
  }
  s.ran = true;
  const at::Tensor ctx = cert.condition_tensor();
  // n * L samples in one call, cut into n blocks of L: the same posterior for
  // every draw (they share the event x >= r*), independent blocks.
  const at::Tensor samples =
      post.Sample(n * l, ctx,
                  inference::MakeGenerator(o.seed, kDiagnoseRound, inference::Stream::kSampling))
          .to(at::kFloat)
          .contiguous();
  const at::Tensor theta = draws.to(at::kFloat).contiguous();
  const at::Tensor lq_samples = post.LogProb(samples, ctx).to(at::kDouble).contiguous();
  const at::Tensor lq_theta = post.LogProb(theta, ctx).to(at::kDouble).contiguous();
  const float* sv = samples.data_ptr<float>();
  const float* tv = theta.data_ptr<float>();
  const double* ls = lq_samples.data_ptr<double>();
  const double* lt = lq_theta.data_ptr<double>();
  const uint64_t jitter =
      inference::StreamSeed(o.seed, kDiagnoseRound, static_cast<inference::Stream>(kJitterStream));
  // A rank r in {0..L} is discrete; (r + v) / (L + 1) with v ~ U(0, 1) is exactly
  // U(0, 1) under a correct posterior (the randomized PIT, Czado, Gneiting and
  // Held 2009, Biometrics 65(4), Sec. 2.1), so the KS test is not biased by ties
  // of the grid. sbi's check_sbc tests r / L instead.
  auto jittered = [&](int64_t rank, int64_t i, int64_t k) {
    const double v = util::CounterUniform(jitter, static_cast<uint64_t>(i * (d + 1) + k));
    return (static_cast<double>(rank) + v) / static_cast<double>(l + 1);
  };
  std::vector<std::vector<double>> u(d + 1, std::vector<double>(n));
  for (int64_t i = 0; i < n; ++i) {
    for (int64_t k = 0; k < d; ++k) {
      int64_t rank = 0;
      for (int64_t j = 0; j < l; ++j) rank += sv[(i * l + j) * d + k] < tv[i * d + k];
      u[k][i] = jittered(rank, i, k);
    }
    // Expected coverage: the fraction of samples denser than theta_i is the
    // smallest credibility level whose HPD region holds theta_i.
    int64_t denser = 0;
    for (int64_t j = 0; j < l; ++j) denser += ls[i * l + j] > lt[i];
    u[d][i] = jittered(denser, i, d);
  }
  s.pass = true;
  for (int64_t k = 0; k < d; ++k) {
    s.dims.push_back(MakeRankCheck(cert.space.names()[k], u[k], o.bins, o.ks_threshold));
    s.pass = s.pass && s.dims.back().pass;
  }
  for (int64_t c = 0; c <= 20; ++c) {
    const double level = c / 20.0;
    int64_t inside = 0;
    for (double v : u[d]) inside += v < level;
    s.levels.push_back(level);
    s.empirical.push_back(static_cast<double>(inside) / n);
  }
  s.coverage = MakeRankCheck("log_prob", u[d], o.bins, o.ks_threshold);
  s.pass = s.pass && s.coverage.pass;
  return s;
}

// ECE of outcomes `y` against claims `p` over `rows`, `bins` equal bins.
double Ece(const std::vector<double>& p, const std::vector<bool>& y,
           const std::vector<int64_t>& rows, int64_t bins) {
  std::vector<double> sum_p(bins, 0), sum_y(bins, 0);
  for (int64_t i : rows) {
    const int64_t b = std::clamp<int64_t>(static_cast<int64_t>(p[i] * bins), 0, bins - 1);
    sum_p[b] += p[i];
    sum_y[b] += y[i] ? 1.0 : 0.0;
  }
  double ece = 0;
  for (int64_t b = 0; b < bins; ++b) {
    ece += std::abs(sum_y[b] - sum_p[b]) / static_cast<double>(rows.size());
  }
  return ece;
}

CalibrationScore Score(const std::string& name, const std::vector<double>& p,
                       const std::vector<bool>& y, const std::vector<int64_t>& rows, int64_t bins,
                       uint64_t noise_seed) {
  CalibrationScore s;
  s.name = name;
  s.rollouts = static_cast<int64_t>(rows.size());
  std::vector<double> sum_p(bins, 0), sum_y(bins, 0);
  std::vector<int64_t> count(bins, 0);
  double brier = 0, all_p = 0, all_y = 0;
  for (int64_t i : rows) {
    const int64_t b = std::clamp<int64_t>(static_cast<int64_t>(p[i] * bins), 0, bins - 1);
    const double yi = y[i] ? 1.0 : 0.0;
    sum_p[b] += p[i];
    sum_y[b] += yi;
    ++count[b];
    brier += (p[i] - yi) * (p[i] - yi);
    all_p += p[i];
    all_y += yi;
  }
  const double n = static_cast<double>(rows.size());
  const double nan = std::nan("");
  s.mean_predicted = rows.empty() ? nan : all_p / n;
  s.observed = rows.empty() ? nan : all_y / n;
  s.brier = rows.empty() ? nan : brier / n;
  s.ece = rows.empty() ? nan : 0.0;
  for (int64_t b = 0; b < bins; ++b) {
    ReliabilityBin r;
    r.low = static_cast<double>(b) / bins;
    r.high = static_cast<double>(b + 1) / bins;
    r.count = count[b];
    r.mean_predicted = count[b] ? sum_p[b] / count[b] : nan;
    r.observed = count[b] ? sum_y[b] / count[b] : nan;
    // ECE = sum_b (n_b / N) |observed_b - predicted_b| (Guo et al. 2017, eq. 3).
    if (count[b]) s.ece += count[b] / n * std::abs(r.observed - r.mean_predicted);
    s.bins.push_back(r);
  }
  // What ECE sampling noise alone gives on these claims: outcomes drawn from
  // the claims themselves (a perfectly calibrated certificate), kNoiseReplicas
  // times from a seeded stream.
  if (!rows.empty()) {
    std::vector<double> eces;
    std::vector<bool> fake(y.size(), false);
    for (int64_t k = 0; k < kNoiseReplicas; ++k) {
      for (int64_t i : rows) {
        fake[i] = util::CounterUniform(noise_seed + static_cast<uint64_t>(k),
                                       static_cast<uint64_t>(i)) < p[i];
      }
      eces.push_back(Ece(p, fake, rows, bins));
    }
    std::sort(eces.begin(), eces.end());
    double sum = 0;
    for (double e : eces) sum += e;
    s.ece_noise_mean = sum / kNoiseReplicas;
    s.ece_noise_q95 = eces[static_cast<size_t>(0.95 * (kNoiseReplicas - 1))];
  } else {
    s.ece_noise_mean = s.ece_noise_q95 = nan;
  }
  return s;
}

SuccessCalibration RunCalibration(const inference::Certificate& cert,
                                  const inference::Posterior& post, const at::Tensor& theta,
                                  const at::Tensor& x, int64_t prior_rows,
                                  const DiagnoseOptions& o) {
  SuccessCalibration s;
  s.prior_success_rate = cert.calibration.prior_success_rate;
  s.ran = true;
  const int64_t n = theta.size(0), d = cert.space.dim();
  // The claim as the calibrated selector makes it (selection/selection.cc,
  // SuccessFromLogProb): P0 q(theta | r*) / p(theta) with the leakage-normalised
  // q, clipped to [0, 1] (a density ratio can exceed 1/P0 where q is too high).
  const at::Tensor lq =
      post.LogProb(theta.to(at::kFloat), cert.condition_tensor(), /*normalize=*/true)
          .to(at::kDouble)
          .contiguous();
  double log_volume = 0;
  for (int64_t k = 0; k < d; ++k)
    log_volume += std::log(cert.space.high()[k] - cert.space.low()[k]);
  const double log_p0 = std::log(std::max(s.prior_success_rate, 1e-300));
  const auto [success, valid] = Outcomes(x, cert.condition);
  std::vector<double> p(n);
  const double* lv = lq.data_ptr<double>();
  for (int64_t i = 0; i < n; ++i) {
    const double claim = std::exp(lv[i] + log_volume + log_p0);
    if (claim > 1.0 && valid[i]) ++s.clipped;
    p[i] = std::clamp(std::isfinite(claim) ? claim : (claim > 0 ? 1.0 : 0.0), 0.0, 1.0);
  }
  const at::Tensor t = theta.to(at::kDouble).contiguous();
  const double* tv = t.data_ptr<double>();
  std::vector<int64_t> prior, certificate, all;
  std::vector<std::vector<int64_t>> faces(4);
  for (int64_t i = 0; i < n; ++i) {
    if (!valid[i]) {
      ++s.invalid;
      continue;
    }
    (i < prior_rows ? prior : certificate).push_back(i);
    all.push_back(i);
    int64_t near = 0;
    for (int64_t k = 0; k < d; ++k) {
      const double lo = cert.space.low()[k], hi = cert.space.high()[k], v = tv[i * d + k];
      near += std::min(v - lo, hi - v) / (hi - lo) < o.near;
    }
    faces[std::min<int64_t>(near, 3)].push_back(i);
  }
  const uint64_t noise =
      inference::StreamSeed(o.seed, kDiagnoseRound, static_cast<inference::Stream>(kNoiseStream));
  s.prior = Score("prior", p, success, prior, o.bins, noise);
  s.certificate = Score("certificate", p, success, certificate, o.bins, noise);
  s.all = Score("all", p, success, all, o.bins, noise);
  const char* names[] = {"0 near a face", "1 near a face", "2 near a face", "3+ near a face"};
  for (int g = 0; g < 4; ++g)
    s.faces.push_back(Score(names[g], p, success, faces[g], o.bins, noise));
  s.pass = s.all.rollouts > 0 && s.all.ece <= o.ece_threshold;
  return s;
}

io::Json RankJson(const RankCheck& r) {
  return {{"name", r.name},
          {"ks_statistic", r.ks.statistic},
          {"ks_p_value", r.ks.p_value},
          {"pass", r.pass},
          {"histogram", r.histogram}};
}

io::Json ScoreJson(const CalibrationScore& s) {
  io::Json bins = io::Json::array();
  for (const auto& b : s.bins) {
    bins.push_back({{"low", b.low},
                    {"high", b.high},
                    {"count", b.count},
                    {"mean_predicted", b.mean_predicted},
                    {"observed", b.observed}});
  }
  return {{"name", s.name},
          {"rollouts", s.rollouts},
          {"mean_predicted", s.mean_predicted},
          {"observed", s.observed},
          {"ece", s.ece},
          {"ece_noise_mean", s.ece_noise_mean},
          {"ece_noise_q95", s.ece_noise_q95},
          {"brier", s.brier},
          {"bins", bins}};
}

std::string ReadText(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::runtime_error(path + ": cannot read");
  std::ostringstream s;
  s << in.rdbuf();
  return s.str();
}

// The spec of a run directory, parsed as if from the original spec's location
// (run.yaml's spec_path), as ResumeExperiment does, so that relative paths
// (policy files, command argv) resolve as in the run.
ExperimentSpec LoadRunSpec(const std::string& spec_path, const std::string& run_dir) {
  std::string original = spec_path;
  const fs::path info_path = fs::path(run_dir) / "run.yaml";
  if (!run_dir.empty() && fs::exists(info_path)) {
    const YAML::Node info = YAML::LoadFile(info_path.string());
    if (info["spec_path"]) original = info["spec_path"].as<std::string>();
  }
  return ParseRunSpec(ReadText(spec_path), original);
}

}  // namespace

double KolmogorovSurvival(double t) {
  // Kolmogorov (1933): P(K <= t) = 1 - 2 sum_{k>=1} (-1)^(k-1) exp(-2 k^2 t^2),
  // which converges fast for large t; for small t the equivalent theta-function
  // form P(K <= t) = sqrt(2 pi) / t sum_{k>=1} exp(-(2k-1)^2 pi^2 / (8 t^2))
  // does. Both and the switch near t = 1 as in Marsaglia, Tsang and Wang (2003),
  // "Evaluating Kolmogorov's distribution", J. Stat. Softw. 8(18), and scipy's
  // cephes kolmogorov.c (which switches at 1.18, as here).
  if (!(t > 0)) return 1.0;
  constexpr double kPi = 3.14159265358979323846;
  if (t < 1.18) {
    double cdf = 0;
    const double w = kPi * kPi / (8 * t * t);
    for (int k = 1; k <= 20; ++k) cdf += std::exp(-(2.0 * k - 1) * (2.0 * k - 1) * w);
    cdf *= std::sqrt(2 * kPi) / t;
    return std::clamp(1.0 - cdf, 0.0, 1.0);
  }
  double sf = 0, sign = 1;
  for (int k = 1; k <= 100; ++k) {
    const double term = std::exp(-2.0 * k * k * t * t);
    sf += sign * term;
    sign = -sign;
    if (term < 1e-300) break;
  }
  return std::clamp(2 * sf, 0.0, 1.0);
}

KsTest KsUniform(std::vector<double> u) {
  if (u.empty()) throw std::invalid_argument("KS test: no values");
  std::sort(u.begin(), u.end());
  const double n = static_cast<double>(u.size());
  double d = 0;
  for (size_t i = 0; i < u.size(); ++i) {
    const double f = std::clamp(u[i], 0.0, 1.0);
    d = std::max({d, (i + 1) / n - f, f - i / n});
  }
  // Stephens' correction of the limiting law for finite n (Stephens 1970,
  // J. R. Stat. Soc. B 32(1), Table 1A; Press et al., Numerical Recipes, 3rd
  // ed., Sec. 14.3.3): p = Q_KS((sqrt(n) + 0.12 + 0.11 / sqrt(n)) D).
  const double sn = std::sqrt(n);
  return {d, KolmogorovSurvival((sn + 0.12 + 0.11 / sn) * d)};
}

Diagnostics Diagnose(const inference::Certificate& cert, const at::Tensor& round0_theta,
                     const at::Tensor& round0_x, inference::Simulator* simulator,
                     const DiagnoseOptions& o) {
  if (o.posterior_samples < 1 || o.simulate < 0 || o.prior_rollouts < 0 ||
      o.certificate_rollouts < 0 || o.bins < 2 || !(o.near > 0 && o.near < 0.5)) {
    throw std::invalid_argument(
        "diagnose: need posterior samples >= 1, draw counts >= 0, bins >= 2 and near in (0, 0.5)");
  }
  const auto t0 = Clock::now();
  Diagnostics d;
  d.names = cert.space.names();
  d.options = o;
  const inference::Posterior post = cert.MakePosterior();
  const int64_t dim = cert.space.dim();

  // Fresh draws: one prior sequence (SBC takes its first `simulate`, the
  // calibration its first `prior_rollouts`) and the certificate's draws,
  // simulated in one batch, rows 0.. in that order.
  // P0 = 0 (no prior draw reached r*: a max_reward r* on a continuous reward)
  // makes every claim 0 and every outcome a failure, a "pass" that says nothing.
  const bool calibrate = o.calibration && simulator != nullptr &&
                         cert.calibration.prior_success_rate > 0 &&
                         o.prior_rollouts + o.certificate_rollouts > 0;
  const int64_t n_prior =
      simulator ? std::max(o.simulate, calibrate ? o.prior_rollouts : int64_t{0}) : 0;
  const int64_t n_cert = calibrate ? o.certificate_rollouts : 0;
  at::Tensor fresh_theta = at::empty({0, dim}, at::kFloat), fresh_x;
  if (n_prior + n_cert > 0) {
    const at::Tensor prior_theta =
        inference::BoxUniform(cert.space)
            .Sample(n_prior,
                    inference::MakeGenerator(o.seed, kDiagnoseRound, inference::Stream::kProposal));
    const at::Tensor cert_theta =
        n_cert > 0 ? post.Sample(n_cert, cert.condition_tensor(),
                                 inference::MakeGenerator(o.seed, kDiagnoseRound + 1,
                                                          inference::Stream::kSampling))
                         .to(at::kFloat)
                   : at::empty({0, dim}, at::kFloat);
    fresh_theta = at::cat({prior_theta.to(at::kFloat), cert_theta}, 0).contiguous();
    inference::BatchInfo batch;
    batch.seed = inference::StreamSeed(o.seed, kDiagnoseRound, inference::Stream::kSimulator);
    batch.round = kDiagnoseRound;
    batch.first_row = 0;
    const auto t_sim = Clock::now();
    spdlog::info("diagnose: simulating {} fresh prior and {} certificate draws", n_prior, n_cert);
    fresh_x = simulator->simulate(fresh_theta, batch);
    d.simulate_seconds = SecondsSince(t_sim);
    if (fresh_x.dim() != 2 || fresh_x.size(0) != fresh_theta.size(0) ||
        fresh_x.size(1) != static_cast<int64_t>(cert.condition.size())) {
      throw std::runtime_error("diagnose: the simulator returned x of the wrong shape");
    }
  }

  // SBC: round-0 draws that reached r*, then fresh prior draws that did.
  std::vector<at::Tensor> sbc_rows;
  if (o.use_round0 && round0_theta.defined() && round0_theta.size(0) > 0) {
    const auto [success, valid] = Outcomes(round0_x, cert.condition);
    std::vector<int64_t> keep;
    for (int64_t i = 0; i < round0_theta.size(0); ++i) {
      d.sbc.round0_draws += valid[i];
      if (success[i]) keep.push_back(i);
    }
    d.sbc.round0_successes = static_cast<int64_t>(keep.size());
    sbc_rows.push_back(round0_theta.to(at::kFloat).index_select(0, at::tensor(keep)));
  }
  if (o.simulate > 0 && n_prior > 0) {
    const at::Tensor x = fresh_x.narrow(0, 0, o.simulate);
    const auto [success, valid] = Outcomes(x, cert.condition);
    std::vector<int64_t> keep;
    for (int64_t i = 0; i < o.simulate; ++i) {
      d.sbc.fresh_draws += valid[i];
      d.sbc.fresh_invalid += !valid[i];
      if (success[i]) keep.push_back(i);
    }
    d.sbc.fresh_successes = static_cast<int64_t>(keep.size());
    sbc_rows.push_back(fresh_theta.index_select(0, at::tensor(keep)));
    if (!keep.empty()) {
      const at::Tensor lq =
          post.LogProb(sbc_rows.back(), cert.condition_tensor(), true).to(at::kDouble).contiguous();
      d.heldout.ran = true;
      d.heldout.draws = lq.size(0);
      d.heldout.mean = lq.mean().item<double>();
      d.heldout.standard_error =
          d.heldout.draws > 1 ? lq.std().item<double>() / std::sqrt(double(d.heldout.draws)) : 0.0;
    }
  }
  if (sbc_rows.empty()) {
    d.sbc.note = "no prior draws: give round-0 simulations or --simulate N with a spec";
    d.sbc.posterior_samples = o.posterior_samples;
  } else {
    const SbcResult counts = d.sbc;
    d.sbc = RunSbc(cert, post, at::cat(sbc_rows, 0), o);
    d.sbc.round0_draws = counts.round0_draws;
    d.sbc.round0_successes = counts.round0_successes;
    d.sbc.fresh_draws = counts.fresh_draws;
    d.sbc.fresh_successes = counts.fresh_successes;
    d.sbc.fresh_invalid = counts.fresh_invalid;
  }

  if (calibrate) {
    const at::Tensor theta = at::cat(
        {fresh_theta.narrow(0, 0, o.prior_rollouts), fresh_theta.narrow(0, n_prior, n_cert)});
    const at::Tensor x =
        at::cat({fresh_x.narrow(0, 0, o.prior_rollouts), fresh_x.narrow(0, n_prior, n_cert)});
    d.calibration = RunCalibration(cert, post, theta, x, o.prior_rollouts, o);
  } else {
    d.calibration.prior_success_rate = cert.calibration.prior_success_rate;
    d.calibration.note = !o.calibration ? "not asked for (--no-calibration)"
                         : simulator == nullptr
                             ? "needs a simulator: a run directory's spec.yaml or --spec SPEC"
                         : cert.calibration.prior_success_rate < 0
                             ? "the certificate records no prior success rate P0"
                         : cert.calibration.prior_success_rate == 0
                             ? "P0 = 0: no prior draw of the run reached r*, so every claim "
                               "P0 q / p is 0 (r* is the maximum of a continuous reward?)"
                             : "no rollouts asked for";
  }
  d.seconds = SecondsSince(t0);
  return d;
}

Diagnostics DiagnoseTarget(const std::string& target, const DiagnoseOptions& o,
                           inference::Simulator* simulator) {
  std::string run_dir, cert_path = target, spec_path = o.spec, prior_path = o.prior_data;
  if (fs::is_directory(target)) {
    run_dir = target;
    cert_path = (fs::path(target) / "certificate.pt").string();
    if (spec_path.empty()) spec_path = (fs::path(target) / "spec.yaml").string();
    const fs::path round0 = fs::path(target) / "round_0" / "simulations.csv";
    if (prior_path.empty() && fs::exists(round0)) prior_path = round0.string();
    if (!fs::exists(cert_path)) {
      throw std::runtime_error(cert_path + ": missing; is " + target +
                               " a finished run directory?");
    }
  }
  const inference::Certificate cert = inference::LoadCertificate(cert_path);
  const bool round0 = o.use_round0 && !prior_path.empty();
  const bool have_spec = simulator != nullptr || (!spec_path.empty() && fs::exists(spec_path));
  if (!o.spec.empty() && !fs::exists(o.spec) && simulator == nullptr) {
    throw std::runtime_error(spec_path + ": no such spec file");
  }
  const bool sbc_possible = round0 || (have_spec && o.simulate > 0);
  const bool calibration_possible = have_spec && o.calibration;
  if (!sbc_possible && !calibration_possible) {
    throw DiagnoseUsageError(
        cert_path +
        ": nothing to check it against. SBC needs round-0 simulations (a run directory, or "
        "--prior-data round_0/simulations.csv) or --spec SPEC with --simulate N; the success "
        "calibration needs --spec SPEC (the spec that made the certificate, to simulate with)");
  }

  at::Tensor theta0, x0;
  if (round0) {
    const io::CsvTable table = io::ReadCsv(prior_path);
    theta0 = io::SelectColumns(table, cert.space.names(), prior_path);
    x0 = io::SelectColumns(table, ContextNames(static_cast<int64_t>(cert.condition.size())),
                           prior_path);
  }
  std::unique_ptr<inference::Simulator> sim;
  std::string used_spec, spec_note;
  if (simulator != nullptr) {
    if (simulator->output_dim() != static_cast<int64_t>(cert.condition.size())) {
      throw std::runtime_error("diagnose: the simulator returns " +
                               std::to_string(simulator->output_dim()) + " columns, r* has " +
                               std::to_string(cert.condition.size()));
    }
    used_spec = simulator->name() + " (the caller's simulator)";
  } else if (have_spec && (o.calibration || o.simulate > 0)) {
    ExperimentSpec spec = o.spec.empty() ? LoadRunSpec(spec_path, run_dir) : LoadSpec(spec_path);
    std::vector<std::string> names;
    for (const auto& q : spec.parameters) names.push_back(q.name);
    if (names != cert.space.names()) {
      throw std::runtime_error(spec_path + ": its parameters are not the certificate's (" +
                               cert_path + ")");
    }
    if (o.workers > 0) spec.simulator.workers = o.workers;
    // torch's intra-op threads as the run had them (run.cc), so that the flow's
    // sampling and log-probs reduce in the same order.
    at::set_num_threads(static_cast<int>(spec.threads));
    sim = envs::MakeSimulator(spec.simulator, cert.space.dim(),
                              fs::absolute(spec.source_path).parent_path().string());
    if (sim->output_dim() != static_cast<int64_t>(cert.condition.size())) {
      throw std::runtime_error(spec_path + ": its simulator returns " +
                               std::to_string(sim->output_dim()) + " columns, r* has " +
                               std::to_string(cert.condition.size()));
    }
    used_spec = spec_path;
    if (!cert.provenance.spec_hash.empty() && SpecHash(spec) != cert.provenance.spec_hash) {
      // Not an error: workers or output.dir change the hash and not the
      // simulator; but a different policy or box would make the check moot.
      spec_note = spec_path + " resolves to spec hash " + SpecHash(spec) +
                  ", the certificate's is " + cert.provenance.spec_hash +
                  ": check that it simulates what the run did";
      spdlog::warn("diagnose: {}", spec_note);
    }
  }
  Diagnostics d = Diagnose(cert, theta0, x0, simulator ? simulator : sim.get(), o);
  d.spec_note = spec_note;
  d.certificate_path = cert_path;
  d.spec_path = used_spec;
  return d;
}

io::Json DiagnosticsJson(const Diagnostics& d) {
  const DiagnoseOptions& o = d.options;
  io::Json sbc = {{"ran", d.sbc.ran},
                  {"note", d.sbc.note},
                  {"round0_draws", d.sbc.round0_draws},
                  {"round0_successes", d.sbc.round0_successes},
                  {"fresh_draws", d.sbc.fresh_draws},
                  {"fresh_successes", d.sbc.fresh_successes},
                  {"fresh_invalid", d.sbc.fresh_invalid},
                  {"posterior_samples", d.sbc.posterior_samples},
                  {"ks_threshold", o.ks_threshold},
                  {"pass", d.sbc.pass}};
  io::Json dims = io::Json::array();
  for (const auto& r : d.sbc.dims) dims.push_back(RankJson(r));
  sbc["dimensions"] = dims;
  if (d.sbc.ran) {
    sbc["expected_coverage"] = RankJson(d.sbc.coverage);
    sbc["coverage_curve"] = {{"level", d.sbc.levels}, {"empirical", d.sbc.empirical}};
  }
  const SuccessCalibration& c = d.calibration;
  io::Json cal = {{"ran", c.ran},
                  {"note", c.note},
                  {"prior_success_rate", c.prior_success_rate},
                  {"prior_rollouts", c.ran ? o.prior_rollouts : 0},
                  {"certificate_rollouts", c.ran ? o.certificate_rollouts : 0},
                  {"invalid", c.invalid},
                  {"clipped", c.clipped},
                  {"near", o.near},
                  {"ece_threshold", o.ece_threshold},
                  {"pass", c.pass}};
  if (c.ran) {
    cal["all"] = ScoreJson(c.all);
    cal["prior"] = ScoreJson(c.prior);
    cal["certificate"] = ScoreJson(c.certificate);
    io::Json faces = io::Json::array();
    for (const auto& f : c.faces) faces.push_back(ScoreJson(f));
    cal["faces"] = faces;
  }
  return {{"certificate", d.certificate_path},
          {"spec", d.spec_path},
          {"spec_note", d.spec_note},
          {"seed", o.seed},
          {"parameters", d.names},
          {"sbc", sbc},
          {"heldout_log_likelihood",
           {{"ran", d.heldout.ran},
            {"draws", d.heldout.draws},
            {"mean", d.heldout.mean},
            {"standard_error", d.heldout.standard_error}}},
          {"calibration", cal},
          {"simulate_seconds", d.simulate_seconds},
          {"seconds", d.seconds}};
}

std::string DiagnosticsMarkdown(const Diagnostics& d) {
  const DiagnoseOptions& o = d.options;
  std::ostringstream m;
  m << "# Diagnostics of " << d.certificate_path << "\n\n";
  if (!d.spec_path.empty()) m << "Simulated with " << d.spec_path << "; ";
  m << "seed " << o.seed << ". `ivpost diagnose` (docs/diagnostics.md).\n\n";
  if (!d.spec_note.empty()) m << "Note: " << d.spec_note << ".\n\n";
  m << "## Simulation-based calibration at r*\n\n";
  const SbcResult& s = d.sbc;
  if (!s.ran) {
    m << "Not run: " << s.note << ".\n\n";
  } else {
    m << "Draws: " << s.round0_successes << " of " << s.round0_draws
      << " valid round-0 simulations reached r*, and " << s.fresh_successes << " of "
      << s.fresh_draws << " fresh prior draws";
    if (s.fresh_invalid) m << " (" << s.fresh_invalid << " invalid left out)";
    m << "; " << s.posterior_samples << " posterior samples each.\n\n";
    m << "| rank of | KS D | KS p | pass (p > " << Num(o.ks_threshold)
      << ") |\n|---|---|---|---|\n";
    for (const auto* r : [&] {
           std::vector<const RankCheck*> v;
           for (const auto& x : s.dims) v.push_back(&x);
           v.push_back(&s.coverage);
           return v;
         }()) {
      m << "| " << r->name << " | " << Num(r->ks.statistic, "%.4f") << " | "
        << Num(r->ks.p_value, "%.3g") << " | " << (r->pass ? "yes" : "**no**") << " |\n";
    }
    m << "\nExpected coverage (credibility level: fraction of draws inside the HPD region):";
    for (size_t i = 2; i < s.levels.size(); i += 2) {
      m << (i > 2 ? "," : "") << " " << Num(s.levels[i], "%.1f") << ": "
        << Num(s.empirical[i], "%.3f");
    }
    m << ".\n\n";
    m << "**SBC: " << (s.pass ? "pass" : "FAIL") << "** (every KS p-value > " << Num(o.ks_threshold)
      << ": ranks uniform, Talts et al. 2018; KS per dimension as sbi's check_sbc).\n\n";
  }
  if (d.heldout.ran) {
    m << "Held-out log-likelihood of successful parameters: " << Num(d.heldout.mean, "%.4g")
      << " +- " << Num(d.heldout.standard_error, "%.2g")
      << " nats (mean normalised log q(theta | r*) "
      << "and its standard error over the " << d.heldout.draws
      << " fresh prior draws that reached r*; higher is better).\n\n";
  }
  m << "## Success calibration against fresh rollouts\n\n";
  const SuccessCalibration& c = d.calibration;
  if (!c.ran) {
    m << "Not run: " << c.note << ".\n\n";
    return m.str();
  }
  m << "P(success | theta) = P0 q(theta | r*) / p(theta), P0 = "
    << Num(c.prior_success_rate, "%.4f") << ", clipped to [0, 1] (" << c.clipped
    << " claims above 1); success: x >= r* in every column. " << o.prior_rollouts
    << " fresh prior draws and " << o.certificate_rollouts << " certificate draws";
  if (c.invalid) m << " (" << c.invalid << " invalid left out)";
  m << "; " << o.bins << " equal-width bins; near a face: within " << Num(o.near)
    << " of the range of a face.\n\n";
  m << "| rollouts | n | mean claim | observed | ECE | ECE if calibrated (mean, 95%) | Brier "
       "|\n|---|---|---|---|---|---|---|\n";
  std::vector<const CalibrationScore*> rows = {&c.all, &c.prior, &c.certificate};
  for (const auto& f : c.faces) rows.push_back(&f);
  for (const auto* r : rows) {
    m << "| " << r->name << " | " << r->rollouts << " | " << Num(r->mean_predicted, "%.3f") << " | "
      << Num(r->observed, "%.3f") << " | " << Num(r->ece, "%.3f") << " | "
      << Num(r->ece_noise_mean, "%.3f") << ", " << Num(r->ece_noise_q95, "%.3f") << " | "
      << Num(r->brier, "%.3f") << " |\n";
  }
  m << "\nECE if calibrated: the ECE of outcomes drawn from the claims themselves ("
    << kNoiseReplicas << " seeded replicas), what sampling noise alone gives on these claims.\n";
  m << "\nReliability (all rollouts): bin, n, mean claim, observed\n\n";
  for (const auto& b : c.all.bins) {
    m << "- [" << Num(b.low, "%.1f") << ", " << Num(b.high, "%.1f") << "): " << b.count << ", "
      << Num(b.mean_predicted, "%.3f") << ", " << Num(b.observed, "%.3f") << "\n";
  }
  m << "\n**Calibration: " << (c.pass ? "pass" : "FAIL")
    << "** (ECE over all rollouts <= " << Num(o.ece_threshold) << ", issue 17's target).\n";
  return m.str();
}

DiagnosticsFiles WriteDiagnostics(const Diagnostics& d, const std::string& out_dir,
                                  const std::string& plots_dir, bool plot) {
  DiagnosticsFiles f;
  fs::create_directories(out_dir);
  f.json = (fs::path(out_dir) / "diagnostics.json").string();
  f.markdown = (fs::path(out_dir) / "diagnostics.md").string();
  util::AtomicWriteText(f.json, io::JsonLine(DiagnosticsJson(d)) + "\n");
  if (plot) {
    fs::create_directories(plots_dir);
    const util::PythonToolRun drawn =
        util::RunPythonTool("plot_diagnostics.py", {f.json, plots_dir});
    f.plot_warning = drawn.problem;
    if (drawn.ok) {
      std::istringstream lines(drawn.output);
      for (std::string line; std::getline(lines, line);) {
        if (!line.empty()) f.images.push_back(fs::absolute(fs::path(plots_dir) / line).string());
      }
    }
    if (!f.plot_warning.empty()) spdlog::warn("diagnose: {}", f.plot_warning);
  }
  std::string md = DiagnosticsMarkdown(d);
  if (!f.images.empty()) {
    md += "\n## Plots\n\n";
    for (const auto& image : f.images) {
      const std::string rel = fs::relative(image, fs::absolute(out_dir)).string();
      md += "![" + fs::path(image).stem().string() + "](" + rel + ")\n";
    }
  }
  util::AtomicWriteText(f.markdown, md);
  if (d.sbc.ran) {
    for (const auto& r : d.sbc.dims) f.scalars.push_back({"sbc/ks_p_" + r.name, r.ks.p_value});
    f.scalars.push_back({"sbc/ks_p_log_prob", d.sbc.coverage.ks.p_value});
    f.scalars.push_back({"sbc/pass", d.sbc.pass ? 1.0 : 0.0});
  }
  if (d.heldout.ran) {
    f.scalars.push_back({"heldout/log_likelihood", d.heldout.mean});
  }
  if (d.calibration.ran) {
    f.scalars.push_back({"calibration/ece", d.calibration.all.ece});
    f.scalars.push_back({"calibration/brier", d.calibration.all.brier});
    f.scalars.push_back({"calibration/ece_prior", d.calibration.prior.ece});
    f.scalars.push_back({"calibration/ece_certificate", d.calibration.certificate.ece});
    f.scalars.push_back({"calibration/pass", d.calibration.pass ? 1.0 : 0.0});
  }
  return f;
}

DiagnosticsFiles DiagnoseRun(const std::string& run_dir, const DiagnoseOptions& options,
                             inference::Simulator* simulator) {
  const Diagnostics d = DiagnoseTarget(run_dir, options, simulator);
  return WriteDiagnostics(d, run_dir, (fs::path(run_dir) / "plots").string(), /*plot=*/true);
}

}  // namespace ivpost::experiment
