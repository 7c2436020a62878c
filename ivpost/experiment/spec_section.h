// envs::SpecSection over the located YAML tree: how an env type's reader
// (envs/env_type.h) sees its `simulator.<section>` map, with errors in the
// spec's one-line form "<file>:<line>: <key.path>: <problem>". Internal to the
// spec parser.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "ivpost/envs/env_type.h"
#include "ivpost/experiment/spec_tree.h"

namespace ivpost::experiment::spec_detail {

/// The section's own keys from its KeyDoc names: the first segment of each
/// name below `prefix` ("puck." for the nested puck map), in order, once.
std::vector<std::string> SectionKeys(const std::vector<std::string>& names,
                                     const std::string& prefix);

class DocSection : public envs::SpecSection {
 public:
  /// `node` is the section's map, or null when the spec does not write it;
  /// `absent_origin` is the line failures point at when a key (or the whole
  /// section) is absent: the key line of the map holding it. `names` are the
  /// documented keys (KeyDoc names, dotted below nested maps). With
  /// `schema` true the map is checked against them now (unknown keys fail) and
  /// asking for an undocumented key throws std::logic_error; readers of
  /// already-checked maps (the root, `simulator:`) pass false.
  DocSection(const Doc* node, std::string path, Origin absent_origin,
             std::vector<std::string> names, std::string spec_dir, bool schema);

  std::string path() const override { return path_; }
  bool present() const override { return node_ != nullptr; }
  bool Has(const std::string& key) const override;

  double Number(const std::string& key, double fallback, const std::string& expected,
                const std::function<bool(double)>& in_range) const override;
  int64_t Integer(const std::string& key, int64_t fallback, int64_t min,
                  int64_t max) const override;
  bool Bool(const std::string& key, bool fallback) const override;
  std::string String(const std::string& key, const std::string& fallback,
                     const std::string& expected) const override;
  std::string Choice(const std::string& key, const std::string& fallback,
                     const std::vector<std::string>& choices, const std::string& noun,
                     const std::string& nouns) const override;
  std::vector<double> Numbers(const std::string& key, const std::vector<double>& fallback,
                              const std::string& expected) const override;
  std::vector<std::vector<double>> NumberRows(
      const std::string& key, const std::vector<std::vector<double>>& fallback,
      const std::string& expected, const std::string& row_expected,
      const std::function<void(size_t, const std::vector<double>&)>& each_row) const override;
  std::vector<std::string> Strings(const std::string& key, const std::vector<std::string>& fallback,
                                   const std::string& expected) const override;
  std::string File(const std::string& key, const std::string& expected) const override;
  std::unique_ptr<envs::SpecSection> Section(const std::string& key) const override;
  [[noreturn]] void Fail(const std::string& key, const std::string& problem) const override;
  std::string Suggestion(const std::string& word,
                         const std::vector<std::string>& candidates) const override;

 private:
  /// The value of a documented key, or null when absent.
  const Doc* Value(const std::string& key) const;
  std::string PathOf(const std::string& key) const { return Join(path_, key); }

  const Doc* node_;
  std::string path_;
  Origin absent_origin_;
  std::vector<std::string> names_;
  std::vector<std::string> keys_;  ///< SectionKeys(names_, "")
  std::string spec_dir_;
  bool schema_;
};

}  // namespace ivpost::experiment::spec_detail
