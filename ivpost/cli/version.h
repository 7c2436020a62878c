// `ivpost --version`.
#pragma once

#include <string>

namespace ivpost::cli {

/// Several lines, no trailing newline: the project version and the git commit
/// the build was configured at, then the LibTorch, MuJoCo and Box2D versions
/// (MuJoCo and Box2D as the linked libraries report them, LibTorch as its headers do).
std::string VersionText();

}  // namespace ivpost::cli
