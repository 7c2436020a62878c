#include "ivpost/selection/selection.h"

#include <yaml-cpp/yaml.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <sstream>
#include <stdexcept>

#include "ivpost/io/json.h"
#include "ivpost/util/random.h"

namespace ivpost::selection {

Criterion ParseCriterion(const std::string& name) {
  if (name == "logprob" || name == "log_prob") return Criterion::kLogProb;
  if (name == "success" || name == "expected_success") return Criterion::kExpectedSuccess;
  throw std::invalid_argument("unknown criterion '" + name + "' (known: logprob, success)");
}

std::string CriterionName(Criterion c) { return c == Criterion::kLogProb ? "logprob" : "success"; }

const inference::Posterior& Candidate::posterior() const {
  if (!posterior_) {
    posterior_ = std::make_shared<const inference::Posterior>(
        certificate.estimator(), inference::BoxUniform(certificate.space), certificate.sampling);
  }
  return *posterior_;
}

at::Tensor Belief::Sample(int64_t n, const std::vector<double>& low,
                          const std::vector<double>& high, uint64_t seed) const {
  const int64_t d = static_cast<int64_t>(names.size());
  at::Tensor out = at::empty({n, d}, at::kFloat);
  auto a = out.accessor<float, 2>();
  for (int64_t k = 0; k < d; ++k) {
    const uint64_t key = util::Mix64(seed ^ util::Mix64(static_cast<uint64_t>(k) + 1));
    if (std[k] == 0) {
      if (mean[k] < low[k] || mean[k] > high[k]) {
        throw std::runtime_error("belief: " + names[k] + " is a point outside its box");
      }
      for (int64_t i = 0; i < n; ++i) a[i][k] = static_cast<float>(mean[k]);
      continue;
    }
    uint64_t draw = 0;
    for (int64_t i = 0; i < n; ++i) {
      // Rejection to the box; 1e6 misses in a row means (nearly) no mass inside.
      int64_t misses = 0;
      while (true) {
        const double v = mean[k] + std[k] * util::CounterNormal(key, draw++);
        if (v >= low[k] && v <= high[k]) {
          a[i][k] = static_cast<float>(v);
          break;
        }
        if (++misses > 1000000) {
          throw std::runtime_error("belief: " + names[k] + " ~ N(" + std::to_string(mean[k]) +
                                   ", " + std::to_string(std[k]) +
                                   "^2) has almost no mass inside [" + std::to_string(low[k]) +
                                   ", " + std::to_string(high[k]) + "]");
        }
      }
    }
  }
  return out;
}

at::Tensor Belief::SampleInBox(int64_t n, const inference::ParameterSpace& box, uint64_t seed,
                               const std::string& box_source) const {
  std::vector<double> low, high;
  const auto& box_names = box.names();
  for (const std::string& name : names) {
    auto it = std::find(box_names.begin(), box_names.end(), name);
    if (it == box_names.end()) {
      throw std::invalid_argument("belief parameter '" + name + "' is not a parameter of " +
                                  box_source);
    }
    low.push_back(box.low()[it - box_names.begin()]);
    high.push_back(box.high()[it - box_names.begin()]);
  }
  return Sample(n, low, high, seed);
}

Belief LoadBelief(const std::string& path, int64_t* samples) {
  YAML::Node root;
  try {
    root = YAML::LoadFile(path);
  } catch (const YAML::BadFile&) {
    throw std::runtime_error(path + ": cannot read belief file");
  } catch (const YAML::Exception& e) {
    throw std::runtime_error(path + ":" + std::to_string(e.mark.line + 1) +
                             ": belief is not valid YAML: " + e.msg);
  }
  if (!root.IsMap() || !root["parameters"] || !root["parameters"].IsSequence()) {
    throw std::runtime_error(path + ": expected a map with 'parameters: [{name, mean, std}, ...]'");
  }
  for (auto it = root.begin(); it != root.end(); ++it) {
    const std::string key = it->first.as<std::string>();
    if (key != "parameters" && key != "samples") {
      throw std::runtime_error(path + ":" + std::to_string(it->first.Mark().line + 1) +
                               ": unknown key '" + key + "' (known: parameters, samples)");
    }
  }
  Belief b;
  for (const auto& p : root["parameters"]) {
    const int line = p.Mark().line + 1;
    auto fail = [&](const std::string& what) {
      throw std::runtime_error(path + ":" + std::to_string(line) + ": " + what);
    };
    if (!p.IsMap() || !p["name"] || !p["mean"] || !p["std"]) fail("expected {name, mean, std}");
    double mean = 0, sd = 0;
    std::string name;
    try {
      name = p["name"].as<std::string>();
      mean = p["mean"].as<double>();
      sd = p["std"].as<double>();
    } catch (const YAML::Exception&) {
      fail("expected a name and two numbers");
    }
    if (!std::isfinite(mean) || !std::isfinite(sd) || sd < 0)
      fail(name + ": need a finite mean and a std >= 0");
    if (std::find(b.names.begin(), b.names.end(), name) != b.names.end())
      fail("duplicate parameter '" + name + "'");
    b.names.push_back(name);
    b.mean.push_back(mean);
    b.std.push_back(sd);
  }
  if (b.names.empty()) throw std::runtime_error(path + ": the belief names no parameters");
  if (samples != nullptr) {
    *samples = 1000;
    if (root["samples"]) {
      try {
        *samples = root["samples"].as<int64_t>();
      } catch (const YAML::Exception&) {
        *samples = -1;
      }
      if (*samples < 1) throw std::runtime_error(path + ": samples must be an integer >= 1");
    }
  }
  return b;
}

namespace {

/// Columns of `samples` (named `names`) in the order of the certificate's parameters.
at::Tensor ColumnsFor(const inference::Certificate& cert, const at::Tensor& samples,
                      const std::vector<std::string>& names, const std::string& who) {
  std::vector<int64_t> cols;
  for (const std::string& p : cert.space.names()) {
    auto it = std::find(names.begin(), names.end(), p);
    if (it == names.end()) {
      throw std::invalid_argument(who + ": the belief does not cover parameter '" + p + "'");
    }
    cols.push_back(static_cast<int64_t>(it - names.begin()));
  }
  return samples.index_select(1, at::tensor(cols, at::kLong)).to(at::kFloat).contiguous();
}

double LogBoxVolume(const inference::ParameterSpace& space) {
  double v = 0;
  for (int64_t k = 0; k < space.dim(); ++k) v += std::log(space.high()[k] - space.low()[k]);
  return v;
}

}  // namespace

namespace {

void CheckCalibrated(const Candidate& candidate) {
  if (candidate.certificate.calibration.prior_success_rate < 0) {
    throw std::invalid_argument(
        candidate.name +
        ": the certificate has no prior success rate (written before calibration "
        "existed, or its reward is not scalar); rerun the experiment or use --criterion logprob");
  }
}

/// P(success | theta) from the leakage-normalised log q(theta | r*):
/// log P(success) + log q(theta | r*) - log p(theta), log p = -log vol(box).
at::Tensor SuccessFromLogProb(const inference::Certificate& c, const at::Tensor& log_q_normalized) {
  const at::Tensor lp = log_q_normalized.to(at::kDouble) + LogBoxVolume(c.space) +
                        std::log(std::max(c.calibration.prior_success_rate, 1e-300));
  return lp.exp().clamp_max(1.0);
}

}  // namespace

at::Tensor SuccessProbability(const Candidate& candidate, const at::Tensor& belief_samples,
                              const std::vector<std::string>& names) {
  CheckCalibrated(candidate);
  const inference::Certificate& c = candidate.certificate;
  const at::Tensor theta = ColumnsFor(c, belief_samples, names, candidate.name);
  return SuccessFromLogProb(
      c, candidate.posterior().LogProb(theta, c.condition_tensor(), /*normalize=*/true));
}

Selection Select(const std::vector<Candidate>& candidates, const at::Tensor& belief_samples,
                 const std::vector<std::string>& names, Criterion criterion) {
  if (candidates.empty()) throw std::invalid_argument("select: no certificates");
  if (belief_samples.dim() != 2 || belief_samples.size(0) < 1 ||
      belief_samples.size(1) != static_cast<int64_t>(names.size())) {
    throw std::invalid_argument("select: belief samples must be [M >= 1, " +
                                std::to_string(names.size()) + "]");
  }
  Selection out;
  out.criterion = criterion;
  for (const Candidate& cand : candidates) {
    const inference::Certificate& c = cand.certificate;
    PolicyScore s;
    s.name = cand.name;
    const inference::Posterior& post = cand.posterior();
    s.acceptance = post.Acceptance(c.condition_tensor());
    const at::Tensor theta = ColumnsFor(c, belief_samples, names, cand.name);
    // One density pass serves both criteria.
    const at::Tensor lq = post.LogProb(theta, c.condition_tensor(), /*normalize=*/s.acceptance > 0);
    // With no flow draw in the box the normaliser is unknown: the raw density is reported.
    s.mean_log_prob = lq.to(at::kDouble).mean().item<double>();
    s.prior_success = c.calibration.prior_success_rate;
    if (c.calibration.prior_success_rate >= 0 && s.acceptance > 0) {
      s.expected_success = SuccessFromLogProb(c, lq).mean().item<double>();
    } else if (criterion == Criterion::kExpectedSuccess) {
      CheckCalibrated(cand);  // throws the explanation if uncalibrated
      throw std::invalid_argument(cand.name +
                                  ": no flow draw at r* lies inside the prior box, so the density "
                                  "cannot be normalised for the success criterion");
    }
    out.scores.push_back(s);
  }
  out.chosen = Choose(out.scores, criterion);
  return out;
}

int64_t Choose(const std::vector<PolicyScore>& scores, Criterion criterion) {
  int64_t best = 0;
  for (int64_t i = 1; i < static_cast<int64_t>(scores.size()); ++i) {
    const PolicyScore& a = scores[i];
    const PolicyScore& b = scores[best];
    const bool better = criterion == Criterion::kLogProb ? a.mean_log_prob > b.mean_log_prob
                                                         : a.expected_success > b.expected_success;
    if (better) best = i;  // ties keep the first candidate
  }
  return best;
}

std::string FormatSelectionTable(const Selection& s) {
  std::ostringstream o;
  char line[256];
  std::snprintf(line, sizeof(line), "%-3s %-24s %16s %18s %14s %11s\n", "", "policy",
                "mean log q(.|r*)", "P(success|belief)", "P(success)", "acceptance");
  o << line;
  for (size_t i = 0; i < s.scores.size(); ++i) {
    const PolicyScore& p = s.scores[i];
    char es[32], ps[32];
    if (p.expected_success >= 0)
      std::snprintf(es, sizeof(es), "%.4f", p.expected_success);
    else
      std::snprintf(es, sizeof(es), "n/a");
    if (p.prior_success >= 0)
      std::snprintf(ps, sizeof(ps), "%.4f", p.prior_success);
    else
      std::snprintf(ps, sizeof(ps), "n/a");
    std::snprintf(line, sizeof(line), "%-3s %-24s %16.4f %18s %14s %11.4f\n",
                  static_cast<int64_t>(i) == s.chosen ? "*" : "", p.name.c_str(), p.mean_log_prob,
                  es, ps, p.acceptance);
    o << line;
  }
  o << "chosen by " << CriterionName(s.criterion) << ": " << s.scores[s.chosen].name << "\n";
  return o.str();
}

std::string FormatSelectionJson(const Selection& s) {
  // Unknown scores are null; io::JsonLine also writes a non-finite mean log-prob as null.
  auto known = [](double v) { return v >= 0 ? io::Json(v) : io::Json(nullptr); };
  io::Json policies = io::Json::array();
  for (const PolicyScore& p : s.scores) {
    policies.push_back({{"name", p.name},
                        {"mean_log_prob", p.mean_log_prob},
                        {"expected_success", known(p.expected_success)},
                        {"prior_success", known(p.prior_success)},
                        {"acceptance", p.acceptance}});
  }
  const io::Json out = {{"criterion", CriterionName(s.criterion)},
                        {"chosen", s.scores[s.chosen].name},
                        {"policies", policies}};
  return io::JsonLine(out) + "\n";
}

}  // namespace ivpost::selection
