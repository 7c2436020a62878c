// The Python plotting scripts in tools/ (plot_run.py, plot_diagnostics.py,
// plot_compare.py, plot_regions.py), run the one way every command runs them:
// Debian's /usr/bin/python3 (the default python3 here may lack matplotlib),
// the script from ToolsDir(), no shell, stdout and stderr captured together.
#pragma once

#include <string>
#include <vector>

namespace ivpost::util {

/// Debian's interpreter, which has python3-matplotlib and python3-torch.
inline constexpr const char* kSystemPython = "/usr/bin/python3";

/// What a script run gave.
struct PythonToolRun {
  bool ok = false;     ///< it ran and exited 0
  std::string output;  ///< its stdout and stderr, interleaved as written
  std::string
      problem;  ///< empty when ok; else one line, e.g. "no /usr/bin/python3: plots skipped (...)"
};

/// Runs `kSystemPython ToolsDir()/script args...` and waits. Never throws for a
/// missing interpreter or script, a failed start or a failing script: each is
/// a `problem` ("... not found: plots skipped (set IVPOST_TOOLS_DIR)",
/// "tools/<script> failed, plots skipped: <output>", "plots skipped: <why>").
PythonToolRun RunPythonTool(const std::string& script, const std::vector<std::string>& args);

/// ToolsDir()/script, the path RunPythonTool runs (for messages).
std::string PythonToolPath(const std::string& script);

}  // namespace ivpost::util
