# A project outside the ivpost tree that builds against an installed ivpost
# (docs/library.md):
#   cmake --install build --prefix $HOME/ivpost-prefix
#   cmake -S examples/consumer -B /tmp/consumer -DCMAKE_PREFIX_PATH=$HOME/ivpost-prefix
#   cmake --build /tmp/consumer && /tmp/consumer/consumer CERTIFICATE.pt examples/consumer/tiny.yaml OUT
cmake_minimum_required(VERSION 3.18)
project(ivpost_consumer LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

find_package(ivpost 0.3 CONFIG REQUIRED)

add_executable(consumer main.cc)
target_link_libraries(consumer PRIVATE ivpost::ivpost)
