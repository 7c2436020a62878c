// CSV: exact round trips for float32 and float64, non-finite values, every
// read error with its file:line, atomic writes, and column selection.
#include <ATen/ATen.h>
#include <gtest/gtest.h>
#include <stdlib.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <string>
#include <vector>

#include "ivpost/io/csv.h"

namespace ivpost::io {
namespace {

namespace fs = std::filesystem;

std::string ParseError(const std::string& text) {
  try {
    ParseCsv(text, "t.csv");
  } catch (const std::runtime_error& e) {
    return e.what();
  }
  return "<no error>";
}

class CsvFiles : public ::testing::Test {
 protected:
  void SetUp() override {
    std::string tmpl = (fs::temp_directory_path() / "ivpost_csv_XXXXXX").string();
    ASSERT_NE(mkdtemp(tmpl.data()), nullptr);
    dir_ = tmpl;
  }
  void TearDown() override { fs::remove_all(dir_); }
  std::string Path(const std::string& name) const { return (fs::path(dir_) / name).string(); }
  std::string dir_;
};

/// Values that stress shortest round-trip formatting: tiny, huge, subnormal,
/// negative zero, and many random mantissas.
at::Tensor HardValues(at::ScalarType dtype) {
  at::manual_seed(0);
  at::Tensor random = (at::randn({200, 3}, at::kDouble) *
                       at::pow(10.0, at::randint(-30, 30, {200, 3}, at::kDouble)))
                          .to(dtype);
  std::vector<double> special = {0.1,         -0.0, 1e-40,    3.4e38,    1.0 / 3.0,
                                 123456789.0, 1e-7, -2.5e-12, 16777217.0};
  at::Tensor extra = at::tensor(special, at::kDouble).to(dtype).reshape({3, 3});
  return at::cat({random, extra}, 0);
}

TEST(Csv, Float32RoundTripsExactly) {
  const at::Tensor v = HardValues(at::kFloat);
  const CsvTable t = ParseCsv(FormatCsv({"a", "b", "c"}, v), "mem");
  EXPECT_EQ(t.header, (std::vector<std::string>{"a", "b", "c"}));
  ASSERT_EQ(t.values.scalar_type(), at::kDouble);
  ASSERT_EQ(t.values.sizes(), v.sizes());
  EXPECT_TRUE(at::equal(t.values.to(at::kFloat), v));
  // The text is short: at most 9 significant digits per float32 value.
  EXPECT_NE(FormatCsv({"x"}, at::tensor({0.1f}).reshape({1, 1})).find("\n0.1\n"),
            std::string::npos);
}

TEST(Csv, WholeNumbersAreWrittenInPlainDigits) {
  // Counts (env steps, episodes) must parse with int(): not "2e+06".
  const at::Tensor v = at::tensor({2000000.0, -40000.0, 1e20, 0.5}, at::kDouble).reshape({1, 4});
  EXPECT_EQ(FormatCsv({"a", "b", "c", "d"}, v), "a,b,c,d\n2000000,-40000,1e+20,0.5\n");
  EXPECT_EQ(FormatCsv({"a"}, at::tensor({16777216.0f}).reshape({1, 1})), "a\n16777216\n");
}

TEST(Csv, Float64RoundTripsExactly) {
  const at::Tensor v = HardValues(at::kDouble);
  const CsvTable t = ParseCsv(FormatCsv({"a", "b", "c"}, v), "mem");
  EXPECT_TRUE(at::equal(t.values, v));
  // Negative zero keeps its sign.
  EXPECT_TRUE(std::signbit(t.values[200][1].item<double>()));
}

TEST(Csv, OtherFloatTypesAndNonContiguousInput) {
  const at::Tensor half =
      at::tensor({0.5, 1.25, -3.0, 1000.0}, at::kDouble).reshape({2, 2}).to(at::kHalf);
  EXPECT_TRUE(at::equal(ParseCsv(FormatCsv({"p", "q"}, half), "mem").values.to(at::kHalf), half));
  const at::Tensor base = at::arange(6, at::kDouble).reshape({2, 3});
  const at::Tensor transposed = base.t();  // [3, 2], not contiguous
  EXPECT_TRUE(at::equal(ParseCsv(FormatCsv({"p", "q"}, transposed), "mem").values, transposed));
}

TEST(Csv, NonFiniteValues) {
  const double inf = std::numeric_limits<double>::infinity();
  const double nan = std::numeric_limits<double>::quiet_NaN();
  const at::Tensor v = at::tensor({nan, inf, -inf, -nan}, at::kDouble).reshape({1, 4});
  const std::string text = FormatCsv({"a", "b", "c", "d"}, v);
  EXPECT_EQ(text, "a,b,c,d\nnan,inf,-inf,nan\n");
  const CsvTable t = ParseCsv(text, "mem");
  EXPECT_TRUE(std::isnan(t.values[0][0].item<double>()));
  EXPECT_EQ(t.values[0][1].item<double>(), inf);
  EXPECT_EQ(t.values[0][2].item<double>(), -inf);
  EXPECT_TRUE(std::isnan(t.values[0][3].item<double>()));
  EXPECT_EQ(FormatCsv({"f"}, at::tensor({-std::numeric_limits<float>::infinity()}).reshape({1, 1})),
            "f\n-inf\n");
}

TEST(Csv, TolerantReading) {
  // BOM, CRLF, comments, blanks around cells, '+' signs, blank trailing lines.
  const CsvTable t = ParseCsv(
      "\xEF\xBB\xBF# made by hand\r\n x , y \r\n1, +2.5\r\n# note\r\n\r\n-3,4e2\r\n\r\n\n", "mem");
  EXPECT_EQ(t.header, (std::vector<std::string>{"x", "y"}));
  EXPECT_TRUE(
      at::equal(t.values, at::tensor({1.0, 2.5, -3.0, 400.0}, at::kDouble).reshape({2, 2})));
  const CsvTable empty = ParseCsv("a,b\n", "mem");
  EXPECT_EQ(empty.values.sizes(), (at::IntArrayRef{0, 2}));
}

TEST(Csv, ReadErrorsNameFileAndLine) {
  EXPECT_EQ(ParseError(""), "t.csv:1: empty file; expected a header row of column names");
  EXPECT_EQ(ParseError("\n  \n"), "t.csv:1: empty file; expected a header row of column names");
  EXPECT_EQ(ParseError("# only\n# comments\n"),
            "t.csv:1: missing header row: the file holds only comments and blank lines");
  EXPECT_EQ(
      ParseError("# c\n1,2\n3,4\n"),
      "t.csv:2: missing header row: the first row '1,2' holds numbers; expected column names");
  EXPECT_EQ(ParseError("x,y\n1,2\n3,abc\n"), "t.csv:3: column 'y': expected a number, got 'abc'");
  EXPECT_EQ(ParseError("x,y\n1,\n"), "t.csv:2: column 'y': expected a number, got ''");
  EXPECT_EQ(ParseError("x,y\n1,2\r\n\n3\n"), "t.csv:4: expected 2 cells, got 1");
  EXPECT_EQ(ParseError("x,y\n1,2,3\n"), "t.csv:2: expected 2 cells, got 3");
  EXPECT_EQ(ParseError("x,y,x\n1,2,3\n"), "t.csv:1: duplicate column name 'x' (columns 1 and 3)");
  EXPECT_EQ(ParseError("x,,z\n1,2,3\n"), "t.csv:1: empty column name in column 2");
  EXPECT_EQ(ParseError("x\n1e999\n"), "t.csv:2: column 'x': expected a number, got '1e999'");
  EXPECT_EQ(ParseError("x\n0x10\n"), "t.csv:2: column 'x': expected a number, got '0x10'");
}

TEST_F(CsvFiles, WriteThenReadAndNoTemporaryLeft) {
  const at::Tensor v = HardValues(at::kFloat);
  const std::string path = Path("theta.csv");
  WriteCsv(path, {"a", "b", "c"}, v);
  EXPECT_FALSE(fs::exists(path + ".tmp"));
  const CsvTable t = ReadCsv(path);
  EXPECT_TRUE(at::equal(t.values.to(at::kFloat), v));
  // Overwriting replaces the whole file.
  WriteCsv(path, {"only"}, at::ones({1, 1}));
  std::ifstream in(path);
  std::string text((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  EXPECT_EQ(text, "only\n1\n");
}

TEST_F(CsvFiles, FileErrors) {
  try {
    ReadCsv(Path("missing.csv"));
    FAIL() << "no error";
  } catch (const std::runtime_error& e) {
    EXPECT_EQ(std::string(e.what()),
              Path("missing.csv") + ": cannot read CSV file: No such file or directory");
  }
  std::ofstream(Path("empty.csv")).flush();
  try {
    ReadCsv(Path("empty.csv"));
    FAIL() << "no error";
  } catch (const std::runtime_error& e) {
    EXPECT_EQ(std::string(e.what()),
              Path("empty.csv") + ":1: empty file; expected a header row of column names");
  }
  try {
    WriteCsv(Path("no/such/dir/x.csv"), {"a"}, at::zeros({1, 1}));
    FAIL() << "no error";
  } catch (const std::runtime_error& e) {
    EXPECT_EQ(
        std::string(e.what()).rfind(Path("no/such/dir/x.csv") + ": cannot write CSV file: ", 0), 0u)
        << e.what();
  }
}

// Issue 15 item 12: the chunked reader gives ReadCsv's rows, whatever the chunk
// size, and ReadCsv's errors (file:line) from the chunk that reaches them.
TEST_F(CsvFiles, ChunkReaderMatchesReadCsv) {
  const std::string text =
      "\xEF\xBB\xBF# made by hand\r\n x , y \r\n1, +2.5\r\n# note\r\n\r\n-3,4e2\r\n\n5,6\n7,8";
  const std::string path = Path("t.csv");
  std::ofstream(path, std::ios::binary) << text;
  const CsvTable whole = ReadCsv(path);
  for (int64_t chunk_rows : {1, 2, 3, 4, 100}) {
    SCOPED_TRACE("chunk of " + std::to_string(chunk_rows));
    CsvChunkReader reader(path);
    EXPECT_EQ(reader.header(), whole.header);
    std::vector<at::Tensor> parts;
    CsvTable chunk;
    while (true) {
      const int64_t n = reader.Next(chunk_rows, &chunk);
      EXPECT_EQ(chunk.header, whole.header);
      ASSERT_EQ(chunk.values.size(0), n);
      ASSERT_LE(n, chunk_rows);
      if (n == 0) break;
      parts.push_back(chunk.values);
    }
    EXPECT_EQ(reader.Next(chunk_rows, &chunk), 0);  // stays at the end
    EXPECT_TRUE(at::equal(at::cat(parts), whole.values));
  }
  // A header and no rows: one empty chunk [0, K].
  std::ofstream(Path("h.csv")) << "a,b,c\n# nothing\n";
  CsvChunkReader header_only(Path("h.csv"));
  CsvTable chunk;
  EXPECT_EQ(header_only.Next(5, &chunk), 0);
  EXPECT_EQ(chunk.values.sizes(), (at::IntArrayRef{0, 3}));
}

TEST_F(CsvFiles, ChunkReaderErrorsAreReadCsvErrors) {
  const std::vector<std::string> texts = {"",
                                          "\n  \n",
                                          "# only\n# comments\n",
                                          "# c\n1,2\n3,4\n",
                                          "x,y\n1,2\n3,4\n5,6\n7,abc\n",
                                          "x,y\n1,2\r\n\n3,4\n5\n",
                                          "x,y,x\n1,2,3\n",
                                          "x\n1\n2\n3\n1e999\n"};
  for (size_t i = 0; i < texts.size(); ++i) {
    const std::string path = Path("bad" + std::to_string(i) + ".csv");
    std::ofstream(path, std::ios::binary) << texts[i];
    std::string want = "<no error>", got = "<no error>";
    try {
      ReadCsv(path);
    } catch (const std::runtime_error& e) {
      want = e.what();
    }
    try {
      CsvChunkReader reader(path);
      CsvTable chunk;
      while (reader.Next(2, &chunk) > 0) {
      }
    } catch (const std::runtime_error& e) {
      got = e.what();
    }
    EXPECT_NE(want, "<no error>") << texts[i];
    EXPECT_EQ(got, want) << texts[i];
  }
  std::string missing;
  try {
    CsvChunkReader reader(Path("missing.csv"));
  } catch (const std::runtime_error& e) {
    missing = e.what();
  }
  EXPECT_EQ(missing, Path("missing.csv") + ": cannot read CSV file: No such file or directory");
  try {
    CsvChunkReader reader(dir_);
    FAIL() << "no error";
  } catch (const std::runtime_error& e) {
    EXPECT_EQ(std::string(e.what()), dir_ + ": cannot read CSV file: is a directory");
  }
}

// CsvWriter's file is FormatCsv of all its chunks at once; abandoned, it leaves
// the old file and no temporary.
TEST_F(CsvFiles, ChunkWriterGivesFormatCsvText) {
  const at::Tensor v = HardValues(at::kFloat);
  const std::string path = Path("out.csv");
  {
    CsvWriter writer(path, {"a", "b", "c"});
    for (int64_t begin = 0; begin < v.size(0); begin += 50) {
      writer.Append(v.slice(0, begin, std::min<int64_t>(begin + 50, v.size(0))));
    }
    writer.Append(v.slice(0, 0, 0));
    EXPECT_EQ(writer.rows(), v.size(0));
    EXPECT_FALSE(fs::exists(path));  // nothing at `path` before Commit
    writer.Commit();
  }
  std::ifstream in(path, std::ios::binary);
  const std::string text((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  EXPECT_EQ(text, FormatCsv({"a", "b", "c"}, v));
  EXPECT_EQ(FormatCsv({"a", "b", "c"}, v), "a,b,c\n" + FormatCsvRows(v));
  EXPECT_FALSE(fs::exists(path + ".tmp"));
  {
    CsvWriter abandoned(path, {"x"});
    abandoned.Append(at::ones({3, 1}));
    EXPECT_THROW(abandoned.Append(at::ones({3, 2})), std::invalid_argument);
  }
  EXPECT_FALSE(fs::exists(path + ".tmp"));
  std::ifstream again(path, std::ios::binary);
  EXPECT_EQ(std::string((std::istreambuf_iterator<char>(again)), std::istreambuf_iterator<char>()),
            text);
  EXPECT_THROW(CsvWriter(path, {"a", "a"}), std::invalid_argument);
}

TEST(Csv, WriteArgumentErrors) {
  EXPECT_THROW(FormatCsv({"a", "b"}, at::zeros({2, 3})), std::invalid_argument);
  EXPECT_THROW(FormatCsv({"a"}, at::zeros({3})), std::invalid_argument);
  EXPECT_THROW(FormatCsv({"a"}, at::zeros({3, 1}, at::kLong)), std::invalid_argument);
  EXPECT_THROW(FormatCsv({"a,b"}, at::zeros({1, 1})), std::invalid_argument);
  EXPECT_THROW(FormatCsv({"#a"}, at::zeros({1, 1})), std::invalid_argument);
  EXPECT_THROW(FormatCsv({"a", "a"}, at::zeros({1, 2})), std::invalid_argument);
  EXPECT_THROW(FormatCsv({""}, at::zeros({1, 1})), std::invalid_argument);
}

TEST(Csv, SelectColumnsReordersByName) {
  const CsvTable t = ParseCsv("a,b,c\n1,2,3\n4,5,6\n", "mem");
  const at::Tensor s = SelectColumns(t, {"c", "a"}, "t.csv");
  EXPECT_TRUE(at::equal(s, at::tensor({3.0, 1.0, 6.0, 4.0}, at::kDouble).reshape({2, 2})));
  try {
    SelectColumns(t, {"a", "mass"}, "t.csv");
    FAIL() << "no error";
  } catch (const std::runtime_error& e) {
    EXPECT_STREQ(e.what(), "t.csv: no column 'mass' (columns: a, b, c)");
  }
}

}  // namespace
}  // namespace ivpost::io
