#include "ivpost/envs/fetch/lockstep.h"

#include <ATen/ATen.h>

#include <algorithm>
#include <array>
#include <cstring>
#include <stdexcept>
#include <string>

#include "ivpost/util/shape_string.h"

namespace ivpost::envs::fetch {
namespace {

void CheckCount(int64_t v, const char* name) {
  if (v < 1)
    throw std::invalid_argument(std::string("LockstepEnvs: ") + name + " must be >= 1, got " +
                                std::to_string(v));
}

}  // namespace

LockstepPlacement LockstepPlacement::OneChunk(int64_t n) {
  LockstepPlacement p;
  p.chunk_rows = n;
  p.chunk.assign(static_cast<size_t>(std::max<int64_t>(n, 0)), 0);
  p.slot.resize(p.chunk.size());
  for (size_t e = 0; e < p.slot.size(); ++e) p.slot[e] = static_cast<int64_t>(e);
  return p;
}

LockstepPlacement LockstepPlacement::ByRow(const std::vector<int64_t>& rows, int64_t chunk_rows) {
  if (chunk_rows < 1)
    throw std::invalid_argument("LockstepPlacement::ByRow: chunk_rows must be >= 1");
  LockstepPlacement p;
  p.chunk_rows = chunk_rows;
  p.chunk.resize(rows.size());
  p.slot.resize(rows.size());
  int64_t chunks = 0, last = -1;
  for (size_t e = 0; e < rows.size(); ++e) {
    if (rows[e] < 0 || (e > 0 && rows[e] <= rows[e - 1])) {
      throw std::invalid_argument(
          "LockstepPlacement::ByRow: rows must be >= 0 and strictly increasing (entry " +
          std::to_string(e) + " is " + std::to_string(rows[e]) + ")");
    }
    const int64_t c = rows[e] / chunk_rows;
    if (c != last) {
      last = c;
      ++chunks;
    }
    p.chunk[e] = chunks - 1;
    p.slot[e] = rows[e] % chunk_rows;
  }
  return p;
}

LockstepEnvs::LockstepEnvs(std::shared_ptr<const FetchModel> model, Task task, int64_t envs,
                           int64_t workers, int64_t slices_per_worker,
                           const std::optional<PuckParams>& puck)
    : task_(task),
      pool_((CheckCount(workers, "workers"), workers)),
      slices_per_worker_(slices_per_worker) {
  CheckCount(envs, "envs");
  CheckCount(slices_per_worker, "slices_per_worker");
  if (!model) throw std::invalid_argument("LockstepEnvs: null FetchModel");
  envs_.reserve(static_cast<size_t>(envs));
  for (int64_t i = 0; i < envs; ++i) {
    envs_.push_back(std::make_unique<FetchEnv>(model, task));
    // Every env state then comes from SetPuck (docs/fetch.md: SetPuck(p) after
    // any other puck equals SetPuck(p) on a fresh env), never from construction.
    envs_.back()->SetPuck(puck ? *puck : envs_.back()->puck());
  }
  chunk_.assign(static_cast<size_t>(envs), 0);
  slot_.assign(static_cast<size_t>(envs), 0);
  live_.assign(static_cast<size_t>(envs), 0);
  // Slice s of the placed envs is [n s / S, n (s + 1) / S): contiguous and balanced.
  each_item_ = [this](int64_t s, int64_t) {
    const int64_t lo = placed_ * s / slices_, hi = placed_ * (s + 1) / slices_;
    for (int64_t e = lo; e < hi; ++e) (*each_)(e);
  };
  step_item_ = [this](int64_t s, int64_t) {
    const int64_t lo = placed_ * s / slices_, hi = placed_ * (s + 1) / slices_;
    for (int64_t e = lo; e < hi; ++e) StepEnv(e);
  };
}

LockstepEnvs::~LockstepEnvs() = default;

void LockstepEnvs::Place(const LockstepPlacement& p) {
  const int64_t n = static_cast<int64_t>(p.chunk.size()), K = p.chunk_rows;
  if (n < 1 || n > size()) {
    throw std::invalid_argument("LockstepEnvs::Place: " + std::to_string(n) +
                                " envs, expected 1 to " + std::to_string(size()));
  }
  if (p.slot.size() != p.chunk.size()) {
    throw std::invalid_argument("LockstepEnvs::Place: " + std::to_string(p.chunk.size()) +
                                " chunks but " + std::to_string(p.slot.size()) + " slots");
  }
  if (K < 1)
    throw std::invalid_argument("LockstepEnvs::Place: chunk_rows must be >= 1, got " +
                                std::to_string(K));
  int64_t chunks = 0;
  for (int64_t e = 0; e < n; ++e) {
    const int64_t c = p.chunk[static_cast<size_t>(e)], s = p.slot[static_cast<size_t>(e)];
    if (c < 0 || s < 0 || s >= K) {
      throw std::invalid_argument("LockstepEnvs::Place: env " + std::to_string(e) +
                                  " placed in chunk " + std::to_string(c) + ", row " +
                                  std::to_string(s) + " (rows are 0 to " + std::to_string(K - 1) +
                                  ")");
    }
    chunks = std::max(chunks, c + 1);
  }
  // Two envs in one row would overwrite each other's observations.
  std::vector<int64_t> owner(static_cast<size_t>(chunks * K), -1);
  for (int64_t e = 0; e < n; ++e) {
    int64_t& o = owner[static_cast<size_t>(p.chunk[static_cast<size_t>(e)] * K +
                                           p.slot[static_cast<size_t>(e)])];
    if (o >= 0) {
      throw std::invalid_argument("LockstepEnvs::Place: envs " + std::to_string(o) + " and " +
                                  std::to_string(e) + " share row " +
                                  std::to_string(p.slot[static_cast<size_t>(e)]) + " of chunk " +
                                  std::to_string(p.chunk[static_cast<size_t>(e)]));
    }
    o = e;
  }

  placed_ = n;
  chunks_ = chunks;
  slices_ = std::min<int64_t>(n, workers() * slices_per_worker_);
  std::fill(live_.begin(), live_.end(), 0);
  std::copy(p.chunk.begin(), p.chunk.end(), chunk_.begin());
  std::copy(p.slot.begin(), p.slot.end(), slot_.begin());
  if (K != chunk_rows_) {  // buffers of another row count: start over
    obs_.clear();
    goal_.clear();
    act_.clear();
    obs_ptr_.clear();
    goal_ptr_.clear();
    act_ptr_.clear();
    chunk_rows_ = K;
  }
  while (static_cast<int64_t>(obs_.size()) < chunks_) {
    obs_.push_back(at::zeros({K, kObsDim}, at::kFloat));
    goal_.push_back(at::zeros({K, kGoalDim}, at::kFloat));
    act_.emplace_back();
    obs_ptr_.push_back(obs_.back().data_ptr<float>());
    goal_ptr_.push_back(goal_.back().data_ptr<float>());
    act_ptr_.push_back(nullptr);
  }
  for (int64_t b = 0; b < chunks_; ++b) {
    obs_[b].zero_();
    goal_[b].zero_();
  }
  ReleaseActions();
}

void LockstepEnvs::ForEach(const EnvFn& fn) {
  each_ = &fn;
  try {
    pool_.ParallelFor(slices_, each_item_);
  } catch (...) {
    each_ = nullptr;
    throw;
  }
  each_ = nullptr;
}

void LockstepEnvs::Load(int64_t e, const Observation& o) {
  std::memcpy(obs_ptr_[chunk_[e]] + slot_[e] * kObsDim, o.obs.data(), sizeof(float) * kObsDim);
  std::memcpy(goal_ptr_[chunk_[e]] + slot_[e] * kGoalDim, o.desired_goal.data(),
              sizeof(float) * kGoalDim);
  live_[static_cast<size_t>(e)] = 1;
}

int64_t LockstepEnvs::Act(const LockstepPolicyFn& policy, int64_t t) {
  for (int64_t b = 0; b < chunks_; ++b) {
    at::Tensor a = policy(obs_[b], goal_[b], t);
    if (!a.defined() || a.dim() != 2 || a.size(0) != chunk_rows_ || a.size(1) != kActionDim) {
      // Nothing may step on a partial set of actions.
      ReleaseActions();
      throw std::runtime_error(
          "policy returned actions of shape " +
          (a.defined() ? util::ShapeString(a.sizes()) : std::string("(undefined)")) +
          ", expected [" + std::to_string(chunk_rows_) + ", " + std::to_string(kActionDim) + "]");
    }
    // The workers overwrite the obs buffers while they read the actions: never let them alias.
    if (a.is_alias_of(obs_[b]) || a.is_alias_of(goal_[b])) a = a.clone();
    act_[b] = a.to(at::kFloat).contiguous();
    act_ptr_[b] = act_[b].data_ptr<float>();
  }
  return chunks_;
}

void LockstepEnvs::Step(const ObservedFn& observed) {
  for (int64_t b = 0; b < chunks_; ++b) {
    if (act_ptr_[b] == nullptr) throw std::logic_error("LockstepEnvs::Step before Act");
  }
  observed_ = observed ? &observed : nullptr;
  try {
    pool_.ParallelFor(slices_, step_item_);
  } catch (...) {
    observed_ = nullptr;
    throw;
  }
  observed_ = nullptr;
}

void LockstepEnvs::StepEnv(int64_t e) {
  if (!live_[static_cast<size_t>(e)]) return;
  std::array<float, kActionDim> action;
  std::memcpy(action.data(), act_ptr_[chunk_[e]] + slot_[e] * kActionDim,
              sizeof(float) * kActionDim);
  const Observation o = envs_[static_cast<size_t>(e)]->Step(action);
  Load(e, o);
  if (observed_) (*observed_)(e, o);
}

void LockstepEnvs::ReleaseActions() {
  for (size_t b = 0; b < act_.size(); ++b) {
    act_[b] = at::Tensor();
    act_ptr_[b] = nullptr;
  }
}

const float* LockstepEnvs::obs(int64_t e) const { return obs_ptr_[chunk_[e]] + slot_[e] * kObsDim; }
const float* LockstepEnvs::goal(int64_t e) const {
  return goal_ptr_[chunk_[e]] + slot_[e] * kGoalDim;
}
const float* LockstepEnvs::action(int64_t e) const {
  const float* a = act_ptr_[chunk_[e]];
  return a ? a + slot_[e] * kActionDim : nullptr;
}

}  // namespace ivpost::envs::fetch
