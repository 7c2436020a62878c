#!/usr/bin/env bash
# Configures and builds IV-Posterior in build/ (Release, Ninja). Installs the
# Debian packages it needs first.
set -euo pipefail
cd "$(dirname "$0")/.."
tools/install_deps.sh
cmake -S . -B build -G Ninja -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build build -j "$(nproc)"
