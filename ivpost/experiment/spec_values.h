// Typed getters and validators on the located YAML tree (spec_tree.h): each
// takes a node and its key path and either returns the value or throws the
// spec's one-line SpecError "<file>:<line>: <key.path>: expected X, got Y".
// Internal to the spec parser.
#pragma once

#include <cstdint>
#include <functional>
#include <limits>
#include <string>
#include <vector>

#include "ivpost/experiment/spec_tree.h"
#include "ivpost/util/worker_pool.h"

namespace ivpost::experiment::spec_detail {

/// "; did you mean 'x'?" when one candidate is close (a typo or two, scaled
/// for long names), else "".
std::string Suggestion(const std::string& word, const std::vector<std::string>& candidates);

/// Checks that `d` is a map whose keys are all in `allowed`.
void CheckMap(const Doc& d, const std::string& path, const std::vector<std::string>& allowed);

/// The value of `key` in `map`; fails "required key is missing; expected <expected>".
const Doc& Require(const Doc& map, const std::string& path, const std::string& key,
                   const std::string& expected);

/// An integer in [min, max]. Integral floats (1e8, 200.0) are accepted so that
/// large counts can be written in exponent form.
int64_t GetInt(const Doc& d, const std::string& path, int64_t min,
               int64_t max = std::numeric_limits<int64_t>::max());
/// The most threads (or worker processes) one count key may ask for (util/worker_pool.h).
inline constexpr int64_t kMaxThreads = util::kMaxThreads;
/// A thread or worker count in [1, kMaxThreads]; the lower bound keeps GetInt's
/// message, the upper one names the limit.
int64_t GetThreadCount(const Doc& d, const std::string& path);
/// `[A-Za-z_][A-Za-z0-9_]*`, checked without std::regex (see spec_values.cc).
bool IsIdentifier(const std::string& s);
/// An unsigned 64-bit integer written in decimal digits (seeds).
uint64_t GetUInt64(const Doc& d, const std::string& path);
/// A finite number accepted by `in_range`; `expected` names the range ("a number > 0").
double GetNumber(const Doc& d, const std::string& path, const std::string& expected,
                 const std::function<bool(double)>& in_range = nullptr);
/// true/True/TRUE or false/False/FALSE, unquoted.
bool GetBool(const Doc& d, const std::string& path);
/// Any scalar, quoted or plain, not empty; `expected` describes what it should be.
std::string GetString(const Doc& d, const std::string& path, const std::string& expected);
/// Numbers for a vector key: a sequence of finite numbers.
std::vector<double> GetNumbers(const Doc& d, const std::string& path, const std::string& expected);

/// Finds `relative` against the spec's folder, then the current directory:
/// the absolute path with *found = true, else the places looked at (" and ").
std::string ResolveExisting(const std::string& relative, const std::string& spec_dir, bool* found);

/// name (required), seed, device, threads: the keys every spec kind shares.
void ParseCommonKeys(const Doc& root, std::string* name_out, uint64_t* seed, std::string* device,
                     int64_t* threads);

}  // namespace ivpost::experiment::spec_detail
