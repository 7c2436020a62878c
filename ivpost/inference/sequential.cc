#include "ivpost/inference/sequential.h"

#include <fmt/ranges.h>
#include <spdlog/spdlog.h>
#include <torch/serialize.h>

#include <cmath>
#include <stdexcept>

#include "ivpost/inference/random_streams.h"
#include "ivpost/io/verified_archive.h"
#include "ivpost/util/timer.h"

namespace ivpost::inference {
namespace {

using util::Clock;
using util::SecondsSince;

flows::Flow MakeInitializedFlow(const flows::FlowOptions& options, uint64_t seed) {
  flows::Flow flow = flows::MakeFlow(options);
  InitializeFlowParameters(*flow, MakeGenerator(seed, 0, Stream::kInit));
  return flow;
}

constexpr int64_t kCheckpointVersion = 1;

}  // namespace

std::vector<double> ChooseCondition(const ConditionRule& rule, const Dataset& data) {
  if (rule.kind == ConditionRule::Kind::kFixed) return rule.value;
  const at::Tensor valid = data.ValidIndices(0);
  if (valid.numel() == 0) {
    throw std::runtime_error("cannot choose r*: no simulation so far returned a finite result");
  }
  const at::Tensor x = data.x().index_select(0, valid).to(at::kDouble);
  at::Tensor r;
  if (rule.kind == ConditionRule::Kind::kMaxReward) {
    // The row with the largest reward (column 0); for C > 1 its whole x.
    r = x[x.select(1, 0).argmax().item<int64_t>()];
  } else {
    r = at::quantile(x, rule.quantile, /*dim=*/0);
  }
  return std::vector<double>(r.data_ptr<double>(), r.data_ptr<double>() + r.numel());
}

SequentialInference::SequentialInference(ParameterSpace space, Simulator& simulator,
                                         flows::FlowOptions flow_options, SequentialOptions options,
                                         c10::Device device)
    : prior_(std::move(space)),
      simulator_(simulator),
      flow_options_(flow_options),
      options_(std::move(options)),
      device_(device),
      flow_(MakeInitializedFlow(flow_options_, options_.seed)),
      trainer_(flow_, prior_, options_.training, device_),
      data_(prior_.space().dim(), simulator.output_dim()) {
  if (flow_options_.features() != prior_.space().dim() ||
      flow_options_.context_features() != simulator.output_dim()) {
    throw std::invalid_argument(
        "sequential inference: flow is " + std::to_string(flow_options_.features()) + " -> " +
        std::to_string(flow_options_.context_features()) + " but the problem has " +
        std::to_string(prior_.space().dim()) + " parameters and " +
        std::to_string(simulator.output_dim()) + " simulator outputs");
  }
}

Posterior SequentialInference::posterior() const {
  if (next_round_ == 0) throw std::logic_error("posterior: no round has completed yet");
  return Posterior(flow_, prior_, options_.sampling);
}

at::Tensor SequentialInference::DrawProposal(int64_t round) const {
  at::Generator gen = MakeGenerator(options_.seed, round, Stream::kProposal);
  const int64_t b = options_.simulations_per_round;
  if (round == 0) return prior_.Sample(b, gen);
  const at::Tensor r = at::tensor(condition_, at::kDouble).to(at::kFloat);
  return posterior().Sample(b, r, gen);
}

std::vector<RoundSummary> SequentialInference::Run(SequentialObserver* observer) {
  std::vector<RoundSummary> out;
  for (int64_t k = next_round_; k < options_.rounds; ++k) {
    const auto t_round = Clock::now();
    RoundSummary s;
    s.round = k;
    s.simulations = options_.simulations_per_round;
    if (observer) observer->OnRoundStart(k, s.simulations);

    const at::Tensor theta = DrawProposal(k);
    const auto t_sim = Clock::now();
    BatchInfo batch;
    batch.seed = options_.seed;
    batch.round = k;
    batch.first_row = data_.size();
    if (observer) {
      const int64_t rows = theta.size(0);
      batch.progress = [observer, k, rows](int64_t done) {
        observer->OnSimulationProgress(k, done, rows);
      };
    }
    const at::Tensor x = simulator_.simulate(theta, batch);
    if (x.dim() != 2 || x.size(0) != theta.size(0) || x.size(1) != simulator_.output_dim()) {
      throw SimulatorError(simulator_.name() +
                           " simulator returned x of the wrong shape in round " +
                           std::to_string(k));
    }
    s.simulate_seconds = SecondsSince(t_sim);
    const int64_t first = data_.size();
    s.invalid = data_.Append(theta, x, k);
    if (observer) observer->OnSimulated(k, theta, x);

    const at::Tensor xs = data_.x().slice(0, first, data_.size()).select(1, 0).to(at::kDouble);
    const at::Tensor ok = at::isfinite(xs);
    if (ok.any().item<bool>()) {
      const at::Tensor v = xs.index({ok});
      s.reward_mean = v.mean().item<double>();
      s.reward_min = v.min().item<double>();
      s.reward_max = v.max().item<double>();
      s.reward_std = v.numel() > 1 ? v.std().item<double>() : 0.0;
    } else {
      s.reward_mean = s.reward_min = s.reward_max = s.reward_std = std::nan("");
    }
    if (s.invalid > 0) {
      spdlog::warn(
          "round {}: {} of {} simulations failed (NaN/inf); kept on disk, excluded from "
          "training",
          k, s.invalid, s.simulations);
    }

    const auto t_train = Clock::now();
    s.training = trainer_.Train(data_, k, options_.seed, [&](const EpochRecord& rec) {
      if (observer) observer->OnEpoch(k, rec);
    });
    s.train_seconds = SecondsSince(t_train);

    condition_ = ChooseCondition(options_.condition, data_);
    s.condition = condition_;
    if (options_.condition.kind == ConditionRule::Kind::kFixed && simulator_.x_is_reward()) {
      // A fixed r* that no simulation has reached makes q(theta | r*) an
      // extrapolation of the flow, not a posterior: say so every round. (An
      // observation x_o is never reached exactly, so not for those.)
      const at::Tensor valid = data_.ValidIndices(0);
      const at::Tensor x = data_.x().index_select(0, valid);
      const at::Tensor r = at::tensor(condition_, at::kDouble).to(at::kFloat);
      const int64_t reached = valid.numel() == 0 ? 0 : x.ge(r).all(1).sum().item<int64_t>();
      if (reached == 0) {
        spdlog::warn(
            "round {}: none of the {} simulations so far reached r* = {}; q(theta | r*) is an "
            "extrapolation of the flow, not a posterior (is the policy able to succeed at all?)",
            k + 1, data_.size(), fmt::format("[{}]", fmt::join(condition_, ", ")));
      }
    }
    next_round_ = k + 1;
    s.acceptance = posterior().Acceptance(at::tensor(condition_, at::kDouble).to(at::kFloat));
    s.round_seconds = SecondsSince(t_round);
    out.push_back(s);
    if (observer) observer->OnRoundEnd(s, *this);
  }
  return out;
}

void SequentialInference::SaveCheckpoint(const std::string& path) const {
  torch::serialize::OutputArchive archive;
  archive.write("version", c10::IValue(kCheckpointVersion));
  archive.write("next_round", c10::IValue(next_round_));
  archive.write("seed", c10::IValue(static_cast<int64_t>(options_.seed)));
  archive.write("condition", at::tensor(condition_, at::kDouble));
  archive.write("theta", data_.theta());
  archive.write("x", data_.x());
  archive.write("round", data_.round());
  archive.write("valid", data_.valid());
  // Written for NSF only, so that a MAF checkpoint stays what older ivpost
  // writes; absent means maf.
  if (flow_->type() != flows::FlowType::kMaf)
    archive.write("flow_type", c10::IValue(std::string(flows::FlowTypeName(flow_->type()))));
  torch::serialize::OutputArchive flow_archive;
  flow_->save(flow_archive);
  archive.write("flow", flow_archive);
  io::SaveVerifiedArchive(archive, path);
}

int64_t SequentialInference::SavedRounds(const std::string& path) {
  torch::serialize::InputArchive archive =
      io::LoadVerifiedArchive(path, "not a readable ivpost checkpoint").archive;
  c10::IValue version, next_round;
  try {
    archive.read("version", version);
    archive.read("next_round", next_round);
  } catch (const std::exception&) {
    throw std::runtime_error(path + ": not a readable ivpost checkpoint");
  }
  if (!version.isInt() || version.toInt() != kCheckpointVersion) {
    throw std::runtime_error(path + ": unsupported checkpoint version");
  }
  if (!next_round.isInt() || next_round.toInt() < 0) {
    throw std::runtime_error(path + ": checkpoint next_round must be an integer >= 0");
  }
  return next_round.toInt();
}

void SequentialInference::LoadCheckpoint(const std::string& path) {
  // Checks the integrity record (io/verified_archive.h) before anything is parsed.
  torch::serialize::InputArchive archive =
      io::LoadVerifiedArchive(path, "not a readable ivpost checkpoint").archive;
  c10::IValue version, next_round, seed;
  at::Tensor condition, theta, x, round, valid;
  try {
    archive.read("version", version);
    archive.read("next_round", next_round);
    archive.read("seed", seed);
    archive.read("condition", condition);
    archive.read("theta", theta);
    archive.read("x", x);
    archive.read("round", round);
    archive.read("valid", valid);
  } catch (const std::exception&) {  // c10::Error, or jit errors for missing attributes
    throw std::runtime_error(path + ": not a readable ivpost checkpoint");
  }
  if (!version.isInt() || version.toInt() != kCheckpointVersion) {
    throw std::runtime_error(path + ": unsupported checkpoint version");
  }
  // Every member is checked before any state changes, so that a bad file gets
  // one message naming it and leaves this object as it was (fuzz_checkpoint).
  if (!seed.isInt() || !next_round.isInt() || next_round.toInt() < 0) {
    throw std::runtime_error(path + ": checkpoint seed and next_round must be integers >= 0");
  }
  if (static_cast<uint64_t>(seed.toInt()) != options_.seed) {
    throw std::runtime_error(path + ": checkpoint was written with seed " +
                             std::to_string(seed.toInt()) + ", the spec says " +
                             std::to_string(options_.seed));
  }
  if (theta.dim() != 2 || theta.size(1) != data_.theta_dim() || x.dim() != 2 ||
      x.size(1) != data_.x_dim()) {
    throw std::runtime_error(path + ": checkpoint dimensions do not match the spec");
  }
  const int64_t next = next_round.toInt();
  if (condition.scalar_type() != at::kDouble || condition.dim() != 1 ||
      condition.numel() != (next > 0 ? data_.x_dim() : 0)) {
    throw std::runtime_error(path + ": checkpoint r* does not match the spec (expected " +
                             std::to_string(data_.x_dim()) + " float64 values)");
  }
  if (round.dim() != 1 || at::isFloatingType(round.scalar_type()) ||
      round.size(0) != theta.size(0) || x.size(0) != theta.size(0)) {
    throw std::runtime_error(path + ": checkpoint theta, x and round do not have one row each");
  }
  // Simulator outputs may be NaN/inf (failed simulations are data); r* and
  // the weights may not.
  io::RequireFinite(condition, path, "checkpoint tensor", "condition");
  io::RequireFinite(theta, path, "checkpoint tensor", "theta");
  const at::Tensor rounds = round.to(at::kLong);
  if (rounds.numel() &&
      (rounds.min().item<int64_t>() < 0 || rounds.max().item<int64_t>() >= next)) {
    throw std::runtime_error(path + ": checkpoint holds rows from rounds outside 0.." +
                             std::to_string(next - 1));
  }
  Dataset restored(data_.theta_dim(), data_.x_dim());
  // Rebuild through Append so the validity mask is recomputed, not trusted;
  // round by round over the rounds present (a missing round appends nothing).
  const at::Tensor present = std::get<0>(at::_unique(rounds, /*sorted=*/true));
  for (int64_t i = 0; i < present.numel(); ++i) {
    const int64_t k = present[i].item<int64_t>();
    const at::Tensor idx = at::nonzero(rounds.eq(k)).flatten();
    restored.Append(theta.index_select(0, idx), x.index_select(0, idx), k);
  }
  std::string saved_type = "maf";
  if (c10::IValue type; archive.try_read("flow_type", type)) {
    saved_type = type.isString() ? type.toStringRef() : "?";
  }
  if (saved_type != flows::FlowTypeName(flow_->type())) {
    throw std::runtime_error(path + ": checkpoint flow is " + saved_type + ", the spec's " +
                             flows::FlowTypeName(flow_->type()) + " (inference.flow.type)");
  }
  try {
    torch::serialize::InputArchive flow_archive;
    archive.read("flow", flow_archive);
    flow_->load(flow_archive);
  } catch (const std::exception&) {
    throw std::runtime_error(path + ": checkpoint flow does not match the spec's flow options");
  }
  // Refused before the data, the round and r* change (the run stops; nothing is written).
  for (const auto& p : flow_->named_parameters()) {
    io::RequireFinite(p.value(), path, "flow parameter", p.key());
  }
  for (const auto& b : flow_->named_buffers()) {
    io::RequireFinite(b.value(), path, "flow buffer", b.key());
  }
  data_ = std::move(restored);
  next_round_ = next;
  condition_.assign(condition.data_ptr<double>(), condition.data_ptr<double>() + condition.numel());
  trainer_.set_standardized(next_round_ > 0);
}

}  // namespace ivpost::inference
