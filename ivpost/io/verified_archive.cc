#include "ivpost/io/verified_archive.h"

#include <ATen/ATen.h>
#include <caffe2/serialize/inline_container.h>
#include <caffe2/serialize/read_adapter_interface.h>
#include <spdlog/spdlog.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <fstream>
#include <functional>
#include <iterator>
#include <memory>
#include <mutex>
#include <set>
#include <sstream>
#include <stdexcept>
#include <string_view>
#include <vector>

#include "ivpost/util/atomic_file.h"
#include "ivpost/util/sha256.h"

namespace ivpost::io {
namespace {

using caffe2::serialize::PyTorchStreamReader;
using caffe2::serialize::PyTorchStreamWriter;

// The records PyTorchStreamWriter::writeEndOfFile writes itself.
bool IsVersionRecord(const std::string& name) {
  return name == "version" || name == ".data/version";
}

// PyTorchStreamReader over bytes in memory (the file is read once, checked,
// then parsed from the same bytes).
class BytesAdapter final : public caffe2::serialize::ReadAdapterInterface {
 public:
  explicit BytesAdapter(std::string_view bytes) : bytes_(bytes) {}
  size_t size() const override { return bytes_.size(); }
  size_t read(uint64_t pos, void* buf, size_t n, const char* /*what*/) const override {
    if (pos >= bytes_.size()) return 0;
    n = std::min<size_t>(n, bytes_.size() - pos);
    std::memcpy(buf, bytes_.data() + pos, n);
    return n;
  }

 private:
  std::string_view bytes_;
};

std::string ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::runtime_error(path + ": cannot read: " + std::strerror(errno));
  std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  if (in.bad()) throw std::runtime_error(path + ": cannot read: " + std::strerror(errno));
  return bytes;
}

void PutLength(util::Sha256& h, uint64_t n) {
  uint8_t le[8];
  for (int i = 0; i < 8; ++i) le[i] = static_cast<uint8_t>(n >> (8 * i));
  h.Update(le, 8);
}

std::string RecordText(PyTorchStreamReader& reader, const std::string& name) {
  auto [data, size] = reader.getRecord(name);
  return std::string(static_cast<const char*>(data.get()), size);
}

std::string Header(int64_t version) { return "ivpost-integrity " + std::to_string(version) + "\n"; }

// The digest of the header line and every record but the integrity record (see
// verified_archive.h).
std::string Digest(PyTorchStreamReader& reader, int64_t version) {
  std::vector<std::string> names = reader.getAllRecords();
  names.erase(std::remove(names.begin(), names.end(), kIntegrityRecordName), names.end());
  std::sort(names.begin(), names.end());
  util::Sha256 h;
  h.Update(Header(version));
  for (const std::string& name : names) {
    auto [data, size] = reader.getRecord(name);
    PutLength(h, name.size());
    h.Update(name);
    PutLength(h, size);
    h.Update(data.get(), size);
  }
  return h.HexDigest();
}

// What the integrity record of an archive says.
struct Record {
  bool present = false;
  int64_t version = 0;
  std::string sha256;
};

Record ParseRecord(const std::string& path, const std::string& text) {
  Record r;
  r.present = true;
  std::istringstream in(text);
  std::string tag, algorithm;
  if (!(in >> tag >> r.version >> algorithm >> r.sha256) || tag != "ivpost-integrity" ||
      r.version < 1) {
    throw std::runtime_error(path + ": corrupt: the integrity record is unreadable");
  }
  if (r.version > kIntegrityFormatVersion) {
    throw std::runtime_error(path + ": format " + std::to_string(r.version) +
                             " is newer than this ivpost reads (max " +
                             std::to_string(kIntegrityFormatVersion) + ")");
  }
  if (algorithm != "sha256" || r.sha256.size() != 64) {
    throw std::runtime_error(path + ": corrupt: the integrity record is unreadable");
  }
  return r;
}

// Opens the zip in `bytes`, checks its record if it has one. Returns the record.
Record Check(const std::string& path, std::string_view bytes, const std::string& not_kind) {
  if (bytes.size() < 4 || bytes.substr(0, 4) != std::string_view("PK\x03\x04", 4)) {
    // A zip's end-of-central-directory record (PKWARE APPNOTE 4.3.16) near the
    // end: a zip whose first header is damaged, not some other kind of file.
    const size_t tail = std::min<size_t>(bytes.size(), 65536 + 22);
    if (bytes.substr(bytes.size() - tail).find(std::string_view("PK\x05\x06", 4)) !=
        std::string_view::npos) {
      throw std::runtime_error(path +
                               ": corrupt: unreadable archive (the first zip header is damaged)");
    }
    throw std::runtime_error(path + ": " + not_kind + " (not a torch archive)");
  }
  try {
    PyTorchStreamReader reader(std::make_shared<BytesAdapter>(bytes));
    if (!reader.hasRecord(kIntegrityRecordName)) return Record{};
    const Record r = ParseRecord(path, RecordText(reader, kIntegrityRecordName));
    if (Digest(reader, r.version) != r.sha256) {
      throw std::runtime_error(path + ": corrupt: checksum mismatch (integrity format " +
                               std::to_string(r.version) + ")");
    }
    return r;
  } catch (const std::runtime_error&) {
    throw;  // ours, naming the path (c10::Error is no std::runtime_error)
  } catch (const std::exception& e) {  // c10::Error, std::bad_alloc from a bogus size
    throw std::runtime_error(path + ": corrupt: unreadable archive (" + ErrorFirstLine(e) + ")");
  }
}

// `source` (a zip) again with every record but the version records copied in
// order, then an integrity record over them.
std::string WithIntegrityRecord(std::string_view source) {
  PyTorchStreamReader reader(std::make_shared<BytesAdapter>(source));
  const std::string text =
      Header(kIntegrityFormatVersion) + "sha256 " + Digest(reader, kIntegrityFormatVersion) + "\n";
  std::string out;
  {
    PyTorchStreamWriter writer([&out](const void* data, size_t n) {
      out.append(static_cast<const char*>(data), n);
      return n;
    });
    writer.setMinVersion(reader.version());
    for (const std::string& name : reader.getAllRecords()) {
      if (IsVersionRecord(name) || name == kIntegrityRecordName) continue;
      auto [data, size] = reader.getRecord(name);
      writer.writeRecord(name, data.get(), size);
    }
    writer.writeRecord(kIntegrityRecordName, text.data(), text.size());
    writer.writeEndOfFile();
  }
  return out;
}

// True when both zips hold the same records with the same bytes, the
// integrity record left out.
bool SameRecords(std::string_view a, std::string_view b) {
  PyTorchStreamReader ra(std::make_shared<BytesAdapter>(a));
  PyTorchStreamReader rb(std::make_shared<BytesAdapter>(b));
  auto names = [](PyTorchStreamReader& r) {
    std::vector<std::string> n = r.getAllRecords();
    n.erase(std::remove(n.begin(), n.end(), kIntegrityRecordName), n.end());
    std::sort(n.begin(), n.end());
    return n;
  };
  const std::vector<std::string> na = names(ra);
  if (na != names(rb)) return false;
  for (const std::string& name : na) {
    if (RecordText(ra, name) != RecordText(rb, name)) return false;
  }
  return true;
}

void WarnUnverifiedOnce(const std::string& path) {
  static std::mutex mutex;
  static std::set<std::string> warned;
  {
    std::lock_guard<std::mutex> lock(mutex);
    if (!warned.insert(path).second) return;
  }
  spdlog::warn(
      "{}: unverified: written before ivpost checked file integrity, so corruption cannot be "
      "detected; 'ivpost upgrade {}' adds a checksum",
      path, path);
}

}  // namespace

void SaveVerifiedZip(const std::string& path, const std::function<void(std::ostream&)>& write) {
  util::AtomicWriteStream(path, [&](std::ostream& out) {
    std::ostringstream plain(std::ios::out | std::ios::binary);
    write(plain);
    const std::string bytes = WithIntegrityRecord(plain.str());
    // The digest is of the first serialization's records; check it holds for
    // the bytes that go to disk (the copy must not have changed any record).
    if (!Check(path, bytes, "not a torch archive").present) {
      throw std::logic_error("SaveVerifiedZip: the integrity record did not survive the copy");
    }
    out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  });
}

std::string ErrorFirstLine(const std::exception& e) {
  const auto* c10 = dynamic_cast<const c10::Error*>(&e);
  std::string s = c10 ? c10->what_without_backtrace() : e.what();
  s = s.substr(0, s.find('\n'));
  if (s.size() > 200) s = s.substr(0, 200) + "...";
  return s;
}

void SaveVerifiedArchive(torch::serialize::OutputArchive& archive, const std::string& path) {
  archive.write(kIntegrityRecordName, c10::IValue(kIntegrityFormatVersion));
  SaveVerifiedZip(path, [&](std::ostream& out) { archive.save_to(out); });
}

std::string ReadVerifiedZip(const std::string& path, const std::string& not_kind, bool* verified) {
  std::string bytes = ReadFile(path);
  const bool present = Check(path, bytes, not_kind).present;
  if (verified != nullptr) *verified = present;
  return bytes;
}

LoadedArchive LoadVerifiedArchive(const std::string& path, const std::string& not_kind) {
  const std::string bytes = ReadFile(path);
  const Record record = Check(path, bytes, not_kind);
  LoadedArchive out;
  try {
    out.archive.load_from(bytes.data(), bytes.size());
  } catch (const std::exception& e) {
    throw std::runtime_error(path + ": corrupt: unreadable archive (" + ErrorFirstLine(e) + ")");
  }
  out.verified = record.present;
  if (!out.verified) {
    c10::IValue marker;
    if (out.archive.try_read(kIntegrityRecordName, marker)) {
      throw std::runtime_error(path + ": corrupt: the integrity record is missing");
    }
    WarnUnverifiedOnce(path);
  }
  return out;
}

UpgradeResult UpgradeArchive(const std::string& path) {
  const std::string bytes = ReadFile(path);
  if (Check(path, bytes, "not an ivpost file").present) return UpgradeResult::kAlreadyCurrent;
  try {
    torch::serialize::InputArchive archive;
    archive.load_from(bytes.data(), bytes.size());
  } catch (const std::exception& e) {
    throw std::runtime_error(path + ": corrupt: unreadable archive (" + ErrorFirstLine(e) + ")");
  }
  std::string upgraded;
  try {
    upgraded = WithIntegrityRecord(bytes);
    if (!Check(path, upgraded, "not an ivpost file").present || !SameRecords(bytes, upgraded)) {
      throw std::runtime_error(path + ": cannot upgrade: the rewritten records differ");
    }
  } catch (const std::runtime_error&) {
    throw;
  } catch (const std::exception& e) {
    throw std::runtime_error(path + ": corrupt: unreadable archive (" + ErrorFirstLine(e) + ")");
  }
  util::AtomicWriteBytes(path, upgraded);
  return UpgradeResult::kUpgraded;
}

void RequireFinite(const at::Tensor& t, const std::string& path, const std::string& what,
                   const std::string& name) {
  if (!t.defined() || !(t.is_floating_point() || t.is_complex())) return;
  if (!at::isfinite(t).all().item<bool>()) {
    throw std::runtime_error(path + ": corrupt: non-finite values in " + what + " '" + name + "'");
  }
}

}  // namespace ivpost::io
