// What every fuzz harness shares (fuzz/README.md): the rule that tells a
// correct outcome from a bug, and scratch files for loaders that take a path.
//
// The rule: for any input, a loader either succeeds or throws a std::exception
// whose what() says what is wrong (non-empty; one line where the loader
// promises one line; starting with the file's path where it promises that).
// Anything else is a bug that libFuzzer reports and keeps: a crash, an
// ASan/UBSan report, an abort (a broken promise below calls std::abort), an
// exception that is not a std::exception (it reaches std::terminate), a hang
// (-timeout) or memory beyond -rss_limit_mb / -malloc_limit_mb.
#pragma once

#include <ATen/Parallel.h>
#include <unistd.h>

#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <filesystem>
#include <fstream>
#include <string>
#include <string_view>
#include <vector>

namespace ivpost::fuzz {

/// Prints `what` and the promise it broke, then aborts (libFuzzer saves the input).
[[noreturn]] inline void Broken(const std::string& promise, const std::string& what) {
  std::fprintf(stderr, "\nfuzz: broken promise: %s\nfuzz: message was: %s\n", promise.c_str(),
               what.c_str());
  std::fflush(stderr);
  std::abort();
}

/// What a thrown exception must look like.
struct MessageRules {
  bool one_line = false;              ///< no '\n' in what()
  std::vector<std::string> prefixes;  ///< what() starts with one of these (none: anything)
};

/// Checks one caught exception's message against `rules`.
inline void CheckMessage(const std::exception& e, const MessageRules& rules) {
  const std::string what = e.what() ? e.what() : "";
  if (what.empty()) Broken("an error says what is wrong (empty what())", what);
  if (rules.one_line && what.find('\n') != std::string::npos) Broken("the error is one line", what);
  bool prefixed = rules.prefixes.empty();
  for (const std::string& p : rules.prefixes)
    prefixed = prefixed || what.compare(0, p.size(), p) == 0;
  if (!prefixed) {
    std::string list;
    for (const std::string& p : rules.prefixes) list += (list.empty() ? "'" : " or '") + p + "'";
    Broken("the error starts with " + list, what);
  }
  if (std::getenv("IVPOST_FUZZ_VERBOSE")) std::fprintf(stderr, "  error: %s\n", what.c_str());
}

/// Runs `body`: returning, or throwing a std::exception that satisfies `rules`,
/// is the expected outcome for any input. Returns true when `body` returned.
template <typename F>
bool ExpectCleanOutcome(const MessageRules& rules, F&& body) {
  try {
    body();
    if (std::getenv("IVPOST_FUZZ_VERBOSE")) std::fprintf(stderr, "  ok\n");
    return true;
  } catch (const std::exception& e) {
    CheckMessage(e, rules);
    return false;
  }
}

/// A scratch folder in memory (/dev/shm when it exists, else the temp
/// folder), one per process, removed at exit; loaders that take a path read
/// the input from a file in it.
class ScratchDir {
 public:
  ScratchDir() {
    std::error_code ec;
    std::filesystem::path base = std::filesystem::is_directory("/dev/shm", ec)
                                     ? "/dev/shm"
                                     : std::filesystem::temp_directory_path();
    dir_ = base / ("ivpost_fuzz." + std::to_string(::getpid()));
    std::filesystem::create_directories(dir_);
  }
  ~ScratchDir() {
    std::error_code ec;
    std::filesystem::remove_all(dir_, ec);
  }
  ScratchDir(const ScratchDir&) = delete;
  ScratchDir& operator=(const ScratchDir&) = delete;

  /// Writes `data` to <dir>/<name> (replacing it) and returns the path.
  std::string Write(const std::string& name, std::string_view data) const {
    const std::string path = (dir_ / name).string();
    std::ofstream out(path, std::ios::binary | std::ios::trunc);
    out.write(data.data(), static_cast<std::streamsize>(data.size()));
    out.close();
    if (!out) Broken("the harness can write its scratch file", path);
    return path;
  }
  const std::filesystem::path& path() const { return dir_; }

 private:
  std::filesystem::path dir_;
};

/// Reads fixed-size values off the front of a fuzz input (zeros once it is
/// used up), for harnesses that build a structured file from the bytes.
class ByteReader {
 public:
  ByteReader(const uint8_t* data, size_t size) : data_(data), size_(size) {}
  uint8_t U8() { return pos_ < size_ ? data_[pos_++] : 0; }
  uint64_t U64() {
    uint64_t v = 0;
    for (int i = 0; i < 8; ++i) v |= static_cast<uint64_t>(U8()) << (8 * i);
    return v;
  }
  int64_t I64() { return static_cast<int64_t>(U64()); }
  double F64() {
    const uint64_t bits = U64();
    double d;
    std::memcpy(&d, &bits, sizeof d);
    return d;
  }
  float F32() {
    uint32_t bits = 0;
    for (int i = 0; i < 4; ++i) bits |= static_cast<uint32_t>(U8()) << (8 * i);
    float f;
    std::memcpy(&f, &bits, sizeof f);
    return f;
  }
  /// Everything not read yet.
  std::string Rest() {
    std::string out(reinterpret_cast<const char*>(data_) + pos_, size_ - pos_);
    pos_ = size_;
    return out;
  }

 private:
  const uint8_t* data_;
  size_t size_;
  size_t pos_ = 0;
};

/// False when IVPOST_FUZZ_RAW_TORCH=0: the certificate and checkpoint harnesses
/// then skip raw archives (only their structured inputs run). libtorch's
/// unpickler allocates a string of a length read from the file before it checks
/// that length (a 10 KB certificate asked for 31 GB); without ASan that is a
/// std::bad_alloc the loaders turn into a clean error, but ASan's operator new
/// reports it as a crash, which the fuzzer finds within a minute from the seeds.
/// It is not ours to fix, so tools/fuzz.sh skips raw archives unless asked
/// (--raw-torch); the input is kept in fuzz/upstream/certificate.
inline bool RawTorchArchives() {
  static const bool raw = [] {
    const char* v = std::getenv("IVPOST_FUZZ_RAW_TORCH");
    return v == nullptr || std::string(v) != "0";
  }();
  return raw;
}

/// One torch intra-op thread, set on the first input: the harnesses run one
/// input at a time, and LibTorch's uninstrumented OpenMP pool would only add
/// noise to the sanitizers.
inline void OneTorchThread() {
  static const bool once = [] {
    at::set_num_threads(1);
    return true;
  }();
  (void)once;
}

/// The process's scratch folder.
inline const ScratchDir& Scratch() {
  static const ScratchDir dir;
  return dir;
}

}  // namespace ivpost::fuzz
