#include "ivpost/io/csv.h"

#include <ATen/ATen.h>
#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <charconv>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <stdexcept>
#include <system_error>

#include "ivpost/util/atomic_file.h"
#include "ivpost/util/signals.h"

namespace ivpost::io {
namespace {

[[noreturn]] void Fail(const std::string& file, size_t line, const std::string& problem) {
  throw std::runtime_error(file + ":" + std::to_string(line) + ": " + problem);
}

std::string Trim(const std::string& s) {
  const size_t begin = s.find_first_not_of(" \t");
  if (begin == std::string::npos) return "";
  const size_t end = s.find_last_not_of(" \t");
  return s.substr(begin, end - begin + 1);
}

std::vector<std::string> SplitCells(const std::string& line) {
  std::vector<std::string> cells;
  size_t start = 0;
  while (true) {
    const size_t comma = line.find(',', start);
    cells.push_back(
        Trim(line.substr(start, comma == std::string::npos ? std::string::npos : comma - start)));
    if (comma == std::string::npos) break;
    start = comma + 1;
  }
  return cells;
}

/// A whole cell as a double: decimal or exponent form, nan, inf, -inf
/// (from_chars: locale-independent, and it rejects trailing junk).
bool ParseNumber(const std::string& cell, double* out) {
  if (cell.empty()) return false;
  const char* begin = cell.data();
  const char* end = cell.data() + cell.size();
  // from_chars refuses a leading '+', which other writers emit for exponents' sake.
  if (*begin == '+') {
    ++begin;
    if (begin == end || *begin == '-' || *begin == '+') return false;
  }
  auto [ptr, ec] = std::from_chars(begin, end, *out);
  return ec == std::errc() && ptr == end;
}

std::string Quoted(const std::string& s) {
  constexpr size_t kMax = 40;  // keep the one-line message short
  return "'" + (s.size() <= kMax ? s : s.substr(0, kMax) + "...") + "'";
}

std::string JoinNames(const std::vector<std::string>& names) {
  std::string out;
  for (size_t i = 0; i < names.size(); ++i) out += (i ? ", " : "") + names[i];
  return out;
}

template <typename T>
void AppendNumber(std::string* out, T v) {
  if (std::isnan(v)) {
    *out += "nan";  // never "-nan": readers disagree about it
    return;
  }
  if (std::isinf(v)) {
    *out += v < 0 ? "-inf" : "inf";
    return;
  }
  // Shortest text that reads back to exactly v in T (at most 9 significant
  // digits for float, 17 for double).
  // Whole numbers below 1e15 (counts: env steps, episodes) in plain digits, as
  // readers that parse a count with int() expect: shortest form writes 2000000
  // as "2e+06". Still the shortest text in fixed notation, so it reads back exactly.
  char buf[64];
  const bool whole = v == std::trunc(v) && std::abs(v) < static_cast<T>(1e15);
  auto [ptr, ec] = whole ? std::to_chars(buf, buf + sizeof(buf), v, std::chars_format::fixed)
                         : std::to_chars(buf, buf + sizeof(buf), v);
  out->append(buf, ptr);
}

void CheckHeaderForWriting(const std::vector<std::string>& header) {
  for (size_t i = 0; i < header.size(); ++i) {
    const std::string& name = header[i];
    const bool bad = name.empty() || name.find_first_of(",\"\r\n") != std::string::npos ||
                     Trim(name) != name ||
                     // The reader drops a UTF-8 BOM that opens the file (fuzz_csv).
                     (i == 0 && (name[0] == '#' || name.compare(0, 3, "\xEF\xBB\xBF") == 0));
    if (bad) {
      throw std::invalid_argument(
          "CSV header name " + Quoted(name) + " (column " + std::to_string(i + 1) +
          ") would not read back: names must be non-empty, without ',', '\"', "
          "line breaks, surrounding blanks or a leading '#' or byte-order mark");
    }
    for (size_t k = 0; k < i; ++k) {
      if (header[k] == name) {
        throw std::invalid_argument("duplicate CSV header name " + Quoted(name) + " (columns " +
                                    std::to_string(k + 1) + " and " + std::to_string(i + 1) + ")");
      }
    }
  }
}

[[noreturn]] void WriteError(const std::string& path, const std::string& what, int err) {
  throw std::runtime_error(path + ": cannot write CSV file: " + what + ": " + std::strerror(err));
}

/// One line at a time of ParseCsv's grammar, so that the whole-text parser and
/// CsvChunkReader give the same rows and the same "<file>:<line>: ..." errors.
class LineParser {
 public:
  explicit LineParser(std::string file) : file_(std::move(file)) {}

  bool have_header() const { return have_header_; }
  const std::vector<std::string>& header() const { return header_; }
  size_t rows() const { return rows_; }

  /// One line without its '\n'; a data row's cells are appended to `values`.
  /// Returns true for a data row.
  bool Feed(std::string line, std::vector<double>* values) {
    ++line_number_;
    if (!line.empty() && line.back() == '\r') line.pop_back();
    if (line.find_first_not_of(" \t\r") != std::string::npos) non_blank_ = true;
    if (line_number_ == 1 && line.compare(0, 3, "\xEF\xBB\xBF") == 0)
      line.erase(0, 3);  // UTF-8 BOM
    const std::string trimmed = Trim(line);
    if (trimmed.empty() || trimmed[0] == '#') return false;

    std::vector<std::string> cells = SplitCells(line);
    if (!have_header_) {
      double unused = 0;
      if (std::all_of(cells.begin(), cells.end(),
                      [&](const std::string& c) { return ParseNumber(c, &unused); })) {
        Fail(file_, line_number_,
             "missing header row: the first row " + Quoted(trimmed) +
                 " holds numbers; expected column names");
      }
      for (size_t i = 0; i < cells.size(); ++i) {
        if (cells[i].empty())
          Fail(file_, line_number_, "empty column name in column " + std::to_string(i + 1));
        for (size_t k = 0; k < i; ++k) {
          if (cells[k] == cells[i]) {
            Fail(file_, line_number_,
                 "duplicate column name " + Quoted(cells[i]) + " (columns " +
                     std::to_string(k + 1) + " and " + std::to_string(i + 1) + ")");
          }
        }
      }
      header_ = std::move(cells);
      have_header_ = true;
      return false;
    }
    const size_t columns = header_.size();
    if (cells.size() != columns) {
      Fail(file_, line_number_,
           "expected " + std::to_string(columns) + " cells, got " + std::to_string(cells.size()));
    }
    for (size_t i = 0; i < columns; ++i) {
      double v = 0;
      if (!ParseNumber(cells[i], &v)) {
        Fail(file_, line_number_,
             "column " + Quoted(header_[i]) + ": expected a number, got " + Quoted(cells[i]));
      }
      values->push_back(v);
    }
    ++rows_;
    return true;
  }

  /// At the end of the text: the errors of a file without a header row.
  void Finish() const {
    if (!non_blank_) Fail(file_, 1, "empty file; expected a header row of column names");
    if (!have_header_)
      Fail(file_, 1, "missing header row: the file holds only comments and blank lines");
  }

  /// `values` (rows of header().size() cells) as a table.
  CsvTable Table(const std::vector<double>& values) const {
    CsvTable table;
    table.header = header_;
    const size_t columns = header_.size();
    const size_t rows = columns == 0 ? 0 : values.size() / columns;
    table.values =
        at::empty({static_cast<int64_t>(rows), static_cast<int64_t>(columns)}, at::kDouble);
    std::copy(values.begin(), values.end(), table.values.data_ptr<double>());
    return table;
  }

 private:
  std::string file_;
  std::vector<std::string> header_;
  bool have_header_ = false;
  bool non_blank_ = false;  ///< a character other than blanks and line ends
  size_t line_number_ = 0;
  size_t rows_ = 0;
};

}  // namespace

std::string FormatNumber(double v) {
  std::string out;
  AppendNumber(&out, v);
  return out;
}

CsvTable ParseCsv(const std::string& text, const std::string& name_for_errors) {
  LineParser parser(name_for_errors);
  std::vector<double> values;
  size_t start = 0;
  while (start < text.size()) {
    size_t end = text.find('\n', start);
    if (end == std::string::npos) end = text.size();
    parser.Feed(text.substr(start, end - start), &values);
    start = end + 1;
  }
  parser.Finish();
  return parser.Table(values);
}

CsvTable ReadCsv(const std::string& path) {
  std::error_code ec;
  if (std::filesystem::is_directory(path, ec)) {
    throw std::runtime_error(path + ": cannot read CSV file: is a directory");
  }
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::runtime_error(path + ": cannot read CSV file: " + std::strerror(errno));
  std::ostringstream buffer;
  buffer << in.rdbuf();
  if (in.bad()) throw std::runtime_error(path + ": cannot read CSV file: " + std::strerror(errno));
  return ParseCsv(buffer.str(), path);
}

struct CsvChunkReader::State {
  State(const std::string& path) : path(path), parser(path) {}
  std::string path;
  std::ifstream in;
  LineParser parser;
  std::vector<double> values;
  bool done = false;

  /// Feeds lines until `rows` more data rows (0: until the header row) or the
  /// end of the file.
  void Read(size_t rows) {
    const size_t target = parser.rows() + rows;
    std::string line;
    while (!done && (rows == 0 ? !parser.have_header() : parser.rows() < target)) {
      if (!std::getline(in, line)) {
        if (in.bad())
          throw std::runtime_error(path + ": cannot read CSV file: " + std::strerror(errno));
        done = true;
        parser.Finish();
        break;
      }
      parser.Feed(std::move(line), &values);
      line.clear();
    }
  }
};

CsvChunkReader::CsvChunkReader(const std::string& path) : state_(std::make_unique<State>(path)) {
  std::error_code ec;
  if (std::filesystem::is_directory(path, ec)) {
    throw std::runtime_error(path + ": cannot read CSV file: is a directory");
  }
  state_->in.open(path, std::ios::binary);
  if (!state_->in)
    throw std::runtime_error(path + ": cannot read CSV file: " + std::strerror(errno));
  state_->Read(0);
}

CsvChunkReader::~CsvChunkReader() = default;

const std::vector<std::string>& CsvChunkReader::header() const { return state_->parser.header(); }

int64_t CsvChunkReader::Next(int64_t max_rows, CsvTable* chunk) {
  if (max_rows < 1) throw std::invalid_argument("CsvChunkReader::Next: max_rows must be >= 1");
  state_->values.clear();
  state_->Read(static_cast<size_t>(max_rows));
  *chunk = state_->parser.Table(state_->values);
  return chunk->values.size(0);
}

namespace {

void CheckValues(const at::Tensor& values) {
  if (!values.defined() || values.dim() != 2 || !at::isFloatingType(values.scalar_type())) {
    throw std::invalid_argument("CSV values must be a 2-D floating-point tensor, got " +
                                (values.defined()
                                     ? std::to_string(values.dim()) + "-D " +
                                           std::string(c10::toString(values.scalar_type()))
                                     : std::string("an undefined tensor")));
  }
}

void CheckHeaderFits(const std::vector<std::string>& header, const at::Tensor& values) {
  if (static_cast<int64_t>(header.size()) != values.size(1)) {
    throw std::invalid_argument("CSV header has " + std::to_string(header.size()) +
                                " names but the values have " + std::to_string(values.size(1)) +
                                " columns");
  }
}

std::string HeaderLine(const std::vector<std::string>& header) {
  std::string out;
  for (size_t i = 0; i < header.size(); ++i) out += (i ? "," : "") + header[i];
  out += '\n';
  return out;
}

void AppendRows(std::string* out, const at::Tensor& values) {
  const int64_t rows = values.size(0);
  const int64_t cols = values.size(1);
  // float64 keeps its precision; every narrower float type is exact in float32.
  const bool is_double = values.scalar_type() == at::kDouble;
  at::Tensor v = values.detach().to(at::kCPU, is_double ? at::kDouble : at::kFloat).contiguous();
  out->reserve(out->size() + static_cast<size_t>(rows * cols) * (is_double ? 20 : 12));
  const double* d = is_double ? v.data_ptr<double>() : nullptr;
  const float* f = is_double ? nullptr : v.data_ptr<float>();
  for (int64_t r = 0; r < rows; ++r) {
    for (int64_t c = 0; c < cols; ++c) {
      if (c) *out += ',';
      if (is_double) {
        AppendNumber(out, d[r * cols + c]);
      } else {
        AppendNumber(out, f[r * cols + c]);
      }
    }
    *out += '\n';
  }
}

}  // namespace

std::string FormatCsv(const std::vector<std::string>& header, const at::Tensor& values) {
  CheckValues(values);
  CheckHeaderFits(header, values);
  CheckHeaderForWriting(header);
  std::string out = HeaderLine(header);
  AppendRows(&out, values);
  return out;
}

std::string FormatCsvRows(const at::Tensor& values) {
  CheckValues(values);
  std::string out;
  AppendRows(&out, values);
  return out;
}

CsvWriter::CsvWriter(const std::string& path, const std::vector<std::string>& header)
    : columns_(header.size()), in_place_(util::IsWrittenInPlace(path)) {
  CheckHeaderForWriting(header);
  if (in_place_) {
    // Stdout ("-"), FIFOs and devices are written in place: a rename over them
    // would put a plain file there. Errors read as util/atomic_file.h's.
    path_ = tmp_ = path;
    fd_ = path == "-" ? ::dup(STDOUT_FILENO) : ::open(path.c_str(), O_WRONLY | O_CLOEXEC);
    if (fd_ < 0) throw std::runtime_error(path + ": cannot write: open: " + std::strerror(errno));
  } else {
    // A symlink's target is replaced, not the link; the temporary name carries
    // the PID, so two processes never share one.
    path_ = util::FollowSymlinks(path);
    tmp_ = path_ + ".tmp." + std::to_string(::getpid());
    // Created and registered at once: an interrupt removes it (util/signals.h).
    const util::CommitSection commit;
    fd_ = ::open(tmp_.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
    if (fd_ < 0) WriteError(path_, "open " + tmp_, errno);
    registration_ = std::make_unique<util::TemporaryFileRegistration>(tmp_);
  }
  WriteText(HeaderLine(header));
}

CsvWriter::~CsvWriter() {
  if (fd_ >= 0) {
    ::close(fd_);
    if (!in_place_) ::unlink(tmp_.c_str());
  }
}

void CsvWriter::Abandon(const std::string& what) {
  const int err = errno;
  ::close(fd_);
  fd_ = -1;
  if (in_place_) {
    throw std::runtime_error(path_ + ": cannot write: " + what.substr(0, what.find(' ')) + ": " +
                             std::strerror(err));
  }
  ::unlink(tmp_.c_str());
  WriteError(path_, what, err);
}

void CsvWriter::WriteText(const std::string& text) {
  size_t done = 0;
  while (done < text.size()) {
    const ssize_t n = ::write(fd_, text.data() + done, text.size() - done);
    if (n < 0) {
      if (errno == EINTR) continue;
      Abandon("write " + tmp_);
    }
    done += static_cast<size_t>(n);
  }
}

void CsvWriter::Append(const at::Tensor& values) {
  if (fd_ < 0) throw std::logic_error("CsvWriter::Append after Commit or a failed write");
  CheckValues(values);
  if (static_cast<int64_t>(columns_) != values.size(1)) {
    throw std::invalid_argument("CSV header has " + std::to_string(columns_) +
                                " names but the values have " + std::to_string(values.size(1)) +
                                " columns");
  }
  std::string text;
  AppendRows(&text, values);
  WriteText(text);
  rows_ += values.size(0);
}

void CsvWriter::Commit() {
  if (fd_ < 0) throw std::logic_error("CsvWriter::Commit twice or after a failed write");
  if (in_place_) {
    const int fd = fd_;
    fd_ = -1;
    if (::close(fd) != 0) {
      throw std::runtime_error(path_ + ": cannot write: close: " + std::strerror(errno));
    }
    return;
  }
  const util::CommitSection commit;  // an interrupt sees the old file or the new one
  if (::fsync(fd_) != 0) Abandon("fsync " + tmp_);
  const int fd = fd_;
  fd_ = -1;
  if (::close(fd) != 0) {
    const int err = errno;
    ::unlink(tmp_.c_str());
    WriteError(path_, "close " + tmp_, err);
  }
  if (::rename(tmp_.c_str(), path_.c_str()) != 0) {
    const int err = errno;
    ::unlink(tmp_.c_str());
    WriteError(path_, "rename " + tmp_, err);
  }
  // Make the rename itself durable; a failure here loses nothing already written.
  std::string dir = std::filesystem::path(path_).parent_path().string();
  if (dir.empty()) dir = ".";
  const int dir_fd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (dir_fd >= 0) {
    ::fsync(dir_fd);
    ::close(dir_fd);
  }
}

void WriteCsv(const std::string& path, const std::vector<std::string>& header,
              const at::Tensor& values) {
  // The checks FormatCsv makes, in its order, before the temporary file exists.
  CheckValues(values);
  CheckHeaderFits(header, values);
  CsvWriter writer(path, header);
  writer.Append(values);
  writer.Commit();
}

at::Tensor SelectColumns(const CsvTable& table, const std::vector<std::string>& names,
                         const std::string& path) {
  std::vector<int64_t> index;
  for (const auto& name : names) {
    auto it = std::find(table.header.begin(), table.header.end(), name);
    if (it == table.header.end()) {
      throw std::runtime_error(path + ": no column " + Quoted(name) +
                               " (columns: " + JoinNames(table.header) + ")");
    }
    index.push_back(it - table.header.begin());
  }
  at::Tensor idx = at::tensor(index, at::kLong);
  return table.values.to(at::kDouble).index_select(1, idx);
}

}  // namespace ivpost::io
