#include "ivpost/cli/version.h"

#include <box2d/b2_common.h>
#include <mujoco/mujoco.h>
#include <torch/version.h>

#include <CLI/Version.hpp>
#include <nlohmann/json.hpp>

#include "ivpost/util/paths.h"

#ifndef IVPOST_VERSION
#define IVPOST_VERSION "unknown"
#endif
#ifndef IVPOST_BOX2D_PACKAGE_VERSION
#define IVPOST_BOX2D_PACKAGE_VERSION "unknown"
#endif
#ifndef IVPOST_GIT_HASH
#define IVPOST_GIT_HASH "unknown"
#endif

namespace ivpost::cli {

std::string VersionText() {
  auto dotted = [](int major, int minor, int patch) {
    return std::to_string(major) + "." + std::to_string(minor) + "." + std::to_string(patch);
  };
  return std::string("ivpost ") + IVPOST_VERSION + " (git " + IVPOST_GIT_HASH + ")\n" +
         "LibTorch " + dotted(TORCH_VERSION_MAJOR, TORCH_VERSION_MINOR, TORCH_VERSION_PATCH) +
         "\n" + "MuJoCo " + mj_versionString() + "\n" +
         // The Box2D 2.4.1 library's b2_version still reads 2.4.0, so the CMake
         // package version is printed too.
         "Box2D " + dotted(b2_version.major, b2_version.minor, b2_version.revision) +
         " (b2_version; package " + IVPOST_BOX2D_PACKAGE_VERSION + ")\n" + "CLI11 " +
         CLI11_VERSION + ", nlohmann-json " +
         dotted(NLOHMANN_JSON_VERSION_MAJOR, NLOHMANN_JSON_VERSION_MINOR,
                NLOHMANN_JSON_VERSION_PATCH) +
         // Where this binary looks for them (util/paths.h): the source tree for
         // a build-tree binary, <prefix>/share/ivpost for an installed one.
         "\nassets " + util::AssetsDir() + "\ntools " + util::ToolsDir();
}

}  // namespace ivpost::cli
