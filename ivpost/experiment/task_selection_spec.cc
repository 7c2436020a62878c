// The task-selection spec (task_selection.h): its schema on the located YAML tree.
#include <filesystem>

#include "ivpost/experiment/spec_tree.h"
#include "ivpost/experiment/spec_values.h"
#include "ivpost/experiment/task_selection.h"

namespace ivpost::experiment {
namespace {

using namespace spec_detail;  // NOLINT: the tree and its getters, file-local
namespace fs = std::filesystem;

/// The task-selection spec (experiment/task_selection.h).
TaskSelectionSpec ValidateTaskSelection(const Doc& root, const std::string& path) {
  if (!root.IsMap() || root.items.empty())
    Fail({path, 1}, "", "the spec is empty; expected name, policies and subsets");
  CheckMap(root, "", {"name", "seed", "trials", "belief", "policies", "subsets", "output"});
  TaskSelectionSpec t;
  std::string device;
  int64_t threads = 1;
  ParseCommonKeys(root, &t.name, &t.seed, &device, &threads);
  if (const Doc* d = root.Find("trials")) t.trials = GetInt(*d, "trials", 1);
  if (const Doc* b = root.Find("belief")) {
    CheckMap(*b, "belief", {"centre_mean", "centre_std", "width", "samples", "rollouts"});
    const auto positive = [](double v) { return v > 0; };
    if (const Doc* d = b->Find("centre_mean"))
      t.belief.centre_mean = GetNumber(*d, "belief.centre_mean", "a number in [0, 1]",
                                       [](double v) { return v >= 0 && v <= 1; });
    if (const Doc* d = b->Find("centre_std"))
      t.belief.centre_std = GetNumber(*d, "belief.centre_std", "a number > 0", positive);
    if (const Doc* d = b->Find("width"))
      t.belief.width = GetNumber(*d, "belief.width", "a number > 0", positive);
    if (const Doc* d = b->Find("samples")) t.belief.samples = GetInt(*d, "belief.samples", 1);
    if (const Doc* d = b->Find("rollouts")) t.belief.rollouts = GetInt(*d, "belief.rollouts", 0);
  }
  const std::string spec_dir = fs::path(path).parent_path().string();
  const std::string pexp = "a sequence of {name, spec, set} maps, one per policy (at least 2)";
  const Doc& pol = Require(root, "", "policies", pexp);
  if (!pol.IsSeq() || pol.items.size() < 2) Fail(pol.origin, "policies", "expected " + pexp);
  for (size_t i = 0; i < pol.items.size(); ++i) {
    const std::string ip = Index("policies", i);
    const Doc& item = pol.items[i];
    CheckMap(item, ip, {"name", "spec", "set"});
    SelectionPolicySpec ps;
    ps.name = GetString(Require(item, ip, "name", "a name"), ip + ".name", "a name");
    const Doc& sp = Require(item, ip, "spec", "an experiment spec path");
    const std::string rel = GetString(sp, ip + ".spec", "an experiment spec path");
    bool found = false;
    ps.spec = ResolveExisting(rel, spec_dir, &found);
    if (!found)
      Fail(sp.origin, ip + ".spec",
           "file not found: " + Quote(rel) + " (looked for " + ps.spec + ")");
    if (const Doc* set = item.Find("set")) {
      if (!set->IsSeq())
        Fail(set->origin, ip + ".set", "expected a sequence of key.path=value strings");
      for (size_t k = 0; k < set->items.size(); ++k) {
        ps.overrides.push_back(
            GetString(set->items[k], Index(ip + ".set", k), "a key.path=value string"));
      }
    }
    for (const auto& other : t.policies) {
      if (other.name == ps.name)
        Fail(item.origin, ip + ".name", "duplicate policy name " + Quote(ps.name));
    }
    t.policies.push_back(ps);
  }
  const std::string sexp = "a non-empty sequence of {name, parameters: [names]} maps";
  const Doc& sub = Require(root, "", "subsets", sexp);
  if (!sub.IsSeq() || sub.items.empty()) Fail(sub.origin, "subsets", "expected " + sexp);
  for (size_t i = 0; i < sub.items.size(); ++i) {
    const std::string ip = Index("subsets", i);
    const Doc& item = sub.items[i];
    CheckMap(item, ip, {"name", "parameters"});
    SelectionSubsetSpec ss;
    ss.name = GetString(Require(item, ip, "name", "a name"), ip + ".name", "a name");
    const Doc& params = Require(item, ip, "parameters", "a sequence of parameter names");
    if (!params.IsSeq() || params.items.empty())
      Fail(params.origin, ip + ".parameters", "expected a non-empty sequence of parameter names");
    for (size_t k = 0; k < params.items.size(); ++k) {
      ss.parameters.push_back(
          GetString(params.items[k], Index(ip + ".parameters", k), "a parameter name"));
    }
    t.subsets.push_back(ss);
  }
  if (const Doc* o = root.Find("output")) {
    CheckMap(*o, "output", {"dir", "certificates"});
    if (const Doc* d = o->Find("dir"))
      t.output_dir = GetString(*d, "output.dir", "a directory path");
    if (const Doc* d = o->Find("certificates")) {
      t.certificates_dir = GetString(*d, "output.certificates", "a directory path");
    }
  }
  t.source_path = path;
  return t;
}

}  // namespace

TaskSelectionSpec LoadTaskSelectionSpec(const std::string& path,
                                        const std::vector<std::string>& overrides) {
  std::string text, reason;
  if (!ReadText(path, &text, &reason))
    throw SpecError(OneLine(path + ": cannot read spec file: " + reason));
  return ValidateTaskSelection(MergedTree(text, path, overrides), path);
}

}  // namespace ivpost::experiment
