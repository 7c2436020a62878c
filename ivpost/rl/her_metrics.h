// The per-epoch metrics of HER training, defined once: EpochRecord holds them
// and kEpochColumns lists them in metrics.csv order with their TensorBoard
// tags. The CSV header, the CSV rows, the history tensor in state.pt (one
// column per entry, same order) and the event scalars are all generated from
// this table, so a new metric is one field plus one row here (state.pt files
// written before such a change then resume with an empty history: the
// column count no longer matches).
#pragma once

#include <array>
#include <cstdint>
#include <string>
#include <type_traits>
#include <vector>

namespace ivpost::rl {

/// One row of metrics.csv.
struct EpochRecord {
  int64_t epoch = 0;      ///< 1-based
  int64_t env_steps = 0;  ///< exploration steps so far (not counting evaluation)
  int64_t episodes = 0;
  int64_t updates = 0;
  double success_rate = 0;                             ///< deterministic evaluation after the epoch
  double train_success = 0;                            ///< the epoch's exploration episodes
  double actor_loss = 0, critic_loss = 0, q_mean = 0;  ///< means over the epoch's updates
  double collect_s = 0, update_s = 0, eval_s = 0, wall_s = 0;  ///< seconds; wall_s: total so far
};

/// One column of metrics.csv. Values pass through double (the CSV and the
/// state.pt history tensor are double); the counters stay far below 2^53.
struct EpochColumn {
  const char* name;  ///< CSV header cell
  const char* tag;   ///< TensorBoard scalar tag (step = epoch), nullptr: not logged there
  double (*get)(const EpochRecord&);
  void (*set)(EpochRecord&, double);
};

namespace her_metrics_detail {

template <auto Field>
double Get(const EpochRecord& r) {
  return static_cast<double>(r.*Field);
}

template <auto Field>
void Set(EpochRecord& r, double v) {
  using T = std::remove_reference_t<decltype(r.*Field)>;
  r.*Field = static_cast<T>(v);
}

template <auto Field>
constexpr EpochColumn Column(const char* name, const char* tag) {
  return {name, tag, &Get<Field>, &Set<Field>};
}

}  // namespace her_metrics_detail

/// metrics.csv's columns, in file order (also the order of the event scalars).
inline constexpr std::array<EpochColumn, 13> kEpochColumns = {{
    her_metrics_detail::Column<&EpochRecord::epoch>("epoch", nullptr),
    her_metrics_detail::Column<&EpochRecord::env_steps>("env_steps", "her/env_steps"),
    her_metrics_detail::Column<&EpochRecord::episodes>("episodes", nullptr),
    her_metrics_detail::Column<&EpochRecord::updates>("updates", nullptr),
    her_metrics_detail::Column<&EpochRecord::success_rate>("success_rate", "her/success_rate"),
    her_metrics_detail::Column<&EpochRecord::train_success>("train_success",
                                                            "her/exploration_success"),
    her_metrics_detail::Column<&EpochRecord::actor_loss>("actor_loss", "her/actor_loss"),
    her_metrics_detail::Column<&EpochRecord::critic_loss>("critic_loss", "her/critic_loss"),
    her_metrics_detail::Column<&EpochRecord::q_mean>("q_mean", "her/q_mean"),
    her_metrics_detail::Column<&EpochRecord::collect_s>("collect_s", "time/collect_seconds"),
    her_metrics_detail::Column<&EpochRecord::update_s>("update_s", "time/update_seconds"),
    her_metrics_detail::Column<&EpochRecord::eval_s>("eval_s", "time/eval_seconds"),
    her_metrics_detail::Column<&EpochRecord::wall_s>("wall_s", nullptr),
}};

/// Column names of metrics.csv, in kEpochColumns order.
inline std::vector<std::string> EpochRecordHeader() {
  std::vector<std::string> names;
  for (const EpochColumn& c : kEpochColumns) names.emplace_back(c.name);
  return names;
}

}  // namespace ivpost::rl
