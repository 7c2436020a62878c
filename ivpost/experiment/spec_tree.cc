// The located YAML tree: YAML -> Doc, base: merging, --set overrides, and the
// emitter of resolved_yaml (spec_tree.h).
#include "ivpost/experiment/spec_tree.h"

#include <yaml-cpp/eventhandler.h>
#include <yaml-cpp/yaml.h>

#include <algorithm>
#include <cerrno>
#include <charconv>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <system_error>
#include <utility>

namespace ivpost::experiment::spec_detail {

namespace fs = std::filesystem;

std::string OneLine(std::string s) {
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
    case Doc::Kind::kNull:
      return "nothing (null)";
    case Doc::Kind::kMap:
      return "a map";
    case Doc::Kind::kSeq:
      return "a sequence";
    case Doc::Kind::kScalar:
      break;
  }
  return d.plain ? Quote(d.text) : "the quoted string " + Quote(d.text);
}

std::string JoinList(const std::vector<std::string>& names) {
  std::string out;
  for (size_t i = 0; i < names.size(); ++i) out += (i ? ", " : "") + names[i];
  return out;
}

namespace {

// ---------------------------------------------------------------------------
// YAML -> Doc
// ---------------------------------------------------------------------------

int64_t LineOf(const YAML::Node& n, int64_t fallback) {
  const int line = n.Mark().line;
  return line >= 0 ? line + 1 : fallback;
}

/// What is left of the merged tree's node and character limits (spec_tree.h).
struct TreeBudget {
  int64_t nodes = kMaxTreeNodes;
  int64_t chars = kMaxTreeChars;
};

/// Charges one scalar or key of `size` characters; fails past either limit.
void Charge(size_t size, const Origin& where, const std::string& path, const std::string& what,
            TreeBudget* budget) {
  if (size > kMaxScalarChars) {
    Fail(where, path,
         what + " is " + std::to_string(size) + " characters, longer than " +
             std::to_string(kMaxScalarChars) + " characters (the limit for one scalar)");
  }
  budget->chars -= static_cast<int64_t>(size);
  if (budget->chars < 0) {
    Fail(where, path,
         "the spec holds more than " + std::to_string(kMaxTreeChars) +
             " characters of text once YAML aliases are expanded (the limit for one spec)");
  }
}

/// Converts a yaml-cpp node, charging `budget` for every node it expands (an
/// alias is converted, and charged, once per use). `with_lines` is false for
/// `--set` values, whose "file" is the argument itself.
Doc FromYaml(const YAML::Node& n, const Origin& here, const std::string& path, bool with_lines,
             TreeBudget* budget) {
  if (--budget->nodes < 0) {
    Fail(here, path,
         "the spec has more than " + std::to_string(kMaxTreeNodes) +
             " YAML nodes once aliases are expanded (the limit for one spec)");
  }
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
      Charge(n.Scalar().size(), here, path, "the value", budget);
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
        d.items.push_back(FromYaml(child, o, Index(path, i), with_lines, budget));
        ++i;
      }
      break;
    }
    case YAML::NodeType::Map:
      d.kind = Doc::Kind::kMap;
      for (auto it = n.begin(); it != n.end(); ++it) {
        Origin key_origin = origin_of(it->first, here.line);
        if (!it->first.IsScalar()) {
          Fail(key_origin, path,
               "map keys must be names, got a " +
                   std::string(it->first.IsMap() ? "map" : "sequence"));
        }
        Charge(it->first.Scalar().size(), key_origin, path, "the key " + Quote(it->first.Scalar()),
               budget);
        const std::string key = it->first.Scalar();
        const std::string key_path = Join(path, key);
        if (int64_t prev = d.IndexOf(key); prev >= 0) {
          Fail(key_origin, key_path,
               "duplicate key (first given at line " +
                   std::to_string(d.items[prev].key_origin.line) + ")");
        }
        // yaml-cpp marks an empty value at the *next* token; the key's line is
        // where the user looks.
        Origin value_origin =
            it->second.IsNull() ? key_origin : origin_of(it->second, key_origin.line);
        Doc value = FromYaml(it->second, value_origin, key_path, with_lines, budget);
        value.key_origin = key_origin;
        d.keys.push_back(key);
        d.items.push_back(std::move(value));
      }
      break;
  }
  return d;
}

/// Parses one YAML document from `text`, naming `file` in errors.
/// Counts the documents of a YAML stream as YAML::LoadAll finds them, and
/// notes the line of the second one's root node. Not LoadAll itself: on some
/// malformed input (a lone ",") yaml-cpp 0.7's parser reports an empty
/// document again and again without consuming the token it cannot place, so
/// LoadAll loops, and allocates, for ever (jbeder/yaml-cpp issue #1040, fixed
/// in 0.8 by pull request #1319). Here a document that starts where the one
/// before it started ends the stream (fuzz/regressions/spec).
class DocumentCounter : public YAML::EventHandler {
 public:
  int64_t documents() const { return stalled_ ? documents_ - 1 : documents_; }
  bool stalled() const { return stalled_; }
  /// 1-based line of the second document's root node, or `fallback`.
  int64_t second_line(int64_t fallback) const {
    return second_line_ >= 0 ? second_line_ + 1 : fallback;
  }

  void OnDocumentStart(const YAML::Mark& mark) override {
    if (documents_ > 0 && mark.pos == last_start_.pos) stalled_ = true;
    last_start_ = mark;
    ++documents_;
    root_seen_ = false;
  }
  void OnDocumentEnd() override {}
  void OnNull(const YAML::Mark& mark, YAML::anchor_t) override { Node(mark); }
  void OnAlias(const YAML::Mark& mark, YAML::anchor_t) override { Node(mark); }
  void OnScalar(const YAML::Mark& mark, const std::string&, YAML::anchor_t,
                const std::string&) override {
    Node(mark);
  }
  void OnSequenceStart(const YAML::Mark& mark, const std::string&, YAML::anchor_t,
                       YAML::EmitterStyle::value) override {
    Node(mark);
  }
  void OnSequenceEnd() override {}
  void OnMapStart(const YAML::Mark& mark, const std::string&, YAML::anchor_t,
                  YAML::EmitterStyle::value) override {
    Node(mark);
  }
  void OnMapEnd() override {}

 private:
  void Node(const YAML::Mark& mark) {
    if (documents_ == 2 && !root_seen_) second_line_ = mark.line;
    root_seen_ = true;
  }

  int64_t documents_ = 0;
  bool stalled_ = false;
  bool root_seen_ = false;
  YAML::Mark last_start_;
  int64_t second_line_ = -1;
};

Doc ParseDocument(const std::string& text, const std::string& file, TreeBudget* budget) {
  std::vector<YAML::Node> docs;
  DocumentCounter counter;
  try {
    std::istringstream in(text);
    YAML::Parser parser(in);
    while (parser.HandleNextDocument(counter) && !counter.stalled()) {
    }
    // The first document as LoadAll would have built it (YAML::Load parses
    // exactly that one).
    if (counter.documents() > 0) docs.push_back(YAML::Load(text));
  } catch (const YAML::ParserException& e) {
    Fail({file, e.mark.line >= 0 ? e.mark.line + 1 : 1}, "", "YAML syntax error: " + e.msg);
  } catch (const YAML::Exception& e) {
    Fail({file, e.mark.line >= 0 ? e.mark.line + 1 : 1}, "", "YAML error: " + e.msg);
  }
  if (counter.documents() > 1) {
    Fail({file, counter.second_line(1)}, "",
         "expected one YAML document, found " + std::to_string(counter.documents()));
  }
  if (docs.empty()) return Doc{Doc::Kind::kNull, "", true, {}, {}, {file, 1}, {file, 1}};
  Origin root{file, LineOf(docs[0], 1)};
  Doc d = FromYaml(docs[0], root, "", true, budget);
  if (!d.IsMap() && !d.IsNull()) {
    Fail(d.origin, "", "expected a map of keys at the top level, got " + Describe(d));
  }
  return d;
}

}  // namespace

bool ReadText(const std::string& path, std::string* text, std::string* reason) {
  std::error_code ec;
  if (fs::is_directory(path, ec)) {
    *reason = "is a directory";
    return false;
  }
  // A missing file falls through to open(), whose errno names it.
  const fs::file_status status = fs::status(path, ec);
  if (!ec && fs::exists(status) && !fs::is_regular_file(status)) {
    *reason = "is not a regular file";
    return false;
  }
  std::ifstream in(path, std::ios::binary);
  if (!in) {
    *reason = std::strerror(errno);
    return false;
  }
  // Read at most one byte past the limit: the file may grow while it is read.
  std::string buffer(kMaxSpecFileBytes + 1, '\0');
  in.read(buffer.data(), static_cast<std::streamsize>(buffer.size()));
  if (in.bad()) {
    *reason = std::strerror(errno);
    return false;
  }
  buffer.resize(static_cast<size_t>(in.gcount()));
  if (buffer.size() > kMaxSpecFileBytes) {
    *reason = "is larger than 1 MiB (" + std::to_string(kMaxSpecFileBytes) +
              " bytes), the limit for a spec file";
    return false;
  }
  *text = std::move(buffer);
  return true;
}

namespace {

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
  TreeBudget budget;  ///< shared by every file of the chain and the --set values
};

fs::path Canonical(const std::string& path) {
  std::error_code ec;
  fs::path p = fs::weakly_canonical(fs::absolute(path), ec);
  return ec ? fs::absolute(path).lexically_normal() : p;
}

/// Parses `text` (the contents of `file`) and, if it names a `base:`, loads
/// the base (recursively) and merges this document over it.
Doc LoadWithBases(const std::string& text, const std::string& file, LoadState* state) {
  Doc doc = ParseDocument(text, file, &state->budget);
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
void ApplyOverride(const std::string& spec, Doc* root, TreeBudget* budget) {
  // The argument names itself in errors; one too long to be valid is cut so that
  // the message stays one readable line.
  const Origin here{"--set " + (spec.size() > kMaxScalarChars ? spec.substr(0, 60) + "..." : spec),
                    0};
  const size_t eq = spec.find('=');
  if (eq == std::string::npos || eq == 0) {
    Fail(here, "", "expected key.path=value (e.g. inference.rounds=5)");
  }
  const std::string key_path = spec.substr(0, eq);
  if (key_path.size() > kMaxScalarChars) {
    Fail(here, "",
         "the key path is " + std::to_string(key_path.size()) + " characters, longer than " +
             std::to_string(kMaxScalarChars) + " characters (the limit for one scalar)");
  }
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
      Fail(here, key_path,
           "bad key path (" + why + "); expected keys joined by '.' with [i] for items");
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
        if (digits.empty() || ec != std::errc() || ptr != digits.data() + digits.size() ||
            index < 0) {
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
    value = FromYaml(YAML::Load(value_text), here, key_path, false, budget);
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
        Fail(here, path,
             "cannot index [" + std::to_string(s.index) + "] into " + Describe(*node) +
                 "; expected a sequence");
      }
      const size_t size = node->items.size();
      if (static_cast<size_t>(s.index) > size) {
        Fail(here, Index(path, s.index),
             "index out of range: the sequence has " + std::to_string(size) + " items (use [" +
                 std::to_string(size) + "] to append one)");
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

}  // namespace

/// The merged tree of a spec text: `base:` files, then `--set` overrides.
Doc MergedTree(const std::string& text, const std::string& path,
               const std::vector<std::string>& overrides) {
  if (text.size() > kMaxSpecFileBytes) {
    throw SpecError(path + ": spec text is larger than 1 MiB (" +
                    std::to_string(kMaxSpecFileBytes) + " bytes), the limit for a spec file");
  }
  LoadState state;
  state.chain_canonical.push_back(Canonical(path).string());
  state.chain_display.push_back(path);
  Doc root = LoadWithBases(text, path, &state);
  if (root.IsNull()) root.kind = Doc::Kind::kMap;  // an empty file plus --set keys
  for (const auto& o : overrides) ApplyOverride(o, &root, &state.budget);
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

}  // namespace ivpost::experiment::spec_detail
