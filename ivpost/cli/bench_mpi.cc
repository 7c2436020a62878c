// `ivpost bench mpi` (docs/distributed.md): simulations/s at 1 rank and at K
// ranks in one job, for Kitchen2D pours and FetchBox rollouts with one env
// worker per rank, the messages rank 0 sends and receives per round, the cost
// of one chunk's round trip, and from those a projection of the round time of
// the paper's runs at 16, 64 and 256 ranks.
//
//   mpirun --allow-run-as-root --oversubscribe -np 2 build/bin/ivpost bench mpi
//
// The measurements run in the same job on the same theta (prior draws): 1 rank
// is a DistributedSimulator with active_ranks = 1 (rank 0's own simulator, one
// call for the whole batch, as `ivpost run` in one process), then the same
// simulator over the K-rank run's chunks one after another (the chunking's own
// effect), then K ranks, chunks handed out to every rank; they repeat in turn,
// and the medians and each repeat's ratios are printed. Ranks 1..K-1 serve as
// in `ivpost run` (cli/main.cc). Figures are printed, never asserted.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <spdlog/spdlog.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "ivpost/cli/commands.h"
#include "ivpost/dist/comm.h"
#include "ivpost/experiment/distributed.h"
#include "ivpost/experiment/spec.h"
#include "ivpost/inference/distributed_simulator.h"
#include "ivpost/io/json.h"
#include "ivpost/io/log.h"
#include "ivpost/util/random.h"
#include "ivpost/util/timer.h"

namespace ivpost::cli {
namespace {

namespace fs = std::filesystem;
using util::Clock;
using util::SecondsSince;

struct MpiBenchConfig {
  int64_t rows = 0;  // 0: the target's default
  int64_t repeats = 3;
  int64_t chunk_rows = 0;  // 0: DistributedSimulator's default, factoring (ChunkStarts)
  int64_t pings = 30;
  uint64_t seed = 1;
  std::vector<std::string> what{"kitchen2d", "fetchbox"};
  std::string policy;
  bool json = false;
};

struct Target {
  std::string what, spec, label;
  int64_t default_rows;
};

// The paper's specs. Default rows: a 1-rank batch of ~30 s (Kitchen2D) or ~5 s (FetchBox)
// of one core.
const std::vector<Target>& Targets() {
  static const std::vector<Target> targets = {
      {"kitchen2d", "experiments/kitchen2d_pour.yaml", "Kitchen2D pours", 24},
      {"fetchbox", "experiments/fetchbox_push.yaml", "FetchBox push rollouts", 128},
      {"fetchbox_pickplace", "experiments/fetchbox_pickplace.yaml",
       "FetchBox pick-and-place rollouts", 128}};
  return targets;
}

// A repository file from the working directory or from the executable
// (build/bin/ivpost -> ../../experiments).
std::string FindRepositoryFile(const std::string& relative) {
  std::vector<std::string> candidates{relative};
  char exe[4096];
  const ssize_t len = readlink("/proc/self/exe", exe, sizeof(exe) - 1);
  if (len > 0) {
    std::string dir(exe, static_cast<size_t>(len));
    dir = dir.substr(0, dir.find_last_of('/'));
    candidates.push_back(dir + "/../" + relative);
    candidates.push_back(dir + "/../../" + relative);
  }
  for (const auto& c : candidates) {
    if (std::ifstream(c).good()) return c;
  }
  throw std::runtime_error(relative + " not found (run from the repository root)");
}

double Median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const size_t n = v.size();
  return n % 2 == 1 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

double Mean(const std::vector<double>& v) {
  double s = 0;
  for (double x : v) s += x;
  return v.empty() ? 0 : s / static_cast<double>(v.size());
}

double Std(const std::vector<double>& v) {
  if (v.size() < 2) return 0;
  const double m = Mean(v);
  double s = 0;
  for (double x : v) s += (x - m) * (x - m);
  return std::sqrt(s / static_cast<double>(v.size() - 1));
}

double Max(const std::vector<double>& v) {
  return v.empty() ? 0 : *std::max_element(v.begin(), v.end());
}

// Each value with `format`, space-separated: "2.09x 1.95x" (ratios, "%.2fx"),
// "1.23 1.25" (seconds of each repeat, "%.2f").
std::string Joined(const std::vector<double>& v, const char* format) {
  std::string s;
  char buf[32];
  for (double x : v) {
    std::snprintf(buf, sizeof(buf), format, x);
    s += (s.empty() ? "" : " ") + std::string(buf);
  }
  return s;
}

// A simulator of `spec` as `ivpost run` makes it, with `active_ranks` ranks
// taking part and `chunk_rows` rows per chunk.
std::unique_ptr<inference::Simulator> MakeSimulator(const experiment::ExperimentSpec& spec,
                                                    const std::string& spec_dir, int active_ranks,
                                                    int64_t chunk_rows) {
  const inference::DistributedOptions saved = experiment::GetDistributedOptions();
  inference::DistributedOptions options = saved;
  options.active_ranks = active_ranks;
  options.chunk_rows = chunk_rows;
  experiment::SetDistributedOptions(options);
  auto sim =
      experiment::MakeRankedSimulator(spec, static_cast<int64_t>(spec.parameters.size()), spec_dir);
  experiment::SetDistributedOptions(saved);
  return sim;
}

// Row i of stream `seed`, uniform over the spec's prior box.
at::Tensor PriorDraws(const experiment::ExperimentSpec& spec, int64_t rows, uint64_t seed) {
  const int64_t d = static_cast<int64_t>(spec.parameters.size());
  at::Tensor theta = at::empty({rows, d}, at::kFloat);
  float* p = theta.data_ptr<float>();
  for (int64_t i = 0; i < rows; ++i) {
    for (int64_t j = 0; j < d; ++j) {
      const auto& ps = spec.parameters[static_cast<size_t>(j)];
      p[i * d + j] = static_cast<float>(
          ps.low +
          (ps.high - ps.low) * util::CounterUniform(seed, static_cast<uint64_t>(i * d + j)));
    }
  }
  return theta;
}

// The rows of each chunk of a ChunkStarts plan.
std::vector<int64_t> ChunkRows(const std::vector<int64_t>& starts) {
  std::vector<int64_t> rows;
  for (size_t i = 0; i + 1 < starts.size(); ++i) rows.push_back(starts[i + 1] - starts[i]);
  return rows;
}

// "32, 32, 16, ..., 1": the rows of each chunk, in the order they are handed out.
std::string JoinedRows(const std::vector<int64_t>& starts) {
  std::string out;
  for (int64_t r : ChunkRows(starts)) out += (out.empty() ? "" : ", ") + std::to_string(r);
  return out;
}

struct Measured {
  Target target;
  int64_t rows = 0, dim = 0, ranks = 1, rounds = 0, simulations = 0;
  std::vector<double> one_s, all_s;  // wall s per batch, per repeat
  std::vector<double> chunked_s;     // 1 rank, the K-rank run's chunks one after another
  std::vector<int64_t> starts;       // the K-rank run's chunks (ChunkStarts)
  std::vector<double> row_s;         // the profile: wall s of each row alone
  // K ranks, medians over the repeats (rank 0's view).
  double chunks = 0, remote_chunks = 0;
  double bytes_sent = 0, bytes_received = 0, messages_sent = 0, messages_received = 0;
  double dispatch_s = 0;
  bool identical = true;
};

Measured Measure(const Target& target, const MpiBenchConfig& cfg) {
  Measured m;
  m.target = target;
  const std::string path = FindRepositoryFile(target.spec);
  std::vector<std::string> overrides{"simulator.workers=1"};
  if (!cfg.policy.empty() && target.what != "kitchen2d") {
    overrides.push_back("simulator.policy=" + fs::absolute(cfg.policy).string());
  }
  const experiment::ExperimentSpec spec = experiment::LoadSpec(path, overrides);
  at::set_num_threads(static_cast<int>(spec.threads));  // as `ivpost run` (experiment/run.cc)
  const std::string spec_dir = fs::absolute(fs::path(path)).parent_path().string();
  m.rows = cfg.rows > 0 ? cfg.rows : target.default_rows;
  m.dim = static_cast<int64_t>(spec.parameters.size());
  m.ranks = dist::Size();
  m.rounds = spec.inference.rounds;
  m.simulations = spec.inference.simulations_per_round;
  const at::Tensor theta = PriorDraws(spec, m.rows, cfg.seed);

  auto one = MakeSimulator(spec, spec_dir, 1, cfg.chunk_rows);
  auto all = MakeSimulator(spec, spec_dir, 0, cfg.chunk_rows);
  auto* dist_all = dynamic_cast<inference::DistributedSimulator*>(all.get());
  inference::BatchInfo info;
  info.seed = spec.seed;

  // The profile, one row per call on rank 0 (also the 1-rank warm-up: a
  // TorchScript policy is optimised during its first calls).
  for (int64_t i = 0; i < m.rows; ++i) {
    info.first_row = i;
    const auto t0 = Clock::now();
    one->simulate(theta.slice(0, i, i + 1), info);
    m.row_s.push_back(SecondsSince(t0));
  }
  info.first_row = 0;
  if (dist_all != nullptr) {
    // Warm-up of the serving ranks: the recipe, their simulator, their first calls.
    all->simulate(theta.slice(0, 0, std::min<int64_t>(m.rows, 2 * m.ranks)), info);
  }

  // The K-rank run's chunks (DistributedSimulator's rule), for the 1-rank
  // pass over the same chunks: it tells the ranks' share of the speed-up from
  // the chunking's (a FetchBox call of 8 rows is not 1/16 of one of 128).
  m.starts = inference::ChunkStarts(m.rows, static_cast<int>(m.ranks), cfg.chunk_rows);
  std::vector<double> chunks, remote, bytes_s, bytes_r, msg_s, msg_r, dispatch;
  for (int64_t r = 0; r < cfg.repeats; ++r) {
    auto t0 = Clock::now();
    const at::Tensor x1 = one->simulate(theta, info);
    m.one_s.push_back(SecondsSince(t0));
    if (dist_all == nullptr) continue;
    t0 = Clock::now();
    at::Tensor xc = at::empty_like(x1);
    for (size_t i = 0; i + 1 < m.starts.size(); ++i) {
      const int64_t a = m.starts[i], b = m.starts[i + 1];
      inference::BatchInfo ci = info;
      ci.first_row = a;
      xc.slice(0, a, b).copy_(one->simulate(theta.slice(0, a, b), ci));
    }
    m.chunked_s.push_back(SecondsSince(t0));
    m.identical = m.identical && at::equal(x1, xc);
    const dist::Traffic before = dist::CountedTraffic();
    t0 = Clock::now();
    const at::Tensor xk = all->simulate(theta, info);
    m.all_s.push_back(SecondsSince(t0));
    const dist::Traffic after = dist::CountedTraffic();
    const inference::DistributedRoundStats& s = dist_all->last_stats();
    chunks.push_back(static_cast<double>(s.chunks));
    remote.push_back(static_cast<double>(s.remote_chunks));
    bytes_s.push_back(static_cast<double>(s.bytes_sent));
    bytes_r.push_back(static_cast<double>(s.bytes_received));
    msg_s.push_back(static_cast<double>(after.messages_sent - before.messages_sent));
    msg_r.push_back(static_cast<double>(after.messages_received - before.messages_received));
    dispatch.push_back(s.dispatch_seconds);
    m.identical = m.identical && at::equal(x1, xk);
  }
  m.chunks = Median(chunks);
  m.remote_chunks = Median(remote);
  m.bytes_sent = Median(bytes_s);
  m.bytes_received = Median(bytes_r);
  m.messages_sent = Median(msg_s);
  m.messages_received = Median(msg_r);
  m.dispatch_s = Median(dispatch);
  return m;
}

// One chunk's round trip between rank 0 and the serving ranks, on a simulator
// that costs microseconds (linear_gaussian): K chunks of `rows` rows, one per
// rank; a sample counts when rank 0's local thread took exactly one.
struct PingResult {
  int64_t rows = 0, bytes = 0, samples = 0;
  double round_trip_s = 0, max_s = 0, dispatch_per_chunk_s = 0;
};

PingResult Ping(int64_t rows, const MpiBenchConfig& cfg) {
  PingResult p;
  p.rows = rows;
  const int k = dist::Size();
  const std::string path = FindRepositoryFile("experiments/linear_gaussian.yaml");
  const experiment::ExperimentSpec spec = experiment::LoadSpec(path);
  const std::string spec_dir = fs::absolute(fs::path(path)).parent_path().string();
  auto sim = MakeSimulator(spec, spec_dir, 0, rows);
  auto* d = dynamic_cast<inference::DistributedSimulator*>(sim.get());
  if (d == nullptr) return p;
  const at::Tensor theta = PriorDraws(spec, rows * k, cfg.seed);
  inference::BatchInfo info;
  info.seed = spec.seed;
  sim->simulate(theta, info);  // warm-up: the recipe and the serving ranks' simulator
  std::vector<double> trips, dispatch;
  for (int64_t i = 0; i < cfg.pings; ++i) {
    const auto t0 = Clock::now();
    sim->simulate(theta, info);
    const double s = SecondsSince(t0);
    const auto& st = d->last_stats();
    if (st.local_rows != rows) continue;
    trips.push_back(s);
    dispatch.push_back(st.dispatch_seconds / (k - 1));
    p.bytes = (st.bytes_sent + st.bytes_received) / (k - 1);
  }
  p.samples = static_cast<int64_t>(trips.size());
  p.round_trip_s = Median(trips);
  p.max_s = Max(trips);
  p.dispatch_per_chunk_s = Median(dispatch);
  return p;
}

// A Kitchen2D row that took longer ran the pour (its start pose and sweep were feasible), s.
constexpr double kRanThePour = 0.01;

// The projection (docs/distributed.md, "Projection"): a round of B rows over K
// ranks in DistributedSimulator's chunks (ChunkStarts: factoring by default).
struct Scenario {
  std::string name;
  int64_t batch = 0, rounds = 0;
  double mu = 0;       // s of compute per row (the profile: rows alone, one worker)
  double slowest = 0;  // s of the slowest row measured
};

struct Projected {
  int64_t ranks = 0, chunks = 0;
  int64_t largest_chunk = 0, tail_chunk = 0;  // rows: the first stage's, the last K's
  double work_s = 0, dispenser_s = 0, largest_chunk_s = 0, tail_chunk_s = 0;
  double low_s = 0, high_s = 0, one_rank_s = 0;
  bool dispenser_bound = false;
};

Projected Project(const Scenario& sc, int64_t k, int64_t chunk_rows, double message_s,
                  double service_s) {
  Projected p;
  p.ranks = k;
  const int64_t b = sc.batch;
  const std::vector<int64_t> rows =
      ChunkRows(inference::ChunkStarts(b, static_cast<int>(k), chunk_rows));
  p.chunks = static_cast<int64_t>(rows.size());
  int64_t smallest = rows.empty() ? 0 : rows.front();
  for (size_t i = 0; i < rows.size(); ++i) {
    p.largest_chunk = std::max(p.largest_chunk, rows[i]);
    smallest = std::min(smallest, rows[i]);
    if (i + static_cast<size_t>(k) >= rows.size()) p.tail_chunk = std::max(p.tail_chunk, rows[i]);
  }
  const double n = static_cast<double>(p.chunks);
  // Every rank takes a chunk when it is done with one: B rows of compute and
  // one round trip per chunk, shared by K ranks.
  p.work_s = (static_cast<double>(b) * sc.mu + n * message_s) / static_cast<double>(k);
  // Rank 0 serves one chunk at a time: it hands out at most 1 / s chunks per
  // second, and K - 1 ranks on the smallest chunks ask for (K - 1) / (chunk
  // compute + L).
  p.dispenser_s = n * service_s;
  p.dispenser_bound =
      static_cast<double>(k - 1) * service_s > static_cast<double>(smallest) * sc.mu + message_s;
  // A chunk is not split: the round lasts at least its largest chunk (with the
  // slowest row measured in it). The chunks handed out last decide how long
  // the round goes on after the work runs out: with rows of about their mean
  // cost the early, large chunks end together, and one of the last K chunks,
  // holding the slowest row, is still running at worst.
  p.largest_chunk_s = static_cast<double>(p.largest_chunk - 1) * sc.mu + sc.slowest;
  p.tail_chunk_s = static_cast<double>(p.tail_chunk - 1) * sc.mu + sc.slowest;
  const double balanced = std::max(p.work_s, p.dispenser_s);
  p.low_s = std::max(balanced, p.largest_chunk_s);
  p.high_s = std::max(p.low_s, balanced + p.tail_chunk_s);
  p.one_rank_s = static_cast<double>(b) * sc.mu;
  return p;
}

// At 16..256 ranks the paper's rounds go in chunks of 1-4 rows: the cost of a
// row alone (the profile) is the figure that carries over.
std::vector<Scenario> Scenarios(const Measured& m) {
  std::vector<Scenario> out;
  out.push_back(
      {m.target.what + " (prior draws)", m.simulations, m.rounds, Mean(m.row_s), Max(m.row_s)});
  if (m.target.what == "kitchen2d") {
    // Later rounds propose mostly feasible pours: the profile's rows that ran
    // the pour (an infeasible one returns in ~0.1 ms; x alone cannot tell, a
    // pour that spills everything also gives x = -1 in float).
    std::vector<double> feasible;
    for (double s : m.row_s) {
      if (s > kRanThePour) feasible.push_back(s);
    }
    if (!feasible.empty()) {
      out.push_back({"kitchen2d (feasible pours only)", m.simulations, m.rounds, Mean(feasible),
                     Max(feasible)});
    }
  }
  return out;
}

int BenchMpi(const MpiBenchConfig& cfg) {
  const int k = dist::Size();
  std::vector<Target> targets;
  for (const std::string& w : cfg.what) {
    bool found = false;
    for (const Target& t : Targets()) {
      if (t.what == w) {
        targets.push_back(t);
        found = true;
      }
    }
    if (!found) {
      throw UsageError("--what: unknown '" + w + "' (kitchen2d, fetchbox, fetchbox_pickplace)");
    }
  }
  const bool text = !cfg.json;
  // The simulators log a line per call; the profile makes hundreds.
  const auto logger = io::Logger();
  const auto level = logger->level();
  logger->set_level(spdlog::level::warn);
  struct Restore {
    std::shared_ptr<spdlog::logger> logger;
    spdlog::level::level_enum level;
    ~Restore() { logger->set_level(level); }
  } restore{logger, level};
  if (text) {
    std::printf("ivpost bench mpi: %d rank(s), one env worker per rank, %u hardware threads\n", k,
                std::thread::hardware_concurrency());
    if (k == 1) {
      std::printf(
          "  one process: measuring 1 rank only (start it with mpirun -np K for K ranks)\n");
    }
    std::fflush(stdout);
  }

  // The message cost first: it needs only microseconds of simulation.
  std::vector<PingResult> pings;
  if (k > 1) {
    for (int64_t rows : {int64_t{1}, int64_t{64}, int64_t{4096}}) pings.push_back(Ping(rows, cfg));
    if (text) {
      std::printf(
          "  chunk round trip rank 0 -> rank r -> rank 0, linear_gaussian (us of compute):\n");
      for (const PingResult& p : pings) {
        std::printf(
            "    %5lld rows (%7lld bytes both ways): median %.3f ms, max %.3f ms over %lld; rank "
            "0 busy %.3f ms per chunk\n",
            static_cast<long long>(p.rows), static_cast<long long>(p.bytes), 1e3 * p.round_trip_s,
            1e3 * p.max_s, static_cast<long long>(p.samples), 1e3 * p.dispatch_per_chunk_s);
      }
      std::fflush(stdout);
    }
  }
  const double message_s = pings.empty() ? 0.0 : pings.front().round_trip_s;

  io::Json out;
  out["ranks"] = k;
  out["hardware_threads"] = std::thread::hardware_concurrency();
  io::Json jpings = io::Json::array();
  for (const PingResult& p : pings) {
    jpings.push_back({{"rows", p.rows},
                      {"bytes", p.bytes},
                      {"samples", p.samples},
                      {"round_trip_s", p.round_trip_s},
                      {"max_s", p.max_s},
                      {"rank0_busy_per_chunk_s", p.dispatch_per_chunk_s}});
  }
  out["round_trip"] = jpings;
  io::Json jtargets = io::Json::array(), jproj = io::Json::array();

  for (const Target& t : targets) {
    if (text) {
      std::printf("\n%s (%s), %lld prior draws, %lld repeats:\n", t.label.c_str(), t.spec.c_str(),
                  static_cast<long long>(cfg.rows > 0 ? cfg.rows : t.default_rows),
                  static_cast<long long>(cfg.repeats));
      std::fflush(stdout);
    }
    const Measured m = Measure(t, cfg);
    const double one = Median(m.one_s), all = Median(m.all_s), chunked = Median(m.chunked_s);
    // Each repeat's pair (they ran one after the other, under the same load).
    std::vector<double> pair_one, pair_chunked;
    for (size_t i = 0; i < m.all_s.size(); ++i) {
      pair_one.push_back(m.one_s[i] / m.all_s[i]);
      pair_chunked.push_back(m.chunked_s[i] / m.all_s[i]);
    }
    const double rows = static_cast<double>(m.rows);
    double service_s = m.remote_chunks > 0 ? m.dispatch_s / m.remote_chunks : 0.0;
    if (service_s == 0 && !pings.empty()) service_s = pings.front().dispatch_per_chunk_s;
    int64_t feasible = 0;
    for (double s : m.row_s) feasible += s > kRanThePour ? 1 : 0;
    if (text) {
      std::printf("  per row alone (rank 0, %lld calls): mean %.4f s, sd %.4f, max %.4f",
                  static_cast<long long>(m.rows), Mean(m.row_s), Std(m.row_s), Max(m.row_s));
      if (t.what == "kitchen2d") {
        std::printf("; %lld of %lld ran the pour (> 10 ms)", static_cast<long long>(feasible),
                    static_cast<long long>(m.rows));
      }
      std::printf("\n  1 rank:  %.2f s per batch (median of %s), %.2f simulations/s\n", one,
                  Joined(m.one_s, "%.2f").c_str(), rows / one);
      if (k > 1) {
        std::printf("  %d ranks: %.2f s per batch (median of %s), %.2f simulations/s\n", k, all,
                    Joined(m.all_s, "%.2f").c_str(), rows / all);
        std::printf(
            "  1 rank, the same chunks one after another: %.2f s per batch (median of "
            "%s), %.2f simulations/s\n",
            chunked, Joined(m.chunked_s, "%.2f").c_str(), rows / chunked);
        std::printf(
            "  ratio %d ranks / 1 rank: %.2fx against one call, %.2fx against the same chunks "
            "(medians; each repeat's pair: %s and %s; target >= 1.8x at 2 ranks); x identical: "
            "%s\n",
            k, one / all, chunked / all, Joined(pair_one, "%.2fx").c_str(),
            Joined(pair_chunked, "%.2fx").c_str(), m.identical ? "yes" : "NO");
        std::printf(
            "  per round, rank 0: %.0f chunks of %s rows (%.0f to other ranks), sent %.0f "
            "messages / %.0f bytes, received %.0f / %.0f; busy with messages %.3f ms (%.3f ms per "
            "remote chunk)\n",
            m.chunks, JoinedRows(m.starts).c_str(), m.remote_chunks, m.messages_sent, m.bytes_sent,
            m.messages_received, m.bytes_received, 1e3 * m.dispatch_s, 1e3 * service_s);
      }
      std::fflush(stdout);
    }
    io::Json jt = {{"what", t.what},
                   {"spec", t.spec},
                   {"rows", m.rows},
                   {"repeats", cfg.repeats},
                   {"one_rank_s", m.one_s},
                   {"k_ranks_s", m.all_s},
                   {"one_rank_sims_per_s", rows / one},
                   {"one_rank_chunked_s", m.chunked_s},
                   {"chunk_rows", ChunkRows(m.starts)},
                   {"row_mean_s", Mean(m.row_s)},
                   {"row_sd_s", Std(m.row_s)},
                   {"row_max_s", Max(m.row_s)}};
    if (k > 1) {
      jt["k_ranks_sims_per_s"] = rows / all;
      jt["ratio"] = one / all;
      jt["ratio_same_chunks"] = chunked / all;
      jt["identical"] = m.identical;
      jt["chunks"] = m.chunks;
      jt["remote_chunks"] = m.remote_chunks;
      jt["messages_sent"] = m.messages_sent;
      jt["bytes_sent"] = m.bytes_sent;
      jt["messages_received"] = m.messages_received;
      jt["bytes_received"] = m.bytes_received;
      jt["dispatch_s"] = m.dispatch_s;
      jt["rank0_busy_per_chunk_s"] = service_s;
    }
    jtargets.push_back(jt);

    // The model checked against this job's own K (B = the bench's rows), then the paper's runs.
    for (const Scenario& sc0 : Scenarios(m)) {
      if (text) {
        std::printf(
            "  projection, %s: mu %.4f s per row, slowest row %.3f s, L %.3f ms, s %.3f ms per "
            "chunk\n",
            sc0.name.c_str(), sc0.mu, sc0.slowest, 1e3 * message_s, 1e3 * service_s);
        if (k == 1) std::printf("    (one process: L and s not measured, taken as 0)\n");
      }
      if (k > 1 && sc0.name.find("prior") != std::string::npos) {
        Scenario here = sc0;
        here.batch = m.rows;
        const Projected p = Project(here, k, cfg.chunk_rows, message_s, service_s);
        if (text) {
          std::printf(
              "    the model at this job's %d ranks, B = %lld: %.2f..%.2f s per batch (measured "
              "%.2f)\n",
              k, static_cast<long long>(m.rows), p.low_s, p.high_s, all);
        }
      }
      if (text) {
        std::printf("    B = %lld, %lld rounds (1 rank: %.1f s per round)\n",
                    static_cast<long long>(sc0.batch), static_cast<long long>(sc0.rounds),
                    static_cast<double>(sc0.batch) * sc0.mu);
        std::printf("    %6s %7s %11s %9s %9s %10s %8s %-17s %-15s %-15s\n", "ranks", "chunks",
                    "rows", "work s", "rank0 s", "largest s", "tail s", "round s", "speed-up",
                    "all rounds s");
      }
      for (int64_t kk : {int64_t{16}, int64_t{64}, int64_t{256}}) {
        const Projected p = Project(sc0, kk, cfg.chunk_rows, message_s, service_s);
        if (text) {
          char round[48], speed[48], total[48], rows[48];
          std::snprintf(rows, sizeof(rows), "%lld..%lld", static_cast<long long>(p.largest_chunk),
                        static_cast<long long>(p.tail_chunk));
          std::snprintf(round, sizeof(round), "%.2f..%.2f", p.low_s, p.high_s);
          std::snprintf(speed, sizeof(speed), "%.1f..%.1fx", p.one_rank_s / p.high_s,
                        p.one_rank_s / p.low_s);
          std::snprintf(total, sizeof(total), "%.0f..%.0f", p.low_s * double(sc0.rounds),
                        p.high_s * double(sc0.rounds));
          std::printf("    %6lld %7lld %11s %9.2f %9.3f %10.2f %8.2f %-17s %-15s %s%s\n",
                      static_cast<long long>(kk), static_cast<long long>(p.chunks), rows, p.work_s,
                      p.dispenser_s, p.largest_chunk_s, p.tail_chunk_s, round, speed, total,
                      p.dispenser_bound ? " dispenser-bound" : "");
        }
        jproj.push_back({{"scenario", sc0.name},
                         {"batch", sc0.batch},
                         {"rounds", sc0.rounds},
                         {"row_s", sc0.mu},
                         {"slowest_row_s", sc0.slowest},
                         {"message_s", message_s},
                         {"rank0_per_chunk_s", service_s},
                         {"ranks", kk},
                         {"chunks", p.chunks},
                         {"largest_chunk_rows", p.largest_chunk},
                         {"tail_chunk_rows", p.tail_chunk},
                         {"work_s", p.work_s},
                         {"dispenser_s", p.dispenser_s},
                         {"largest_chunk_s", p.largest_chunk_s},
                         {"tail_chunk_s", p.tail_chunk_s},
                         {"round_low_s", p.low_s},
                         {"round_high_s", p.high_s},
                         {"one_rank_round_s", p.one_rank_s},
                         {"dispenser_bound", p.dispenser_bound}});
      }
      if (text) std::fflush(stdout);
    }
  }
  if (text) {
    std::printf(
        "\n  model (docs/distributed.md): n chunks (rows: the largest, c1, .. the largest of the "
        "last K, ct),\n"
        "  W = (B mu + n L) / K, D = n s, S1 = (c1 - 1) mu + slowest row, St = (ct - 1) mu + "
        "slowest row;\n"
        "  round between max(W, D, S1) and max(W, D) + St; 1 rank: B mu\n"
        "  (mu: s per row alone, L: chunk round trip, s: rank 0's s per chunk).\n"
        "  A projection from this machine's figures, not a measurement.\n");
  } else {
    out["targets"] = jtargets;
    out["projection"] = jproj;
    std::cout << io::JsonLine(out) << "\n";
  }
  return 0;
}

}  // namespace

void AddBenchMpi(CLI::App* bench, Action* action) {
  auto o = std::make_shared<MpiBenchConfig>();
  CLI::App* cmd = bench->add_subcommand(
      "mpi", "simulations/s at 1 and K MPI ranks, message cost, projection (docs/distributed.md)");
  cmd->add_option("--rows", o->rows, "prior draws per batch (default: kitchen2d 24, fetchbox 128)")
      ->check(AtLeast(1));
  cmd->add_option("--repeats", o->repeats,
                  "measurements of each kind per target, one after the other")
      ->check(AtLeast(1))
      ->capture_default_str();
  cmd->add_option("--chunk-rows", o->chunk_rows, "rows per chunk (0: factoring)")
      ->check(AtLeast(0))
      ->capture_default_str();
  cmd->add_option("--pings", o->pings, "round trips timed per message size")
      ->check(AtLeast(1))
      ->capture_default_str();
  cmd->add_option("--seed", o->seed, "prior draw stream")->capture_default_str();
  cmd->add_option("--what", o->what, "kitchen2d, fetchbox, fetchbox_pickplace")
      ->delimiter(',')
      ->capture_default_str();
  cmd->add_option("--policy", o->policy, "FetchBox policy instead of the spec's")
      ->type_name("P.pt");
  cmd->add_flag("--json", o->json, "one JSON line instead of the tables");
  cmd->callback([o, action] { *action = [o] { return BenchMpi(*o); }; });
}

}  // namespace ivpost::cli
