// Where the program finds files that live in the source tree rather than in
// the binary: MuJoCo scenes (assets/) and the Python plotting and checking
// scripts (tools/). Each has an environment override, so an installed or
// relocated binary can point at a copy.
#pragma once

#include <string>

namespace ivpost::util {

/// The assets folder, without a trailing slash: $IVPOST_ASSETS_DIR when set and
/// non-empty, else <source tree>/assets. Example: AssetsDir() + "/fetch/tabletop.xml".
std::string AssetsDir();

/// The tools folder: $IVPOST_TOOLS_DIR when set (even if empty, which then means
/// the working directory), else <source tree>/tools.
std::string ToolsDir();

}  // namespace ivpost::util
