#include "ivpost/inference/apt_trainer.h"

#include <ATen/CPUGeneratorImpl.h>
#include <spdlog/spdlog.h>
#include <torch/autograd.h>
#include <torch/nn/utils/clip_grad.h>
#include <torch/optim/adam.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <mutex>
#include <stdexcept>

#include "ivpost/flows/fused_adam.h"
#include "ivpost/inference/random_streams.h"
#include "ivpost/util/timer.h"

namespace ivpost::inference {
namespace {

using util::Clock;
using util::SecondsSince;

void CheckFinite(const at::Tensor& t, const char* what) {
  // sbi asserts the same (assert_all_finite) on both log-prob terms: a
  // non-finite value here means the flow has diverged or an atom left the prior.
  bool finite = true;
  if (t.device().is_cpu() && t.scalar_type() == at::kFloat && t.is_contiguous()) {
    // One loop instead of three ATen ops and a reduction per training step.
    const float* p = t.data_ptr<float>();
    for (int64_t i = 0, n = t.numel(); i < n; ++i) finite = finite && std::isfinite(p[i]);
  } else {
    finite = at::isfinite(t).all().item<bool>();
  }
  if (!finite) {
    throw std::runtime_error(std::string("APT: non-finite ") + what +
                             " (the flow diverged or a training row lies outside the prior)");
  }
}

std::vector<at::Tensor> Snapshot(const torch::nn::Module& m) {
  std::vector<at::Tensor> out;
  for (const auto& p : m.parameters()) out.push_back(p.detach().clone());
  for (const auto& b : m.buffers()) out.push_back(b.detach().clone());
  return out;
}

void Restore(torch::nn::Module& m, const std::vector<at::Tensor>& state) {
  torch::NoGradGuard no_grad;
  size_t i = 0;
  for (auto& p : m.parameters()) p.copy_(state[i++]);
  for (auto& b : m.buffers()) b.copy_(state[i++]);
}

}  // namespace

void InitializeFlowParameters(flows::ConditionalFlow& flow, at::Generator generator) {
  if (auto* nsf = dynamic_cast<flows::NsfImpl*>(&flow.module())) {
    InitializeFlowParameters(*nsf, std::move(generator));
  } else if (auto* mdn = dynamic_cast<flows::MdnImpl*>(&flow.module())) {
    InitializeFlowParameters(*mdn, std::move(generator));
  } else if (auto* maf = dynamic_cast<flows::MafImpl*>(&flow.module())) {
    InitializeFlowParameters(*maf, std::move(generator));
  } else {
    throw std::logic_error("InitializeFlowParameters: unknown flow type");
  }
}

void InitializeFlowParameters(flows::NsfImpl& flow, at::Generator generator) {
  flow.ResetParameters(std::move(generator));
}

void InitializeFlowParameters(flows::MdnImpl& flow, at::Generator generator) {
  flow.ResetParameters(std::move(generator));
}

void InitializeFlowParameters(flows::MafImpl& flow, at::Generator generator) {
  torch::NoGradGuard no_grad;
  int64_t layers = 0;
  for (const auto& module : flow.modules(/*include_self=*/false)) {
    if (auto* linear = module->as<torch::nn::Linear>()) {
      const double bound = 1.0 / std::sqrt(static_cast<double>(linear->weight.size(1)));
      linear->weight.uniform_(-bound, bound, generator);
      if (linear->bias.defined()) linear->bias.uniform_(-bound, bound, generator);
      ++layers;
    }
  }
  if (layers == 0)
    throw std::logic_error("InitializeFlowParameters: the flow has no Linear layers");
}

at::Tensor DrawAtoms(int64_t batch, int64_t atoms, at::Generator generator) {
  if (atoms < 2 || atoms > batch) {
    throw std::invalid_argument("APT atoms: need 2 <= M <= batch, got M = " +
                                std::to_string(atoms) + ", batch = " + std::to_string(batch));
  }
  // Row i gets M-1 distinct rows other than i, a uniform draw without
  // replacement (the law of sbi's multinomial over (1 - I) / (B - 1)), by
  // Floyd's algorithm over the B-1 candidates: k = M-1 integer draws per row
  // instead of a B x B key matrix and a top-k (that cost ~7% of an atomic
  // step at B = 200). Candidate c stands for row c < i ? c : c + 1.
  const int64_t n = batch - 1, k = atoms - 1;
  at::Tensor out = at::empty({batch, atoms}, at::kLong);
  int64_t* o = out.data_ptr<int64_t>();
  auto* gen = at::check_generator<at::CPUGeneratorImpl>(generator);
  std::lock_guard<std::mutex> lock(generator.mutex());
  for (int64_t i = 0; i < batch; ++i) {
    int64_t* row = o + i * atoms;
    row[0] = i;
    int64_t filled = 0;
    for (int64_t j = n - k; j < n; ++j) {
      // Uniform in [0, j]; the modulo bias of a 64-bit draw is below 2^-56.
      const int64_t t = static_cast<int64_t>(gen->random64() % static_cast<uint64_t>(j + 1));
      bool seen = false;
      for (int64_t q = 0; q < filled; ++q) seen |= (row[1 + q] == t);
      row[1 + filled++] = seen ? j : t;
    }
    for (int64_t q = 1; q < atoms; ++q) row[q] += row[q] >= i ? 1 : 0;
  }
  return out;
}

at::Tensor MaximumLikelihoodLoss(const flows::Flow& flow, const at::Tensor& theta,
                                 const at::Tensor& x) {
  const at::Tensor lq = flow->LogProb(theta, x);
  return -lq.mean();
}

at::Tensor AtomicLoss(const flows::Flow& flow, const BoxUniform& prior, const at::Tensor& theta,
                      const at::Tensor& x, const at::Tensor& atom_index,
                      const at::Tensor& prior_row, bool combined_loss) {
  const int64_t b = theta.size(0);
  const int64_t m = atom_index.size(1);
  const at::Tensor atom_rows = atom_index.flatten().to(theta.device());
  const at::Tensor context_rows = at::arange(b, atom_rows.options()).repeat_interleave(m);
  // One pass over B*M (theta, x) pairs; the context terms are computed for the
  // B distinct x only (MafImpl::LogProbPairs).
  const at::Tensor log_q = flow->LogProbPairs(theta, x, atom_rows, context_rows).view({b, m});
  const at::Tensor log_prior = prior.LogProb(theta).index_select(0, atom_rows).view({b, m});
  CheckFinite(log_q, "log q(theta | x)");
  CheckFinite(log_prior, "log prior(theta)");
  const at::Tensor logits = log_q - log_prior;
  at::Tensor log_proposal_posterior = logits.select(1, 0) - at::logsumexp(logits, 1);
  if (combined_loss && prior_row.defined()) {
    // sbi use_combined_loss: plain MLE on rows simulated from the prior.
    log_proposal_posterior =
        log_proposal_posterior + prior_row.to(log_q.dtype()) * log_q.select(1, 0);
  }
  return -log_proposal_posterior.mean();
}

AptTrainer::AptTrainer(flows::Flow flow, BoxUniform prior, TrainingOptions options,
                       c10::Device device)
    : flow_(std::move(flow)), prior_(std::move(prior)), options_(options), device_(device) {
  flow_->to(device_);
}

double AptTrainer::RunEpoch(const at::Tensor& theta, const at::Tensor& x,
                            const at::Tensor& prior_row, const at::Tensor& rows, bool atomic,
                            int64_t batch, int64_t atoms, at::Generator gen,
                            torch::optim::Optimizer* optimizer) {
  const int64_t n = rows.size(0);
  const int64_t batches = n / batch;  // drop_last, as sbi's dataloaders
  const at::Tensor order = rows.index_select(0, at::randperm(n, gen, at::kLong).to(rows.device()));
  double total = 0.0;
  for (int64_t k = 0; k < batches; ++k) {
    const at::Tensor idx = order.slice(0, k * batch, (k + 1) * batch);
    const at::Tensor th = theta.index_select(0, idx);
    const at::Tensor xx = x.index_select(0, idx);
    at::Tensor loss;
    if (atomic) {
      const at::Tensor atom_index = DrawAtoms(batch, atoms, gen);
      loss = AtomicLoss(flow_, prior_, th, xx, atom_index,
                        options_.combined_loss ? prior_row.index_select(0, idx) : at::Tensor(),
                        options_.combined_loss);
    } else {
      loss = MaximumLikelihoodLoss(flow_, th, xx);
    }
    const double value = loss.item<double>();
    if (!std::isfinite(value)) throw std::runtime_error("APT: training loss is not finite");
    if (auto* fused = dynamic_cast<flows::FusedAdam*>(optimizer); fused != nullptr) {
      // clip_grad_norm_ + Adam in a few loops over the parameters (fused_adam.h).
      fused->ZeroGrad();
      loss.backward();
      fused->ClipAndStep(options_.clip_norm > 0 ? options_.clip_norm : 0.0);
    } else if (optimizer != nullptr) {
      optimizer->zero_grad();
      loss.backward();
      if (options_.clip_norm > 0)
        torch::nn::utils::clip_grad_norm_(flow_->parameters(), options_.clip_norm);
      optimizer->step();
    }
    total += value;
  }
  return total / static_cast<double>(batches);
}

TrainResult AptTrainer::Train(const Dataset& data, int64_t round, uint64_t seed,
                              const EpochCallback& on_epoch) {
  const auto t0 = Clock::now();
  // Only the fused flow passes use threads; every other op of a training step
  // stays on this thread, so libgomp workers never spin-wait against it on a
  // loaded machine (flows/fused_flow.h).
  flows::FusedThreadsScope threads_scope;
  TrainResult result;
  result.round = round;
  result.atomic = round > 0;
  const int64_t first_round = (options_.discard_prior_samples && round > 0) ? 1 : 0;
  const at::Tensor valid = data.ValidIndices(first_round);
  const int64_t in_range = data.round().ge(first_round).sum().item<int64_t>();
  result.invalid_rows = in_range - valid.size(0);
  if (result.invalid_rows > 0) {
    spdlog::warn("round {}: {} of {} simulations returned NaN/inf and are excluded from training",
                 round, result.invalid_rows, in_range);
  }

  const int64_t n = valid.size(0);
  const int64_t n_train = static_cast<int64_t>((1.0 - options_.validation_fraction) * n);
  const int64_t n_val = n - n_train;
  const int64_t min_val = result.atomic ? 2 : 1;
  if (n_train < 2 || n_val < min_val) {
    throw std::runtime_error("APT: " + std::to_string(n) +
                             " valid simulations are too few to train (" + std::to_string(n_train) +
                             " train, " + std::to_string(n_val) +
                             " validation rows); simulate more or lower validation_fraction");
  }
  const at::Tensor split =
      valid.index_select(0, at::randperm(n, MakeGenerator(seed, round, Stream::kSplit), at::kLong));
  const at::Tensor train_rows = split.slice(0, 0, n_train).to(device_);
  const at::Tensor val_rows = split.slice(0, n_train, n).to(device_);
  result.train_rows = n_train;
  result.validation_rows = n_val;

  const at::Tensor theta = data.theta().to(device_);
  const at::Tensor x = data.x().to(device_);
  const at::Tensor prior_row = data.round().eq(0).to(device_);

  if (options_.retrain_from_scratch && standardized_) {
    InitializeFlowParameters(*flow_, MakeGenerator(seed, round, Stream::kInit));
    standardized_ = false;
  }
  if (!standardized_) {
    flow_->FitStandardization(theta.index_select(0, train_rows), x.index_select(0, train_rows));
    standardized_ = true;
  }

  const int64_t batch = std::min(options_.batch_size, n_train);
  const int64_t val_batch = std::min(options_.batch_size, n_val);
  int64_t atoms = std::clamp<int64_t>(options_.atoms, 2, batch);
  if (result.atomic && atoms != options_.atoms) {
    spdlog::warn("APT: {} atoms clamped to {} (batch of {})", options_.atoms, atoms, batch);
  }
  result.atoms = result.atomic ? atoms : 0;
  const int64_t val_atoms = std::min(atoms, val_batch);

  // A new optimiser each round, as sbi does; the weights are warm-started.
  flows::FusedAdam optimizer(flow_->parameters(),
                             torch::optim::AdamOptions(options_.learning_rate));
  at::Generator shuffle_gen = MakeGenerator(seed, round, Stream::kShuffle);
  at::Generator val_gen = MakeGenerator(seed, round, Stream::kValidation);
  double best = std::numeric_limits<double>::infinity();
  std::vector<at::Tensor> best_state = Snapshot(flow_->module());
  int64_t since_best = 0;
  for (int64_t epoch = 1; epoch <= options_.max_epochs; ++epoch) {
    const auto te = Clock::now();
    flow_->train();
    EpochRecord rec;
    rec.epoch = epoch;
    rec.train_loss = RunEpoch(theta, x, prior_row, train_rows, result.atomic, batch, atoms,
                              shuffle_gen, &optimizer);
    flow_->eval();
    {
      torch::NoGradGuard no_grad;
      rec.validation_loss = RunEpoch(theta, x, prior_row, val_rows, result.atomic, val_batch,
                                     val_atoms, val_gen, nullptr);
    }
    rec.seconds = SecondsSince(te);
    result.history.push_back(rec);
    result.epochs = epoch;
    if (on_epoch) on_epoch(rec);
    if (rec.validation_loss < best) {
      best = rec.validation_loss;
      best_state = Snapshot(flow_->module());
      result.best_epoch = epoch;
      since_best = 0;
    } else if (++since_best >= options_.patience) {
      break;
    }
  }
  Restore(flow_->module(), best_state);
  flow_->eval();
  result.best_validation_loss = best;
  result.seconds = SecondsSince(t0);
  return result;
}

}  // namespace ivpost::inference
