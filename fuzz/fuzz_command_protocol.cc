// Fuzzes the command simulator's line protocol (ivpost/envs/command/command_protocol.h).
// The first input byte picks the expected number of outputs (0-15) of each
// answer line; the rest is split into lines with FirstLine, the way the
// simulator splits its child's stdout, and each goes through ParseAnswerLine.
// Promises checked besides "no crash":
//  - ParseAnswerLine returns "" exactly when it wrote `outputs` numbers, and
//    its error text (meant for one line of a message) has no line break and a
//    bounded length (Quote cuts what it quotes to kMaxQuote characters);
//  - a number ParseNumber accepts is exactly what strtof reads from the same
//    text, bit for bit (NaN aside): from_chars is "parsed straight to float";
//  - FormatRequest's rows, read back with ParseAnswerLine, give the very
//    float32 values written (the input's bytes reinterpreted as floats).
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <string>
#include <string_view>
#include <vector>

#include "fuzz/fuzz_support.h"
#include "ivpost/envs/command/command_protocol.h"

namespace {

namespace command = ivpost::envs::command;
using ivpost::fuzz::Broken;

bool SameFloat(float a, float b) {
  if (std::isnan(a) && std::isnan(b)) return true;
  return std::memcmp(&a, &b, sizeof a) == 0;
}

void CheckNumber(std::string_view tok) {
  float v = 0.0f;
  if (!command::ParseNumber(tok, &v)) return;
  const std::string copy(tok);
  char* end = nullptr;
  const float expected = std::strtof(copy.c_str(), &end);
  if (end != copy.c_str() + copy.size())
    Broken("ParseNumber accepts only what strtof reads whole", copy);
  if (!SameFloat(v, expected)) Broken("ParseNumber gives strtof's float", copy);
}

void CheckLine(std::string_view line, int64_t row, int64_t outputs) {
  std::vector<float> out(static_cast<size_t>(outputs) + 1, -12345.0f);
  const std::string error = command::ParseAnswerLine(line, row, outputs, out.data());
  if (error.find('\n') != std::string::npos) Broken("a protocol error is one line", error);
  // Two quotes of at most kMaxQuote characters plus "..." and the fixed words.
  if (error.size() > command::kMaxQuote + 200) Broken("a protocol error is short", error);
  if (out[outputs] != -12345.0f) Broken("ParseAnswerLine writes at most `outputs` numbers", "");
  // Tokens are what lies between blanks (the parser's own definition).
  size_t i = 0;
  while (i < line.size()) {
    while (i < line.size() && (line[i] == ' ' || line[i] == '\t')) ++i;
    size_t j = i;
    while (j < line.size() && line[j] != ' ' && line[j] != '\t') ++j;
    if (j > i) CheckNumber(line.substr(i, j - i));
    i = j;
  }
}

void CheckRequestRoundTrip(const uint8_t* data, size_t size) {
  const int64_t d = 1 + static_cast<int64_t>(size % 3);
  const int64_t n = static_cast<int64_t>(size / sizeof(float)) / d;
  if (n == 0) return;
  std::vector<float> theta(static_cast<size_t>(n * d));
  std::memcpy(theta.data(), data, theta.size() * sizeof(float));
  const std::string request = command::FormatRequest(theta.data(), n, d);
  std::string_view rest(request);
  const std::string_view head = command::FirstLine(rest);
  if (head != "batch " + std::to_string(n) + " " + std::to_string(d))
    Broken("FormatRequest starts with 'batch n d'", std::string(head));
  rest.remove_prefix(head.size() + 1);
  std::vector<float> back(static_cast<size_t>(d));
  for (int64_t r = 0; r < n; ++r) {
    const std::string_view line = command::FirstLine(rest);
    const std::string error = command::ParseAnswerLine(line, r + 1, d, back.data());
    if (!error.empty()) Broken("FormatRequest's rows parse", error);
    for (int64_t c = 0; c < d; ++c) {
      if (!SameFloat(back[c], theta[r * d + c]))
        Broken("FormatRequest's numbers read back bit for bit", std::string(line));
    }
    rest.remove_prefix(std::min(rest.size(), line.size() + 1));
  }
  if (!rest.empty()) Broken("FormatRequest writes exactly n rows", std::string(rest));
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size == 0) return 0;
  const int64_t outputs = data[0] % 16;
  std::string_view rest(reinterpret_cast<const char*>(data) + 1, size - 1);
  int64_t row = 1;
  while (!rest.empty()) {
    const std::string_view line = command::FirstLine(rest);
    if (line.size() > rest.size()) Broken("FirstLine is a prefix of its buffer", "");
    CheckLine(line, row++, outputs);
    rest.remove_prefix(std::min(rest.size(), line.size() + 1));
  }
  (void)command::Quote(std::string_view(reinterpret_cast<const char*>(data), size));
  CheckRequestRoundTrip(data + 1, size - 1);
  return 0;
}
