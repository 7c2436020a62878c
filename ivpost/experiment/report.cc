#include "ivpost/experiment/report.h"

#include <spdlog/spdlog.h>
#include <yaml-cpp/yaml.h>

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iomanip>
#include <sstream>
#include <stdexcept>

#include "ivpost/experiment/run.h"
#include "ivpost/experiment/spec.h"
#include "ivpost/io/csv.h"
#include "ivpost/util/atomic_file.h"
#include "ivpost/util/python_tool.h"

namespace ivpost::experiment {
namespace fs = std::filesystem;
namespace {

std::string Fmt(double v) {
  std::ostringstream os;
  os << std::setprecision(4) << v;
  return os.str();
}

}  // namespace

std::vector<std::string> MetricsHeader(int64_t c) {
  std::vector<std::string> h = {"round",      "simulations", "invalid",   "reward_mean",
                                "reward_std", "reward_min",  "reward_max"};
  for (const auto& n : ContextNames(c)) h.push_back("r_star_" + n);
  for (const char* n :
       {"success_rate", "acceptance", "epochs", "best_epoch", "best_validation_loss",
        "final_train_loss", "simulate_seconds", "train_seconds", "round_seconds"}) {
    h.emplace_back(n);
  }
  return h;
}

size_t MetricsColumn(const std::vector<double>& row, const std::string& name) {
  const int64_t c = static_cast<int64_t>(row.size()) - kMetricsFixedColumns;
  const auto h = MetricsHeader(c);
  for (size_t i = 0; i < h.size(); ++i) {
    if (h[i] == name) return i;
  }
  throw std::logic_error("no metrics column " + name);
}

void WriteSummary(const std::string& run_dir, const SummaryInfo& info,
                  const std::vector<std::vector<double>>& rows,
                  const std::vector<std::string>& images) {
  std::ostringstream md;
  md << "# " << info.name << "\n\n";
  md << "Spec: [`spec.yaml`](spec.yaml) (hash " << info.spec_hash << "), seed " << info.seed
     << ", simulator `" << info.simulator << "`.\n\n";
  if (!rows.empty()) {
    const auto& r0 = rows.front();
    const int64_t c = static_cast<int64_t>(r0.size()) - kMetricsFixedColumns;
    md << "| round | simulations | invalid | reward mean | reward max | success rate | r* | "
          "proposal acceptance | epochs | seconds |\n";
    md << "|---|---|---|---|---|---|---|---|---|---|\n";
    for (const auto& m : rows) {
      std::string r;
      for (int64_t j = 0; j < c; ++j) r += (j ? ", " : "") + Fmt(m[7 + j]);
      md << "| " << static_cast<int64_t>(m[0]) + 1 << " | " << static_cast<int64_t>(m[1]) << " | "
         << static_cast<int64_t>(m[2]) << " | " << Fmt(m[3]) << " | " << Fmt(m[6]) << " | "
         << Fmt(m[MetricsColumn(m, "success_rate")]) << " | " << r << " | "
         << Fmt(m[MetricsColumn(m, "acceptance")]) << " | "
         << static_cast<int64_t>(m[MetricsColumn(m, "epochs")]) << " | "
         << Fmt(m[MetricsColumn(m, "round_seconds")]) << " |\n";
    }
    md << "\nSuccess rate: the fraction of the round's simulations whose reward reaches r*. "
          "Proposal acceptance: the fraction of q(theta | r*) inside the prior box.\n";
  }
  if (!images.empty()) {
    md << "\n## Plots\n\n";
    for (const auto& img : images) {
      const std::string rel = fs::relative(img, run_dir).string();
      md << "![" << fs::path(img).stem().string() << "](" << rel << ")\n\n";
    }
  }
  md << "\n## Files\n\n";
  if (fs::exists(fs::path(run_dir) / "diagnostics.md")) {
    md << "- [`diagnostics.md`](diagnostics.md): SBC at r* and success calibration against "
          "fresh rollouts (`ivpost diagnose`)\n";
  }
  md << "- `certificate.pt`: the certificate q(theta | r*); `ivpost sample " << run_dir
     << "/certificate.pt -n 1000 --out samples.csv`\n"
     << "- `metrics.csv`: the table above, all columns\n"
     << "- `round_<k>/simulations.csv`, `round_<k>/posterior_samples.csv`, "
        "`round_<k>/training.csv`\n"
     << "- `events.out.tfevents.*`: `tensorboard --logdir " << run_dir << "`\n"
     << "- `log.txt`; `checkpoint/state.pt` (resume: `ivpost run --resume " << run_dir << "`)\n";
  util::AtomicWriteText((fs::path(run_dir) / "summary.md").string(), md.str());
}

ReportResult WriteReport(const std::string& run_dir) {
  const fs::path spec_path = fs::path(run_dir) / "spec.yaml";
  const fs::path metrics_path = fs::path(run_dir) / "metrics.csv";
  if (!fs::exists(spec_path) || !fs::exists(metrics_path)) {
    throw std::runtime_error(
        run_dir + ": not a run directory with a completed round (no spec.yaml or metrics.csv)");
  }
  std::ifstream in(spec_path);
  std::stringstream text;
  text << in.rdbuf();
  ExperimentSpec hashed;
  hashed.resolved_yaml = text.str();
  SummaryInfo info;
  info.spec_hash = SpecHash(hashed);
  try {
    const YAML::Node spec = YAML::Load(text.str());
    info.name = spec["name"] ? spec["name"].as<std::string>() : "";
    info.seed = spec["seed"] ? spec["seed"].as<uint64_t>() : 0;
    info.simulator = spec["simulator"] && spec["simulator"]["type"]
                         ? spec["simulator"]["type"].as<std::string>()
                         : "";
  } catch (const YAML::Exception& e) {
    throw std::runtime_error(spec_path.string() + ": " + e.what());
  }
  const io::CsvTable metrics = io::ReadCsv(metrics_path.string());
  std::vector<std::vector<double>> rows;
  for (int64_t i = 0; i < metrics.values.size(0); ++i) {
    const at::Tensor row = metrics.values[i].contiguous();
    rows.emplace_back(row.data_ptr<double>(), row.data_ptr<double>() + row.numel());
  }

  ReportResult result;
  const fs::path listing = fs::path(run_dir) / "plots" / "index.txt";
  fs::remove(listing);
  const util::PythonToolRun drawn = util::RunPythonTool("plot_run.py", {run_dir});
  result.warning = drawn.problem;
  std::ifstream list(listing);
  for (std::string line; std::getline(list, line);) {
    if (!line.empty()) result.images.push_back((fs::path(run_dir) / "plots" / line).string());
  }
  result.plotted = !result.images.empty();
  if (!result.plotted && result.warning.empty()) result.warning = "no plots drawn: " + drawn.output;
  if (!result.warning.empty()) spdlog::warn("report: {}", result.warning);
  WriteSummary(run_dir, info, rows, result.images);
  return result;
}

}  // namespace ivpost::experiment
