// The experiment spec's schema (spec.h), validated once on the located YAML
// tree (spec_tree.h) with the typed getters of spec_values.h. The simulator
// section is schema-free here: every env type of the registry reads its own
// `simulator.<section>` through a SpecSection (spec_section.h), so this file
// knows no env.
#include "ivpost/experiment/spec.h"

#include <yaml-cpp/yaml.h>

#include <algorithm>
#include <cfloat>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <stdexcept>

#include "ivpost/envs/registry.h"
#include "ivpost/experiment/spec_section.h"
#include "ivpost/experiment/spec_tree.h"
#include "ivpost/experiment/spec_values.h"

namespace ivpost::experiment {
namespace {

using namespace spec_detail;  // NOLINT: the tree and its getters, file-local
namespace fs = std::filesystem;

void ParseParameters(const Doc& root, std::vector<ParameterSpec>* out) {
  const std::string expected = "a non-empty sequence of {name, low, high} maps";
  const Doc& seq = Require(root, "", "parameters", expected);
  if (!seq.IsSeq() || seq.items.empty())
    Fail(seq.origin, "parameters",
         "expected " + expected + ", got " + (seq.IsSeq() ? "an empty sequence" : Describe(seq)));
  for (size_t i = 0; i < seq.items.size(); ++i) {
    const Doc& item = seq.items[i];
    const std::string path = Index("parameters", i);
    CheckMap(item, path, {"name", "low", "high"});
    ParameterSpec p;
    const Doc& name = Require(item, path, "name", "an identifier");
    p.name = GetString(name, path + ".name", "an identifier ([A-Za-z_][A-Za-z0-9_]*)");
    if (!IsIdentifier(p.name)) {
      Fail(name.origin, path + ".name",
           "expected an identifier ([A-Za-z_][A-Za-z0-9_]*), got " + Describe(name));
    }
    for (size_t k = 0; k < out->size(); ++k) {
      if ((*out)[k].name == p.name) {
        Fail(name.origin, path + ".name",
             "duplicate parameter name '" + p.name + "' (also " + Index("parameters", k) + ")");
      }
    }
    const Doc& low = Require(item, path, "low", "a finite number");
    const Doc& high = Require(item, path, "high", "a finite number");
    p.low = GetNumber(low, path + ".low", "a finite number");
    p.high = GetNumber(high, path + ".high", "a finite number");
    if (!(p.low < p.high)) {
      Fail(item.origin, path, "low (" + low.text + ") must be < high (" + high.text + ")");
    }
    // theta lives in float32 (ParameterSpace::low_tensor): a bound beyond its finite
    // range becomes inf there, and bounds that round to one float leave an empty box.
    // Checked after low < high so that the old message keeps its precedence.
    const auto check_float32 = [&](const Doc& bound, const std::string& key, double v) {
      if (std::fabs(v) > FLT_MAX) {
        Fail(bound.origin, path + "." + key,
             "expected a number within float32's finite range (magnitude at most "
             "3.4028234663852886e+38), got " +
                 Describe(bound));
      }
    };
    check_float32(low, "low", p.low);
    check_float32(high, "high", p.high);
    if (!(static_cast<float>(p.low) < static_cast<float>(p.high))) {
      Fail(item.origin, path,
           "low (" + low.text + ") and high (" + high.text + ") are the same number in float32");
    }
    out->push_back(p);
  }
}

/// `simulator:`: the keys every env shares (type, workers, policy), then one
/// section per registered env type, each read (and, for the chosen type,
/// cross-checked) by its EnvType in registry order.
void ParseSimulator(const Doc& root, const std::vector<ParameterSpec>& parameters,
                    const std::string& spec_dir, envs::SimulatorSpec* sim) {
  const std::string p = "simulator";
  const Doc& s = Require(root, "", p, "a map with at least 'type'");
  const std::vector<envs::EnvType>& env_types = envs::EnvTypes();
  std::vector<std::string> keys = {"type", "workers", "policy"};
  for (const auto& e : env_types) keys.push_back(e.section_key);
  CheckMap(s, p, keys);
  sim->parameter_names.clear();
  for (const auto& q : parameters) sim->parameter_names.push_back(q.name);

  const std::vector<std::string> types = envs::SimulatorTypes();
  const Doc& type = Require(s, p, "type", "one of: " + JoinList(types));
  sim->type = GetString(type, p + ".type", "one of: " + JoinList(types));
  if (std::find(types.begin(), types.end(), sim->type) == types.end()) {
    Fail(type.origin, p + ".type",
         "unknown simulator type " + Quote(sim->type) + Suggestion(sim->type, types) +
             " (known types: " + JoinList(types) + ")");
  }
  if (const Doc* d = s.Find("workers")) sim->workers = GetThreadCount(*d, p + ".workers");
  if (const Doc* d = s.Find("policy")) {
    sim->policy = GetString(*d, p + ".policy", "the path of a TorchScript policy file");
    bool found = false;
    std::string resolved = ResolveExisting(sim->policy, spec_dir, &found);
    if (!found)
      Fail(d->origin, p + ".policy",
           "file not found: " + Quote(sim->policy) + " (looked for " + resolved + ")");
    sim->policy = resolved;
  }

  const DocSection root_reader(&root, "", root.key_origin, {}, spec_dir, false);
  const DocSection simulator_reader(&s, p, s.key_origin, keys, spec_dir, false);
  envs::EnvContext ctx{root_reader, simulator_reader, {}};
  for (const auto& q : parameters) ctx.parameters.push_back({q.name, q.low, q.high});
  for (const envs::EnvType& env : env_types) {
    std::vector<std::string> names;
    for (const auto& k : env.keys) names.push_back(k.name);
    const DocSection section(s.Find(env.section_key), Join(p, env.section_key), s.key_origin,
                             std::move(names), spec_dir, true);
    sim->set_options(env.read(section, ctx));
    if (sim->type == env.type && env.check) env.check(*sim, section, ctx);
  }
}

void ParseCondition(const Doc& c, const std::string& p, int64_t context_dim,
                    inference::ConditionRule* rule) {
  CheckMap(c, p, {"rule", "quantile", "value"});
  const std::vector<std::string> rules = {"max_reward", "quantile", "fixed"};
  const Doc* rule_doc = c.Find("rule");
  const Doc* quantile = c.Find("quantile");
  const Doc* value = c.Find("value");
  std::string name;
  if (rule_doc != nullptr) {
    name = GetString(*rule_doc, p + ".rule", "one of: " + JoinList(rules));
    if (std::find(rules.begin(), rules.end(), name) == rules.end()) {
      Fail(rule_doc->origin, p + ".rule",
           "unknown rule " + Quote(name) + Suggestion(name, rules) +
               " (known rules: " + JoinList(rules) + ")");
    }
  } else if (value != nullptr && quantile != nullptr) {
    Fail(c.origin, p, "give either value (a fixed context) or quantile, not both");
  } else {
    // The rule may be left implicit when the other key says it.
    name = value != nullptr ? "fixed" : quantile != nullptr ? "quantile" : "max_reward";
  }
  if (quantile != nullptr && name != "quantile") {
    Fail(quantile->key_origin, p + ".quantile",
         "only used with rule: quantile (the rule is " + name + ")");
  }
  if (value != nullptr && name != "fixed") {
    Fail(value->key_origin, p + ".value", "only used with rule: fixed (the rule is " + name + ")");
  }
  if (name == "max_reward") {
    rule->kind = inference::ConditionRule::Kind::kMaxReward;
  } else if (name == "quantile") {
    rule->kind = inference::ConditionRule::Kind::kQuantile;
    if (quantile != nullptr) {
      rule->quantile = GetNumber(*quantile, p + ".quantile", "a number in (0, 1]",
                                 [](double v) { return v > 0 && v <= 1; });
    }
  } else {
    rule->kind = inference::ConditionRule::Kind::kFixed;
    const std::string expected = std::to_string(context_dim) + " number" +
                                 (context_dim == 1 ? "" : "s") + " (one per simulator output)";
    if (value == nullptr)
      Fail(c.key_origin, p + ".value",
           "required key is missing for rule: fixed; expected " + expected);
    rule->value = GetNumbers(*value, p + ".value", "a sequence of " + expected);
    if (static_cast<int64_t>(rule->value.size()) != context_dim) {
      Fail(value->origin, p + ".value",
           "expected " + expected + ", got " + std::to_string(rule->value.size()));
    }
  }
}

void ParseInference(const Doc& root, int64_t context_dim,
                    const std::vector<ParameterSpec>& parameters, inference::SequentialOptions* inf,
                    flows::MafOptions* flow, flows::FlowType* flow_type, flows::NsfOptions* nsf,
                    flows::MdnOptions* mdn) {
  const Doc* i = root.Find("inference");
  if (i == nullptr) return;
  const std::string p = "inference";
  CheckMap(*i, p, {"rounds", "simulations_per_round", "condition", "flow", "training", "sampling"});
  if (const Doc* d = i->Find("rounds")) inf->rounds = GetInt(*d, p + ".rounds", 1);
  if (const Doc* d = i->Find("simulations_per_round")) {
    inf->simulations_per_round = GetInt(*d, p + ".simulations_per_round", 2);
  }
  if (const Doc* c = i->Find("condition"))
    ParseCondition(*c, p + ".condition", context_dim, &inf->condition);

  if (const Doc* f = i->Find("flow")) {
    const std::string fp = p + ".flow";
    CheckMap(*f, fp,
             {"type", "transforms", "hidden", "blocks", "batch_norm", "support", "bins",
              "tail_bound", "context_layers", "lu_linear", "components"});
    if (const Doc* d = f->Find("type")) {
      const std::string expected = "one of: " + JoinList({"maf", "nsf", "mdn"});
      const std::string type = GetString(*d, fp + ".type", expected);
      if (type == "nsf") {
        *flow_type = flows::FlowType::kNsf;
      } else if (type == "mdn") {
        *flow_type = flows::FlowType::kMdn;
      } else if (type != "maf") {
        Fail(d->origin, fp + ".type",
             "unknown flow type " + Quote(type) + " (expected " + expected + ")");
      }
    }
    const bool is_nsf = *flow_type == flows::FlowType::kNsf;
    const bool is_mdn = *flow_type == flows::FlowType::kMdn;
    // A type Build wrote in (line 0, and not from --set, whose line is 0 too)
    // is the default, which a spec written for ivpost 0.2 or before, where it
    // was maf, did not expect.
    const Doc* type_node = f->Find("type");
    const bool defaulted_type = type_node != nullptr && type_node->origin.line == 0 &&
                                type_node->origin.file.rfind("--set ", 0) != 0;
    auto type_is = [&](bool maf_key) {
      std::string t = std::string(" (the type is ") + flows::FlowTypeName(*flow_type);
      if (defaulted_type) t += ", the default for a spec that names none since ivpost 0.3";
      if (defaulted_type && maf_key) t += "; add type: maf for the estimator of ivpost 0.2";
      return t + ")";
    };
    // A key of the other type would be silently ignored: refused, naming it.
    if (!is_mdn) {
      for (const char* key : {"batch_norm", "bins", "tail_bound", "context_layers", "lu_linear"}) {
        const bool maf_key = std::string(key) == "batch_norm";
        if (const Doc* d = f->Find(key); d != nullptr && maf_key == is_nsf) {
          Fail(d->key_origin, fp + "." + key,
               std::string("only used with type: ") + (maf_key ? "maf" : "nsf") + type_is(maf_key));
        }
      }
    }
    // An MDN has one hidden net and no transforms: only hidden, components
    // and support apply to it, and components to nothing else.
    for (const char* key : {"transforms", "blocks", "batch_norm", "bins", "tail_bound",
                            "context_layers", "lu_linear", "components"}) {
      const bool mdn_key = std::string(key) == "components";
      if (const Doc* d = f->Find(key); d != nullptr && mdn_key != is_mdn) {
        const std::string used = mdn_key                            ? "mdn"
                                 : std::string(key) == "batch_norm" ? "maf"
                                 : std::string(key) == "transforms" || std::string(key) == "blocks"
                                     ? "maf or nsf"
                                     : "nsf";
        Fail(d->key_origin, fp + "." + key,
             "only used with type: " + used + type_is(used == "maf"));
      }
    }
    if (const Doc* d = f->Find("components")) mdn->components(GetInt(*d, fp + ".components", 1));
    if (const Doc* d = f->Find("transforms")) flow->transforms(GetInt(*d, fp + ".transforms", 1));
    if (const Doc* d = f->Find("hidden")) flow->hidden(GetInt(*d, fp + ".hidden", 1));
    if (const Doc* d = f->Find("blocks")) flow->blocks(GetInt(*d, fp + ".blocks", 0));
    if (const Doc* d = f->Find("batch_norm")) flow->batch_norm(GetBool(*d, fp + ".batch_norm"));
    if (const Doc* d = f->Find("bins")) {
      // NsfImpl needs bins * its minimum bin width (1e-3) < 1.
      nsf->bins(GetInt(*d, fp + ".bins", 1, 999));
    }
    if (const Doc* d = f->Find("tail_bound")) {
      nsf->tail_bound(GetNumber(*d, fp + ".tail_bound", "a finite number > 0",
                                [](double v) { return v > 0 && std::isfinite(v); }));
    }
    if (const Doc* d = f->Find("context_layers"))
      nsf->context_layers(GetInt(*d, fp + ".context_layers", 0));
    if (const Doc* d = f->Find("lu_linear")) nsf->lu_linear(GetBool(*d, fp + ".lu_linear"));
    if (const Doc* d = f->Find("support")) {
      const std::vector<std::string> supports = {"unbounded", "box"};
      const std::string expected = "one of: " + JoinList(supports);
      const std::string support = GetString(*d, fp + ".support", expected);
      if (support == "box") {
        std::vector<double> low, high;
        for (const auto& q : parameters) {
          low.push_back(q.low);
          high.push_back(q.high);
        }
        flow->support_low(low).support_high(high);
      } else if (support != "unbounded") {
        Fail(d->origin, fp + ".support",
             "unknown support " + Quote(support) + " (expected " + expected + ")");
      }
    }
  }

  if (const Doc* t = i->Find("training")) {
    const std::string tp = p + ".training";
    inference::TrainingOptions& o = inf->training;
    CheckMap(
        *t, tp,
        {"batch_size", "learning_rate", "validation_fraction", "patience", "max_epochs",
         "clip_norm", "atoms", "combined_loss", "discard_prior_samples", "retrain_from_scratch"});
    const Doc* batch = t->Find("batch_size");
    const Doc* atoms = t->Find("atoms");
    if (batch != nullptr) o.batch_size = GetInt(*batch, tp + ".batch_size", 2);
    if (const Doc* d = t->Find("learning_rate")) {
      o.learning_rate =
          GetNumber(*d, tp + ".learning_rate", "a number > 0", [](double v) { return v > 0; });
    }
    if (const Doc* d = t->Find("validation_fraction")) {
      o.validation_fraction = GetNumber(*d, tp + ".validation_fraction", "a number in (0, 1)",
                                        [](double v) { return v > 0 && v < 1; });
    }
    if (const Doc* d = t->Find("patience")) o.patience = GetInt(*d, tp + ".patience", 1);
    if (const Doc* d = t->Find("max_epochs")) o.max_epochs = GetInt(*d, tp + ".max_epochs", 1);
    if (const Doc* d = t->Find("clip_norm")) {
      o.clip_norm = GetNumber(*d, tp + ".clip_norm", "a number >= 0 (0 disables clipping)",
                              [](double v) { return v >= 0; });
    }
    if (atoms != nullptr) o.atoms = GetInt(*atoms, tp + ".atoms", 2);
    if (const Doc* d = t->Find("combined_loss"))
      o.combined_loss = GetBool(*d, tp + ".combined_loss");
    if (const Doc* d = t->Find("discard_prior_samples")) {
      o.discard_prior_samples = GetBool(*d, tp + ".discard_prior_samples");
    }
    if (const Doc* d = t->Find("retrain_from_scratch")) {
      o.retrain_from_scratch = GetBool(*d, tp + ".retrain_from_scratch");
    }
    if (o.atoms > o.batch_size) {
      // Blame the key the user wrote; with only batch_size given, the default atoms is the clash.
      const Doc& where = atoms != nullptr ? *atoms : *batch;
      Fail(where.origin, tp + ".atoms",
           "atoms (" + std::to_string(o.atoms) + (atoms != nullptr ? "" : ", the default") +
               ") must be <= batch_size (" + std::to_string(o.batch_size) + ")");
    }
  }

  if (const Doc* s = i->Find("sampling")) {
    const std::string sp = p + ".sampling";
    inference::PosteriorSamplingOptions& o = inf->sampling;
    CheckMap(*s, sp, {"max_batch", "warn_acceptance", "max_proposals", "max_seconds"});
    if (const Doc* d = s->Find("max_batch")) o.max_batch = GetInt(*d, sp + ".max_batch", 1);
    if (const Doc* d = s->Find("warn_acceptance")) {
      o.warn_acceptance = GetNumber(*d, sp + ".warn_acceptance", "a number in [0, 1]",
                                    [](double v) { return v >= 0 && v <= 1; });
    }
    if (const Doc* d = s->Find("max_proposals"))
      o.max_proposals = GetInt(*d, sp + ".max_proposals", 1);
    if (const Doc* d = s->Find("max_seconds")) {
      o.max_seconds = GetNumber(*d, sp + ".max_seconds",
                                "a finite number of seconds (<= 0 disables the limit)");
    }
  }
}

/// Validates the merged tree and fills the spec.
ExperimentSpec Validate(const Doc& root, const std::string& path) {
  if (!root.IsMap() || root.items.empty()) {
    Fail({path, 1}, "",
         "the spec is empty; expected a map with at least name, parameters and simulator");
  }
  CheckMap(root, "",
           {"name", "seed", "device", "threads", "parameters", "simulator", "inference", "output",
            "diagnostics"});
  ExperimentSpec spec;

  ParseCommonKeys(root, &spec.name, &spec.seed, &spec.device, &spec.threads);

  ParseParameters(root, &spec.parameters);
  const int64_t parameter_dim = static_cast<int64_t>(spec.parameters.size());
  const std::string spec_dir = fs::path(path).parent_path().string();
  ParseSimulator(root, spec.parameters, spec_dir, &spec.simulator);

  int64_t context_dim = 0;
  const Doc& type = *root.Find("simulator")->Find("type");
  try {
    context_dim = envs::SimulatorOutputDim(spec.simulator, parameter_dim);
  } catch (const std::invalid_argument& e) {
    Fail(type.origin, "simulator.type", e.what());
  }
  if (context_dim < 1) {
    Fail(type.origin, "simulator",
         "the simulator reports " + std::to_string(context_dim) + " outputs; expected >= 1");
  }

  ParseInference(root, context_dim, spec.parameters, &spec.inference, &spec.flow, &spec.flow_type,
                 &spec.nsf_flow, &spec.mdn_flow);
  spec.flow.features(parameter_dim).context_features(context_dim).seed(spec.seed);
  // The shared keys, whatever the type (ExperimentSpec::nsf_flow).
  spec.nsf_flow.features(parameter_dim)
      .context_features(context_dim)
      .seed(spec.seed)
      .hidden(spec.flow.hidden())
      .transforms(spec.flow.transforms())
      .blocks(spec.flow.blocks())
      .support_low(spec.flow.support_low())
      .support_high(spec.flow.support_high());
  spec.mdn_flow.features(parameter_dim)
      .context_features(context_dim)
      .seed(spec.seed)
      .hidden(spec.flow.hidden())
      .support_low(spec.flow.support_low())
      .support_high(spec.flow.support_high());
  spec.inference.seed = spec.seed;

  if (const Doc* o = root.Find("output")) {
    CheckMap(*o, "output", {"dir"});
    if (const Doc* d = o->Find("dir"))
      spec.output.dir = GetString(*d, "output.dir", "a directory path");
  }
  DiagnosticsSpec& diag = spec.diagnostics;
  if (const Doc* g = root.Find("diagnostics")) {
    CheckMap(*g, "diagnostics",
             {"enabled", "prior_rollouts", "certificate_rollouts", "posterior_samples"});
    if (const Doc* d = g->Find("enabled")) diag.enabled = GetBool(*d, "diagnostics.enabled");
    if (const Doc* d = g->Find("prior_rollouts"))
      diag.prior_rollouts = GetInt(*d, "diagnostics.prior_rollouts", 1);
    if (const Doc* d = g->Find("certificate_rollouts"))
      diag.certificate_rollouts = GetInt(*d, "diagnostics.certificate_rollouts", 1);
    if (const Doc* d = g->Find("posterior_samples"))
      diag.posterior_samples = GetInt(*d, "diagnostics.posterior_samples", 1);
  }
  // About two rounds' worth of rollouts by default: the diagnosis then costs
  // what the run's own rounds cost, whatever their size.
  if (diag.prior_rollouts == 0) diag.prior_rollouts = spec.inference.simulations_per_round;
  if (diag.certificate_rollouts == 0)
    diag.certificate_rollouts = spec.inference.simulations_per_round;
  return spec;
}

// What a spec that names no inference.flow.type or .support gets.
struct FlowDefaults {
  const char* type;
  const char* support;
};

// True when the tree names no inference.flow.<key> but could (a map spec
// whose inference and flow, where present, are maps; other shapes are left to
// Validate's errors).
bool LacksFlowKey(const Doc& root, const char* key) {
  if (!root.IsMap() || root.keys.empty()) return false;  // an empty spec is refused as such
  const Doc* i = root.Find("inference");
  if (i == nullptr) return true;
  if (!i->IsMap()) return false;
  const Doc* f = i->Find("flow");
  if (f == nullptr) return true;
  return f->IsMap() && f->Find(key) == nullptr;
}

// Writes inference.flow.<key>: `value` into a tree that LacksFlowKey, creating
// the maps where they are missing, as `--set` would; the type goes first in
// the flow map and the support last, where the experiment files write them,
// so that a spec naming its type and one given it here resolve alike.
void AddFlowKey(Doc* root, const char* key, const char* value, bool first,
                const std::string& path) {
  const Origin here{path, 0};
  Doc* node = root;
  for (const char* level : {"inference", "flow"}) {
    Doc* child = node->Find(level);
    if (child == nullptr) {
      node->keys.push_back(level);
      node->items.push_back(Doc{Doc::Kind::kMap, "", true, {}, {}, here, here});
      child = &node->items.back();
    }
    node = child;
  }
  Doc item{Doc::Kind::kScalar, value, true, {}, {}, here, here};
  if (first) {
    node->keys.insert(node->keys.begin(), key);
    node->items.insert(node->items.begin(), std::move(item));
  } else {
    node->keys.push_back(key);
    node->items.push_back(std::move(item));
  }
}

// The defaults for a merged tree that names no inference.flow.type or
// .support, written into the tree: the resolved spec a run records then names
// both, whatever the defaults of a later ivpost.
ExperimentSpec Build(const std::string& text, const std::string& path,
                     const std::vector<std::string>& overrides, const FlowDefaults& defaults) {
  Doc root = MergedTree(text, path, overrides);
  if (LacksFlowKey(root, "type")) AddFlowKey(&root, "type", defaults.type, true, path);
  if (LacksFlowKey(root, "support")) AddFlowKey(&root, "support", defaults.support, false, path);
  ExperimentSpec spec = Validate(root, path);
  spec.source_path = path;
  spec.resolved_yaml = ResolvedYaml(root, path);
  return spec;
}

}  // namespace

ExperimentSpec LoadSpec(const std::string& path, const std::vector<std::string>& overrides) {
  std::string text, reason;
  if (!ReadText(path, &text, &reason))
    throw SpecError(OneLine(path + ": cannot read spec file: " + reason));
  return Build(text, path, overrides, {kDefaultFlowType, kDefaultFlowSupport});
}

ExperimentSpec ParseSpec(const std::string& yaml_text, const std::string& path,
                         const std::vector<std::string>& overrides) {
  return Build(yaml_text, path, overrides, {kDefaultFlowType, kDefaultFlowSupport});
}

ExperimentSpec ParseRunSpec(const std::string& yaml_text, const std::string& path) {
  return Build(yaml_text, path, {}, {kLegacyFlowType, kLegacyFlowSupport});
}

SpecKind DetectSpecKind(const std::string& path) {
  std::string text, reason;
  if (!ReadText(path, &text, &reason)) return SpecKind::kExperiment;
  try {
    const YAML::Node root = YAML::Load(text);
    if (!root.IsMap()) return SpecKind::kExperiment;
    if (root["subsets"] || root["trials"]) return SpecKind::kTaskSelection;
    if (root["her"] || root["task"]) return SpecKind::kHerTraining;
  } catch (const YAML::Exception&) {
    // the experiment loader reports the syntax error with its line
  }
  return SpecKind::kExperiment;
}

std::string SpecHash(const ExperimentSpec& spec) {
  // FNV-1a 64: tiny, stable across platforms and releases, good enough to tell specs apart.
  uint64_t h = 14695981039346656037ull;
  for (unsigned char c : spec.resolved_yaml) {
    h ^= c;
    h *= 1099511628211ull;
  }
  char buf[17];
  std::snprintf(buf, sizeof(buf), "%016llx", static_cast<unsigned long long>(h));
  return buf;
}

}  // namespace ivpost::experiment
