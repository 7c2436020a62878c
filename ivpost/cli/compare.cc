// `ivpost compare CERT_OR_RUN... --out F.png`: several certificates on the
// parameters they share (selection/compare.h): a table on stdout and as CSV,
// and the marginals (and, for <= 4 shared parameters, a pair plot) drawn by
// tools/plot_compare.py from the samples behind the table.
#include "ivpost/selection/compare.h"

#include <CLI/CLI.hpp>
#include <filesystem>
#include <iostream>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include "ivpost/cli/commands.h"
#include "ivpost/inference/certificate.h"
#include "ivpost/io/csv.h"
#include "ivpost/util/atomic_file.h"
#include "ivpost/util/python_tool.h"

namespace ivpost::cli {
namespace {

struct CompareOptions {
  std::vector<std::string> inputs, labels;
  std::string out, table;
  int64_t samples = 5000, bins = 10, seed = 0;
};

/// F.png -> F_pairs.png (beside it), as tools/plot_compare.py names it.
std::string PairsPath(const std::string& out) {
  std::filesystem::path p(out);
  const std::string ext = p.has_extension() ? p.extension().string() : ".png";
  return (p.parent_path() / (p.stem().string() + "_pairs" + ext)).string();
}

int Compare(const CompareOptions& o) {
  if (o.inputs.size() < 2) throw UsageError("compare needs at least two CERT_OR_RUN");
  std::vector<std::string> labels = o.labels;
  if (labels.empty()) labels = selection::DefaultLabels(o.inputs);
  if (labels.size() != o.inputs.size()) {
    throw UsageError("--labels: " + std::to_string(labels.size()) + " labels for " +
                     std::to_string(o.inputs.size()) + " inputs");
  }
  std::vector<selection::LabelledCertificate> certificates;
  for (size_t i = 0; i < o.inputs.size(); ++i) {
    const std::string path = selection::CertificateFileOf(o.inputs[i]);
    certificates.push_back({labels[i], path, inference::LoadCertificate(path)});
  }
  selection::Comparison cmp;
  try {
    cmp = selection::CompareCertificates(certificates, o.samples, o.bins,
                                         static_cast<uint64_t>(o.seed));
  } catch (const std::invalid_argument& e) {  // repeated or empty labels
    throw UsageError(std::string("--labels: ") + e.what());
  }
  std::cout << selection::FormatComparison(cmp);

  const std::string table = o.table.empty() ? o.out + ".csv" : o.table;
  util::AtomicWriteText(table, selection::ComparisonCsv(cmp));
  std::vector<std::string> header = {"input"};
  header.insert(header.end(), cmp.names.begin(), cmp.names.end());
  const std::string samples = o.out + ".samples.csv";
  io::WriteCsv(samples, header, selection::ComparisonSamples(cmp));

  const util::PythonToolRun drawn = util::RunPythonTool("plot_compare.py", {samples, table, o.out});
  if (!drawn.ok) {
    std::cerr << drawn.problem << "\n";  // the script's own say, then our one line
    throw std::runtime_error("cannot draw " + o.out + " (" +
                             util::PythonToolPath("plot_compare.py") + ")");
  }
  std::cerr << "wrote " << table << "\n"
            << "wrote " << samples << "\n"
            << "wrote " << o.out << "\n";
  if (cmp.names.size() >= 2 && cmp.names.size() <= 4)
    std::cerr << "wrote " << PairsPath(o.out) << "\n";
  return 0;
}

}  // namespace

void AddCompare(CLI::App* app, Action* action) {
  auto o = std::make_shared<CompareOptions>();
  CLI::App* cmd = app->add_subcommand(
      "compare", "several certificates on their shared parameters: a table and a figure");
  cmd->add_option("CERT_OR_RUN", o->inputs,
                  "two or more certificates (.pt) or run directories (RUN/certificate.pt); they "
                  "are compared on the parameter names they all have, whose prior boxes must be "
                  "the same")
      ->required();
  cmd->add_option("--labels", o->labels,
                  "one label per input, in order (default: the run directory's name or the "
                  "certificate's stem)")
      ->type_name("A,B,...")
      ->delimiter(',')
      ->allow_extra_args(false);
  cmd->add_option(
         "--out", o->out,
         "the marginals figure; for 2 to 4 shared parameters also F_pairs.png, a pair plot "
         "(needs /usr/bin/python3 with matplotlib); the samples behind it go to "
         "F.png.samples.csv")
      ->type_name("F.png")
      ->required();
  cmd->add_option("--table", o->table,
                  "the table as CSV, one row per input, parameter and bin (default: F.png.csv)")
      ->type_name("F.csv");
  cmd->add_option("--samples", o->samples, "posterior samples per certificate")
      ->check(AtLeast(1))
      ->capture_default_str();
  cmd->add_option("--bins", o->bins, "regions (equal-width bins) per parameter")
      ->check(AtLeast(2))
      ->capture_default_str();
  cmd->add_option("--seed", o->seed,
                  "sampling seed; input i is sampled as `ivpost explain --seed (S + i)` samples it")
      ->capture_default_str();
  cmd->callback([o, action] { *action = [o] { return Compare(*o); }; });
}

}  // namespace ivpost::cli
