// The ivpost subcommands. Each parses its own arguments and calls the library;
// each returns the process exit code and prints one clear line on bad input.
#pragma once

#include <string>
#include <vector>

namespace ivpost::cli {

using Args = std::vector<std::string>;

int Run(const Args& args);
int Validate(const Args& args);
int Sample(const Args& args);
int LogProb(const Args& args);
int Simulate(const Args& args);
int Bench(const Args& args);
int Report(const Args& args);

}  // namespace ivpost::cli
