// What an environment brings to the env registry: its `simulator.type` name,
// the spec section it reads (`simulator.<section_key>`), the documented keys of
// that section, and the functions that read, check and build it. The spec
// parser (experiment/) knows no env: it walks EnvTypes() and hands each one a
// SpecSection, a reader interface declared here so that envs/ does not depend
// on experiment/. Adding an env = its folder + one line in registry.cc
// (or one RegisterEnvType call before specs are parsed).
#pragma once

#include <any>
#include <cstdint>
#include <functional>
#include <limits>
#include <memory>
#include <string>
#include <vector>

#include "ivpost/envs/env_options.h"
#include "ivpost/inference/simulator.h"

namespace ivpost::envs {

/// One documented key of an env's spec section: a row of that env's table in
/// docs/specs.md (tests/test_env_registry.cc compares them row by row). The
/// section accepts exactly the keys named here; `puck.mass` declares the key
/// `puck` and, inside it, `mass`.
struct KeyDoc {
  std::string name;          ///< relative to the section: "timeout_s", "puck.mass"
  std::string type;          ///< "number", "integer", "bool", "string", "sequence of numbers", ...
  std::string default_text;  ///< as the docs show it: "`60`", "none", "`[]` (identity, C = D)"
  std::string description;   ///< the "valid" column: range, units, meaning
};

/// Reads one map of a spec. Getters return `fallback` when the key is absent
/// and fail (throw, never return) with the spec's one-line error
/// "<file>:<line>: <section.key>: expected <expected>, got <what was written>"
/// when it is present but unusable. Every key asked for must be one of the
/// section's KeyDoc names (a std::logic_error otherwise: the docs would miss it).
class SpecSection {
 public:
  virtual ~SpecSection() = default;

  /// The section's key path, e.g. "simulator.fetchbox".
  virtual std::string path() const = 0;
  /// Whether the spec wrote this section at all (all getters fall back if not).
  virtual bool present() const = 0;
  virtual bool Has(const std::string& key) const = 0;

  /// A finite number for which `in_range` holds; `expected` names the range ("a number > 0").
  virtual double Number(const std::string& key, double fallback, const std::string& expected,
                        const std::function<bool(double)>& in_range = nullptr) const = 0;
  /// An integer in [min, max] (integral floats such as 1e8 are accepted).
  virtual int64_t Integer(const std::string& key, int64_t fallback, int64_t min,
                          int64_t max = std::numeric_limits<int64_t>::max()) const = 0;
  virtual bool Bool(const std::string& key, bool fallback) const = 0;
  /// Any non-empty scalar.
  virtual std::string String(const std::string& key, const std::string& fallback,
                             const std::string& expected) const = 0;
  /// A string from `choices`; else "unknown <noun> '<x>'[; did you mean ...] (known <nouns>: ...)".
  virtual std::string Choice(const std::string& key, const std::string& fallback,
                             const std::vector<std::string>& choices, const std::string& noun,
                             const std::string& nouns) const = 0;
  /// A sequence of finite numbers.
  virtual std::vector<double> Numbers(const std::string& key, const std::vector<double>& fallback,
                                      const std::string& expected) const = 0;
  /// A sequence of rows, each a sequence of finite numbers (`row_expected` names
  /// one row); `each_row(r, row)` runs after row r is read (and may Fail on it).
  virtual std::vector<std::vector<double>> NumberRows(
      const std::string& key, const std::vector<std::vector<double>>& fallback,
      const std::string& expected, const std::string& row_expected,
      const std::function<void(size_t, const std::vector<double>&)>& each_row = nullptr) const = 0;
  /// A non-empty sequence of non-empty strings.
  virtual std::vector<std::string> Strings(const std::string& key,
                                           const std::vector<std::string>& fallback,
                                           const std::string& expected) const = 0;
  /// The absolute path of an existing file, looked up relative to the spec's
  /// folder, then the current directory; "" when the key is absent.
  virtual std::string File(const std::string& key, const std::string& expected) const = 0;

  /// A nested map (`puck`), checked against the KeyDoc names below it; absent
  /// sections read as empty.
  virtual std::unique_ptr<SpecSection> Section(const std::string& key) const = 0;

  /// Throws the spec error "<file>:<line>: <path>.<key>: <problem>". `key` may
  /// be a relative path with indices ("matrix[1]") or "" for the section
  /// itself; the line is that value's, or the section's key line when absent.
  [[noreturn]] virtual void Fail(const std::string& key, const std::string& problem) const = 0;
  /// "; did you mean 'x'?" when one candidate is a typo or two away from `word`, else "".
  virtual std::string Suggestion(const std::string& word,
                                 const std::vector<std::string>& candidates) const = 0;
};

/// One uniform prior dimension as the env sees it (simulator units).
struct ParameterRange {
  std::string name;
  double low = 0.0;
  double high = 1.0;
};

/// What an env's read and check may look at besides its own section.
struct EnvContext {
  const SpecSection& root;                 ///< the whole spec (for "parameters[i].name" errors)
  const SpecSection& simulator;            ///< the `simulator:` map (type, workers, policy)
  std::vector<ParameterRange> parameters;  ///< in theta column order; D = size()
};

/// An env registry entry. The functions take the options type-erased; use
/// MakeEnvType to write them with the env's own option struct.
struct EnvType {
  std::string type;          ///< what `simulator.type` names: "command", "fetchbox", ...
  std::string section_key;   ///< its section below `simulator:`: "command", "kitchen2d", ...
  std::vector<KeyDoc> keys;  ///< the section's documented (and accepted) keys, in order
  /// Reads the section into the options (defaults when the section is absent).
  std::function<std::any(const SpecSection& section, const EnvContext& ctx)> read;
  /// Cross-checks run only when `simulator.type` is this type (may be empty).
  std::function<void(const SimulatorSpec& spec, const SpecSection& section, const EnvContext& ctx)>
      check;
  /// C, the output columns, given D.
  std::function<int64_t(const SimulatorSpec& spec, int64_t parameter_dim)> output_dim;
  /// Builds the simulator; `spec_dir` resolves relative paths.
  std::function<std::unique_ptr<inference::Simulator>(
      const SimulatorSpec& spec, int64_t parameter_dim, const std::string& spec_dir)>
      make;
};

/// Builds an EnvType from functions written against the option struct
/// `Options`: `read` runs only when the section is present (else Options{}),
/// and the parsed spec holds the result (SimulatorSpec::options<Options>()).
template <class Options>
EnvType MakeEnvType(
    std::string type, std::string section_key, std::vector<KeyDoc> keys,
    std::function<Options(const SpecSection&, const EnvContext&)> read,
    std::function<void(const SimulatorSpec&, const Options&, const SpecSection&, const EnvContext&)>
        check,
    std::function<int64_t(const SimulatorSpec&, int64_t)> output_dim,
    std::function<std::unique_ptr<inference::Simulator>(const SimulatorSpec&, int64_t,
                                                        const std::string&)>
        make) {
  EnvType e;
  e.type = std::move(type);
  e.section_key = std::move(section_key);
  e.keys = std::move(keys);
  e.read = [read = std::move(read)](const SpecSection& s, const EnvContext& ctx) -> std::any {
    return s.present() ? read(s, ctx) : Options{};
  };
  if (check) {
    e.check = [check = std::move(check)](const SimulatorSpec& spec, const SpecSection& s,
                                         const EnvContext& ctx) {
      check(spec, spec.options<Options>(), s, ctx);
    };
  }
  e.output_dim = std::move(output_dim);
  e.make = std::move(make);
  return e;
}

/// Every env type, in registry order: the built-in list of registry.cc, then
/// those added with RegisterEnvType. The spec parser accepts exactly these.
const std::vector<EnvType>& EnvTypes();

/// Adds an env type (a test's toy env, an out-of-tree env). Call it before any
/// spec is parsed and before any other thread uses the registry (not
/// synchronised). Throws std::invalid_argument for an empty, duplicate or
/// reserved type or section key (type, workers, policy) or a key documented twice.
void RegisterEnvType(EnvType env);

/// The entry named `type`; throws std::invalid_argument
/// "unknown simulator type '<type>' (known: ...)".
const EnvType& FindEnvType(const std::string& type);

}  // namespace ivpost::envs
