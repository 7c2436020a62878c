// Where the program finds files that live in the source tree rather than in
// the binary: MuJoCo scenes (assets/) and the Python plotting and checking
// scripts (tools/). Each has an environment override; an installed binary
// finds the copies `cmake --install` put beside it (docs/library.md).
#pragma once

#include <string>

namespace ivpost::util {

/// The assets folder, without a trailing slash, the first of: $IVPOST_ASSETS_DIR
/// when set and non-empty; <executable's folder>/../share/ivpost/assets when it
/// exists (an installed `ivpost`, or a program installed beside it); <source
/// tree>/assets when it exists (the build tree); <install prefix>/share/ivpost/assets
/// (the prefix the build was configured with). Example: AssetsDir() + "/fetch/tabletop.xml".
std::string AssetsDir();

/// The tools folder: $IVPOST_TOOLS_DIR when set (even if empty, which then means
/// the working directory), else as AssetsDir, with tools for assets.
std::string ToolsDir();

}  // namespace ivpost::util
