#include "ivpost/util/python_tool.h"

#include <filesystem>

#include "ivpost/util/paths.h"
#include "ivpost/util/subprocess.h"

namespace ivpost::util {

std::string PythonToolPath(const std::string& script) {
  return (std::filesystem::path(ToolsDir()) / script).string();
}

PythonToolRun RunPythonTool(const std::string& script, const std::vector<std::string>& args) {
  PythonToolRun result;
  const std::string path = PythonToolPath(script);
  if (!std::filesystem::exists(kSystemPython)) {
    result.problem =
        std::string("no ") + kSystemPython + ": plots skipped (apt-get install python3-matplotlib)";
    return result;
  }
  if (!std::filesystem::exists(path)) {
    result.problem = path + " not found: plots skipped (set IVPOST_TOOLS_DIR)";
    return result;
  }
  std::vector<std::string> argv{kSystemPython, path};
  argv.insert(argv.end(), args.begin(), args.end());
  RunOptions options;
  options.stderr_mode = Stream::kStdout;  // one stream: the script's say in order
  try {
    const ProcessResult run = RunProcess(argv, options);
    result.output = run.stdout_text;
    result.ok = run.ok();
    if (!result.ok) result.problem = "tools/" + script + " failed, plots skipped: " + result.output;
  } catch (const SpawnError& e) {
    result.problem = std::string("plots skipped: ") + e.what();
  }
  return result;
}

}  // namespace ivpost::util
