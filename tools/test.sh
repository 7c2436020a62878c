#!/usr/bin/env bash
# The test command of the README: installs what is missing, builds, runs the
# whole GoogleTest suite through ctest. Extra arguments go to ctest
# (e.g. tools/test.sh -E Slow skips the oracle tests that train flows).
#
# tools/test.sh --sanitize=address [ctest args]: the whole suite under
# AddressSanitizer + LeakSanitizer + UndefinedBehaviorSanitizer, in build-asan/,
# one ctest test per test binary (GTEST_FILTER='-*Slow*' tools/test.sh
# --sanitize=address skips the oracle tests).
# tools/test.sh --sanitize=thread [ctest args]: the concurrent parts (worker
# pool, rollout pool and lockstep envs, subprocess and command simulator I/O,
# progress, HER's episode runner, the fused flow's chunk threads) under
# ThreadSanitizer, in build-tsan/. docs/testing.md, "Sanitizers", says more.
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ "${1:-}" != --sanitize=* ]]; then
  tools/build.sh
  cd build
  ctest --output-on-failure -j "$(nproc)" "$@"
  exit
fi

sanitize="${1#--sanitize=}"
shift
case "$sanitize" in
  address) dir=build-asan ;;
  thread) dir=build-tsan ;;
  *)
    echo "tools/test.sh: --sanitize takes address or thread, not '$sanitize'" >&2
    exit 2
    ;;
esac
tools/install_deps.sh
# Before OMP_NUM_THREADS is set below: nproc honours it.
jobs="$(nproc)"
# Clang by default, so that the libFuzzer harnesses can share this build; GCC
# works as well (CC=gcc CXX=g++ tools/test.sh --sanitize=...). The compiler is
# fixed when $dir is first configured: remove $dir to switch.
if [ -z "${CXX:-}" ] && command -v clang++ >/dev/null && command -v clang >/dev/null; then
  export CC=clang CXX=clang++
fi

supp="$PWD/tools/sanitizers"
# halt_on_error: the first report fails the test (UBSan's checks are also
# compiled with -fno-sanitize-recover). exitcode 86 (TSan's own default is 66):
# a report in an ivpost child process (tests/test_cli.cc runs the binary) must
# not pass for the exit status 1 of an expected error. Set before the build
# too: ctest's test discovery runs every test binary at build time.
export ASAN_OPTIONS="halt_on_error=1:exitcode=86:detect_leaks=1:check_initialization_order=1:suppressions=$supp/asan.supp"
export LSAN_OPTIONS="exitcode=86:suppressions=$supp/lsan.supp:print_suppressions=0"
export UBSAN_OPTIONS="halt_on_error=1:exitcode=86:print_stacktrace=1:suppressions=$supp/ubsan.supp"
export TSAN_OPTIONS="halt_on_error=1:second_deadlock_stack=1:suppressions=$supp/tsan.supp"
# One thread inside LibTorch and OpenBLAS: their OpenMP pools (libgomp) are not
# instrumented, so TSan cannot see their synchronisation. Our own threads
# (WorkerPool, the fused flow's chunk pool, the stderr reader) are unaffected.
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1

# Without MPI: OpenMPI's own threads and shared-memory transport are not
# instrumented (false reports), and the sanitizer builds are thereby the
# project's tested build without MPI (docs/distributed.md); the MPI tests skip.
# With Clang, the ASan build is also the libFuzzer build (IVPOST_FUZZ=ON,
# cmake/IvpostFuzz.cmake: coverage instrumentation, -O1, the harnesses as
# libFuzzer binaries), so that CI compiles the tree once for both:
# IVPOST_FUZZ_BUILD_DIR=build-asan tools/fuzz.sh then builds nothing new.
fuzz=OFF
if [ "$sanitize" = address ] && [[ "${CXX:-}" == *clang* ]]; then fuzz=ON; fi
# Under ASan one ctest test per gtest binary (tests/CMakeLists.txt,
# IVPOST_TESTS_PER_BINARY: a process start costs about a second there): the
# ctest arguments select binaries, GTEST_FILTER selects tests. TSan selects
# single tests with -R below, so it keeps one ctest test per test.
per_binary=OFF
if [ "$sanitize" = address ]; then per_binary=ON; fi
cmake -S . -B "$dir" -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo -DIVPOST_SANITIZE="$sanitize" \
  -DIVPOST_MPI=OFF -DIVPOST_FUZZ="$fuzz" -DIVPOST_TESTS_PER_BINARY="$per_binary" \
  -DIVPOST_BUILD_TESTS=ON >/dev/null
if [ "$sanitize" = address ]; then
  cmake --build "$dir" -j "$jobs"
  cd "$dir"
  ctest --output-on-failure -j "$jobs" "$@"
else
  # Only the binaries of the concurrent parts, and in them only those tests
  # (HerTrainer.ReachLearnsSlow trains for minutes; its threads are the
  # EpisodeRunner's, tested alone).
  cmake --build "$dir" -j "$jobs" --target test_rollout test_subprocess \
    test_command_simulator test_rl test_fetchbox test_kitchen2d test_flows test_concurrency
  cd "$dir"
  ctest --output-on-failure -j "$jobs" -R \
    '^(WorkerPool|LockstepEnvs|FetchRolloutPool|RunProcess|Subprocess|CommandSimulator|CommandExample|EpisodeRunner|Progress)\.|^FetchBox\.SameRewardsForAnyWorkerCount|^Kitchen2dSimulator\.|^FusedFlow\.ThreadsScope' \
    "$@"
fi
