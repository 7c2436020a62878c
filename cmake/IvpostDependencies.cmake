# Every dependency is a Debian bookworm package (see tools/install_deps.sh);
# nothing is downloaded at configure or build time.
find_package(Torch REQUIRED)          # libtorch-dev 1.13
find_package(yaml-cpp REQUIRED)       # libyaml-cpp-dev 0.7
find_package(spdlog REQUIRED)         # libspdlog-dev 1.10
find_package(Threads REQUIRED)
find_package(box2d 2.4.1 REQUIRED)    # libbox2d-dev 2.4.1 (envs/kitchen2d)
find_package(ZLIB REQUIRED)           # zlib1g-dev (kitchen2d PNG snapshots)
find_package(mujoco 2.2.2 REQUIRED)   # libmujoco-dev 2.2.2 (its config needs libqhull-dev)
find_package(nlohmann_json 3.11 CONFIG REQUIRED)  # nlohmann-json3-dev 3.11 (header only: JSON output)
find_package(CLI11 2.1 CONFIG REQUIRED)           # libcli11-dev 2.1 (header only: the ivpost command line)
if(IVPOST_BUILD_TESTS)
  find_package(GTest REQUIRED)        # libgtest-dev 1.12
endif()

# Torch's exported flags add -D_GLIBCXX_USE_CXX11_ABI; keep them on every target
# that includes torch headers through the ivpost_base interface (ivpost/CMakeLists.txt).
string(REPLACE " " ";" IVPOST_TORCH_CXX_FLAGS "${TORCH_CXX_FLAGS}")

# MPI (libopenmpi-dev; docs/distributed.md): optional. On by default where
# FindMPI finds it; -DIVPOST_MPI=OFF builds the one-process ivpost (the
# sanitizer and fuzzing builds do, so both builds stay tested).
option(IVPOST_MPI "Build with MPI where it is found (mpirun -np K ivpost ...)" ON)
set(IVPOST_WITH_MPI OFF)
if(IVPOST_MPI)
  set(MPI_CXX_SKIP_MPICXX ON)  # the C API only: no libmpi_cxx (the removed C++ bindings)
  find_package(MPI COMPONENTS CXX)
  if(MPI_CXX_FOUND)
    set(IVPOST_WITH_MPI ON)
    message(STATUS "ivpost: building with MPI ${MPI_CXX_VERSION} (${MPI_CXX_LIBRARIES})")
  else()
    message(STATUS "ivpost: MPI not found; building without it (install libopenmpi-dev for mpirun)")
  endif()
endif()
