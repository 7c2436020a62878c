// The batch line protocol of the `command` simulator (see the header).

#include "ivpost/envs/command/command_protocol.h"

#include <spdlog/fmt/fmt.h>

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstdlib>
#include <system_error>
#include <vector>

namespace ivpost::envs::command {

std::string Quote(std::string_view s) {
  std::string out(s.substr(0, kMaxQuote));
  if (s.size() > kMaxQuote) out += "...";
  return "'" + out + "'";
}

std::string FormatSeconds(double s) {
  if (std::fabs(s * 10 - std::round(s * 10)) < 1e-9) return fmt::format("{:.1f} s", s);
  return fmt::format("{:g} s", s);
}

std::string FormatRequest(const float* theta, int64_t n, int64_t d) {
  std::string request = fmt::format("batch {} {}\n", n, d);
  request.reserve(request.size() + static_cast<size_t>(n * std::max<int64_t>(d, 1) * 16));
  char num[64];
  for (int64_t r = 0; r < n; ++r) {
    for (int64_t c = 0; c < d; ++c) {
      if (c) request.push_back(' ');
      auto res = std::to_chars(num, num + sizeof num, theta[r * d + c]);
      request.append(num, res.ptr);
    }
    request.push_back('\n');
  }
  return request;
}

bool ParseNumber(std::string_view tok, float* out) {
  std::string_view body = tok;
  if (!body.empty() && body.front() == '+') body.remove_prefix(1);
  if (body.size() < tok.size() && (body.empty() || body.front() == '-')) return false;  // "+-1"

  float v = 0.0f;
  auto res = std::from_chars(body.data(), body.data() + body.size(), v);
  if (res.ptr != body.data() + body.size()) return false;
  if (res.ec == std::errc::result_out_of_range) {
    // from_chars leaves v unset on overflow/underflow; strtof says which.
    std::string copy(body);
    v = std::strtof(copy.c_str(), nullptr);
  } else if (res.ec != std::errc()) {
    return false;
  }
  *out = v;
  return true;
}

std::string ParseAnswerLine(std::string_view line, int64_t row, int64_t outputs, float* out) {
  if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
  std::vector<std::string_view> toks;
  size_t i = 0;
  while (i < line.size()) {
    while (i < line.size() && (line[i] == ' ' || line[i] == '\t')) ++i;
    size_t j = i;
    while (j < line.size() && line[j] != ' ' && line[j] != '\t') ++j;
    if (j > i) toks.push_back(line.substr(i, j - i));
    i = j;
  }
  if (static_cast<int64_t>(toks.size()) != outputs) {
    return fmt::format(", row {}: expected {} number{}, got {}: {}", row, outputs,
                       outputs == 1 ? "" : "s", toks.size(), Quote(line));
  }
  for (int64_t c = 0; c < outputs; ++c) {
    if (!ParseNumber(toks[c], out + c)) {
      return fmt::format(", row {}: cannot parse {} as a number", row, Quote(toks[c]));
    }
  }
  return {};
}

std::string TooFewLinesError(int64_t n, int64_t lines) {
  return fmt::format(": expected {} line{}, got {}", n, n == 1 ? "" : "s", lines);
}

std::string TooManyLinesError(int64_t n, std::string_view surplus) {
  return fmt::format(": expected {} line{}, got more: {}", n, n == 1 ? "" : "s", Quote(surplus));
}

std::string StoppedReadingError(int64_t lines, int64_t n) {
  return fmt::format(": the program stopped reading its input with {} of {} rows answered", lines,
                     n);
}

std::string AnsweredEarlyError(int64_t n) {
  return fmt::format(": the program answered all {} rows before reading the whole batch", n);
}

std::string LineTooLongError(int64_t row) {
  return fmt::format(", row {}: answer line longer than {} bytes", row, kMaxLineBytes);
}

std::string OutputBetweenBatchesError(std::string_view extra) {
  return fmt::format(": the program wrote to stdout between batches: {}", Quote(extra));
}

std::string_view FirstLine(std::string_view buffer) { return buffer.substr(0, buffer.find('\n')); }

}  // namespace ivpost::envs::command
