// Verified torch archives: the one integrity mechanism of every certificate and
// checkpoint ivpost writes (inference/certificate.cc, inference/sequential.cc,
// inference/dataset.cc, rl/her_trainer.cc).
//
// The file stays a plain LibTorch archive (a zip of records: data.pkl, the
// tensors' data/<n>, code/, version), which torch.jit.load and Python's
// zipfile open as before; one record is added beside the others,
// `<archive>/ivpost_integrity`, a text of two lines:
//
//   ivpost-integrity 1
//   sha256 <64 hex digits>
//
// The digest is SHA-256 (FIPS 180-4) of the first line (with its newline)
// followed by every other record, sorted by name (bytewise), each as
// u64le(name length) name u64le(data length) data; names are those inside the
// archive folder ("data.pkl", "data/0", ...). It covers every byte torch reads:
// the tensors' bytes and, through data.pkl, their dtypes, shapes and strides,
// and every key and value (metadata, format versions). Zip headers are not
// hashed: a damaged header either makes the zip unreadable or moves a record,
// which then no longer hashes to the digest. The loader checks the digest
// before torch parses anything. tools/archive_integrity.py implements the same
// check in Python.
//
// Files written before this existed have no record; they load with one
// warning (see LoadVerifiedArchive) and `ivpost upgrade` adds it. A file this
// code writes also carries the integer key `ivpost_integrity` in data.pkl, so
// that one whose record was lost reads as corrupt, not as an old file.
#pragma once

#include <ATen/core/Tensor.h>
#include <torch/serialize/input-archive.h>
#include <torch/serialize/output-archive.h>

#include <cstdint>
#include <functional>
#include <iosfwd>
#include <string>

namespace ivpost::io {

/// The first line of an error's message, without a c10::Error's backtrace, at
/// most 200 characters: for one-line errors that quote LibTorch.
std::string ErrorFirstLine(const std::exception& e);

/// The integrity record's version (its first line); loaders refuse newer ones.
constexpr int64_t kIntegrityFormatVersion = 1;

/// The integrity record's name inside the archive folder.
constexpr const char* kIntegrityRecordName = "ivpost_integrity";

/// Adds the data.pkl marker to `archive`, serializes it, adds the integrity
/// record and writes the file atomically (util::AtomicWriteBytes). Throws one
/// std::runtime_error naming `path` ("<path>: cannot write: ...").
void SaveVerifiedArchive(torch::serialize::OutputArchive& archive, const std::string& path);

/// SaveVerifiedArchive for any torch zip: `write` serializes it (for example
/// `jit::Module::save(out)`), the integrity record is added, the file written
/// atomically. No data.pkl marker (a module's attributes are its interface).
void SaveVerifiedZip(const std::string& path, const std::function<void(std::ostream&)>& write);

/// The bytes of `path` after the integrity check of LoadVerifiedArchive (same
/// errors), for loaders that parse them themselves (`torch::jit::load` of an
/// istringstream). *verified (when given) says whether a record was there; no
/// warning is logged.
std::string ReadVerifiedZip(const std::string& path, const std::string& not_kind,
                            bool* verified = nullptr);

/// What LoadVerifiedArchive found.
struct LoadedArchive {
  torch::serialize::InputArchive archive;
  bool verified = false;  ///< false: an old file without an integrity record
};

/// Reads `path` once, checks its integrity record, then parses the checked
/// bytes. Throws std::runtime_error with one line:
///   "<path>: cannot read: <errno text>"
///   "<path>: <not_kind> (not a torch archive)"           no zip signature
///   "<path>: corrupt: unreadable archive (<torch's first line>)"
///   "<path>: format N is newer than this ivpost reads (max M)"   integrity record
///   "<path>: corrupt: checksum mismatch (integrity format N)"
///   "<path>: corrupt: the integrity record is missing"     marker without record
/// An old file (no record, no marker) loads; the first load of each path in a
/// process logs one warning that it is unverified and how to upgrade it.
/// `not_kind` is e.g. "not an ivpost certificate".
LoadedArchive LoadVerifiedArchive(const std::string& path, const std::string& not_kind);

/// What UpgradeArchive did.
enum class UpgradeResult { kUpgraded, kAlreadyCurrent };

/// Rewrites an old archive at `path` with an integrity record: the same
/// records, byte for byte (checked on the re-read bytes before writing),
/// plus the record. A file that already has a valid record is left as it is.
/// Throws what LoadVerifiedArchive throws, or "<path>: cannot write: ...".
UpgradeResult UpgradeArchive(const std::string& path);

/// Throws std::runtime_error "<path>: corrupt: non-finite values in <what> '<name>'"
/// unless every element of `t` is finite (no NaN, no +-inf). Integer tensors pass.
void RequireFinite(const at::Tensor& t, const std::string& path, const std::string& what,
                   const std::string& name);

}  // namespace ivpost::io
