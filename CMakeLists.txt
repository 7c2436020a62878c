cmake_minimum_required(VERSION 3.18)
project(ivpost VERSION 0.3.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(IVPOST_BUILD_TESTS "Build the GoogleTest suite" ON)

# All third-party code comes from Debian packages; cmake/IvpostDependencies.cmake
# holds every find_package call in one place.
include(cmake/IvpostDependencies.cmake)
include(cmake/IvpostFuzz.cmake)  # IVPOST_FUZZ: libFuzzer harnesses (fuzz/README.md)
include(cmake/IvpostSanitizers.cmake)  # IVPOST_SANITIZE=address|thread

# lld (Debian's lld, tools/install_deps.sh) links a test binary against
# LibTorch 6-8x faster than ld.bfd (docs/testing.md, "CI"), and each of the
# three CI builds links ~50 of them; without lld the default linker is used.
option(IVPOST_USE_LLD "Link with lld when the compiler accepts -fuse-ld=lld" ON)
if(IVPOST_USE_LLD)
  include(CheckLinkerFlag)
  check_linker_flag(CXX "-fuse-ld=lld" IVPOST_HAVE_LLD)
  if(IVPOST_HAVE_LLD)
    add_link_options(-fuse-ld=lld)
  endif()
endif()
include(GNUInstallDirs)

add_subdirectory(ivpost)
# cmake --install, find_package(ivpost) and cpack -G DEB (docs/library.md).
include(cmake/IvpostInstall.cmake)

if(IVPOST_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()

# The fuzz harnesses: libFuzzer binaries when IVPOST_FUZZ is ON, else plain
# replay programs for ctest FuzzRegressions (fuzz/CMakeLists.txt).
if(IVPOST_FUZZ OR IVPOST_BUILD_TESTS)
  add_subdirectory(fuzz)
endif()
