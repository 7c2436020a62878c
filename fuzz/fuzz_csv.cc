// Fuzzes io's CSV readers (ivpost/io/csv.h): ParseCsv, ReadCsv and
// CsvChunkReader on the same bytes. Beyond the shared rule (fuzz_support.h:
// success or a one-line error starting with the file name), the three must
// agree, as csv.h promises: the same table, or the same error text. A table
// that parses must also survive FormatCsv and read back bit for bit (NaN
// payloads and signs aside: FormatCsv writes every NaN as "nan").
#include <ATen/ATen.h>

#include <cmath>
#include <cstring>
#include <optional>
#include <string>
#include <vector>

#include "fuzz/fuzz_support.h"
#include "ivpost/io/csv.h"

namespace {

using ivpost::fuzz::Broken;

struct Outcome {
  std::optional<ivpost::io::CsvTable> table;  ///< set on success
  std::string error;                          ///< what() on failure
};

template <typename F>
Outcome Capture(const ivpost::fuzz::MessageRules& rules, F&& read) {
  Outcome o;
  try {
    o.table = read();
  } catch (const std::exception& e) {
    ivpost::fuzz::CheckMessage(e, rules);
    o.error = e.what();
  }
  return o;
}

bool SameValues(const at::Tensor& a, const at::Tensor& b) {
  if (a.sizes() != b.sizes()) return false;
  const at::Tensor ca = a.contiguous(), cb = b.contiguous();
  const double* pa = ca.data_ptr<double>();
  const double* pb = cb.data_ptr<double>();
  for (int64_t i = 0; i < ca.numel(); ++i) {
    if (std::isnan(pa[i]) && std::isnan(pb[i])) continue;
    if (std::memcmp(&pa[i], &pb[i], sizeof(double)) != 0) return false;
  }
  return true;
}

void ExpectSame(const Outcome& a, const Outcome& b, const std::string& what) {
  if (a.table.has_value() != b.table.has_value())
    Broken(what + " agree on success", a.table ? b.error : a.error);
  if (!a.table) {
    if (a.error != b.error) Broken(what + " give the same error", a.error + " | " + b.error);
    return;
  }
  if (a.table->header != b.table->header) Broken(what + " give the same header", "");
  if (!SameValues(a.table->values, b.table->values)) Broken(what + " give the same values", "");
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  ivpost::fuzz::OneTorchThread();
  const std::string text(reinterpret_cast<const char*>(data), size);
  const std::string path = ivpost::fuzz::Scratch().Write("input.csv", text);
  const ivpost::fuzz::MessageRules rules{/*one_line=*/true, /*prefixes=*/{path + ":"}};

  const Outcome whole = Capture(rules, [&] { return ivpost::io::ParseCsv(text, path); });
  const Outcome read = Capture(rules, [&] { return ivpost::io::ReadCsv(path); });
  // 1 to 4 rows per chunk, so that chunk boundaries fall everywhere.
  const int64_t chunk_rows = 1 + static_cast<int64_t>(size % 4);
  const Outcome chunked = Capture(rules, [&] {
    ivpost::io::CsvChunkReader reader(path);
    std::vector<at::Tensor> parts;
    ivpost::io::CsvTable chunk;
    while (reader.Next(chunk_rows, &chunk) > 0) {
      if (chunk.header != reader.header()) Broken("every chunk carries the header", "");
      if (chunk.values.size(0) > chunk_rows) Broken("a chunk holds at most max_rows rows", "");
      parts.push_back(chunk.values);
    }
    ivpost::io::CsvTable all;
    all.header = reader.header();
    all.values = parts.empty()
                     ? at::empty({0, static_cast<int64_t>(all.header.size())}, at::kDouble)
                     : at::cat(parts, 0);
    return all;
  });
  ExpectSame(whole, read, "ParseCsv and ReadCsv");
  ExpectSame(whole, chunked, "ParseCsv and CsvChunkReader");

  if (whole.table) {
    std::string written;
    try {
      written = ivpost::io::FormatCsv(whole.table->header, whole.table->values);
    } catch (const std::invalid_argument&) {
      return 0;  // a header name FormatCsv refuses to write (a '"' or a lone '\r' in it)
    }
    Outcome again = Capture(rules, [&] { return ivpost::io::ParseCsv(written, path); });
    if (!again.table) Broken("FormatCsv's text reads back", again.error);
    ExpectSame(whole, again, "a table and its FormatCsv text");
  }
  return 0;
}
