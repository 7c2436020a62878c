// Typed getters and validators on the located YAML tree (spec_values.h).
#include "ivpost/experiment/spec_values.h"

#include <algorithm>
#include <charconv>
#include <cmath>
#include <filesystem>
#include <system_error>

namespace ivpost::experiment::spec_detail {
namespace {

namespace fs = std::filesystem;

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

bool IsDigit(char c) { return c >= '0' && c <= '9'; }

/// The count of decimal digits at s[i..]; hand-written scanners like this one
/// replace std::regex, whose libstdc++ matcher recurses once per character and
/// overflows the stack on a long scalar (GCC bug 86164).
size_t Digits(const std::string& s, size_t i) {
  size_t n = 0;
  while (i + n < s.size() && IsDigit(s[i + n])) ++n;
  return n;
}

/// `[-+]?[0-9]+`
bool IsIntegerText(const std::string& s) {
  const size_t sign = !s.empty() && (s[0] == '-' || s[0] == '+') ? 1 : 0;
  const size_t n = Digits(s, sign);
  return n > 0 && sign + n == s.size();
}

/// `[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?`
bool IsDecimalText(const std::string& s) {
  size_t i = !s.empty() && (s[0] == '-' || s[0] == '+') ? 1 : 0;
  const size_t whole = Digits(s, i);
  i += whole;
  if (i < s.size() && s[i] == '.') {
    ++i;
    const size_t fraction = Digits(s, i);
    if (whole == 0 && fraction == 0) return false;
    i += fraction;
  } else if (whole == 0) {
    return false;
  }
  if (i < s.size() && (s[i] == 'e' || s[i] == 'E')) {
    ++i;
    if (i < s.size() && (s[i] == '-' || s[i] == '+')) ++i;
    const size_t exponent = Digits(s, i);
    if (exponent == 0) return false;
    i += exponent;
  }
  return i == s.size();
}

/// `[-+]?\.(inf|Inf|INF)`
bool IsInfText(const std::string& s) {
  const size_t sign = !s.empty() && (s[0] == '-' || s[0] == '+') ? 1 : 0;
  const std::string rest = s.substr(sign);
  return rest == ".inf" || rest == ".Inf" || rest == ".INF";
}

/// `\.(nan|NaN|NAN)`
bool IsNanText(const std::string& s) { return s == ".nan" || s == ".NaN" || s == ".NAN"; }

/// A YAML 1.2 core-schema float (decimal, exponent, .inf, .nan).
bool ParseNumberText(const std::string& s, double* out) {
  if (IsInfText(s)) {
    *out = s[0] == '-' ? -std::numeric_limits<double>::infinity()
                       : std::numeric_limits<double>::infinity();
    return true;
  }
  if (IsNanText(s)) {
    *out = std::numeric_limits<double>::quiet_NaN();
    return true;
  }
  if (!IsDecimalText(s)) return false;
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

}  // namespace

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

/// An integer in [min, max]. Integral floats (1e8, 200.0) are accepted so that
/// large counts can be written in exponent form.
int64_t GetInt(const Doc& d, const std::string& path, int64_t min, int64_t max) {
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
  if (!ok || v < min || v > max)
    Fail(d.origin, path, "expected " + expected + ", got " + Describe(d));
  return v;
}

int64_t GetThreadCount(const Doc& d, const std::string& path) {
  const int64_t v = GetInt(d, path, 1);
  if (v > kMaxThreads) {
    Fail(d.origin, path,
         "at most " + std::to_string(kMaxThreads) + " threads, got " + std::to_string(v));
  }
  return v;
}

bool IsIdentifier(const std::string& s) {
  const auto letter = [](char c) {
    return (c >= 'A' && c <= 'Z') || (c >= 'a' && c <= 'z') || c == '_';
  };
  return !s.empty() && letter(s[0]) &&
         std::all_of(s.begin() + 1, s.end(), [&](char c) { return letter(c) || IsDigit(c); });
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
                 const std::function<bool(double)>& in_range) {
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
  if (!d.IsScalar() || d.text.empty())
    Fail(d.origin, path, "expected " + expected + ", got " + Describe(d));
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

/// name (required), seed, device, threads: the keys every spec kind shares.
void ParseCommonKeys(const Doc& root, std::string* name_out, uint64_t* seed, std::string* device,
                     int64_t* threads) {
  const std::string name_expected = "a run name matching [A-Za-z0-9_.-]+";
  const Doc& name = Require(root, "", "name", name_expected);
  *name_out = GetString(name, "name", name_expected);
  // "." and ".." match the pattern but would escape the run directory.
  const bool name_chars = std::all_of(name_out->begin(), name_out->end(), [](char c) {
    return IsDigit(c) || (c >= 'A' && c <= 'Z') || (c >= 'a' && c <= 'z') || c == '_' || c == '.' ||
           c == '-';
  });
  if (!name_chars || *name_out == "." || *name_out == "..") {
    Fail(name.origin, "name",
         "expected " + name_expected + " (not . or ..), got " + Describe(name));
  }
  if (const Doc* d = root.Find("seed")) *seed = GetUInt64(*d, "seed");
  if (const Doc* d = root.Find("device")) {
    const std::string expected = "a torch device: cpu, cuda or cuda:N";
    *device = GetString(*d, "device", expected);
    // cpu|cuda(:[0-9]+)?
    const bool device_ok = *device == "cpu" || *device == "cuda" ||
                           (device->compare(0, 5, "cuda:") == 0 && Digits(*device, 5) > 0 &&
                            5 + Digits(*device, 5) == device->size());
    if (!device_ok) Fail(d->origin, "device", "expected " + expected + ", got " + Describe(*d));
  }
  if (const Doc* d = root.Find("threads")) *threads = GetThreadCount(*d, "threads");
}

}  // namespace ivpost::experiment::spec_detail
