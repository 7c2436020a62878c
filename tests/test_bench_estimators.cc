// `ivpost c2st` and `ivpost bench estimators` (cli/c2st.cc,
// cli/bench_estimators.cc): the numbers, the errors, and the grid's resume.
#include <gtest/gtest.h>

#include <fstream>
#include <string>

#include "test_support.h"

namespace ivpost {
namespace {

const std::string kIvpost = IVPOST_BINARY;

int Lines(const std::string& text) {
  int n = 0;
  for (char c : text) n += c == '\n';
  return n;
}

TEST(C2stCommand, BothCommandsHaveHelp) {
  for (const std::string args : {"c2st --help", "bench estimators --help"}) {
    const auto r = testing::Shell(kIvpost + " " + args);
    EXPECT_EQ(r.code, 0) << args << "\n" << r.out;
    EXPECT_NE(r.out.find("Usage:"), std::string::npos) << args << "\n" << r.out;
  }
  const auto top = testing::Shell(kIvpost + " --help");
  EXPECT_NE(top.out.find("  c2st "), std::string::npos) << top.out;
  const auto bench = testing::Shell(kIvpost + " bench --help");
  EXPECT_NE(bench.out.find("  estimators "), std::string::npos) << bench.out;
}

TEST(C2stCommand, PrintsTheAccuracyAndNamesABadFile) {
  const auto dir = testing::TempDir("c2st", "cmd");
  {
    std::ofstream a(dir / "a.csv"), b(dir / "b.csv"), far(dir / "far.csv");
    a << "x,y\n";
    b << "x,y\n";
    far << "x,y\n";
    for (int i = 0; i < 200; ++i) {
      const double u = (i % 20) / 20.0, v = (i / 20) / 10.0;
      a << u << "," << v << "\n";
      b << (u + 0.025) << "," << (v + 0.05) << "\n";
      far << (u + 5) << "," << v << "\n";
    }
  }
  const auto same = testing::Shell(kIvpost + " c2st " + (dir / "a.csv").string() + " " +
                                   (dir / "b.csv").string() + " --max-epochs 50");
  ASSERT_EQ(same.code, 0) << same.out;
  EXPECT_LT(std::stod(same.out), 0.7) << same.out;
  const auto apart = testing::Shell(kIvpost + " c2st " + (dir / "a.csv").string() + " " +
                                    (dir / "far.csv").string() + " --max-epochs 50");
  ASSERT_EQ(apart.code, 0) << apart.out;
  EXPECT_GT(std::stod(apart.out), 0.95) << apart.out;

  std::ofstream(dir / "three.csv") << "x,y,z\n1,2,3\n4,5,6\n1,1,1\n2,2,2\n3,3,4\n";
  const auto wrong = testing::Shell(kIvpost + " c2st " + (dir / "a.csv").string() + " " +
                                    (dir / "three.csv").string());
  EXPECT_EQ(wrong.code, 1);
  EXPECT_NE(wrong.out.find("three.csv: 3 columns, but"), std::string::npos) << wrong.out;
  EXPECT_EQ(Lines(wrong.out), 1) << wrong.out;
  const auto missing = testing::Shell(kIvpost + " c2st " + (dir / "a.csv").string() + " " +
                                      (dir / "no.csv").string());
  EXPECT_EQ(missing.code, 1);
  EXPECT_NE(missing.out.find("no.csv"), std::string::npos) << missing.out;
}

TEST(BenchEstimators, RunsTheGridFailsAnUnknownFlowAndResumes) {
  const auto dir = testing::TempDir("bench", "estimators");
  const std::string out = (dir / "ablation.csv").string();
  const std::string cmd = "IVPOST_TOOLS_DIR=/nonexistent " + kIvpost +
                          " bench estimators --tasks two_moons --flows maf,nosuchflow --seeds 1 "
                          "--budgets 1x60 --set inference.training.max_epochs=2 "
                          "--posterior-samples 100 --reference-samples 100 --c2st-max-epochs 5 "
                          "--out " +
                          out;
  const auto first = testing::Shell(cmd);
  EXPECT_EQ(first.code, 1) << first.out;  // the unknown flow's cell failed
  EXPECT_NE(first.out.find("two_moons,1x60,nosuchflow,1 failed:"), std::string::npos) << first.out;
  EXPECT_NE(first.out.find("unknown flow type 'nosuchflow'"), std::string::npos) << first.out;
  EXPECT_NE(first.out.find("1 cells run, 0 already in"), std::string::npos) << first.out;
  const std::string table = testing::ReadFile(out);
  ASSERT_EQ(Lines(table), 2) << table;
  EXPECT_EQ(table.rfind("task,budget,flow,seed,c2st,seconds,", 0), 0u) << table;
  EXPECT_NE(table.find("\ntwo_moons,1x60,maf,1,"), std::string::npos) << table;

  const auto again = testing::Shell(cmd);
  EXPECT_NE(again.out.find("0 cells run, 1 already in"), std::string::npos) << again.out;
  EXPECT_EQ(testing::ReadFile(out), table);  // nothing re-run, nothing appended

  const auto bad = testing::Shell(kIvpost + " bench estimators --tasks nine_moons --out " + out);
  EXPECT_EQ(bad.code, 2) << bad.out;
  EXPECT_NE(bad.out.find("unknown task 'nine_moons'"), std::string::npos) << bad.out;
}

}  // namespace
}  // namespace ivpost
