// Fuzzes the spec loaders the way `ivpost validate SPEC --set k=v ...` runs
// them (ivpost/cli/main.cc): the input is a spec file, optionally followed by
// `--set` overrides, and goes through DetectSpecKind and then LoadSpec,
// LoadHerSpec or LoadTaskSelectionSpec with those overrides.
//
// Input format: the text up to a line that reads exactly `#--set` is the
// YAML file (a YAML comment, so any seed stays a valid spec); every line after
// it is one `key.path=value` override. The file is written to a scratch
// folder, so a relative `base:` finds nothing there (absolute ones are read,
// within the 1 MiB limit of docs/specs.md).
//
// Promise (spec.h, SpecError): success, or one line "<file>:<line>: <key>:
// <problem>"; so every error is one line and starts with the file: the
// spec's absolute scratch path, an absolute base file's, or "--set k=v" for
// a value that came from an override (spec_tree.h, Origin).
#include <string>
#include <string_view>
#include <vector>

#include "fuzz/fuzz_support.h"
#include "ivpost/experiment/her_spec.h"
#include "ivpost/experiment/spec.h"
#include "ivpost/experiment/task_selection.h"

namespace {

constexpr std::string_view kSetMarker = "#--set";

/// Splits the input into the YAML text and the override lines.
void SplitInput(std::string_view input, std::string* yaml, std::vector<std::string>* overrides) {
  size_t pos = 0;
  while (pos <= input.size()) {
    size_t end = input.find('\n', pos);
    if (end == std::string_view::npos) end = input.size();
    std::string_view line = input.substr(pos, end - pos);
    if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
    if (line == kSetMarker) {
      *yaml = std::string(input.substr(0, pos));
      std::string_view rest = end < input.size() ? input.substr(end + 1) : std::string_view();
      while (!rest.empty()) {
        const size_t nl = rest.find('\n');
        overrides->emplace_back(rest.substr(0, nl));
        if (nl == std::string_view::npos) break;
        rest.remove_prefix(nl + 1);
      }
      return;
    }
    pos = end + 1;
  }
  *yaml = std::string(input);
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  std::string yaml;
  std::vector<std::string> overrides;
  SplitInput(std::string_view(reinterpret_cast<const char*>(data), size), &yaml, &overrides);
  const std::string path = ivpost::fuzz::Scratch().Write("spec.yaml", yaml);

  namespace ex = ivpost::experiment;
  ivpost::fuzz::ExpectCleanOutcome({/*one_line=*/true, /*prefixes=*/{"/", "--set "}}, [&] {
    switch (ex::DetectSpecKind(path)) {
      case ex::SpecKind::kTaskSelection:
        (void)ex::LoadTaskSelectionSpec(path, overrides);
        break;
      case ex::SpecKind::kHerTraining:
        (void)ex::LoadHerSpec(path, overrides);
        break;
      case ex::SpecKind::kExperiment: {
        const ex::ExperimentSpec spec = ex::LoadSpec(path, overrides);
        (void)ex::SpecHash(spec);
        break;
      }
    }
  });
  return 0;
}
