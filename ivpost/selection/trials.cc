#include "ivpost/selection/trials.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>

#include "ivpost/util/random.h"

namespace ivpost::selection {
namespace {

// Stream keys of the protocol's draws.
constexpr uint64_t kCentreStream = 0xC3;
constexpr uint64_t kTruthStream = 0x7A;
constexpr uint64_t kBeliefStream = 0xB5;
constexpr uint64_t kRandomStream = 0x9D;
constexpr uint64_t kRolloutStream = 0xE1;

uint64_t Key(uint64_t seed, uint64_t stream, uint64_t trial) {
  return util::Mix64(util::Mix64(util::Mix64(seed) ^ stream) ^ trial);
}

MethodResult Summarise(const std::string& name, const std::vector<double>& r) {
  MethodResult m;
  m.method = name;
  const double n = static_cast<double>(r.size());
  for (double v : r) m.mean += v;
  m.mean /= n;
  double ss = 0;
  for (double v : r) ss += (v - m.mean) * (v - m.mean);
  m.se = r.size() > 1 ? std::sqrt(ss / (n - 1) / n) : 0.0;
  return m;
}

// Per row of estimate [trials, policies]: the policy with the highest value;
// ties go to the policy with the higher mean over all rows.
std::vector<int64_t> ChooseByEstimate(const at::Tensor& estimate) {
  const at::Tensor pooled = estimate.mean(0);
  auto e = estimate.accessor<float, 2>();
  auto pm = pooled.accessor<float, 1>();
  std::vector<int64_t> chosen(static_cast<size_t>(estimate.size(0)));
  for (int64_t i = 0; i < estimate.size(0); ++i) {
    int64_t best = 0;
    for (int64_t c = 1; c < estimate.size(1); ++c) {
      if (e[i][c] > e[i][best] || (e[i][c] == e[i][best] && pm[c] > pm[best])) best = c;
    }
    chosen[i] = best;
  }
  return chosen;
}

}  // namespace

TrialsResult RunSelectionTrials(const std::vector<Candidate>& candidates,
                                const std::vector<inference::Simulator*>& simulators,
                                const std::vector<std::string>& names, int64_t trials,
                                const BeliefProtocol& protocol, uint64_t seed) {
  if (candidates.empty() || candidates.size() != simulators.size()) {
    throw std::invalid_argument("selection trials: need one simulator per certificate");
  }
  if (trials < 1) throw std::invalid_argument("selection trials: trials must be >= 1");
  const int64_t d = static_cast<int64_t>(names.size());
  // The shared box, by name.
  std::vector<double> low(d), high(d);
  for (size_t c = 0; c < candidates.size(); ++c) {
    const inference::ParameterSpace& s = candidates[c].certificate.space;
    if (s.dim() != d) {
      throw std::invalid_argument(candidates[c].name + ": the certificate has " +
                                  std::to_string(s.dim()) + " parameters, the subset " +
                                  std::to_string(d));
    }
    for (int64_t k = 0; k < d; ++k) {
      const auto it = std::find(s.names().begin(), s.names().end(), names[k]);
      if (it == s.names().end())
        throw std::invalid_argument(candidates[c].name + ": no parameter '" + names[k] + "'");
      const int64_t j = it - s.names().begin();
      if (c == 0) {
        low[k] = s.low()[j];
        high[k] = s.high()[j];
      } else if (s.low()[j] != low[k] || s.high()[j] != high[k]) {
        throw std::invalid_argument(candidates[c].name + ": parameter '" + names[k] +
                                    "' has another prior range than " + candidates[0].name);
      }
    }
  }
  bool calibrated = true;
  for (const Candidate& c : candidates)
    calibrated = calibrated && c.certificate.calibration.prior_success_rate >= 0;

  TrialsResult out;
  out.truths = at::empty({trials, d}, at::kFloat);
  std::vector<Belief> beliefs;
  beliefs.reserve(trials);
  {
    auto t = out.truths.accessor<float, 2>();
    for (int64_t i = 0; i < trials; ++i) {
      Belief unit{names, std::vector<double>(d), std::vector<double>(d, protocol.width)};
      const uint64_t ck = Key(seed, kCentreStream, static_cast<uint64_t>(i));
      for (int64_t k = 0; k < d; ++k) {
        unit.mean[k] = std::clamp(
            protocol.centre_mean + protocol.centre_std * util::CounterNormal(ck, k), 0.0, 1.0);
      }
      const at::Tensor u = unit.Sample(1, std::vector<double>(d, 0.0), std::vector<double>(d, 1.0),
                                       Key(seed, kTruthStream, static_cast<uint64_t>(i)));
      Belief scaled = unit;
      for (int64_t k = 0; k < d; ++k) {
        const double range = high[k] - low[k];
        t[i][k] = static_cast<float>(low[k] + range * u[0][k].item<float>());
        scaled.mean[k] = low[k] + range * unit.mean[k];
        scaled.std[k] = range * unit.std[k];
      }
      beliefs.push_back(scaled);
    }
  }

  // Every policy on every true object, once.
  const int64_t p = static_cast<int64_t>(candidates.size());
  out.rewards = at::empty({trials, p}, at::kFloat);
  for (int64_t c = 0; c < p; ++c) {
    inference::BatchInfo info;
    info.seed = seed;
    const at::Tensor x = simulators[c]->simulate(out.truths, info);
    out.rewards.select(1, c).copy_(x.select(1, 0));
  }
  const at::Tensor nan = at::isnan(out.rewards);
  out.failed_rollouts = nan.sum().item<int64_t>();
  out.rewards.masked_fill_(nan, 0.0);
  auto r = out.rewards.accessor<float, 2>();

  // The belief_rollouts reference: every policy on `rollouts` fresh draws of
  // each trial's belief, in one batch per policy. Ties (common with 0/1
  // rewards and few draws) go to the policy with the higher mean over all the
  // reference's draws, the best fixed policy as the rollouts themselves see it.
  const bool reference = protocol.rollouts > 0;
  if (reference) {
    const int64_t k = protocol.rollouts;
    at::Tensor draws = at::empty({trials * k, d}, at::kFloat);
    for (int64_t i = 0; i < trials; ++i) {
      draws.narrow(0, i * k, k)
          .copy_(beliefs[i].Sample(k, low, high, Key(seed, kRolloutStream, i)));
    }
    at::Tensor estimate = at::empty({trials, p}, at::kFloat),
               half = at::empty({trials, p}, at::kFloat);
    for (int64_t c = 0; c < p; ++c) {
      inference::BatchInfo info;
      info.seed = Key(seed, kRolloutStream, static_cast<uint64_t>(trials));
      at::Tensor x = simulators[c]->simulate(draws, info).select(1, 0).contiguous();
      const at::Tensor bad = at::isnan(x);
      out.failed_rollouts += bad.sum().item<int64_t>();
      x.masked_fill_(bad, 0.0);
      estimate.select(1, c).copy_(x.view({trials, k}).mean(1));
      if (k >= 2) half.select(1, c).copy_(x.view({trials, k}).narrow(1, 0, k / 2).mean(1));
    }
    out.chosen_rollouts = ChooseByEstimate(estimate);
    out.rollout_estimates = estimate;
    if (k >= 2) {
      const std::vector<int64_t> chosen_half = ChooseByEstimate(half);
      std::vector<double> rewards(static_cast<size_t>(trials));
      for (int64_t i = 0; i < trials; ++i) rewards[i] = r[i][chosen_half[i]];
      out.rollouts_half = Summarise("belief_rollouts_half", rewards);
    }
  }

  std::vector<std::vector<double>> per_method(
      static_cast<size_t>(p + 3 + (calibrated ? 1 : 0) + (reference ? 1 : 0)));
  out.predicted_success = at::full({trials, p}, std::nanf(""), at::kFloat);
  auto predicted = out.predicted_success.accessor<float, 2>();
  for (int64_t i = 0; i < trials; ++i) {
    const at::Tensor samples =
        beliefs[i].Sample(protocol.samples, low, high, Key(seed, kBeliefStream, i));
    const Selection lp = Select(candidates, samples, names, Criterion::kLogProb);
    out.chosen_logprob.push_back(lp.chosen);
    size_t m = 0;
    per_method[m++].push_back(r[i][lp.chosen]);
    if (calibrated) {
      // lp already holds both criteria's scores. A score < 0 means the success
      // criterion is undefined here; Select with it throws the explanation.
      for (const PolicyScore& score : lp.scores) {
        if (score.expected_success < 0)
          Select(candidates, samples, names, Criterion::kExpectedSuccess);
      }
      const int64_t chosen = Choose(lp.scores, Criterion::kExpectedSuccess);
      out.chosen_success.push_back(chosen);
      for (int64_t c = 0; c < p; ++c)
        predicted[i][c] = static_cast<float>(lp.scores[c].expected_success);
      per_method[m++].push_back(r[i][chosen]);
    }
    const int64_t coin = std::min<int64_t>(
        static_cast<int64_t>(util::CounterUniform(Key(seed, kRandomStream, i), 0) *
                             static_cast<double>(p)),
        p - 1);
    per_method[m++].push_back(r[i][coin]);
    double best = 0;
    for (int64_t c = 0; c < p; ++c) {
      per_method[m++].push_back(r[i][c]);
      best = std::max(best, static_cast<double>(r[i][c]));
    }
    if (reference) per_method[m++].push_back(r[i][out.chosen_rollouts[i]]);
    per_method[m++].push_back(best);
  }
  size_t m = 0;
  out.methods.push_back(Summarise("logprob", per_method[m++]));
  if (calibrated) out.methods.push_back(Summarise("success", per_method[m++]));
  out.methods.push_back(Summarise("random", per_method[m++]));
  for (int64_t c = 0; c < p; ++c)
    out.methods.push_back(Summarise("always_" + candidates[c].name, per_method[m++]));
  if (reference) out.methods.push_back(Summarise("belief_rollouts", per_method[m++]));
  out.methods.push_back(Summarise("oracle", per_method[m++]));

  // Paired comparisons and the gap closed. per_method is in the order of
  // out.methods: the selectors first, then random, always_*, belief_rollouts
  // (when it ran), oracle.
  const size_t selectors = calibrated ? 2 : 1, random_index = selectors;
  const size_t first_fixed = random_index + 1, end_fixed = first_fixed + static_cast<size_t>(p);
  const size_t oracle_index = per_method.size() - 1;
  size_t best_fixed = first_fixed;
  for (size_t k = first_fixed; k < end_fixed; ++k) {
    if (out.methods[k].mean > out.methods[best_fixed].mean) best_fixed = k;
  }
  const auto share = [&](size_t s, size_t ceiling) {
    const double gap = out.methods[ceiling].mean - out.methods[best_fixed].mean;
    return gap > 0 ? (out.methods[s].mean - out.methods[best_fixed].mean) / gap : std::nan("");
  };
  // Method `s` against every baseline in [first, end), paired per trial.
  const auto compare = [&](size_t s, size_t first, size_t end) {
    for (size_t b = first; b < end; ++b) {
      std::vector<double> diff(per_method[s].size());
      for (size_t i = 0; i < diff.size(); ++i) diff[i] = per_method[s][i] - per_method[b][i];
      const MethodResult d = Summarise("", diff);
      out.comparisons.push_back({out.methods[s].method, out.methods[b].method, d.mean, d.se});
    }
  };
  for (size_t s = 0; s < selectors; ++s) {
    compare(s, random_index, oracle_index);
    out.gap_closed.emplace_back(out.methods[s].method, share(s, oracle_index));
    if (reference)
      out.attainable_gap_closed.emplace_back(out.methods[s].method, share(s, end_fixed));
  }
  // The reference against the same baselines, and its own share of the oracle
  // gap: how much of that gap any choice from the belief can close.
  if (reference) {
    compare(end_fixed, random_index, end_fixed);
    out.gap_closed.emplace_back(out.methods[end_fixed].method, share(end_fixed, oracle_index));
  }
  return out;
}

}  // namespace ivpost::selection
