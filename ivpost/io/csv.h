// Plain numeric CSV: one header row of column names, then rows of numbers.
// Used for parameter samples (--theta F.csv), metrics and the CLI's stdout.
// No quoting: names are identifiers and cells are numbers, so a comma never
// needs escaping; '#' lines are comments.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

namespace ivpost::util {
class TemporaryFileRegistration;
}  // namespace ivpost::util

namespace ivpost::io {

struct CsvTable {
  std::vector<std::string> header;  ///< K column names, unique
  at::Tensor values;                ///< float64 [N, K]
};

/// Reads a CSV file. Throws std::runtime_error with one line "<file>:<line>: <problem>"
/// (or "<file>: cannot read CSV file: <reason>") for a missing or empty file, a missing
/// or duplicate header, a row with the wrong number of cells or a non-numeric cell.
/// Blank lines, '#' comment lines, CRLF line ends and a UTF-8 BOM are accepted.
CsvTable ReadCsv(const std::string& path);

/// Parses CSV text like ReadCsv; `name_for_errors` stands for the file in messages.
CsvTable ParseCsv(const std::string& text, const std::string& name_for_errors);

/// Reads a CSV file a chunk of rows at a time, so that memory does not grow with
/// the file (`ivpost log-prob` on a million rows). The rows, and every error with
/// its "<file>:<line>: <problem>" text, are those ReadCsv gives; an error in a
/// later row is thrown by the Next call that reaches it.
class CsvChunkReader {
 public:
  /// Opens `path` and reads up to its header row. Throws what ReadCsv throws for
  /// a missing, unreadable, empty or header-less file.
  explicit CsvChunkReader(const std::string& path);
  ~CsvChunkReader();
  CsvChunkReader(const CsvChunkReader&) = delete;
  CsvChunkReader& operator=(const CsvChunkReader&) = delete;

  const std::vector<std::string>& header() const;

  /// The next at most `max_rows` (>= 1) rows: chunk->header is the file's header,
  /// chunk->values float64 [n, K]. Returns n; 0 once every row has been read.
  int64_t Next(int64_t max_rows, CsvTable* chunk);

 private:
  struct State;
  std::unique_ptr<State> state_;
};

/// The CSV text for a 2-D floating-point tensor (any float dtype, any device).
/// Each value is written with the fewest digits that read back to exactly the same
/// value of its dtype (float64 values as doubles, every other dtype as float32);
/// non-finite values are written nan, inf, -inf. Throws std::invalid_argument when
/// the tensor is not 2-D floating point, when header.size() != columns, or for a
/// header name that would not read back (empty, duplicate, or holding ',', '"',
/// a line break, surrounding blanks, or a leading '#' or UTF-8 byte-order mark).
std::string FormatCsv(const std::vector<std::string>& header, const at::Tensor& values);

/// FormatCsv's rows alone, without the header line (the same checks on `values`).
std::string FormatCsvRows(const at::Tensor& values);

/// One number as FormatCsv writes a float64 cell: the shortest text that reads
/// back to exactly `v` (0.1 is "0.1", not 0.10000000000000001), whole numbers
/// in plain digits, nan, inf, -inf. For CSV written field by field.
std::string FormatNumber(double v);

/// Writes a CSV file a chunk of rows at a time: the file holds exactly the text
/// FormatCsv(header, all rows) would give, written atomically like WriteCsv (to
/// <target>.tmp.<pid>, fsync, rename on Commit; a symlink's target is replaced;
/// stdout "-", FIFOs and devices are written in place). Destroyed without Commit,
/// the temporary file is removed and `path` is left as it was. Throws what WriteCsv
/// throws (std::invalid_argument for the header or values, std::runtime_error
/// "<path>: cannot write CSV file: <reason>").
class CsvWriter {
 public:
  CsvWriter(const std::string& path, const std::vector<std::string>& header);
  ~CsvWriter();
  CsvWriter(const CsvWriter&) = delete;
  CsvWriter& operator=(const CsvWriter&) = delete;

  /// Appends the rows of `values`, 2-D floating point with header.size() columns.
  void Append(const at::Tensor& values);
  /// fsync, rename onto `path`, fsync the folder.
  void Commit();
  /// Rows appended so far.
  int64_t rows() const { return rows_; }

 private:
  void WriteText(const std::string& text);
  [[noreturn]] void Abandon(const std::string& what);

  std::string path_, tmp_;
  size_t columns_ = 0;
  bool in_place_ = false;  ///< stdout, a FIFO or a device: no temporary file, no rename
  int fd_ = -1;
  int64_t rows_ = 0;
  /// The temporary, for an interrupt to remove (util/signals.h).
  std::unique_ptr<util::TemporaryFileRegistration> registration_;
};

/// Writes FormatCsv(header, values) to `path` atomically: to path + ".tmp", fsync,
/// then rename, so a crash never leaves a half-written file (a symlink's target is
/// replaced; stdout "-", FIFOs and devices are written in place). Throws
/// std::runtime_error "<path>: cannot write CSV file: <reason>" on I/O failure.
void WriteCsv(const std::string& path, const std::vector<std::string>& header,
              const at::Tensor& values);

/// The columns `names`, in that order, as float64 [N, names.size()]. Throws
/// std::runtime_error "<path>: no column 'x' (columns: a, b, ...)" for a name the
/// table lacks; `path` names the table's file in that message.
at::Tensor SelectColumns(const CsvTable& table, const std::vector<std::string>& names,
                         const std::string& path);

}  // namespace ivpost::io
