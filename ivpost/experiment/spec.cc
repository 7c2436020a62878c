// The spec parser. YAML is first turned into a small tree of our own (Doc)
// that remembers, for every node, the file and line it came from; `base:`
// merging and `--set` overrides operate on that tree, so an error found during
// validation still points at the file that wrote the offending value. Only
// then is the tree validated against the schema, once, key by key.
#include "ivpost/experiment/spec.h"

#include "ivpost/experiment/her_spec.h"
#include "ivpost/experiment/task_selection.h"

#include "ivpost/envs/fetchbox/fetchbox.h"
#include "ivpost/envs/kitchen2d/pour.h"
#include "ivpost/envs/registry.h"

#include <yaml-cpp/yaml.h>

#include <algorithm>
#include <cerrno>
#include <charconv>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <limits>
#include <regex>
#include <sstream>
#include <system_error>
#include <utility>

namespace ivpost::experiment {
namespace {

namespace fs = std::filesystem;

// ---------------------------------------------------------------------------
// Provenance-carrying document tree
// ---------------------------------------------------------------------------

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

std::string OneLine(std::string s) {
  // what() must be one line whatever a YAML message or a value contains.
  for (char& c : s) {
    if (c == '\n' || c == '\r') c = ' ';
  }
  return s;
}

std::string Where(const Origin& o) {
  return o.line > 0 ? o.file + ":" + std::to_string(o.line) : o.file;
}

[[noreturn]] void Fail(const Origin& o, const std::string& path, const std::string& problem) {
  throw SpecError(OneLine(Where(o) + ": " + (path.empty() ? "" : path + ": ") + problem));
}

std::string Join(const std::string& path, const std::string& key) {
  return path.empty() ? key : path + "." + key;
}
std::string Index(const std::string& path, size_t i) {
  return path + "[" + std::to_string(i) + "]";
}

std::string Quote(const std::string& text) {
  constexpr size_t kMax = 60;  // keep the one-line message readable
  if (text.size() <= kMax) return "'" + text + "'";
  return "'" + text.substr(0, kMax) + "...'";
}

/// What was found, for "expected X, got Y".
std::string Describe(const Doc& d) {
  switch (d.kind) {
    case Doc::Kind::kNull: return "nothing (null)";
    case Doc::Kind::kMap: return "a map";
    case Doc::Kind::kSeq: return "a sequence";
    case Doc::Kind::kScalar: break;
  }
  return d.plain ? Quote(d.text) : "the quoted string " + Quote(d.text);
}

std::string JoinList(const std::vector<std::string>& names) {
  std::string out;
  for (size_t i = 0; i < names.size(); ++i) out += (i ? ", " : "") + names[i];
  return out;
}

size_t EditDistance(const std::string& a, const std::string& b) {
  std::vector<size_t> row(b.size() + 1);
  for (size_t j = 0; j <= b.size(); ++j) row[j] = j;
  for (size_t i = 1; i <= a.size(); ++i) {
    size_t diagonal = row[0];
    row[0] = i;
    for (size_t j = 1; j <= b.size(); ++j) {
      size_t up = row[j];
      row[j] = std::min({row[j] + 1, row[j - 1] + 1, diagonal + (a[i - 1] == b[j - 1] ? 0 : 1)});
      diagonal = up;
    }
  }
  return row[b.size()];
}

/// "; did you mean 'x'?" when one candidate is close, else "".
std::string Suggestion(const std::string& word, const std::vector<std::string>& candidates) {
  // Close = a typo or two, scaled for long names (batchsize -> batch_size).
  const size_t limit = std::max<size_t>(2, word.size() / 3);
  size_t best = limit + 1;
  std::string best_name;
  for (const auto& c : candidates) {
    size_t d = EditDistance(word, c);
    if (d < best) {
      best = d;
      best_name = c;
    }
  }
  return best <= limit ? "; did you mean '" + best_name + "'?" : "";
}

// ---------------------------------------------------------------------------
// YAML -> Doc
// ---------------------------------------------------------------------------

int64_t LineOf(const YAML::Node& n, int64_t fallback) {
  const int line = n.Mark().line;
  return line >= 0 ? line + 1 : fallback;
}

/// Converts a yaml-cpp node. `with_lines` is false for `--set` values, whose
/// "file" is the argument itself.
Doc FromYaml(const YAML::Node& n, const Origin& here, const std::string& path, bool with_lines) {
  Doc d;
  d.origin = here;
  d.key_origin = here;
  auto origin_of = [&](const YAML::Node& child, int64_t fallback) {
    Origin o{here.file, 0};
    if (with_lines) o.line = LineOf(child, fallback);
    return o;
  };
  switch (n.Type()) {
    case YAML::NodeType::Undefined:
    case YAML::NodeType::Null:
      d.kind = Doc::Kind::kNull;
      break;
    case YAML::NodeType::Scalar:
      d.kind = Doc::Kind::kScalar;
      d.text = n.Scalar();
      // "?" is yaml-cpp's tag for a plain, untagged scalar; quoted scalars get
      // "!" and explicit tags their own name. Only plain ones may be numbers.
      d.plain = n.Tag() == "?";
      break;
    case YAML::NodeType::Sequence: {
      d.kind = Doc::Kind::kSeq;
      size_t i = 0;
      for (const auto& child : n) {
        Origin o = origin_of(child, here.line);
        d.items.push_back(FromYaml(child, o, Index(path, i), with_lines));
        ++i;
      }
      break;
    }
    case YAML::NodeType::Map:
      d.kind = Doc::Kind::kMap;
      for (auto it = n.begin(); it != n.end(); ++it) {
        Origin key_origin = origin_of(it->first, here.line);
        if (!it->first.IsScalar()) {
          Fail(key_origin, path, "map keys must be names, got a " +
                                     std::string(it->first.IsMap() ? "map" : "sequence"));
        }
        const std::string key = it->first.Scalar();
        const std::string key_path = Join(path, key);
        if (int64_t prev = d.IndexOf(key); prev >= 0) {
          Fail(key_origin, key_path,
               "duplicate key (first given at line " +
                   std::to_string(d.items[prev].key_origin.line) + ")");
        }
        // yaml-cpp marks an empty value at the *next* token; the key's line is
        // where the user looks.
        Origin value_origin = it->second.IsNull() ? key_origin : origin_of(it->second, key_origin.line);
        Doc value = FromYaml(it->second, value_origin, key_path, with_lines);
        value.key_origin = key_origin;
        d.keys.push_back(key);
        d.items.push_back(std::move(value));
      }
      break;
  }
  return d;
}

/// Parses one YAML document from `text`, naming `file` in errors.
Doc ParseDocument(const std::string& text, const std::string& file) {
  std::vector<YAML::Node> docs;
  try {
    docs = YAML::LoadAll(text);
  } catch (const YAML::ParserException& e) {
    Fail({file, e.mark.line >= 0 ? e.mark.line + 1 : 1}, "", "YAML syntax error: " + e.msg);
  } catch (const YAML::Exception& e) {
    Fail({file, e.mark.line >= 0 ? e.mark.line + 1 : 1}, "", "YAML error: " + e.msg);
  }
  if (docs.size() > 1) {
    Fail({file, LineOf(docs[1], 1)}, "",
         "expected one YAML document, found " + std::to_string(docs.size()));
  }
  if (docs.empty()) return Doc{Doc::Kind::kNull, "", true, {}, {}, {file, 1}, {file, 1}};
  Origin root{file, LineOf(docs[0], 1)};
  Doc d = FromYaml(docs[0], root, "", true);
  if (!d.IsMap() && !d.IsNull()) {
    Fail(d.origin, "", "expected a map of keys at the top level, got " + Describe(d));
  }
  return d;
}

bool ReadText(const std::string& path, std::string* text, std::string* reason) {
  std::error_code ec;
  if (fs::is_directory(path, ec)) {
    *reason = "is a directory";
    return false;
  }
  std::ifstream in(path, std::ios::binary);
  if (!in) {
    *reason = std::strerror(errno);
    return false;
  }
  std::ostringstream buffer;
  buffer << in.rdbuf();
  if (in.bad()) {
    *reason = std::strerror(errno);
    return false;
  }
  *text = buffer.str();
  return true;
}

// ---------------------------------------------------------------------------
// base: merging, null pruning, --set overrides
// ---------------------------------------------------------------------------

/// Deep merge: maps merge key by key (base order first, new keys appended);
/// anything else in `over` replaces what `base` had.
Doc Merge(Doc base, Doc over) {
  if (!base.IsMap() || !over.IsMap()) return over;
  for (size_t i = 0; i < over.keys.size(); ++i) {
    if (Doc* existing = base.Find(over.keys[i])) {
      *existing = Merge(std::move(*existing), std::move(over.items[i]));
    } else {
      base.keys.push_back(over.keys[i]);
      base.items.push_back(std::move(over.items[i]));
    }
  }
  // The overriding file now owns the map (its line is where a missing key is reported).
  base.origin = over.origin;
  base.key_origin = over.key_origin;
  return base;
}

/// A key whose value is null counts as absent, so a derived file or `--set`
/// can remove a key a base set (`quantile: ~`) and restore the default.
void PruneNulls(Doc* d) {
  if (d->IsMap()) {
    for (size_t i = d->keys.size(); i-- > 0;) {
      if (d->items[i].IsNull()) {
        d->keys.erase(d->keys.begin() + i);
        d->items.erase(d->items.begin() + i);
      }
    }
  }
  for (auto& child : d->items) PruneNulls(&child);
}

struct LoadState {
  std::vector<std::string> chain_canonical;  ///< the files being loaded, outermost first
  std::vector<std::string> chain_display;
};

fs::path Canonical(const std::string& path) {
  std::error_code ec;
  fs::path p = fs::weakly_canonical(fs::absolute(path), ec);
  return ec ? fs::absolute(path).lexically_normal() : p;
}

/// Parses `text` (the contents of `file`) and, if it names a `base:`, loads
/// the base (recursively) and merges this document over it.
Doc LoadWithBases(const std::string& text, const std::string& file, LoadState* state) {
  Doc doc = ParseDocument(text, file);
  if (!doc.IsMap()) return doc;
  const Doc* base = doc.Find("base");
  if (base == nullptr) return doc;
  if (!base->IsScalar() || base->text.empty()) {
    Fail(base->origin, "base", "expected the path of a base spec file, got " + Describe(*base));
  }
  fs::path base_path(base->text);
  if (base_path.is_relative()) base_path = fs::path(file).parent_path() / base_path;
  const std::string display = base_path.lexically_normal().string();
  const std::string canonical = Canonical(display).string();
  for (size_t i = 0; i < state->chain_canonical.size(); ++i) {
    if (state->chain_canonical[i] == canonical) {
      std::vector<std::string> cycle(state->chain_display.begin() + i, state->chain_display.end());
      cycle.push_back(display);
      std::string arrows;
      for (size_t k = 0; k < cycle.size(); ++k) arrows += (k ? " -> " : "") + cycle[k];
      Fail(base->origin, "base", "cycle in base files: " + arrows);
    }
  }
  std::string base_text, reason;
  if (!ReadText(display, &base_text, &reason)) {
    Fail(base->origin, "base", "cannot read spec file '" + display + "': " + reason);
  }
  state->chain_canonical.push_back(canonical);
  state->chain_display.push_back(display);
  Doc parent = LoadWithBases(base_text, display, state);
  state->chain_canonical.pop_back();
  state->chain_display.pop_back();
  doc.Erase("base");
  return Merge(std::move(parent), std::move(doc));
}

/// Applies one `key.path=value` override to the merged tree.
void ApplyOverride(const std::string& spec, Doc* root) {
  const Origin here{"--set " + spec, 0};
  const size_t eq = spec.find('=');
  if (eq == std::string::npos || eq == 0) {
    Fail(here, "", "expected key.path=value (e.g. inference.rounds=5)");
  }
  const std::string key_path = spec.substr(0, eq);
  const std::string value_text = spec.substr(eq + 1);

  // Split "a.b[2].c" into keys and indices; a segment is a key or an index.
  struct Segment {
    std::string key;
    int64_t index = -1;
  };
  std::vector<Segment> segments;
  {
    size_t i = 0;
    const auto bad = [&](const std::string& why) {
      Fail(here, key_path, "bad key path (" + why + "); expected keys joined by '.' with [i] for items");
    };
    while (i < key_path.size()) {
      size_t end = key_path.find_first_of(".[", i);
      if (end == std::string::npos) end = key_path.size();
      if (end == i) bad("empty key");
      segments.push_back({key_path.substr(i, end - i), -1});
      i = end;
      while (i < key_path.size() && key_path[i] == '[') {
        const size_t close = key_path.find(']', i);
        if (close == std::string::npos) bad("missing ']'");
        const std::string digits = key_path.substr(i + 1, close - i - 1);
        int64_t index = 0;
        auto [ptr, ec] = std::from_chars(digits.data(), digits.data() + digits.size(), index);
        if (digits.empty() || ec != std::errc() || ptr != digits.data() + digits.size() || index < 0) {
          bad("index '" + digits + "' is not a non-negative integer");
        }
        segments.push_back({"", index});
        i = close + 1;
      }
      if (i < key_path.size()) {
        if (key_path[i] != '.') bad("unexpected '" + std::string(1, key_path[i]) + "'");
        ++i;
        if (i == key_path.size()) bad("trailing '.'");
      }
    }
  }
  if (segments.front().key == "base") {
    Fail(here, "base", "base: cannot be overridden with --set; edit the spec file");
  }

  Doc value;
  try {
    value = FromYaml(YAML::Load(value_text), here, key_path, false);
  } catch (const YAML::Exception& e) {
    Fail(here, key_path, "value is not valid YAML: " + e.msg);
  }

  Doc* node = root;
  std::string path;
  for (const Segment& s : segments) {
    if (s.index < 0) {
      if (node->IsNull()) node->kind = Doc::Kind::kMap;  // --set creates missing maps
      if (!node->IsMap()) {
        Fail(here, path.empty() ? key_path : path,
             "cannot set key '" + s.key + "' inside " + Describe(*node) + "; expected a map");
      }
      path = Join(path, s.key);
      Doc* child = node->Find(s.key);
      if (child == nullptr) {
        node->keys.push_back(s.key);
        node->items.push_back(Doc{Doc::Kind::kNull, "", true, {}, {}, here, here});
        child = &node->items.back();
      }
      node = child;
    } else {
      if (node->IsNull()) node->kind = Doc::Kind::kSeq;
      if (!node->IsSeq()) {
        Fail(here, path, "cannot index [" + std::to_string(s.index) + "] into " + Describe(*node) +
                             "; expected a sequence");
      }
      const size_t size = node->items.size();
      if (static_cast<size_t>(s.index) > size) {
        Fail(here, Index(path, s.index),
             "index out of range: the sequence has " + std::to_string(size) +
                 " items (use [" + std::to_string(size) + "] to append one)");
      }
      if (static_cast<size_t>(s.index) == size) {
        node->items.push_back(Doc{Doc::Kind::kNull, "", true, {}, {}, here, here});
      }
      path = Index(path, s.index);
      node = &node->items[s.index];
    }
  }
  // The key now holds what --set wrote: a missing key inside it is the override's.
  *node = std::move(value);
  node->key_origin = here;
}

// ---------------------------------------------------------------------------
// Doc -> YAML text (resolved_yaml)
// ---------------------------------------------------------------------------

bool AllScalars(const Doc& d) {
  return std::all_of(d.items.begin(), d.items.end(),
                     [](const Doc& c) { return c.IsScalar() || c.IsNull(); });
}

void Emit(YAML::Emitter& out, const Doc& d, bool in_seq) {
  switch (d.kind) {
    case Doc::Kind::kNull:
      out << YAML::Null;
      break;
    case Doc::Kind::kScalar:
      // Quoted scalars stay quoted so that a string never becomes a number.
      if (!d.plain) out << YAML::DoubleQuoted;
      out << d.text;
      break;
    case Doc::Kind::kSeq:
      if (AllScalars(d)) out << YAML::Flow;
      out << YAML::BeginSeq;
      for (const auto& item : d.items) Emit(out, item, true);
      out << YAML::EndSeq;
      break;
    case Doc::Kind::kMap:
      // Small maps inside sequences (parameters) read best on one line.
      if (d.items.empty() || (in_seq && AllScalars(d))) out << YAML::Flow;
      out << YAML::BeginMap;
      for (size_t i = 0; i < d.keys.size(); ++i) {
        out << YAML::Key << d.keys[i] << YAML::Value;
        Emit(out, d.items[i], false);
      }
      out << YAML::EndMap;
      break;
  }
}

// ---------------------------------------------------------------------------
// Validation: typed getters
// ---------------------------------------------------------------------------

/// Checks that `d` is a map whose keys are all in `allowed`.
void CheckMap(const Doc& d, const std::string& path, const std::vector<std::string>& allowed) {
  if (!d.IsMap()) {
    Fail(d.origin, path, "expected a map with keys " + JoinList(allowed) + ", got " + Describe(d));
  }
  for (size_t i = 0; i < d.keys.size(); ++i) {
    const std::string& key = d.keys[i];
    if (std::find(allowed.begin(), allowed.end(), key) == allowed.end()) {
      std::string hint = Suggestion(key, allowed);
      if (hint.empty()) hint = " (known keys: " + JoinList(allowed) + ")";
      Fail(d.items[i].key_origin, Join(path, key), "unknown key '" + key + "'" + hint);
    }
  }
}

const Doc& Require(const Doc& map, const std::string& path, const std::string& key,
                   const std::string& expected) {
  const Doc* d = map.Find(key);
  if (d == nullptr) {
    Fail(map.key_origin, Join(path, key), "required key is missing; expected " + expected);
  }
  return *d;
}

bool IsIntegerText(const std::string& s) {
  static const std::regex kInteger("[-+]?[0-9]+");
  return std::regex_match(s, kInteger);
}

/// A YAML 1.2 core-schema float (decimal, exponent, .inf, .nan).
bool ParseNumberText(const std::string& s, double* out) {
  static const std::regex kDecimal(R"([-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?)");
  static const std::regex kInf(R"([-+]?\.(inf|Inf|INF))");
  static const std::regex kNan(R"(\.(nan|NaN|NAN))");
  if (std::regex_match(s, kInf)) {
    *out = s[0] == '-' ? -std::numeric_limits<double>::infinity() : std::numeric_limits<double>::infinity();
    return true;
  }
  if (std::regex_match(s, kNan)) {
    *out = std::numeric_limits<double>::quiet_NaN();
    return true;
  }
  if (!std::regex_match(s, kDecimal)) return false;
  const char* begin = s.data() + (s[0] == '+' ? 1 : 0);
  const char* end = s.data() + s.size();
  auto [ptr, ec] = std::from_chars(begin, end, *out);
  if (ec == std::errc::result_out_of_range) {
    // from_chars leaves the value unset; an overflowing literal is infinite.
    *out = (s[0] == '-' ? -1.0 : 1.0) * std::numeric_limits<double>::infinity();
    return true;
  }
  return ec == std::errc() && ptr == end;
}

/// An integer in [min, max]. Integral floats (1e8, 200.0) are accepted so that
/// large counts can be written in exponent form.
int64_t GetInt(const Doc& d, const std::string& path, int64_t min,
               int64_t max = std::numeric_limits<int64_t>::max()) {
  std::string expected = "an integer >= " + std::to_string(min);
  if (max != std::numeric_limits<int64_t>::max()) {
    expected = "an integer in [" + std::to_string(min) + ", " + std::to_string(max) + "]";
  }
  bool ok = false;
  int64_t v = 0;
  if (d.IsScalar() && d.plain) {
    if (IsIntegerText(d.text)) {
      const char* begin = d.text.data() + (d.text[0] == '+' ? 1 : 0);
      auto [ptr, ec] = std::from_chars(begin, d.text.data() + d.text.size(), v);
      ok = ec == std::errc() && ptr == d.text.data() + d.text.size();
    } else if (double x = 0; ParseNumberText(d.text, &x) && std::isfinite(x) &&
                             x == std::floor(x) && std::fabs(x) <= 9.007199254740992e15) {
      v = static_cast<int64_t>(x);
      ok = true;
    }
  }
  if (!ok || v < min || v > max) Fail(d.origin, path, "expected " + expected + ", got " + Describe(d));
  return v;
}

uint64_t GetUInt64(const Doc& d, const std::string& path) {
  uint64_t v = 0;
  bool ok = false;
  if (d.IsScalar() && d.plain && !d.text.empty() &&
      std::all_of(d.text.begin(), d.text.end(), [](char c) { return c >= '0' && c <= '9'; })) {
    auto [ptr, ec] = std::from_chars(d.text.data(), d.text.data() + d.text.size(), v);
    ok = ec == std::errc() && ptr == d.text.data() + d.text.size();
  }
  if (!ok) Fail(d.origin, path, "expected an unsigned 64-bit integer, got " + Describe(d));
  return v;
}

/// A finite number accepted by `in_range`; `expected` names the range ("a number > 0").
double GetNumber(const Doc& d, const std::string& path, const std::string& expected,
                 const std::function<bool(double)>& in_range = nullptr) {
  double v = 0;
  const bool ok = d.IsScalar() && d.plain && ParseNumberText(d.text, &v) && std::isfinite(v) &&
                  (!in_range || in_range(v));
  if (!ok) Fail(d.origin, path, "expected " + expected + ", got " + Describe(d));
  return v;
}

bool GetBool(const Doc& d, const std::string& path) {
  if (d.IsScalar() && d.plain) {
    if (d.text == "true" || d.text == "True" || d.text == "TRUE") return true;
    if (d.text == "false" || d.text == "False" || d.text == "FALSE") return false;
  }
  Fail(d.origin, path, "expected true or false, got " + Describe(d));
}

/// Any scalar, quoted or plain; `expected` describes what it should be.
std::string GetString(const Doc& d, const std::string& path, const std::string& expected) {
  if (!d.IsScalar() || d.text.empty()) Fail(d.origin, path, "expected " + expected + ", got " + Describe(d));
  return d.text;
}

/// Numbers for a vector key: a sequence of finite numbers.
std::vector<double> GetNumbers(const Doc& d, const std::string& path, const std::string& expected) {
  if (!d.IsSeq()) Fail(d.origin, path, "expected " + expected + ", got " + Describe(d));
  std::vector<double> out;
  for (size_t i = 0; i < d.items.size(); ++i) {
    out.push_back(GetNumber(d.items[i], Index(path, i), "a finite number"));
  }
  return out;
}

// ---------------------------------------------------------------------------
// Validation: the schema, section by section
// ---------------------------------------------------------------------------

void ParseParameters(const Doc& root, std::vector<ParameterSpec>* out) {
  const std::string expected = "a non-empty sequence of {name, low, high} maps";
  const Doc& seq = Require(root, "", "parameters", expected);
  if (!seq.IsSeq() || seq.items.empty()) Fail(seq.origin, "parameters", "expected " + expected + ", got " +
                                                (seq.IsSeq() ? "an empty sequence" : Describe(seq)));
  static const std::regex kIdentifier("[A-Za-z_][A-Za-z0-9_]*");
  for (size_t i = 0; i < seq.items.size(); ++i) {
    const Doc& item = seq.items[i];
    const std::string path = Index("parameters", i);
    CheckMap(item, path, {"name", "low", "high"});
    ParameterSpec p;
    const Doc& name = Require(item, path, "name", "an identifier");
    p.name = GetString(name, path + ".name", "an identifier ([A-Za-z_][A-Za-z0-9_]*)");
    if (!std::regex_match(p.name, kIdentifier)) {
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
    out->push_back(p);
  }
}

/// Finds `relative` against the spec's folder, then the current directory.
std::string ResolveExisting(const std::string& relative, const std::string& spec_dir, bool* found) {
  std::vector<fs::path> candidates;
  fs::path p(relative);
  if (p.is_absolute()) {
    candidates.push_back(p);
  } else {
    candidates.push_back(fs::path(spec_dir.empty() ? "." : spec_dir) / p);
    candidates.push_back(fs::current_path() / p);
  }
  std::string looked;
  for (const auto& c : candidates) {
    std::error_code ec;
    if (fs::is_regular_file(c, ec)) {
      *found = true;
      return fs::absolute(c).lexically_normal().string();
    }
    looked += (looked.empty() ? "" : " and ") + c.lexically_normal().string();
  }
  *found = false;
  return looked;
}

/// `simulator.fetchbox` (docs/fetchbox.md), and the checks that type fetchbox
/// puts on the parameters and the policy.
void ParseFetchBox(const Doc& root, const Doc& s, const std::vector<ParameterSpec>& parameters,
                   const std::string& spec_dir, envs::SimulatorSpec* sim) {
  const std::string p = "simulator";
  const std::string fp = p + ".fetchbox";
  envs::FetchBoxSpec& o = sim->fetchbox;
  if (const Doc* f = s.Find("fetchbox")) {
    CheckMap(*f, fp, {"model", "task", "start", "puck", "settle_steps", "settle_rest_steps", "pickplace_goal_height",
                      "envs_per_worker"});
    if (const Doc* d = f->Find("model")) {
      o.model = GetString(*d, fp + ".model", "the path of a FetchBox MJCF file");
      bool found = false;
      const std::string resolved = ResolveExisting(o.model, spec_dir, &found);
      if (!found) Fail(d->origin, fp + ".model", "file not found: " + Quote(o.model) + " (looked for " + resolved + ")");
      o.model = resolved;
    }
    if (const Doc* d = f->Find("task")) {
      const std::vector<std::string> tasks = {"push", "pickplace"};
      o.task = GetString(*d, fp + ".task", "one of: " + JoinList(tasks));
      if (std::find(tasks.begin(), tasks.end(), o.task) == tasks.end()) {
        Fail(d->origin, fp + ".task",
             "unknown task " + Quote(o.task) + Suggestion(o.task, tasks) + " (known tasks: " + JoinList(tasks) + ")");
      }
    }
    if (const Doc* d = f->Find("start")) {
      const std::string expected = "[x, y]: the puck's start on the table when theta has no x / y";
      o.start = GetNumbers(*d, fp + ".start", expected);
      if (o.start.size() != 2) Fail(d->origin, fp + ".start", "expected " + expected + ", got " + std::to_string(o.start.size()) + " numbers");
      for (int i = 0; i < 2; ++i) {
        const std::string why = envs::fetchbox::CheckParameter(i == 0 ? "x" : "y", o.start[i], o.start[i]);
        if (!why.empty()) Fail(d->origin, fp + ".start", why);
      }
    }
    if (const Doc* pk = f->Find("puck")) {
      const std::string pp = fp + ".puck";
      CheckMap(*pk, pp, {"mass", "radius", "half_height", "sliding_friction", "torsional_friction", "rolling_friction"});
      const auto positive = [](double v) { return v > 0; };
      const std::pair<const char*, double*> fields[] = {
          {"mass", &o.puck.mass}, {"radius", &o.puck.radius}, {"half_height", &o.puck.half_height},
          {"sliding_friction", &o.puck.sliding_friction}, {"torsional_friction", &o.puck.torsional_friction},
          {"rolling_friction", &o.puck.rolling_friction}};
      for (const auto& [key, field] : fields) {
        if (const Doc* d = pk->Find(key)) *field = GetNumber(*d, pp + "." + key, "a number > 0", positive);
      }
    }
    if (const Doc* d = f->Find("settle_steps")) o.settle_steps = GetInt(*d, fp + ".settle_steps", 0);
    if (const Doc* d = f->Find("settle_rest_steps")) o.settle_rest_steps = GetInt(*d, fp + ".settle_rest_steps", 0);
    if (const Doc* d = f->Find("pickplace_goal_height")) {
      o.pickplace_goal_height = GetNumber(*d, fp + ".pickplace_goal_height", "a number > 0 (metres above the table top)",
                                          [](double v) { return v > 0; });
    }
    if (const Doc* d = f->Find("envs_per_worker")) o.envs_per_worker = GetInt(*d, fp + ".envs_per_worker", 1);
  }
  if (sim->type != "fetchbox") return;
  if (sim->policy.empty()) {
    Fail(s.key_origin, p + ".policy",
         "required key is missing when simulator.type is fetchbox; expected the path of a TorchScript policy file");
  }
  // Columns are matched by name: every name must be one FetchBox knows, with a usable range.
  const Doc& seq = *root.Find("parameters");
  for (size_t i = 0; i < parameters.size(); ++i) {
    const ParameterSpec& q = parameters[i];
    const std::string why = envs::fetchbox::CheckParameter(q.name, q.low, q.high);
    if (why.empty()) continue;
    const Doc& item = seq.items[i];
    const bool name_problem = why.rfind("unknown", 0) == 0;
    const Doc* name = item.Find("name");
    if (name_problem && name != nullptr) {
      Fail(name->origin, Index("parameters", i) + ".name", why + Suggestion(q.name, envs::fetchbox::ParameterNames()));
    }
    Fail(item.origin, Index("parameters", i), why);
  }
}

void ParseSimulator(const Doc& root, const std::vector<ParameterSpec>& parameters, const std::string& spec_dir,
                    envs::SimulatorSpec* sim) {
  const size_t parameter_dim = parameters.size();
  const std::string p = "simulator";
  const Doc& s = Require(root, "", p, "a map with at least 'type'");
  CheckMap(s, p, {"type", "workers", "policy", "command", "linear_gaussian", "kitchen2d", "fetchbox"});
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
  if (const Doc* d = s.Find("workers")) sim->workers = GetInt(*d, p + ".workers", 1);
  if (const Doc* d = s.Find("policy")) {
    sim->policy = GetString(*d, p + ".policy", "the path of a TorchScript policy file");
    bool found = false;
    std::string resolved = ResolveExisting(sim->policy, spec_dir, &found);
    if (!found) Fail(d->origin, p + ".policy", "file not found: " + Quote(sim->policy) + " (looked for " + resolved + ")");
    sim->policy = resolved;
  }

  const std::string cp = p + ".command";
  const Doc* command = s.Find("command");
  if (command != nullptr) {
    CheckMap(*command, cp, {"argv", "timeout_s", "outputs"});
    if (const Doc* argv = command->Find("argv")) {
      const std::string expected = "a non-empty sequence of strings (program and arguments)";
      if (!argv->IsSeq() || argv->items.empty()) {
        Fail(argv->origin, cp + ".argv",
             "expected " + expected + ", got " + (argv->IsSeq() ? "an empty sequence" : Describe(*argv)));
      }
      for (size_t i = 0; i < argv->items.size(); ++i) {
        sim->command.argv.push_back(GetString(argv->items[i], Index(cp + ".argv", i), "a non-empty string"));
      }
    }
    if (const Doc* d = command->Find("timeout_s")) {
      sim->command.timeout_s = GetNumber(*d, cp + ".timeout_s", "a number > 0 (seconds)", [](double v) { return v > 0; });
    }
    if (const Doc* d = command->Find("outputs")) sim->command.outputs = GetInt(*d, cp + ".outputs", 1);
  }
  if (sim->type == "command" && sim->command.argv.empty()) {
    const Origin& where = command != nullptr ? command->key_origin : s.key_origin;
    Fail(where, cp + ".argv",
         "required key is missing when simulator.type is command; expected a non-empty sequence of strings");
  }

  const std::string lp = p + ".linear_gaussian";
  if (const Doc* lg = s.Find("linear_gaussian")) {
    CheckMap(*lg, lp, {"matrix", "offset", "noise_std"});
    const std::string d_text = std::to_string(parameter_dim);
    if (const Doc* m = lg->Find("matrix")) {
      if (!m->IsSeq()) {
        Fail(m->origin, lp + ".matrix",
             "expected a sequence of rows of " + d_text + " numbers (one per parameter), got " + Describe(*m));
      }
      for (size_t r = 0; r < m->items.size(); ++r) {
        const std::string rp = Index(lp + ".matrix", r);
        std::vector<double> row = GetNumbers(m->items[r], rp, "a row of " + d_text + " numbers");
        if (row.size() != parameter_dim) {
          Fail(m->items[r].origin, rp,
               "expected a row of " + d_text + " numbers (one per parameter), got " + std::to_string(row.size()));
        }
        sim->linear_gaussian.matrix.push_back(std::move(row));
      }
    }
    const size_t rows = sim->linear_gaussian.matrix.empty() ? parameter_dim : sim->linear_gaussian.matrix.size();
    if (const Doc* o = lg->Find("offset")) {
      const std::string expected = std::to_string(rows) + " numbers (one per matrix row)";
      sim->linear_gaussian.offset = GetNumbers(*o, lp + ".offset", expected);
      if (sim->linear_gaussian.offset.size() != rows) {
        Fail(o->origin, lp + ".offset",
             "expected " + expected + ", got " + std::to_string(sim->linear_gaussian.offset.size()));
      }
    }
    if (const Doc* d = lg->Find("noise_std")) {
      sim->linear_gaussian.noise_std = GetNumber(*d, lp + ".noise_std", "a number > 0", [](double v) { return v > 0; });
    }
  }

  const std::string kp = p + ".kitchen2d";
  if (const Doc* k = s.Find("kitchen2d")) {
    envs::Kitchen2dSpec& o = sim->kitchen2d;
    CheckMap(*k, kp, {"target_width", "target_height", "source_width", "source_height", "literal", "snapshot_png",
                      "snapshot_row"});
    const auto positive = [](double v) { return v > 0; };
    const std::string metres = "a number > 0 (metres)";
    if (const Doc* d = k->Find("target_width")) o.target_width = GetNumber(*d, kp + ".target_width", metres, positive);
    if (const Doc* d = k->Find("target_height")) o.target_height = GetNumber(*d, kp + ".target_height", metres, positive);
    if (const Doc* d = k->Find("source_width")) o.source_width = GetNumber(*d, kp + ".source_width", metres, positive);
    if (const Doc* d = k->Find("source_height")) o.source_height = GetNumber(*d, kp + ".source_height", metres, positive);
    if (const Doc* d = k->Find("literal")) o.literal = GetBool(*d, kp + ".literal");
    if (const Doc* d = k->Find("snapshot_png")) o.snapshot_png = GetString(*d, kp + ".snapshot_png", "a PNG file path");
    if (const Doc* d = k->Find("snapshot_row")) o.snapshot_row = GetInt(*d, kp + ".snapshot_row", 0);
    // The cups together: the walls, the gripper's opening, Kitchen2D's liquid fit check.
    const envs::kitchen2d::CupContext cups{o.target_width, o.target_height, o.source_width, o.source_height};
    if (const std::string why = envs::kitchen2d::CheckContext(cups); !why.empty()) Fail(k->origin, kp, why);
  }
  if (sim->type == "kitchen2d_pour" && parameter_dim != 4) {
    Fail(s.Find("type")->origin, p + ".type",
         "kitchen2d_pour takes 4 parameters (grasp_ratio, rel_x, rel_y, dangle), the spec has " +
             std::to_string(parameter_dim));
  }
  ParseFetchBox(root, s, parameters, spec_dir, sim);
}

void ParseCondition(const Doc& c, const std::string& p, int64_t context_dim, ConditionRule* rule) {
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
           "unknown rule " + Quote(name) + Suggestion(name, rules) + " (known rules: " + JoinList(rules) + ")");
    }
  } else if (value != nullptr && quantile != nullptr) {
    Fail(c.origin, p, "give either value (a fixed context) or quantile, not both");
  } else {
    // The rule may be left implicit when the other key says it.
    name = value != nullptr ? "fixed" : quantile != nullptr ? "quantile" : "max_reward";
  }
  if (quantile != nullptr && name != "quantile") {
    Fail(quantile->key_origin, p + ".quantile", "only used with rule: quantile (the rule is " + name + ")");
  }
  if (value != nullptr && name != "fixed") {
    Fail(value->key_origin, p + ".value", "only used with rule: fixed (the rule is " + name + ")");
  }
  if (name == "max_reward") {
    rule->kind = ConditionRule::Kind::kMaxReward;
  } else if (name == "quantile") {
    rule->kind = ConditionRule::Kind::kQuantile;
    if (quantile != nullptr) {
      rule->quantile = GetNumber(*quantile, p + ".quantile", "a number in (0, 1]",
                                 [](double v) { return v > 0 && v <= 1; });
    }
  } else {
    rule->kind = ConditionRule::Kind::kFixed;
    const std::string expected = std::to_string(context_dim) + " number" + (context_dim == 1 ? "" : "s") +
                                 " (one per simulator output)";
    if (value == nullptr) Fail(c.key_origin, p + ".value", "required key is missing for rule: fixed; expected " + expected);
    rule->value = GetNumbers(*value, p + ".value", "a sequence of " + expected);
    if (static_cast<int64_t>(rule->value.size()) != context_dim) {
      Fail(value->origin, p + ".value", "expected " + expected + ", got " + std::to_string(rule->value.size()));
    }
  }
}

void ParseInference(const Doc& root, int64_t context_dim, const std::vector<ParameterSpec>& parameters,
                    SequentialOptions* inf, flows::MafOptions* flow) {
  const Doc* i = root.Find("inference");
  if (i == nullptr) return;
  const std::string p = "inference";
  CheckMap(*i, p, {"rounds", "simulations_per_round", "condition", "flow", "training", "sampling"});
  if (const Doc* d = i->Find("rounds")) inf->rounds = GetInt(*d, p + ".rounds", 1);
  if (const Doc* d = i->Find("simulations_per_round")) {
    inf->simulations_per_round = GetInt(*d, p + ".simulations_per_round", 2);
  }
  if (const Doc* c = i->Find("condition")) ParseCondition(*c, p + ".condition", context_dim, &inf->condition);

  if (const Doc* f = i->Find("flow")) {
    const std::string fp = p + ".flow";
    CheckMap(*f, fp, {"transforms", "hidden", "blocks", "batch_norm", "support"});
    if (const Doc* d = f->Find("transforms")) flow->transforms(GetInt(*d, fp + ".transforms", 1));
    if (const Doc* d = f->Find("hidden")) flow->hidden(GetInt(*d, fp + ".hidden", 1));
    if (const Doc* d = f->Find("blocks")) flow->blocks(GetInt(*d, fp + ".blocks", 0));
    if (const Doc* d = f->Find("batch_norm")) flow->batch_norm(GetBool(*d, fp + ".batch_norm"));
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
        Fail(d->origin, fp + ".support", "unknown support " + Quote(support) + " (expected " + expected + ")");
      }
    }
  }

  if (const Doc* t = i->Find("training")) {
    const std::string tp = p + ".training";
    TrainingOptions& o = inf->training;
    CheckMap(*t, tp, {"batch_size", "learning_rate", "validation_fraction", "patience", "max_epochs",
                      "clip_norm", "atoms", "combined_loss", "discard_prior_samples", "retrain_from_scratch"});
    const Doc* batch = t->Find("batch_size");
    const Doc* atoms = t->Find("atoms");
    if (batch != nullptr) o.batch_size = GetInt(*batch, tp + ".batch_size", 2);
    if (const Doc* d = t->Find("learning_rate")) {
      o.learning_rate = GetNumber(*d, tp + ".learning_rate", "a number > 0", [](double v) { return v > 0; });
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
    if (const Doc* d = t->Find("combined_loss")) o.combined_loss = GetBool(*d, tp + ".combined_loss");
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
    PosteriorSamplingOptions& o = inf->sampling;
    CheckMap(*s, sp, {"max_batch", "warn_acceptance", "max_proposals", "max_seconds"});
    if (const Doc* d = s->Find("max_batch")) o.max_batch = GetInt(*d, sp + ".max_batch", 1);
    if (const Doc* d = s->Find("warn_acceptance")) {
      o.warn_acceptance = GetNumber(*d, sp + ".warn_acceptance", "a number in [0, 1]",
                                    [](double v) { return v >= 0 && v <= 1; });
    }
    if (const Doc* d = s->Find("max_proposals")) o.max_proposals = GetInt(*d, sp + ".max_proposals", 1);
    if (const Doc* d = s->Find("max_seconds")) {
      o.max_seconds = GetNumber(*d, sp + ".max_seconds", "a finite number of seconds (<= 0 disables the limit)");
    }
  }
}

/// name (required), seed, device, threads: the keys every spec kind shares.
void ParseCommonKeys(const Doc& root, std::string* name_out, uint64_t* seed, std::string* device, int64_t* threads) {
  static const std::regex kName("[A-Za-z0-9_.-]+");
  const std::string name_expected = "a run name matching [A-Za-z0-9_.-]+";
  const Doc& name = Require(root, "", "name", name_expected);
  *name_out = GetString(name, "name", name_expected);
  // "." and ".." match the pattern but would escape the run directory.
  if (!std::regex_match(*name_out, kName) || *name_out == "." || *name_out == "..") {
    Fail(name.origin, "name", "expected " + name_expected + " (not . or ..), got " + Describe(name));
  }
  if (const Doc* d = root.Find("seed")) *seed = GetUInt64(*d, "seed");
  if (const Doc* d = root.Find("device")) {
    static const std::regex kDevice("cpu|cuda(:[0-9]+)?");
    const std::string expected = "a torch device: cpu, cuda or cuda:N";
    *device = GetString(*d, "device", expected);
    if (!std::regex_match(*device, kDevice)) Fail(d->origin, "device", "expected " + expected + ", got " + Describe(*d));
  }
  if (const Doc* d = root.Find("threads")) *threads = GetInt(*d, "threads", 1);
}

/// Validates the merged tree and fills the spec.
ExperimentSpec Validate(const Doc& root, const std::string& path) {
  if (!root.IsMap() || root.items.empty()) {
    Fail({path, 1}, "", "the spec is empty; expected a map with at least name, parameters and simulator");
  }
  CheckMap(root, "", {"name", "seed", "device", "threads", "parameters", "simulator", "inference", "output"});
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
    Fail(type.origin, "simulator", "the simulator reports " + std::to_string(context_dim) + " outputs; expected >= 1");
  }

  ParseInference(root, context_dim, spec.parameters, &spec.inference, &spec.flow);
  spec.flow.features(parameter_dim).context_features(context_dim).seed(spec.seed);
  spec.inference.seed = spec.seed;

  if (const Doc* o = root.Find("output")) {
    CheckMap(*o, "output", {"dir"});
    if (const Doc* d = o->Find("dir")) spec.output.dir = GetString(*d, "output.dir", "a directory path");
  }
  return spec;
}

/// The HER training spec (experiment/her_spec.h).
rl::HerConfig ValidateHer(const Doc& root, const std::string& path) {
  if (!root.IsMap() || root.items.empty()) {
    Fail({path, 1}, "", "the spec is empty; expected a map with at least name, task and output");
  }
  CheckMap(root, "", {"name", "seed", "device", "threads", "workers", "task", "model", "puck", "ddpg", "her", "output"});
  rl::HerConfig c;
  ParseCommonKeys(root, &c.name, &c.seed, &c.device, &c.threads);
  if (const Doc* d = root.Find("workers")) c.workers = GetInt(*d, "workers", 1);
  const std::vector<std::string> tasks = {"reach", "push", "pickplace"};
  const Doc& task = Require(root, "", "task", "one of: " + JoinList(tasks));
  const std::string task_name = GetString(task, "task", "one of: " + JoinList(tasks));
  try {
    c.task = envs::fetch::ParseTask(task_name);
  } catch (const std::invalid_argument&) {
    Fail(task.origin, "task", "unknown task " + Quote(task_name) + Suggestion(task_name, tasks) +
                                  " (known tasks: " + JoinList(tasks) + ")");
  }
  const std::string spec_dir = fs::path(path).parent_path().string();
  if (const Doc* d = root.Find("model")) {
    const std::string model = GetString(*d, "model", "the path of an MJCF file");
    bool found = false;
    const std::string resolved = ResolveExisting(model, spec_dir, &found);
    if (!found) Fail(d->origin, "model", "file not found: " + Quote(model) + " (looked for " + resolved + ")");
    c.model_path = resolved;
  }
  const auto positive = [](double v) { return v > 0; };
  if (const Doc* p = root.Find("puck")) {
    CheckMap(*p, "puck", {"mass", "radius", "half_height", "sliding_friction", "torsional_friction", "rolling_friction"});
    auto get = [&](const char* key, double* out, const std::string& expected) {
      if (const Doc* d = p->Find(key)) *out = GetNumber(*d, std::string("puck.") + key, expected, positive);
    };
    get("mass", &c.puck.mass, "a number > 0 (kg)");
    get("radius", &c.puck.radius, "a number > 0 (m)");
    get("half_height", &c.puck.half_height, "a number > 0 (m)");
    get("sliding_friction", &c.puck.sliding_friction, "a number > 0");
    get("torsional_friction", &c.puck.torsional_friction, "a number > 0");
    get("rolling_friction", &c.puck.rolling_friction, "a number > 0");
  }
  if (const Doc* d = root.Find("ddpg")) {
    rl::DdpgOptions& o = c.ddpg;
    CheckMap(*d, "ddpg", {"hidden", "layers", "lr_actor", "lr_critic", "polyak", "gamma", "action_l2", "max_action",
                          "clip_obs", "clip_range", "norm_eps"});
    auto num = [&](const char* key, double* out, const std::string& expected, const std::function<bool(double)>& ok) {
      if (const Doc* v = d->Find(key)) *out = GetNumber(*v, std::string("ddpg.") + key, expected, ok);
    };
    if (const Doc* v = d->Find("hidden")) o.hidden = GetInt(*v, "ddpg.hidden", 1);
    if (const Doc* v = d->Find("layers")) o.layers = GetInt(*v, "ddpg.layers", 1);
    num("lr_actor", &o.lr_actor, "a number > 0", positive);
    num("lr_critic", &o.lr_critic, "a number > 0", positive);
    num("polyak", &o.polyak, "a number in [0, 1)", [](double v) { return v >= 0 && v < 1; });
    num("gamma", &o.gamma, "a number in (0, 1)", [](double v) { return v > 0 && v < 1; });
    num("action_l2", &o.action_l2, "a number >= 0", [](double v) { return v >= 0; });
    num("max_action", &o.max_action, "a number > 0", positive);
    num("clip_obs", &o.clip_obs, "a number > 0", positive);
    num("clip_range", &o.clip_range, "a number > 0", positive);
    num("norm_eps", &o.norm_eps, "a number > 0", positive);
  }
  if (const Doc* d = root.Find("her")) {
    rl::HerOptions& o = c.her;
    CheckMap(*d, "her", {"epochs", "cycles", "batches", "rollouts_per_cycle", "batch_size", "buffer_episodes",
                         "replay_k", "noise_eps", "random_eps", "test_rollouts", "normalizer_samples",
                         "stop_success", "stop_epochs", "resume_refill_episodes", "grasped_start",
                         "grasped_start_from_epoch"});
    auto integer = [&](const char* key, int64_t* out, int64_t min) {
      if (const Doc* v = d->Find(key)) *out = GetInt(*v, std::string("her.") + key, min);
    };
    auto num = [&](const char* key, double* out, const std::string& expected, const std::function<bool(double)>& ok) {
      if (const Doc* v = d->Find(key)) *out = GetNumber(*v, std::string("her.") + key, expected, ok);
    };
    const auto unit = [](double v) { return v >= 0 && v <= 1; };
    integer("epochs", &o.epochs, 1);
    integer("cycles", &o.cycles, 1);
    integer("batches", &o.batches, 1);
    integer("rollouts_per_cycle", &o.rollouts_per_cycle, 1);
    integer("batch_size", &o.batch_size, 1);
    integer("buffer_episodes", &o.buffer_episodes, 1);
    num("replay_k", &o.replay_k, "a number >= 0", [](double v) { return v >= 0; });
    num("noise_eps", &o.noise_eps, "a number >= 0", [](double v) { return v >= 0; });
    num("random_eps", &o.random_eps, "a number in [0, 1]", unit);
    integer("test_rollouts", &o.test_rollouts, 1);
    if (const Doc* v = d->Find("normalizer_samples")) o.normalizer_samples = GetInt(*v, "her.normalizer_samples", -1);
    num("stop_success", &o.stop_success, "a number in [0, 1] (0 disables)", unit);
    integer("stop_epochs", &o.stop_epochs, 1);
    if (const Doc* v = d->Find("resume_refill_episodes")) {
      o.resume_refill_episodes = GetInt(*v, "her.resume_refill_episodes", -1);
    }
    num("grasped_start", &o.grasped_start, "a fraction in [0, 1]", unit);
    integer("grasped_start_from_epoch", &o.grasped_start_from_epoch, 1);
    if (o.grasped_start > 0 && c.task != envs::fetch::Task::kPickAndPlace) {
      Fail(d->Find("grasped_start")->origin, "her.grasped_start",
           "needs task pickplace (only its gripper opens), task is " + envs::fetch::TaskName(c.task));
    }
    if (o.buffer_episodes < o.rollouts_per_cycle) {
      Fail(d->origin, "her.buffer_episodes", "must hold at least one cycle's rollouts (" +
                                                 std::to_string(o.rollouts_per_cycle) + ")");
    }
  }
  const Doc& out = Require(root, "", "output", "a map with training_dir (and policy)");
  CheckMap(out, "output", {"training_dir", "policy", "final_eval_episodes"});
  c.training_dir = GetString(Require(out, "output", "training_dir", "a directory path"), "output.training_dir",
                             "a directory path");
  if (const Doc* d = out.Find("policy")) c.policy_out = GetString(*d, "output.policy", "a .pt file path");
  if (const Doc* d = out.Find("final_eval_episodes")) c.final_eval_episodes = GetInt(*d, "output.final_eval_episodes", 0);
  return c;
}

/// The merged tree of a spec text: `base:` files, then `--set` overrides.
Doc MergedTree(const std::string& text, const std::string& path, const std::vector<std::string>& overrides) {
  LoadState state;
  state.chain_canonical.push_back(Canonical(path).string());
  state.chain_display.push_back(path);
  Doc root = LoadWithBases(text, path, &state);
  if (root.IsNull()) root.kind = Doc::Kind::kMap;  // an empty file plus --set keys
  for (const auto& o : overrides) ApplyOverride(o, &root);
  PruneNulls(&root);
  return root;
}

/// The merged tree re-emitted as YAML (the resolved spec a run records).
std::string ResolvedYaml(const Doc& root, const std::string& path) {
  YAML::Emitter out;
  Emit(out, root, false);
  if (!out.good()) throw SpecError(path + ": cannot re-emit the spec: " + out.GetLastError());
  return std::string(out.c_str()) + "\n";
}

/// The task-selection spec (experiment/task_selection.h).
TaskSelectionSpec ValidateTaskSelection(const Doc& root, const std::string& path) {
  if (!root.IsMap() || root.items.empty()) Fail({path, 1}, "", "the spec is empty; expected name, policies and subsets");
  CheckMap(root, "", {"name", "seed", "trials", "belief", "policies", "subsets", "output"});
  TaskSelectionSpec t;
  std::string device;
  int64_t threads = 1;
  ParseCommonKeys(root, &t.name, &t.seed, &device, &threads);
  if (const Doc* d = root.Find("trials")) t.trials = GetInt(*d, "trials", 1);
  if (const Doc* b = root.Find("belief")) {
    CheckMap(*b, "belief", {"centre_mean", "centre_std", "width", "samples", "rollouts"});
    const auto positive = [](double v) { return v > 0; };
    if (const Doc* d = b->Find("centre_mean")) t.belief.centre_mean = GetNumber(*d, "belief.centre_mean", "a number in [0, 1]", [](double v) { return v >= 0 && v <= 1; });
    if (const Doc* d = b->Find("centre_std")) t.belief.centre_std = GetNumber(*d, "belief.centre_std", "a number > 0", positive);
    if (const Doc* d = b->Find("width")) t.belief.width = GetNumber(*d, "belief.width", "a number > 0", positive);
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
    if (!found) Fail(sp.origin, ip + ".spec", "file not found: " + Quote(rel) + " (looked for " + ps.spec + ")");
    if (const Doc* set = item.Find("set")) {
      if (!set->IsSeq()) Fail(set->origin, ip + ".set", "expected a sequence of key.path=value strings");
      for (size_t k = 0; k < set->items.size(); ++k) {
        ps.overrides.push_back(GetString(set->items[k], Index(ip + ".set", k), "a key.path=value string"));
      }
    }
    for (const auto& other : t.policies) {
      if (other.name == ps.name) Fail(item.origin, ip + ".name", "duplicate policy name " + Quote(ps.name));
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
    if (!params.IsSeq() || params.items.empty()) Fail(params.origin, ip + ".parameters", "expected a non-empty sequence of parameter names");
    for (size_t k = 0; k < params.items.size(); ++k) {
      ss.parameters.push_back(GetString(params.items[k], Index(ip + ".parameters", k), "a parameter name"));
    }
    t.subsets.push_back(ss);
  }
  if (const Doc* o = root.Find("output")) {
    CheckMap(*o, "output", {"dir", "certificates"});
    if (const Doc* d = o->Find("dir")) t.output_dir = GetString(*d, "output.dir", "a directory path");
    if (const Doc* d = o->Find("certificates")) {
      t.certificates_dir = GetString(*d, "output.certificates", "a directory path");
    }
  }
  t.source_path = path;
  return t;
}

ExperimentSpec Build(const std::string& text, const std::string& path, const std::vector<std::string>& overrides) {
  const Doc root = MergedTree(text, path, overrides);
  ExperimentSpec spec = Validate(root, path);
  spec.source_path = path;
  spec.resolved_yaml = ResolvedYaml(root, path);
  return spec;
}

}  // namespace

ExperimentSpec LoadSpec(const std::string& path, const std::vector<std::string>& overrides) {
  std::string text, reason;
  if (!ReadText(path, &text, &reason)) throw SpecError(OneLine(path + ": cannot read spec file: " + reason));
  return Build(text, path, overrides);
}

ExperimentSpec ParseSpec(const std::string& yaml_text, const std::string& path,
                         const std::vector<std::string>& overrides) {
  return Build(yaml_text, path, overrides);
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

namespace {
rl::HerConfig BuildHer(const std::string& text, const std::string& path, const std::vector<std::string>& overrides) {
  const Doc root = MergedTree(text, path, overrides);
  rl::HerConfig c = ValidateHer(root, path);
  c.source_path = path;
  c.resolved_yaml = ResolvedYaml(root, path);
  return c;
}
}  // namespace

rl::HerConfig LoadHerSpec(const std::string& path, const std::vector<std::string>& overrides) {
  std::string text, reason;
  if (!ReadText(path, &text, &reason)) throw SpecError(OneLine(path + ": cannot read spec file: " + reason));
  return BuildHer(text, path, overrides);
}

rl::HerConfig ParseHerSpec(const std::string& yaml_text, const std::string& path,
                           const std::vector<std::string>& overrides) {
  return BuildHer(yaml_text, path, overrides);
}

TaskSelectionSpec LoadTaskSelectionSpec(const std::string& path, const std::vector<std::string>& overrides) {
  std::string text, reason;
  if (!ReadText(path, &text, &reason)) throw SpecError(OneLine(path + ": cannot read spec file: " + reason));
  return ValidateTaskSelection(MergedTree(text, path, overrides), path);
}

}  // namespace ivpost::experiment
