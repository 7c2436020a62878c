// The batch line protocol of the `command` simulator (docs/command_simulator.md):
// the text of a request, the parsing of answer lines, and the wording of the
// protocol errors. No processes here; command_simulator.cc moves the bytes.
#pragma once

#include <cstdint>
#include <string>
#include <string_view>

namespace ivpost::envs::command {

/// Characters of a program's line quoted in an error message.
constexpr size_t kMaxQuote = 200;
/// An answer line longer than this (bytes) is an error.
constexpr size_t kMaxLineBytes = 1 << 20;

/// `s` in single quotes, cut to kMaxQuote characters with "..." appended when
/// longer. Used for every piece of the program's text in a message.
std::string Quote(std::string_view s);

/// "2.0 s", "0.5 s", "0.25 s": one decimal unless the value needs more.
std::string FormatSeconds(double s);

/// The request for one batch: "batch <n> <d>\n", then n lines of d numbers
/// separated by single spaces. theta is row-major [n, d]. Each number is the
/// shortest text that reads back as the same float32 (std::to_chars: at most
/// 9 significant digits, like %.9g, locale-independent).
std::string FormatRequest(const float* theta, int64_t n, int64_t d);

/// Parses one number of an answer line. Locale-independent (from_chars), so a
/// host program that called setlocale() cannot turn "0.5" into a parse error.
/// Accepts what C's strtod accepts for decimals, including nan/inf/infinity in
/// any case and a leading '+'. Parsed straight to float (no double rounding,
/// so the text of any float32 reads back bit for bit); values beyond float
/// range become +-inf, values below it +-0. False for anything else.
bool ParseNumber(std::string_view tok, float* out);

/// Parses answer line `row` (without its '\n'; a trailing '\r' is ignored)
/// into out[0, outputs): numbers separated by spaces or tabs. Returns "" on
/// success, else the error to append to "command simulator '...': batch <k>",
/// e.g. ", row 1: expected 1 number, got 2: '0.5 0.7'".
std::string ParseAnswerLine(std::string_view line, int64_t row, int64_t outputs, float* out);

// The protocol errors found by counting lines, each to append to the same
// "command simulator '...': batch <k>" prefix.

/// stdout ended after `lines` of `n` answers: ": expected 3 lines, got 1".
std::string TooFewLinesError(int64_t n, int64_t lines);
/// A line beyond the n answers: ": expected 1 line, got more: '2'".
std::string TooManyLinesError(int64_t n, std::string_view surplus);
/// The program's stdin closed early: ": the program stopped reading its input
/// with 0 of 10000 rows answered".
std::string StoppedReadingError(int64_t lines, int64_t n);
/// All answers arrived before the whole request was written.
std::string AnsweredEarlyError(int64_t n);
/// A partial answer line beyond kMaxLineBytes.
std::string LineTooLongError(int64_t row);
/// Output between two batches: ": the program wrote to stdout between batches: '7'".
std::string OutputBetweenBatchesError(std::string_view extra);

/// The first line of `buffer` (up to its first '\n', or all of it).
std::string_view FirstLine(std::string_view buffer);

}  // namespace ivpost::envs::command
