// JSON output: values are built as nlohmann::ordered_json (keys keep their
// insertion order, strings are escaped by the library) and written on one line
// with ", " and ": " separators, the layout `ivpost ... --json` has always had.
#pragma once

#include <charconv>
#include <cmath>
#include <nlohmann/json.hpp>
#include <string>

namespace ivpost::io {

using Json = nlohmann::ordered_json;

namespace detail {

inline void AppendJson(const Json& v, std::string* out) {
  if (v.is_object()) {
    out->push_back('{');
    bool first = true;
    for (auto it = v.begin(); it != v.end(); ++it) {
      if (!first) out->append(", ");
      first = false;
      out->append(Json(it.key()).dump());
      out->append(": ");
      AppendJson(it.value(), out);
    }
    out->push_back('}');
  } else if (v.is_array()) {
    out->push_back('[');
    for (size_t i = 0; i < v.size(); ++i) {
      if (i) out->append(", ");
      AppendJson(v[i], out);
    }
    out->push_back(']');
  } else if (v.is_number_float()) {
    // Shortest text that reads back to exactly this double (std::to_chars, as
    // the CSV writer): 1.0 is "1", 0.1 is "0.1". JSON has no NaN or infinity.
    const double d = v.get<double>();
    if (!std::isfinite(d)) {
      out->append("null");
      return;
    }
    char buf[32];
    auto res = std::to_chars(buf, buf + sizeof(buf), d);
    out->append(buf, res.ptr);
  } else {
    // Strings are escaped; bytes that are not UTF-8 become U+FFFD instead of throwing.
    out->append(v.dump(-1, ' ', false, Json::error_handler_t::replace));
  }
}

}  // namespace detail

/// `value` as one line of JSON text (no trailing newline): ", " between
/// items, ": " after keys, finite doubles in their shortest round-trip form,
/// NaN and infinities as null.
inline std::string JsonLine(const Json& value) {
  std::string out;
  detail::AppendJson(value, &out);
  return out;
}

}  // namespace ivpost::io
