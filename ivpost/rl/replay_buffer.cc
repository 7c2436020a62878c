#include "ivpost/rl/replay_buffer.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <stdexcept>
#include <string>

#include "ivpost/util/random.h"

namespace ivpost::rl {

void EpisodeBatch::Resize(int64_t n_, int64_t T_, int64_t obs_dim_, int64_t goal_dim_,
                          int64_t action_dim_) {
  n = n_;
  T = T_;
  obs_dim = obs_dim_;
  goal_dim = goal_dim_;
  action_dim = action_dim_;
  obs.assign(n * (T + 1) * obs_dim, 0.f);
  ag.assign(n * (T + 1) * goal_dim, 0.f);
  g.assign(n * T * goal_dim, 0.f);
  actions.assign(n * T * action_dim, 0.f);
  success.assign(n, 0);
}

double EpisodeBatch::SuccessRate() const {
  if (n == 0) return 0.0;
  int64_t s = 0;
  for (uint8_t v : success) s += v;
  return static_cast<double>(s) / static_cast<double>(n);
}

EpisodeBatch EpisodeBatch::Slice(int64_t begin, int64_t count) const {
  if (begin < 0 || count < 0 || begin + count > n) {
    throw std::out_of_range("EpisodeBatch::Slice: episodes [" + std::to_string(begin) + ", " +
                            std::to_string(begin + count) + ") of " + std::to_string(n));
  }
  EpisodeBatch out;
  out.n = count;
  out.T = T;
  out.obs_dim = obs_dim;
  out.goal_dim = goal_dim;
  out.action_dim = action_dim;
  auto part = [&](const std::vector<float>& v, int64_t per) {
    return std::vector<float>(v.begin() + begin * per, v.begin() + (begin + count) * per);
  };
  out.obs = part(obs, (T + 1) * obs_dim);
  out.ag = part(ag, (T + 1) * goal_dim);
  out.g = part(g, T * goal_dim);
  out.actions = part(actions, T * action_dim);
  out.success.assign(success.begin() + begin, success.begin() + begin + count);
  return out;
}

int64_t FutureIndex(int64_t t, int64_t T, double u) {
  // TD her.py: future_offset = (uniform * (T - t)).astype(int); future_t = t + 1 + offset.
  const int64_t offset = static_cast<int64_t>(std::floor(u * static_cast<double>(T - t)));
  return std::min(t + 1 + offset, T);  // u < 1, so the min only guards rounding
}

ReplayBuffer::ReplayBuffer(int64_t capacity_episodes, int64_t T, int64_t obs_dim, int64_t goal_dim,
                           int64_t action_dim, double replay_k, double distance_threshold)
    : capacity_(capacity_episodes),
      T_(T),
      obs_dim_(obs_dim),
      goal_dim_(goal_dim),
      action_dim_(action_dim),
      future_p_(1.0 - 1.0 / (1.0 + replay_k)),
      threshold_(distance_threshold) {
  if (capacity_episodes < 1 || T < 1) {
    throw std::invalid_argument("ReplayBuffer: capacity and T must be >= 1");
  }
  if (!(replay_k >= 0)) throw std::invalid_argument("ReplayBuffer: replay_k must be >= 0");
  data_.Resize(capacity_, T, obs_dim, goal_dim, action_dim);
}

namespace {

void CopyEpisode(const EpisodeBatch& src, int64_t i, EpisodeBatch* dst, int64_t j) {
  const int64_t T = src.T;
  auto copy = [&](const std::vector<float>& s, std::vector<float>& d, int64_t per) {
    std::memcpy(d.data() + j * per, s.data() + i * per, sizeof(float) * per);
  };
  copy(src.obs, dst->obs, (T + 1) * src.obs_dim);
  copy(src.ag, dst->ag, (T + 1) * src.goal_dim);
  copy(src.g, dst->g, T * src.goal_dim);
  copy(src.actions, dst->actions, T * src.action_dim);
  dst->success[j] = src.success[i];
}

Transitions SampleImpl(const EpisodeBatch& d, int64_t n_episodes, int64_t batch_size, uint64_t key,
                       double future_p, double threshold) {
  if (n_episodes < 1) throw std::logic_error("ReplayBuffer: sampling from an empty buffer");
  const int64_t T = d.T, od = d.obs_dim, gd = d.goal_dim, ad = d.action_dim;
  Transitions out;
  out.obs = at::empty({batch_size, od}, at::kFloat);
  out.obs_next = at::empty({batch_size, od}, at::kFloat);
  out.g = at::empty({batch_size, gd}, at::kFloat);
  out.actions = at::empty({batch_size, ad}, at::kFloat);
  out.reward = at::empty({batch_size, 1}, at::kFloat);
  float* o = out.obs.data_ptr<float>();
  float* on = out.obs_next.data_ptr<float>();
  float* g = out.g.data_ptr<float>();
  float* a = out.actions.data_ptr<float>();
  float* r = out.reward.data_ptr<float>();
  const double thr2 = threshold * threshold;
  for (int64_t b = 0; b < batch_size; ++b) {
    // Four independent uniforms per sample: episode, t, relabel?, future offset.
    const uint64_t base = static_cast<uint64_t>(b) * 4;
    const int64_t ep = std::min<int64_t>(
        static_cast<int64_t>(util::CounterUniform(key, base) * static_cast<double>(n_episodes)),
        n_episodes - 1);
    const int64_t t =
        std::min<int64_t>(static_cast<int64_t>(util::CounterUniform(key, base + 1) * T), T - 1);
    const float* ep_obs = d.obs.data() + ep * (T + 1) * od;
    const float* ep_ag = d.ag.data() + ep * (T + 1) * gd;
    std::memcpy(o + b * od, ep_obs + t * od, sizeof(float) * od);
    std::memcpy(on + b * od, ep_obs + (t + 1) * od, sizeof(float) * od);
    std::memcpy(a + b * ad, d.actions.data() + (ep * T + t) * ad, sizeof(float) * ad);
    const float* goal = d.g.data() + (ep * T + t) * gd;
    if (util::CounterUniform(key, base + 2) < future_p) {
      goal = ep_ag + FutureIndex(t, T, util::CounterUniform(key, base + 3)) * gd;
    }
    std::memcpy(g + b * gd, goal, sizeof(float) * gd);
    // Reward from the achieved goal after the action (ag[t+1]) and the goal.
    const float* ag_next = ep_ag + (t + 1) * gd;
    double dist2 = 0;
    for (int64_t k = 0; k < gd; ++k) {
      const double diff = static_cast<double>(ag_next[k]) - goal[k];
      dist2 += diff * diff;
    }
    r[b] = dist2 > thr2 ? -1.f : 0.f;
  }
  return out;
}

}  // namespace

void ReplayBuffer::Store(const EpisodeBatch& batch, uint64_t key) {
  if (batch.T != T_ || batch.obs_dim != obs_dim_ || batch.goal_dim != goal_dim_ ||
      batch.action_dim != action_dim_) {
    throw std::invalid_argument("ReplayBuffer::Store: episode shape does not match the buffer");
  }
  for (int64_t i = 0; i < batch.n; ++i) {
    int64_t slot;
    if (size_ < capacity_) {
      slot = size_++;
    } else {
      slot = std::min<int64_t>(
          static_cast<int64_t>(util::CounterUniform(key, static_cast<uint64_t>(i)) * capacity_),
          capacity_ - 1);
    }
    CopyEpisode(batch, i, &data_, slot);
    ++stored_total_;
  }
}

Transitions ReplayBuffer::Sample(int64_t batch_size, uint64_t key) const {
  return SampleImpl(data_, size_, batch_size, key, future_p_, threshold_);
}

Transitions ReplayBuffer::SampleFrom(const EpisodeBatch& episodes, int64_t batch_size, uint64_t key,
                                     double future_p, double distance_threshold) {
  return SampleImpl(episodes, episodes.n, batch_size, key, future_p, distance_threshold);
}

}  // namespace ivpost::rl
