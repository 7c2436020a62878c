#!/usr/bin/env bash
# The test command of the README: installs what is missing, builds, runs the
# whole GoogleTest suite through ctest. Extra arguments go to ctest
# (e.g. tools/test.sh -E Slow skips the oracle tests that train flows).
set -euo pipefail
cd "$(dirname "$0")/.."
tools/build.sh
cd build
ctest --output-on-failure -j "$(nproc)" "$@"
