// SHA-256 (NIST FIPS 180-4, "Secure Hash Standard", August 2015, sections 4.1.2,
// 4.2.2, 5.1.1, 5.3.3 and 6.2): the checksum of ivpost's verified archives
// (io/verified_archive.h). Written here to keep util/ free of crypto libraries;
// tests/test_integrity.cc checks it on the FIPS 180-4 / NIST CSRC example vectors.
#pragma once

#include <array>
#include <cstdint>
#include <string>
#include <string_view>

namespace ivpost::util {

/// Incremental SHA-256: Update any number of times, then Digest once.
class Sha256 {
 public:
  Sha256();
  /// Appends `bytes` to the message.
  void Update(std::string_view bytes);
  /// Appends `n` bytes at `data`.
  void Update(const void* data, size_t n);
  /// The 32-byte digest of everything appended (pads the message; call once).
  std::array<uint8_t, 32> Digest();
  /// Digest as 64 lower-case hex digits.
  std::string HexDigest();

 private:
  void Block(const uint8_t* block);

  std::array<uint32_t, 8> h_;
  std::array<uint8_t, 64> buffer_{};
  size_t buffered_ = 0;
  uint64_t length_ = 0;  ///< message length in bytes
};

/// SHA-256 of `bytes` as 64 lower-case hex digits.
std::string Sha256Hex(std::string_view bytes);

}  // namespace ivpost::util
