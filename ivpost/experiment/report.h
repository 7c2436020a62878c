// What a run directory says to a person: summary.md (a table per round and
// links to the plots) and the plots, drawn by tools/plot_run.py with Debian's
// matplotlib. A missing Python or matplotlib is a warning, never a failure.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace ivpost::experiment {

/// metrics.csv columns: round, simulations, invalid, reward_mean, reward_std,
/// reward_min, reward_max, r_star_<x> (C of them), success_rate, acceptance,
/// epochs, best_epoch, best_validation_loss, final_train_loss,
/// simulate_seconds, train_seconds, round_seconds.
constexpr int64_t kMetricsFixedColumns = 16;
std::vector<std::string> MetricsHeader(int64_t context_dim);
/// Index of column `name` in a metrics row (C inferred from the row length).
size_t MetricsColumn(const std::vector<double>& row, const std::string& name);

struct SummaryInfo {
  std::string name, spec_hash;
  uint64_t seed = 0;
  std::string simulator;
};

/// Writes <run_dir>/summary.md atomically from the metrics rows, linking `images`
/// (paths relative to run_dir or absolute).
void WriteSummary(const std::string& run_dir, const SummaryInfo& info,
                  const std::vector<std::vector<double>>& metrics_rows,
                  const std::vector<std::string>& images);

struct ReportResult {
  std::vector<std::string> images;  ///< absolute paths of the PNGs drawn
  bool plotted = false;
  std::string warning;  ///< why nothing was plotted, if so
};

/// `ivpost report RUN_DIR`: draws plots/*.png (marginals per round, pair plot of
/// the final posterior with the prior box as axes, training curves, rewards per
/// round) and rewrites summary.md to link them. Throws std::runtime_error only
/// when RUN_DIR is not a run directory.
ReportResult WriteReport(const std::string& run_dir);

}  // namespace ivpost::experiment
