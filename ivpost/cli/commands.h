// The ivpost subcommands. Each parses its own arguments and calls the library;
// each returns the process exit code and prints one clear line on bad input.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace ivpost::cli {

using Args = std::vector<std::string>;

/// "1,2,4" -> {1, 2, 4} (the benchmarks' list options); std::invalid_argument on junk.
std::vector<int64_t> ParseIntList(const std::string& text);

int Run(const Args& args);
int Validate(const Args& args);
int Sample(const Args& args);
int LogProb(const Args& args);
int Simulate(const Args& args);
int Bench(const Args& args);
int Report(const Args& args);
int Her(const Args& args);        ///< her train SPEC [--set ...] [--fresh]
int PolicyCmd(const Args& args);  ///< policy eval POLICY --task T ...

/// Part of `ivpost bench apt`: RSS after each round of a sequential run (theta
/// dim 4, context dim 1) and the peak; prints, returns 0.
int BenchAptMemory(int64_t rounds = 10, int64_t simulations = 300, int64_t max_epochs = 30);

/// `ivpost bench pour [...]` (cli/bench_pour.cc): Kitchen2D pour cost, fast vs
/// literal path, and their x on a fixed set of feasible pours. args exclude "pour".
int BenchPour(const Args& args);

/// `ivpost bench her [...]` (cli/bench_her.cc): DDPG update cost, Fetch env steps/s.
int BenchHer(const Args& args);

/// `ivpost bench rollout [...]` (cli/bench_rollout.cc): FetchBox env steps/s, raw physics vs full rollouts.
int BenchRollout(const Args& args);

}  // namespace ivpost::cli
