// The HER training spec (`ivpost her train SPEC`, experiments/her_*.yaml),
// parsed with the same machinery and error format as experiment specs
// (`<file>:<line>: <key.path>: <problem>`, `base:`, `--set`). docs/her.md lists
// every key; defaults are TianhongDai's (rl/her_config.h).
#pragma once

#include <string>
#include <vector>

#include "ivpost/experiment/spec.h"
#include "ivpost/rl/her_config.h"

namespace ivpost::experiment {

/// Throws SpecError naming the file, line, key path and what was expected.
rl::HerConfig LoadHerSpec(const std::string& path, const std::vector<std::string>& overrides = {});
rl::HerConfig ParseHerSpec(const std::string& yaml_text, const std::string& path,
                           const std::vector<std::string>& overrides = {});

}  // namespace ivpost::experiment
