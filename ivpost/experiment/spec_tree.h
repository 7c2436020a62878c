// The located YAML tree of a spec. YAML is first turned into a small tree of
// our own (Doc) that remembers, for every node, the file and line it came
// from; `base:` merging and `--set` overrides operate on that tree, so an error
// found during validation still points at the file that wrote the offending
// value. The schemas (spec.cc, her_spec.cc, task_selection_spec.cc) then
// validate the merged tree once, key by key (spec_values.h). Internal to the
// spec parser.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "ivpost/experiment/spec.h"

namespace ivpost::experiment::spec_detail {

/// Where a node was written: a file and a 1-based line, or a `--set` argument
/// (line 0, which is never printed).
struct Origin {
  std::string file;
  int64_t line = 0;
};

struct Doc {
  enum class Kind { kNull, kScalar, kSeq, kMap };
  Kind kind = Kind::kNull;
  std::string text;               ///< scalars: the text as written
  bool plain = true;              ///< scalars: written without quotes or tag
  std::vector<std::string> keys;  ///< maps: keys[i] names items[i]
  std::vector<Doc> items;         ///< sequence items, or map values
  Origin origin;                  ///< the node itself
  Origin key_origin;              ///< the key naming it (== origin for items and the root)

  bool IsMap() const { return kind == Kind::kMap; }
  bool IsSeq() const { return kind == Kind::kSeq; }
  bool IsScalar() const { return kind == Kind::kScalar; }
  bool IsNull() const { return kind == Kind::kNull; }

  int64_t IndexOf(const std::string& key) const {
    for (size_t i = 0; i < keys.size(); ++i) {
      if (keys[i] == key) return static_cast<int64_t>(i);
    }
    return -1;
  }
  const Doc* Find(const std::string& key) const {
    int64_t i = IndexOf(key);
    return i < 0 ? nullptr : &items[i];
  }
  Doc* Find(const std::string& key) {
    int64_t i = IndexOf(key);
    return i < 0 ? nullptr : &items[i];
  }
  void Erase(const std::string& key) {
    int64_t i = IndexOf(key);
    if (i < 0) return;
    keys.erase(keys.begin() + i);
    items.erase(items.begin() + i);
  }
};

/// `s` with line breaks replaced by spaces: what() must be one line whatever a
/// YAML message or a value contains.
std::string OneLine(std::string s);
/// "file:line", or "file" for a `--set` origin (line 0).
std::string Where(const Origin& o);
/// Throws SpecError "<where>: <path>: <problem>" (no "<path>: " when path is empty).
[[noreturn]] void Fail(const Origin& o, const std::string& path, const std::string& problem);

/// "a.b" from ("a", "b"); "b" from ("", "b").
std::string Join(const std::string& path, const std::string& key);
/// "a[2]" from ("a", 2).
std::string Index(const std::string& path, size_t i);
/// 'text' in single quotes, cut at 60 characters.
std::string Quote(const std::string& text);
/// What was found, for "expected X, got Y": "a map", "'abc'", "nothing (null)", ...
std::string Describe(const Doc& d);
/// "a, b, c".
std::string JoinList(const std::vector<std::string>& names);

/// Limits on what one spec may hold, so that no input can exhaust memory or the
/// stack: a spec file is a regular file of at most kMaxSpecFileBytes (a FIFO or
/// /dev/zero would read without end); one scalar (a value or a key) holds at most
/// kMaxScalarChars characters; the merged tree (base files and --set values
/// included) holds at most kMaxTreeNodes nodes and kMaxTreeChars characters of
/// scalars and keys, counted after YAML aliases are expanded (a "billion laughs"
/// document is a few hundred bytes and expands exponentially).
inline constexpr size_t kMaxSpecFileBytes = size_t{1} << 20;
inline constexpr size_t kMaxScalarChars = 4096;
inline constexpr int64_t kMaxTreeNodes = 100000;
inline constexpr int64_t kMaxTreeChars = int64_t{4} << 20;

/// Reads a whole spec file; false with `reason` (strerror, "is a directory", "is
/// not a regular file" or "is larger than 1 MiB ...") if it cannot.
bool ReadText(const std::string& path, std::string* text, std::string* reason);

/// The merged tree of a spec text: its `base:` files (recursively, relative to
/// the file naming them, cycles refused), then the `--set key.path=value`
/// overrides in order, then null values pruned (a null key counts as absent).
/// Enforces the limits above (text, scalar length, nodes and characters).
Doc MergedTree(const std::string& text, const std::string& path,
               const std::vector<std::string>& overrides);

/// The merged tree re-emitted as YAML (the resolved spec a run records).
std::string ResolvedYaml(const Doc& root, const std::string& path);

}  // namespace ivpost::experiment::spec_detail
