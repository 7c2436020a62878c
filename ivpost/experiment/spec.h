// The experiment spec: every YAML key maps onto a defaulted struct, validated
// once by ParseSpec before anything runs (docs/specs.md lists every key).
#pragma once

#include <cstdint>
#include <stdexcept>
#include <string>
#include <vector>

#include "ivpost/envs/env_options.h"
#include "ivpost/flows/flow_options.h"
#include "ivpost/inference/options.h"

namespace ivpost::experiment {

/// One uniform prior dimension, in simulator units.
struct ParameterSpec {
  std::string name;
  double low = 0.0;
  double high = 1.0;
};

struct OutputSpec {
  std::string dir = "runs";  ///< run directories go to <dir>/<name>/<timestamp>/
};

/// The diagnosis `ivpost run` writes at the end of a run whose simulator returns
/// one reward (experiment/diagnose.h, docs/diagnostics.md): SBC at r* and
/// success calibration against fresh rollouts.
struct DiagnosticsSpec {
  bool enabled = true;
  int64_t prior_rollouts = 0;        ///< fresh prior draws (0: inference.simulations_per_round)
  int64_t certificate_rollouts = 0;  ///< fresh certificate draws (0: the same)
  int64_t posterior_samples = 100;   ///< L, posterior samples per SBC draw
};

struct ExperimentSpec {
  std::string name;
  uint64_t seed = 1;
  std::string device = "cpu";  ///< torch::Device string
  int64_t threads = 1;         ///< torch intra-op threads
  std::vector<ParameterSpec> parameters;
  envs::SimulatorSpec simulator;
  flows::MafOptions flow;  ///< features/context_features are filled from parameters/simulator
  /// inference.flow.type (absent: kDefaultFlowType, nsf; absent from a spec a
  /// run recorded: maf, kLegacyFlowType). `flow` carries the keys both types share (features,
  /// context_features, seed, support, hidden, transforms, blocks) whatever the
  /// type; for nsf, `nsf_flow` carries them too, with NSF's own keys; for
  /// mdn, `mdn_flow` carries features, context_features, seed, support and
  /// hidden, with `components`. The estimator to build is FlowOptionsOf(spec).
  flows::FlowType flow_type = flows::FlowType::kMaf;
  flows::NsfOptions nsf_flow;
  flows::MdnOptions mdn_flow;
  inference::SequentialOptions inference;  ///< inference.seed mirrors the top-level seed
  OutputSpec output;
  DiagnosticsSpec diagnostics;
  std::string source_path;    ///< the file it was read from (for messages)
  std::string resolved_yaml;  ///< the spec after base: merging and --set overrides, re-emitted
};

/// The estimator the spec asks for: `flow` for type maf, `nsf_flow` for nsf,
/// `mdn_flow` for mdn.
inline flows::FlowOptions FlowOptionsOf(const ExperimentSpec& spec) {
  if (spec.flow_type == flows::FlowType::kNsf) return flows::FlowOptions(spec.nsf_flow);
  if (spec.flow_type == flows::FlowType::kMdn) return flows::FlowOptions(spec.mdn_flow);
  return flows::FlowOptions(spec.flow);
}

/// A spec that cannot be used. what() is one line: "<file>:<line>: <key.path>: <problem>".
class SpecError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

/// Reads, merges (`base:`), overrides (`key.path=value`) and validates a spec.
/// Throws SpecError naming the file, the line, the key path and what was expected.
ExperimentSpec LoadSpec(const std::string& path, const std::vector<std::string>& overrides = {});

/// What a spec file configures, told from its top-level keys: `subsets` or
/// `trials` make a task-selection spec, `her` or `task` a HER training spec,
/// anything else (an unreadable file too) an experiment spec, whose loader then
/// reports what is wrong. For `ivpost validate`, which accepts all three.
enum class SpecKind { kExperiment, kHerTraining, kTaskSelection };
SpecKind DetectSpecKind(const std::string& path);

/// Parses a spec from text (tests); `path` is used in messages and to resolve `base:`.
ExperimentSpec ParseSpec(const std::string& yaml_text, const std::string& path,
                         const std::vector<std::string>& overrides = {});

/// The flow support of a spec that names none (docs/specs.md, "Box support"):
/// the prior is a uniform box, so the flow lives on it, with no mass to leak
/// outside. ivpost 0.1 defaulted to sbi's unbounded flow instead, and the
/// spec.yaml its runs recorded names no support; every spec parsed now records
/// its support in `resolved_yaml`, so a recorded spec without one is a 0.1 run.
inline constexpr const char* kDefaultFlowSupport = "box";
inline constexpr const char* kLegacyFlowSupport = "unbounded";

/// The estimator of a spec that names no inference.flow.type
/// (docs/estimators.md, "The default"): NSF, the one estimator within 0.02
/// C2ST of the best on every benchmark task measured. ivpost 0.2 and before
/// had MAF and recorded no type; every spec parsed now records its type in
/// `resolved_yaml`, so a recorded spec without one is a MAF run.
inline constexpr const char* kDefaultFlowType = "nsf";
inline constexpr const char* kLegacyFlowType = "maf";

/// Parses a spec that a run directory recorded (its spec.yaml, or run.yaml's
/// started_spec): as ParseSpec, but with no inference.flow.support it is an
/// ivpost 0.1 run, whose flow is unbounded, and with no inference.flow.type a
/// run of ivpost 0.2 or before, whose flow is a MAF.
ExperimentSpec ParseRunSpec(const std::string& yaml_text, const std::string& path);

// ---- Added by the spec parser (spec.cc) ------------------------------------

/// A stable 16-hex-digit hash (FNV-1a 64) of `spec.resolved_yaml`: equal for
/// specs that resolve to the same document, different when any value differs.
std::string SpecHash(const ExperimentSpec& spec);

// ---- End of spec parser additions -------------------------------------------

}  // namespace ivpost::experiment
