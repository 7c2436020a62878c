#include "ivpost/experiment/spec_section.h"

#include <algorithm>
#include <charconv>
#include <stdexcept>
#include <utility>

#include "ivpost/experiment/spec_values.h"

namespace ivpost::experiment::spec_detail {

std::vector<std::string> SectionKeys(const std::vector<std::string>& names,
                                     const std::string& prefix) {
  std::vector<std::string> out;
  for (const auto& name : names) {
    if (name.compare(0, prefix.size(), prefix) != 0 || name.size() == prefix.size()) continue;
    std::string key = name.substr(prefix.size(), name.find('.', prefix.size()) - prefix.size());
    if (std::find(out.begin(), out.end(), key) == out.end()) out.push_back(std::move(key));
  }
  return out;
}

DocSection::DocSection(const Doc* node, std::string path, Origin absent_origin,
                       std::vector<std::string> names, std::string spec_dir, bool schema)
    : node_(node),
      path_(std::move(path)),
      absent_origin_(std::move(absent_origin)),
      names_(std::move(names)),
      keys_(SectionKeys(names_, "")),
      spec_dir_(std::move(spec_dir)),
      schema_(schema) {
  if (schema_ && node_ != nullptr) CheckMap(*node_, path_, keys_);
}

const Doc* DocSection::Value(const std::string& key) const {
  if (schema_ && std::find(keys_.begin(), keys_.end(), key) == keys_.end()) {
    // The env read a key its KeyDoc rows do not name: docs/specs.md would miss it.
    throw std::logic_error("spec section " + path_ + ": key '" + key +
                           "' is not one of its documented keys (EnvType::keys)");
  }
  return node_ != nullptr ? node_->Find(key) : nullptr;
}

bool DocSection::Has(const std::string& key) const { return Value(key) != nullptr; }

double DocSection::Number(const std::string& key, double fallback, const std::string& expected,
                          const std::function<bool(double)>& in_range) const {
  const Doc* d = Value(key);
  return d != nullptr ? GetNumber(*d, PathOf(key), expected, in_range) : fallback;
}

int64_t DocSection::Integer(const std::string& key, int64_t fallback, int64_t min,
                            int64_t max) const {
  const Doc* d = Value(key);
  return d != nullptr ? GetInt(*d, PathOf(key), min, max) : fallback;
}

bool DocSection::Bool(const std::string& key, bool fallback) const {
  const Doc* d = Value(key);
  return d != nullptr ? GetBool(*d, PathOf(key)) : fallback;
}

std::string DocSection::String(const std::string& key, const std::string& fallback,
                               const std::string& expected) const {
  const Doc* d = Value(key);
  return d != nullptr ? GetString(*d, PathOf(key), expected) : fallback;
}

std::string DocSection::Choice(const std::string& key, const std::string& fallback,
                               const std::vector<std::string>& choices, const std::string& noun,
                               const std::string& nouns) const {
  const Doc* d = Value(key);
  if (d == nullptr) return fallback;
  const std::string p = PathOf(key);
  std::string value = GetString(*d, p, "one of: " + JoinList(choices));
  if (std::find(choices.begin(), choices.end(), value) == choices.end()) {
    spec_detail::Fail(d->origin, p,
                      "unknown " + noun + " " + Quote(value) +
                          spec_detail::Suggestion(value, choices) + " (known " + nouns + ": " +
                          JoinList(choices) + ")");
  }
  return value;
}

std::vector<double> DocSection::Numbers(const std::string& key, const std::vector<double>& fallback,
                                        const std::string& expected) const {
  const Doc* d = Value(key);
  return d != nullptr ? GetNumbers(*d, PathOf(key), expected) : fallback;
}

std::vector<std::vector<double>> DocSection::NumberRows(
    const std::string& key, const std::vector<std::vector<double>>& fallback,
    const std::string& expected, const std::string& row_expected,
    const std::function<void(size_t, const std::vector<double>&)>& each_row) const {
  const Doc* m = Value(key);
  if (m == nullptr) return fallback;
  const std::string p = PathOf(key);
  if (!m->IsSeq())
    spec_detail::Fail(m->origin, p, "expected " + expected + ", got " + Describe(*m));
  std::vector<std::vector<double>> rows;
  for (size_t r = 0; r < m->items.size(); ++r) {
    std::vector<double> row = GetNumbers(m->items[r], Index(p, r), row_expected);
    if (each_row) each_row(r, row);
    rows.push_back(std::move(row));
  }
  return rows;
}

std::vector<std::string> DocSection::Strings(const std::string& key,
                                             const std::vector<std::string>& fallback,
                                             const std::string& expected) const {
  const Doc* d = Value(key);
  if (d == nullptr) return fallback;
  const std::string p = PathOf(key);
  if (!d->IsSeq() || d->items.empty()) {
    spec_detail::Fail(
        d->origin, p,
        "expected " + expected + ", got " + (d->IsSeq() ? "an empty sequence" : Describe(*d)));
  }
  std::vector<std::string> out;
  for (size_t i = 0; i < d->items.size(); ++i) {
    out.push_back(GetString(d->items[i], Index(p, i), "a non-empty string"));
  }
  return out;
}

std::string DocSection::File(const std::string& key, const std::string& expected) const {
  const Doc* d = Value(key);
  if (d == nullptr) return "";
  const std::string p = PathOf(key);
  const std::string written = GetString(*d, p, expected);
  bool found = false;
  const std::string resolved = ResolveExisting(written, spec_dir_, &found);
  if (!found) {
    spec_detail::Fail(d->origin, p,
                      "file not found: " + Quote(written) + " (looked for " + resolved + ")");
  }
  return resolved;
}

std::unique_ptr<envs::SpecSection> DocSection::Section(const std::string& key) const {
  const Doc* d = Value(key);
  std::vector<std::string> names;
  const std::string prefix = key + ".";
  for (const auto& name : names_) {
    if (name.compare(0, prefix.size(), prefix) == 0) names.push_back(name.substr(prefix.size()));
  }
  if (schema_ && names.empty()) {
    throw std::logic_error("spec section " + path_ + ": key '" + key +
                           "' is not documented as a map");
  }
  const Origin absent = node_ != nullptr ? node_->key_origin : absent_origin_;
  return std::make_unique<DocSection>(d, PathOf(key), absent, std::move(names), spec_dir_, schema_);
}

void DocSection::Fail(const std::string& key, const std::string& problem) const {
  // Walk "a.b[2].c" down from the section; the deepest node found gives the line.
  const Doc* node = node_;
  Origin where = node_ != nullptr ? node_->origin : absent_origin_;
  size_t i = 0;
  while (node != nullptr && i < key.size()) {
    const Doc* next = nullptr;
    if (key[i] == '[') {
      const size_t close = key.find(']', i);
      size_t index = 0;
      std::from_chars(key.data() + i + 1, key.data() + close, index);
      if (node->IsSeq() && index < node->items.size()) next = &node->items[index];
      i = close + 1;
    } else {
      if (key[i] == '.') ++i;
      const size_t end = std::min(key.find_first_of(".[", i), key.size());
      next = node->Find(key.substr(i, end - i));
      i = end;
    }
    if (next == nullptr) {
      where = node->key_origin;  // absent: the line of the map that should hold it
      break;
    }
    node = next;
    where = node->origin;
  }
  spec_detail::Fail(where, key.empty() ? path_ : PathOf(key), problem);
}

std::string DocSection::Suggestion(const std::string& word,
                                   const std::vector<std::string>& candidates) const {
  return spec_detail::Suggestion(word, candidates);
}

}  // namespace ivpost::experiment::spec_detail
