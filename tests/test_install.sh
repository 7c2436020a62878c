#!/usr/bin/env bash
# ctest Install (label install; docs/library.md): installs the build into a
# temporary prefix, moves the prefix (the installed binary must find its assets
# and tools beside itself, not in the source tree), builds examples/consumer
# against it as an outside project and runs it, then packages the build with
# `cpack -G DEB` and checks the package's control file and contents, and that
# the binary unpacked from it (dpkg -x) finds its files under the scratch root.
#
# Usage: tests/test_install.sh BUILD_DIR SOURCE_DIR CXX_COMPILER (works in BUILD_DIR/test_install/)
# Prints the wall time of each step.
set -euo pipefail
build="$(cd "$1" && pwd)"
source="$(cd "$2" && pwd)"
cxx="$3"
# A fixed folder in the build tree rather than mktemp's: the same paths on
# every run let ccache reuse the example's object file.
tmp="$build/test_install"
rm -rf "$tmp"
mkdir -p "$tmp"
trap 'rm -rf "$tmp"' EXIT

start=$EPOCHREALTIME
step() {
  local now=$EPOCHREALTIME
  awk -v s="$start" -v e="$now" -v what="$1" 'BEGIN { printf "test_install: %s took %.1f s\n", what, e - s }'
  start=$now
}
fail() {
  echo "test_install: FAIL: $*" >&2
  exit 1
}
expect_file() { [ -e "$1" ] || fail "missing $1"; }

# 1. Install, then move the prefix.
cmake --install "$build" --prefix "$tmp/prefix" >"$tmp/install.log"
mv "$tmp/prefix" "$tmp/moved"
p="$tmp/moved"
for f in bin/ivpost include/ivpost/inference/certificate.h include/ivpost/experiment/run.h \
  lib/libivpost_inference.a lib/cmake/ivpost/ivpostConfig.cmake \
  lib/cmake/ivpost/ivpostConfigVersion.cmake lib/cmake/ivpost/ivpostTargets.cmake \
  share/ivpost/assets/fetch/tabletop.xml share/ivpost/assets/fetchbox/fetchbox.xml \
  share/ivpost/tools/plot_run.py; do
  expect_file "$p/$f"
done
# Internal headers stay out.
for f in include/ivpost/util/paths.h include/ivpost/flows/fused/plan.h include/ivpost/pch.h; do
  [ ! -e "$p/$f" ] || fail "internal header installed: $f"
done
version="$("$p/bin/ivpost" --version)"
grep -qx "assets $p/share/ivpost/assets" <<<"$version" || fail "installed ivpost's assets: $version"
grep -qx "tools $p/share/ivpost/tools" <<<"$version" || fail "installed ivpost's tools: $version"
step "install ($(du -sh "$p" | cut -f1))"

# 2. The consumer example, an outside project, against the moved prefix.
launcher=()
if command -v ccache >/dev/null; then launcher=(-DCMAKE_CXX_COMPILER_LAUNCHER=ccache); fi
cmake -S "$source/examples/consumer" -B "$tmp/consumer" -G Ninja -DCMAKE_BUILD_TYPE=Release \
  -DCMAKE_CXX_COMPILER="$cxx" -DCMAKE_PREFIX_PATH="$p" "${launcher[@]}" >"$tmp/configure.log" ||
  { cat "$tmp/configure.log"; fail "configuring examples/consumer"; }
cmake --build "$tmp/consumer" >"$tmp/build.log" || { cat "$tmp/build.log"; fail "building examples/consumer"; }
step "example configure + build"

# The consumer lives outside the prefix: the installed plot script is named
# through the override, so that the run's report exercises it.
IVPOST_TOOLS_DIR="$p/share/ivpost/tools" OMP_NUM_THREADS=1 "$tmp/consumer/consumer" \
  "$source/results/fetchbox_push/certificate.pt" "$source/examples/consumer/tiny.yaml" \
  "$tmp/out" >"$tmp/run.log" 2>&1 || { cat "$tmp/run.log"; fail "running the consumer"; }
cat "$tmp/run.log" | grep -v '^\['
# The certificate's parameter count is the FetchBox push run's (results/ may be
# regenerated); the tiny experiment's is the spec's.
for line in "certificate: 1000 samples of [0-9]* parameters, all inside the prior box: yes" \
  "experiment: 1000 samples of 2 parameters, all inside the prior box: yes" "consumer: ok"; do
  grep -qx "$line" "$tmp/run.log" || fail "the consumer did not print '$line'"
done
expect_file "$tmp/out/run/certificate.pt"
expect_file "$tmp/out/run/plots/marginals.png"
step "example run"

# 3. cpack -G DEB: control file, contents, and the unpacked binary.
(cd "$tmp" && cpack -G DEB --config "$build/CPackConfig.cmake" -B "$tmp/deb" >"$tmp/cpack.log") ||
  { cat "$tmp/cpack.log"; fail "cpack -G DEB"; }
deb="$(ls "$tmp"/deb/*.deb)"
info="$(dpkg-deb -I "$deb")"
grep -q "^ Package: ivpost$" <<<"$info" || fail "no 'Package: ivpost' in $info"
depends="$(dpkg-deb -f "$deb" Depends)"
echo "test_install: $(basename "$deb") Depends: $depends"
for pkg in libtorch-dev libyaml-cpp-dev libspdlog-dev libmujoco-dev libbox2d-dev zlib1g-dev \
  nlohmann-json3-dev; do
  grep -q "\(^\|, \)$pkg\b" <<<"$depends" || fail "Depends lacks $pkg: $depends"
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" ||
    fail "Depends names $pkg, which this build did not use (not installed)"
done
# dpkg-shlibdeps' part: the binary's run-time libraries.
for pkg in libstdc++6 libtorch1.13; do
  grep -q "\(^\|, \)$pkg\b" <<<"$depends" || fail "Depends lacks $pkg (dpkg-shlibdeps): $depends"
done
contents="$(dpkg-deb -c "$deb")"
for f in ./usr/bin/ivpost ./usr/include/ivpost/inference/certificate.h \
  ./usr/lib/cmake/ivpost/ivpostConfig.cmake ./usr/lib/libivpost_experiment.a \
  ./usr/share/ivpost/assets/fetch/tabletop.xml ./usr/share/ivpost/tools/plot_run.py; do
  grep -q " $f$" <<<"$contents" || fail "the package lacks $f"
done
dpkg -x "$deb" "$tmp/root"
version="$("$tmp/root/usr/bin/ivpost" --version)"
grep -qx "assets $tmp/root/usr/share/ivpost/assets" <<<"$version" ||
  fail "unpacked ivpost's assets: $version"
step "cpack -G DEB ($(du -h "$deb" | cut -f1)) + checks"
echo "test_install: ok"
