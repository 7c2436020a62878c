// Plain numeric CSV: one header row of column names, then rows of numbers.
// Used for parameter samples (--theta F.csv), metrics and the CLI's stdout.
// No quoting: names are identifiers and cells are numbers, so a comma never
// needs escaping; '#' lines are comments.
#pragma once

#include <ATen/core/Tensor.h>

#include <string>
#include <vector>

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

/// The CSV text for a 2-D floating-point tensor (any float dtype, any device).
/// Each value is written with the fewest digits that read back to exactly the same
/// value of its dtype (float64 values as doubles, every other dtype as float32);
/// non-finite values are written nan, inf, -inf. Throws std::invalid_argument when
/// the tensor is not 2-D floating point, when header.size() != columns, or for a
/// header name that would not read back (empty, duplicate, or holding ',', '"',
/// a line break, surrounding blanks, or a leading '#').
std::string FormatCsv(const std::vector<std::string>& header, const at::Tensor& values);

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
