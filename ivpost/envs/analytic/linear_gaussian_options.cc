#include "ivpost/envs/analytic/linear_gaussian_options.h"

#include <string>

#include "ivpost/envs/analytic/linear_gaussian.h"
#include "ivpost/envs/env_type.h"

namespace ivpost::envs {

EnvType LinearGaussianEnvType() {
  return MakeEnvType<LinearGaussianSpec>(
      "linear_gaussian", "linear_gaussian",
      {{"matrix", "sequence of rows of numbers", "`[]` (identity, C = D)",
        "every row has D numbers"},
       {"offset", "sequence of numbers", "`[]` (zeros)",
        "as many numbers as matrix rows (D if the matrix is empty)"},
       {"noise_std", "number", "`0.1`", "`> 0`"}},
      [](const SpecSection& s, const EnvContext& ctx) {
        LinearGaussianSpec o;
        const size_t parameter_dim = ctx.parameters.size();
        const std::string d_text = std::to_string(parameter_dim);
        o.matrix = s.NumberRows(
            "matrix", o.matrix, "a sequence of rows of " + d_text + " numbers (one per parameter)",
            "a row of " + d_text + " numbers", [&](size_t r, const std::vector<double>& row) {
              if (row.size() == parameter_dim) return;
              s.Fail("matrix[" + std::to_string(r) + "]", "expected a row of " + d_text +
                                                              " numbers (one per parameter), got " +
                                                              std::to_string(row.size()));
            });
        const size_t rows = o.matrix.empty() ? parameter_dim : o.matrix.size();
        const std::string expected = std::to_string(rows) + " numbers (one per matrix row)";
        o.offset = s.Numbers("offset", o.offset, expected);
        if (s.Has("offset") && o.offset.size() != rows) {
          s.Fail("offset", "expected " + expected + ", got " + std::to_string(o.offset.size()));
        }
        o.noise_std =
            s.Number("noise_std", o.noise_std, "a number > 0", [](double v) { return v > 0; });
        return o;
      },
      nullptr,
      [](const SimulatorSpec& s, int64_t d) {
        const LinearGaussianSpec& o = s.options<LinearGaussianSpec>();
        return o.matrix.empty() ? d : static_cast<int64_t>(o.matrix.size());
      },
      [](const SimulatorSpec& s, int64_t d,
         const std::string&) -> std::unique_ptr<inference::Simulator> {
        return std::make_unique<LinearGaussianSimulator>(s.options<LinearGaussianSpec>(), d);
      });
}

}  // namespace ivpost::envs
