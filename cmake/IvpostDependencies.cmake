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
