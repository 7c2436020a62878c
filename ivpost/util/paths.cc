#include "ivpost/util/paths.h"

#include <cstdlib>
#include <filesystem>

// Set for this file only by ivpost/CMakeLists.txt: the tree the build was configured from.
#ifndef IVPOST_SOURCE_DIR
#define IVPOST_SOURCE_DIR "."
#endif

namespace ivpost::util {

std::string AssetsDir() {
  if (const char* dir = std::getenv("IVPOST_ASSETS_DIR"); dir != nullptr && *dir != '\0') {
    return dir;
  }
  return std::string(IVPOST_SOURCE_DIR) + "/assets";
}

std::string ToolsDir() {
  if (const char* dir = std::getenv("IVPOST_TOOLS_DIR")) return dir;
  return (std::filesystem::path(IVPOST_SOURCE_DIR) / "tools").string();
}

}  // namespace ivpost::util
