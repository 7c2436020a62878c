// `ivpost c2st A.csv B.csv`: the classifier two-sample test of two sample
// files (inference/c2st.h), sbibm's metric.
#include "ivpost/inference/c2st.h"

#include <CLI/CLI.hpp>
#include <iostream>
#include <memory>
#include <stdexcept>
#include <string>

#include "ivpost/cli/commands.h"
#include "ivpost/io/csv.h"

namespace ivpost::cli {

void AddC2st(CLI::App* app, Action* action) {
  struct Options {
    std::string a, b;
    int64_t folds = 5, seed = 1, max_epochs = 10000;
  };
  auto o = std::make_shared<Options>();
  CLI::App* cmd = app->add_subcommand(
      "c2st", "classifier two-sample test of two sample CSVs (accuracy; 0.5 = indistinguishable)");
  cmd->add_option("A", o->a, "the first samples (CSV; z-scoring uses its mean and std)")
      ->required();
  cmd->add_option("B", o->b, "the second samples (CSV, the same columns)")->required();
  cmd->add_option("--folds", o->folds, "cross-validation folds")
      ->check(Between(2, 100))
      ->capture_default_str();
  cmd->add_option("--seed", o->seed, "seed of the folds and the classifier")->capture_default_str();
  cmd->add_option("--max-epochs", o->max_epochs, "epochs at most per fold")
      ->check(AtLeast(1))
      ->capture_default_str();
  cmd->callback([o, action] {
    *action = [o] {
      const io::CsvTable a = io::ReadCsv(o->a);
      const io::CsvTable b = io::ReadCsv(o->b);
      const auto check = [&](const io::CsvTable& t, const std::string& path) {
        if (t.values.size(0) < o->folds) {
          throw std::runtime_error(path + ": " + std::to_string(t.values.size(0)) +
                                   " rows, fewer than the " + std::to_string(o->folds) + " folds");
        }
        if (!at::isfinite(t.values).all().item<bool>()) {
          throw std::runtime_error(path + ": a value is not finite (nan or inf)");
        }
      };
      check(a, o->a);
      check(b, o->b);
      if (b.header.size() != a.header.size()) {
        throw std::runtime_error(o->b + ": " + std::to_string(b.header.size()) + " columns, but " +
                                 o->a + " has " + std::to_string(a.header.size()));
      }
      if (!(a.values.std(0) > 0).all().item<bool>()) {
        throw std::runtime_error(o->a + ": a column is constant, so it cannot be z-scored");
      }
      inference::C2stOptions c;
      c.folds = o->folds;
      c.seed = static_cast<uint64_t>(o->seed);
      c.max_epochs = o->max_epochs;
      std::cout << io::FormatNumber(inference::C2st(a.values, b.values, c)) << "\n";
      return 0;
    };
  });
}

}  // namespace ivpost::cli
