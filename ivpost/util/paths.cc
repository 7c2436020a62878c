#include "ivpost/util/paths.h"

#include <cstdlib>
#include <filesystem>
#include <system_error>

// Set for this file only by ivpost/CMakeLists.txt: the tree the build was
// configured from, <datadir>/ivpost relative to <bindir>, and
// <CMAKE_INSTALL_PREFIX>/<datadir>/ivpost.
#ifndef IVPOST_SOURCE_DIR
#define IVPOST_SOURCE_DIR "."
#endif
#ifndef IVPOST_DATA_FROM_BIN
#define IVPOST_DATA_FROM_BIN "../share/ivpost"
#endif
#ifndef IVPOST_INSTALL_DATA_DIR
#define IVPOST_INSTALL_DATA_DIR "/usr/local/share/ivpost"
#endif

namespace ivpost::util {
namespace {

namespace fs = std::filesystem;

// `name` (assets or tools) beside the running executable, in the build's
// source tree, or under the configured install prefix, in that order. The
// executable comes first so that an installed copy never reads the tree it was
// built from; a build-tree binary (build/bin/, build/tests/) has no
// ../share/ivpost/ and falls through to the source tree, as before.
std::string DataDir(const char* name) {
  std::error_code error;
  const fs::path exe = fs::read_symlink("/proc/self/exe", error);
  if (!error) {
    const fs::path installed = exe.parent_path() / IVPOST_DATA_FROM_BIN / name;
    if (fs::is_directory(installed, error)) return installed.lexically_normal().string();
  }
  const fs::path source = fs::path(IVPOST_SOURCE_DIR) / name;
  if (fs::is_directory(source, error)) return source.string();
  return (fs::path(IVPOST_INSTALL_DATA_DIR) / name).string();
}

}  // namespace

std::string AssetsDir() {
  if (const char* dir = std::getenv("IVPOST_ASSETS_DIR"); dir != nullptr && *dir != '\0') {
    return dir;
  }
  return DataDir("assets");
}

std::string ToolsDir() {
  if (const char* dir = std::getenv("IVPOST_TOOLS_DIR")) return dir;
  return DataDir("tools");
}

}  // namespace ivpost::util
