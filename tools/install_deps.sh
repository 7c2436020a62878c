#!/usr/bin/env bash
# Installs the Debian packages that IV-Posterior builds, tests and runs with.
# Idempotent: packages already present are skipped, so it is cheap to call
# from the README commands and from .ci/run.
set -euo pipefail

PACKAGES=(
  build-essential cmake ninja-build pkg-config
  dpkg-dev                # dpkg-shlibdeps for cpack -G DEB (ctest Install); build-essential pulls it in too
  git                     # tools/check_format.sh and tools/check_doc_paths.py list the tracked files
  libtorch-dev            # LibTorch 1.13 (CPU)
  libopenblas0-openmp     # without it torch uses the reference BLAS: ~20x slower dense layers
  libyaml-cpp-dev libspdlog-dev libfmt-dev
  libgtest-dev libgmock-dev
  libmujoco-dev libqhull-dev   # libmujoco-dev's CMake config references libqhull
  libbox2d-dev zlib1g-dev        # zlib: kitchen2d PNG snapshots
  libcli11-dev nlohmann-json3-dev  # header only: the ivpost command line, its JSON output
  python3-torch python3-matplotlib python3-numpy   # tools/ scripts, via /usr/bin/python3
  python3-yaml
  python3-protobuf protobuf-compiler   # the independent TensorBoard event-file check (tools/check_tfevents.py)
  clang-format            # tools/check_format.sh (.ci/run); Debian's 14 for bookworm
  libopenmpi-dev openmpi-bin   # optional MPI (mpirun -np K ivpost ...; docs/distributed.md)
  clang libclang-rt-14-dev   # tools/test.sh --sanitize=... and tools/fuzz.sh: ASan, UBSan, TSan, libFuzzer
  lld                     # the linker of every build (CMakeLists.txt, IVPOST_USE_LLD): 6-8x faster links than ld.bfd
)

missing=()
for p in "${PACKAGES[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$p")
  fi
done

if [ ${#missing[@]} -eq 0 ]; then
  echo "install_deps: all ${#PACKAGES[@]} packages present"
  exit 0
fi

echo "install_deps: installing ${missing[*]}"
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
