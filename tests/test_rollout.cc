// util::WorkerPool: every item exactly once, worker ids in range, results
// independent of the worker count when randomness comes from (seed, row),
// exceptions (lowest failing item), nested calls, many tiny batches, and
// concurrent callers. Then the lockstep batcher built on it
// (envs/fetch/lockstep.h, rollout_pool.h; see below).
#include <ATen/ATen.h>
#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <cstdint>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#include "ivpost/envs/fetch/lockstep.h"
#include "ivpost/envs/fetch/rollout_pool.h"
#include "ivpost/rl/evaluate.h"
#include "ivpost/util/random.h"
#include "ivpost/util/worker_pool.h"

namespace ivpost::util {
namespace {

// A fake rollout: a short random walk whose every step is drawn from
// (seed, row, step), so it does not matter which worker runs it.
double FakeRollout(uint64_t seed, int64_t row) {
  double x = 0;
  for (int64_t k = 0; k < 200; ++k) {
    x += util::CounterNormal(seed, static_cast<uint64_t>(row * 200 + k));
  }
  return x;
}

uint64_t HashDoubles(const std::vector<double>& v) {
  uint64_t h = 14695981039346656037ull;  // FNV-1a over the bytes
  for (double d : v) {
    const auto* p = reinterpret_cast<const unsigned char*>(&d);
    for (size_t i = 0; i < sizeof(double); ++i) h = (h ^ p[i]) * 1099511628211ull;
  }
  return h;
}

TEST(WorkerPool, RejectsZeroWorkers) {
  EXPECT_THROW(WorkerPool(0), std::invalid_argument);
  EXPECT_THROW(WorkerPool(-3), std::invalid_argument);
  // Issue 15 item 9: a typo must not start thousands of threads.
  try {
    WorkerPool pool(ivpost::util::kMaxThreads + 1);
    FAIL() << "no error";
  } catch (const std::invalid_argument& e) {
    EXPECT_STREQ(e.what(), "WorkerPool: at most 1024 workers, got 1025");
  }
}

TEST(WorkerPool, EveryItemExactlyOnceWithValidWorkerIds) {
  for (int64_t workers : {1, 2, 3, 8}) {
    WorkerPool pool(workers);
    EXPECT_EQ(pool.size(), workers);
    for (int64_t n : {0, 1, 2, 7, 100, 1000}) {
      std::vector<std::atomic<int>> hits(static_cast<size_t>(n));
      std::atomic<bool> bad_worker{false};
      pool.ParallelFor(n, [&](int64_t item, int64_t worker) {
        hits[static_cast<size_t>(item)].fetch_add(1);
        if (worker < 0 || worker >= workers) bad_worker = true;
      });
      for (int64_t i = 0; i < n; ++i)
        ASSERT_EQ(hits[static_cast<size_t>(i)].load(), 1) << "item " << i;
      EXPECT_FALSE(bad_worker.load());
    }
  }
}

TEST(WorkerPool, ResultsDoNotDependOnTheWorkerCount) {
  constexpr int64_t kRows = 257;
  constexpr uint64_t kSeed = 42;
  std::vector<uint64_t> hashes;
  for (int64_t workers : {1, 2, 4, 7}) {
    WorkerPool pool(workers);
    std::vector<double> out(kRows);
    // Rows of a "batch" starting at global row 1000, split into two calls to
    // show that the batch split does not matter either.
    const int64_t first_row = 1000;
    pool.ParallelFor(100, [&](int64_t i, int64_t) { out[i] = FakeRollout(kSeed, first_row + i); });
    pool.ParallelFor(kRows - 100, [&](int64_t i, int64_t) {
      out[100 + i] = FakeRollout(kSeed, first_row + 100 + i);
    });
    hashes.push_back(HashDoubles(out));
  }
  for (size_t k = 1; k < hashes.size(); ++k)
    EXPECT_EQ(hashes[k], hashes[0]) << "worker configuration " << k;
}

TEST(WorkerPool, UsesSeveralThreadsWhenItemsBlock) {
  WorkerPool pool(4);
  std::atomic<int> running{0}, peak{0};
  pool.ParallelFor(8, [&](int64_t, int64_t) {
    const int now = ++running;
    int seen = peak.load();
    while (now > seen && !peak.compare_exchange_weak(seen, now)) {
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
    --running;
  });
  EXPECT_GE(peak.load(), 2);
}

TEST(WorkerPool, RethrowsTheLowestFailingItemAfterRunningAll) {
  WorkerPool pool(3);
  for (int repeat = 0; repeat < 20; ++repeat) {
    std::atomic<int> ran{0};
    try {
      pool.ParallelFor(50, [&](int64_t item, int64_t) {
        ++ran;
        if (item == 31 || item == 7 || item == 44)
          throw std::runtime_error("item " + std::to_string(item));
      });
      FAIL() << "expected an exception";
    } catch (const std::runtime_error& e) {
      EXPECT_STREQ(e.what(), "item 7");
    }
    EXPECT_EQ(ran.load(), 50);
  }
  // The pool is still usable afterwards.
  std::atomic<int> after{0};
  pool.ParallelFor(10, [&](int64_t, int64_t) { ++after; });
  EXPECT_EQ(after.load(), 10);
}

TEST(WorkerPool, NestedCallThrowsInsteadOfDeadlocking) {
  WorkerPool pool(2);
  EXPECT_THROW(
      pool.ParallelFor(4, [&](int64_t, int64_t) { pool.ParallelFor(2, [](int64_t, int64_t) {}); }),
      std::logic_error);
}

TEST(WorkerPool, StressManyTinyBatchesAndConcurrentCallers) {
  WorkerPool pool(3);
  std::atomic<int64_t> total{0};
  auto caller = [&](int64_t salt) {
    for (int64_t b = 0; b < 300; ++b) {
      const int64_t n = (b * 7 + salt) % 13;  // includes empty batches
      std::vector<int64_t> out(static_cast<size_t>(n), -1);
      pool.ParallelFor(n, [&](int64_t i, int64_t) { out[static_cast<size_t>(i)] = i * i; });
      for (int64_t i = 0; i < n; ++i) ASSERT_EQ(out[static_cast<size_t>(i)], i * i);
      total += n;
    }
  };
  std::thread a(caller, 1), b(caller, 5);
  caller(3);
  a.join();
  b.join();
  int64_t expected = 0;
  for (int64_t salt : {1, 3, 5}) {
    for (int64_t b2 = 0; b2 < 300; ++b2) expected += (b2 * 7 + salt) % 13;
  }
  EXPECT_EQ(total.load(), expected);
}

TEST(WorkerPool, ConstructAndDestroyRepeatedly) {
  for (int k = 0; k < 50; ++k) {
    WorkerPool pool(1 + k % 4);
    if (k % 2 == 0) {
      std::atomic<int> n{0};
      pool.ParallelFor(5, [&](int64_t, int64_t) { ++n; });
      ASSERT_EQ(n.load(), 5);
    }
  }
}

}  // namespace
}  // namespace ivpost::util

// envs::fetch::LockstepEnvs and FetchRolloutPool, the lockstep batcher behind
// FetchBox and HER: numbers independent of workers, slices and the chunk
// layout; bad placements and bad policy outputs refused.
namespace ivpost::envs::fetch {
namespace {

std::shared_ptr<const FetchModel> Tabletop() {
  static auto model = FetchModel::Load(DefaultTabletopPath());
  return model;
}

// A policy with a GEMM (its rows' results could depend on the batch shape) that
// reacts to the observation, so that any difference in the physics would show.
at::Tensor GemmPolicy(const at::Tensor& obs, const at::Tensor& goal, int64_t t) {
  const at::Tensor w =
      at::linspace(-1, 1, kObsDim * kActionDim, at::kFloat).reshape({kObsDim, kActionDim});
  at::Tensor a = at::tanh(at::matmul(obs, w) * 0.5);
  a.narrow(1, 0, 3).add_(((goal - obs.narrow(1, 3, 3)) * 10).clamp(-1, 1));
  a.select(1, 3).fill_(t % 7 < 3 ? 1.f : -1.f);
  return a.clamp(-1, 1);
}

// Envs 0..n-1 from Reset(seed 3, episode 10 + e), `steps` lockstep steps;
// every observation of every env, env by env.
std::vector<float> Trajectories(LockstepEnvs& lock, const LockstepPlacement& placement,
                                int64_t steps) {
  lock.Place(placement);
  const int64_t n = lock.placed();
  std::vector<float> out(static_cast<size_t>(n * (steps + 1) * kObsDim));
  auto keep = [&](int64_t e, int64_t t, const Observation& o) {
    std::copy(o.obs.begin(), o.obs.end(), out.begin() + (e * (steps + 1) + t) * kObsDim);
  };
  lock.ForEach([&](int64_t e) {
    const Observation o = lock.env(e).Reset(3, 10 + static_cast<uint64_t>(e));
    lock.Load(e, o);
    keep(e, 0, o);
  });
  int64_t t_next = 0;
  const LockstepEnvs::ObservedFn observed = [&](int64_t e, const Observation& o) {
    keep(e, t_next, o);
  };
  for (int64_t t = 0; t < steps; ++t) {
    EXPECT_EQ(lock.Act(GemmPolicy, t), lock.chunks());
    t_next = t + 1;
    lock.Step(observed);
  }
  lock.ReleaseActions();
  return out;
}

TEST(LockstepEnvs, SameStepsForAnyWorkerCountSlicingAndChunkOrder) {
  constexpr int64_t kEnvs = 6, kSteps = 12, kRows = 4;
  // Envs 0-3 in chunk 0, 4-5 in chunk 1 (rows 0..5, four per chunk).
  const LockstepPlacement by_row = LockstepPlacement::ByRow({0, 1, 2, 3, 4, 5}, kRows);
  EXPECT_EQ(by_row.chunk, (std::vector<int64_t>{0, 0, 0, 0, 1, 1}));
  EXPECT_EQ(by_row.slot, (std::vector<int64_t>{0, 1, 2, 3, 0, 1}));
  // The same slots, chunks called in the other order.
  LockstepPlacement swapped = by_row;
  for (int64_t& c : swapped.chunk) c = 1 - c;
  LockstepEnvs reference(Tabletop(), Task::kPickAndPlace, kEnvs, 1);
  const std::vector<float> expected = Trajectories(reference, by_row, kSteps);
  const std::vector<std::pair<int64_t, int64_t>> configs = {
      {2, 1}, {3, 4}, {7, 2}};  // workers, slices each
  for (const auto& [workers, slices] : configs) {
    LockstepEnvs lock(Tabletop(), Task::kPickAndPlace, kEnvs, workers, slices);
    EXPECT_EQ(Trajectories(lock, by_row, kSteps), expected)
        << workers << " workers, " << slices << " slices each";
    EXPECT_EQ(Trajectories(lock, swapped, kSteps), expected) << "chunks in the other order";
  }
  // Fewer envs than the lockstep owns: the first three, the same numbers.
  LockstepEnvs wide(Tabletop(), Task::kPickAndPlace, 10, 3);
  const std::vector<float> three =
      Trajectories(wide, LockstepPlacement::ByRow({0, 1, 2}, kRows), kSteps);
  EXPECT_TRUE(std::equal(three.begin(), three.end(), expected.begin()));
}

TEST(LockstepEnvs, RefusesBadPlacementsAndKeepsTheLastGoodOne) {
  EXPECT_THROW(LockstepEnvs(Tabletop(), Task::kPush, 0, 1), std::invalid_argument);
  EXPECT_THROW(LockstepEnvs(Tabletop(), Task::kPush, 2, 0), std::invalid_argument);
  EXPECT_THROW(LockstepEnvs(Tabletop(), Task::kPush, 2, 1, 0), std::invalid_argument);
  EXPECT_THROW(LockstepEnvs(nullptr, Task::kPush, 2, 1), std::invalid_argument);
  EXPECT_THROW(LockstepPlacement::ByRow({0, 2, 2}, 4), std::invalid_argument);
  EXPECT_THROW(LockstepPlacement::ByRow({-1}, 4), std::invalid_argument);
  EXPECT_THROW(LockstepPlacement::ByRow({0}, 0), std::invalid_argument);

  LockstepEnvs lock(Tabletop(), Task::kPush, 4, 2);
  lock.Place(LockstepPlacement::OneChunk(3));
  auto refused = [&](std::vector<int64_t> chunk, std::vector<int64_t> slot, int64_t rows,
                     const std::string& why) {
    LockstepPlacement p;
    p.chunk = std::move(chunk);
    p.slot = std::move(slot);
    p.chunk_rows = rows;
    try {
      lock.Place(p);
      ADD_FAILURE() << "accepted: " << why;
    } catch (const std::invalid_argument& e) {
      EXPECT_NE(std::string(e.what()).find(why), std::string::npos) << e.what();
    }
    EXPECT_EQ(lock.placed(), 3);  // nothing changed
    EXPECT_EQ(lock.chunk_rows(), 3);
  };
  refused({}, {}, 1, "0 envs, expected 1 to 4");
  refused({0, 0, 0, 0, 0}, {0, 1, 2, 3, 4}, 8, "5 envs, expected 1 to 4");
  refused({0, 0}, {0}, 2, "2 chunks but 1 slots");
  refused({0}, {0}, 0, "chunk_rows must be >= 1");
  refused({0, -1}, {0, 1}, 2, "env 1 placed in chunk -1");
  refused({0, 0}, {0, 2}, 2, "env 1 placed in chunk 0, row 2 (rows are 0 to 1)");
  refused({1, 0, 1}, {1, 0, 1}, 2, "envs 0 and 2 share row 1 of chunk 1");
}

TEST(LockstepEnvs, RefusesActionsOfTheWrongShape) {
  LockstepEnvs lock(Tabletop(), Task::kPush, 3, 2);
  lock.Place(LockstepPlacement::ByRow({1, 2, 5}, 4));  // two chunks of four rows
  lock.ForEach([&](int64_t e) { lock.Load(e, lock.env(e).Reset(1, static_cast<uint64_t>(e))); });
  EXPECT_THROW(lock.Step(), std::logic_error);  // no Act yet
  auto message = [&](const LockstepPolicyFn& policy) -> std::string {
    try {
      lock.Act(policy, 0);
    } catch (const std::runtime_error& e) {
      return e.what();
    }
    return "accepted";
  };
  EXPECT_EQ(message([](const at::Tensor& o, const at::Tensor&, int64_t) {
              return at::zeros({o.size(0), 3});
            }),
            "policy returned actions of shape [4, 3], expected [4, 4]");
  EXPECT_EQ(message([](const at::Tensor&, const at::Tensor&, int64_t) {
              return at::zeros({3, 4});
            }),
            "policy returned actions of shape [3, 4], expected [4, 4]");
  EXPECT_EQ(message([](const at::Tensor&, const at::Tensor&, int64_t) { return at::zeros({16}); }),
            "policy returned actions of shape [16], expected [4, 4]");
  EXPECT_EQ(message([](const at::Tensor&, const at::Tensor&, int64_t) { return at::Tensor(); }),
            "policy returned actions of shape (undefined), expected [4, 4]");
  // Only the second chunk is wrong: the first chunk's actions are dropped too.
  int64_t calls = 0;
  EXPECT_EQ(message([&](const at::Tensor& o, const at::Tensor&, int64_t) {
              return at::zeros({o.size(0), ++calls == 2 ? 5 : 4});
            }),
            "policy returned actions of shape [4, 5], expected [4, 4]");
  EXPECT_EQ(lock.action(0), nullptr);
  EXPECT_THROW(lock.Step(), std::logic_error);
  // Still usable; an action that aliases the observation is copied before the envs write it.
  EXPECT_EQ(lock.Act([](const at::Tensor& o, const at::Tensor&,
                        int64_t) { return o.narrow(1, 0, 4).mul_(0); },
                     0),
            2);
  lock.Step();
  EXPECT_EQ(lock.env(0).steps(), 1);
  EXPECT_EQ(lock.action(2)[0], 0.0f);

  // The same check behind both users.
  rl::EpisodeRunner runner(Tabletop(), Task::kPush, 2, 1);
  rl::EpisodeBatch batch;
  try {
    runner.Run(
        2, 1, 0,
        [](const at::Tensor&, const at::Tensor&, int64_t) {
          return at::zeros({2, 3});
        },
        &batch);
    ADD_FAILURE() << "accepted [2, 3]";
  } catch (const std::runtime_error& e) {
    EXPECT_STREQ(e.what(), "policy returned actions of shape [2, 3], expected [2, 4]");
  }
  FetchRolloutOptions opt;
  opt.policy_chunk = 8;
  FetchRolloutPool pool(Tabletop(), Task::kPush, opt, [](const FetchEnv& env) {
    return std::array<double, 3>{1.3, 0.75, env.height_offset()};
  });
  std::vector<FetchRolloutJob> jobs(2);
  jobs[1].row = 1;
  for (auto& j : jobs) j.object_xy = {1.3, 0.7};
  std::vector<FetchRolloutResult> results;
  EXPECT_THROW(pool.Run(
                   jobs,
                   [](const at::Tensor&, const at::Tensor&) {
                     return at::zeros({2, 4});
                   },
                   &results),
               std::runtime_error);
  pool.Run(
      jobs,
      [](const at::Tensor& o, const at::Tensor&) {
        return at::zeros({o.size(0), 4});
      },
      &results);
  EXPECT_TRUE(results[0].ok && results[1].ok);
}

TEST(FetchRolloutPool, SameResultsForAnyWorkersSlicesWavesAndSplits) {
  auto goal = [](const FetchEnv& env) {
    return std::array<double, 3>{1.35, 0.8, env.height_offset()};
  };
  std::vector<FetchRolloutJob> jobs(11);
  for (size_t i = 0; i < jobs.size(); ++i) {
    jobs[i].puck.mass = 1.0 + 0.5 * static_cast<double>(i % 3);
    jobs[i].puck.radius =
        i == 6 ? -0.01 : 0.02 + 0.002 * static_cast<double>(i % 2);  // row 6 refused
    jobs[i].object_xy = {1.25 + 0.01 * static_cast<double>(i), 0.7};
    jobs[i].row = 4 + static_cast<int64_t>(i) + (i > 7 ? 9 : 0);
  }
  const BatchPolicyFn policy = [](const at::Tensor& o, const at::Tensor& g) {
    return GemmPolicy(o, g, 0);
  };
  auto summary = [](const std::vector<FetchRolloutResult>& rs) {
    std::vector<double> v;
    for (const auto& r : rs) {
      v.push_back(r.ok);
      v.push_back(r.diverged);
      v.insert(v.end(), r.object_policy_end.begin(), r.object_policy_end.end());
      v.insert(v.end(), r.object_end.begin(), r.object_end.end());
      v.push_back(static_cast<double>(r.settle_steps));
      v.insert(v.end(), r.final_obs.obs.begin(), r.final_obs.obs.end());
    }
    return v;
  };
  auto run = [&](int64_t workers, int64_t envs_per_worker, int64_t slices, size_t split) {
    FetchRolloutOptions opt;
    opt.workers = workers;
    opt.envs_per_worker = envs_per_worker;
    opt.slices_per_worker = slices;
    opt.policy_steps = 15;
    opt.settle_steps = 5;
    opt.policy_chunk = 8;
    FetchRolloutPool pool(Tabletop(), Task::kPush, opt, goal);
    std::vector<FetchRolloutResult> all, part;
    const std::vector<FetchRolloutJob> a(jobs.begin(), jobs.begin() + split),
        b(jobs.begin() + split, jobs.end());
    pool.Run(a, policy, &part);
    all = part;
    pool.Run(b, policy, &part);
    all.insert(all.end(), part.begin(), part.end());
    EXPECT_FALSE(all[6].ok);
    return summary(all);
  };
  const std::vector<double> expected = run(1, 16, 1, 11);
  EXPECT_EQ(run(3, 1, 1, 11), expected) << "waves of three";
  EXPECT_EQ(run(2, 2, 5, 11), expected) << "five slices per worker";
  EXPECT_EQ(run(2, 8, 2, 5), expected) << "two calls";
  EXPECT_EQ(run(4, 1, 3, 1), expected) << "two calls, waves of four";
}

}  // namespace
}  // namespace ivpost::envs::fetch
