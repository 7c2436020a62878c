#!/usr/bin/env bash
# Builds the libFuzzer harnesses of fuzz/ with clang (IVPOST_FUZZ=ON, ASan and
# UBSan; build folder build-fuzz) and runs each for a bounded time on a scratch
# copy of its seed corpus (fuzz/corpus/<target>, never grown in place) plus its
# kept crash inputs (fuzz/regressions/<target>). Fails on the first crash,
# sanitizer report, broken promise, hang (-timeout) or memory blow-up
# (-rss_limit_mb), printing the reproducer's path. fuzz/README.md explains
# the harnesses and what counts as a bug.
#
# Usage: tools/fuzz.sh [--time S] [--jobs J] [--seed N] [--raw-torch] [TARGET...]
#   --time S     seconds per fuzzer (default 60)
#   --jobs J     fuzzers run at once (default 1; CI's 2 cores: see fuzz/README.md)
#   --seed N     libFuzzer's random seed (default: a new one each run); CI fixes
#                it so that a red run replays the same mutations
#   --raw-torch  also mutate raw certificate/checkpoint archives (libtorch's
#                unpickler then soon trips ASan; see fuzz/README.md)
#   TARGET     spec csv certificate checkpoint command_protocol tfevents (default: all)
# Environment: IVPOST_FUZZ_BUILD_DIR (default <repo>/build-fuzz), IVPOST_BUILD_JOBS
# (compile jobs, default: nproc). ccache is used when installed (not required).
set -euo pipefail

ROOT="$(cd "$(dirname "$0")/.." && pwd)"
ALL_TARGETS=(spec csv certificate checkpoint command_protocol tfevents)
TIME=60
SEED=0
JOBS=1
RAW_TORCH=0
TARGETS=()
while [ $# -gt 0 ]; do
  case "$1" in
    --time) TIME="$2"; shift 2 ;;
    --time=*) TIME="${1#--time=}"; shift ;;
    --jobs) JOBS="$2"; shift 2 ;;
    --seed) SEED="$2"; shift 2 ;;
    --seed=*) SEED="${1#--seed=}"; shift ;;
    --jobs=*) JOBS="${1#--jobs=}"; shift ;;
    --raw-torch) RAW_TORCH=1; shift ;;
    -h|--help) sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    -*) echo "tools/fuzz.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    *)
      if [[ " ${ALL_TARGETS[*]} " != *" $1 "* ]]; then
        echo "tools/fuzz.sh: unknown target '$1' (targets: ${ALL_TARGETS[*]})" >&2; exit 2
      fi
      TARGETS+=("$1"); shift ;;
  esac
done
[ ${#TARGETS[@]} -gt 0 ] || TARGETS=("${ALL_TARGETS[@]}")
[[ "$TIME" =~ ^[0-9]+$ && "$TIME" -ge 1 ]] || { echo "tools/fuzz.sh: --time takes whole seconds >= 1" >&2; exit 2; }
[[ "$JOBS" =~ ^[0-9]+$ && "$JOBS" -ge 1 ]] || { echo "tools/fuzz.sh: --jobs takes a count >= 1" >&2; exit 2; }
[[ "$SEED" =~ ^[0-9]+$ ]] || { echo "tools/fuzz.sh: --seed takes a whole number (0: a new one each run)" >&2; exit 2; }
command -v clang++ >/dev/null || { echo "tools/fuzz.sh: clang++ not found (apt-get install clang libclang-rt-14-dev)" >&2; exit 1; }

BUILD="${IVPOST_FUZZ_BUILD_DIR:-$ROOT/build-fuzz}"
if [ ! -f "$BUILD/CMakeCache.txt" ]; then
  launcher=()
  if command -v ccache >/dev/null; then launcher=(-DCMAKE_CXX_COMPILER_LAUNCHER=ccache); fi
  # Debug: no NDEBUG, so the assertions of the headers stay on; the harness
  # flags' -O1 (cmake/IvpostFuzz.cmake) still optimises.
  CC=clang CXX=clang++ cmake -S "$ROOT" -B "$BUILD" -G Ninja -DCMAKE_BUILD_TYPE=Debug \
    -DIVPOST_FUZZ=ON -DIVPOST_MPI=OFF -DIVPOST_BUILD_TESTS=OFF \
    "${launcher[@]}"
fi
cmake --build "$BUILD" -j "${IVPOST_BUILD_JOBS:-$(nproc)}" \
  --target "${TARGETS[@]/#/fuzz_}"

SCRATCH="$(mktemp -d "${TMPDIR:-/tmp}/ivpost_fuzz.XXXXXX")"
trap 'rm -rf "$SCRATCH"' EXIT
KEEP="$BUILD/fuzz-artifacts"  # crash inputs are copied here (git-ignored, kept)

# run_one TARGET: fuzzes TARGET for $TIME seconds; its log is $SCRATCH/TARGET.log.
run_one() {
  local t="$1" dir="$SCRATCH/$1"
  mkdir -p "$dir/corpus" "$dir/artifacts"
  cp -R "$ROOT/fuzz/corpus/$t/." "$dir/corpus/"
  local extra=()
  [ -f "$ROOT/fuzz/$t.dict" ] && extra+=("-dict=$ROOT/fuzz/$t.dict")
  [ -d "$ROOT/fuzz/regressions/$t" ] && extra+=("$ROOT/fuzz/regressions/$t")
  # From the repository root: the spec seeds name policies/ and assets/ relative to it.
  # allocator_may_return_null: an allocation the machine cannot serve throws
  # std::bad_alloc, as without ASan (libtorch's unpickler trusts a length read
  # from the file; the loaders turn bad_alloc into a clean error). Allocations
  # over 2 GB that succeed are still reported (-malloc_limit_mb = -rss_limit_mb).
  (cd "$ROOT" && OMP_NUM_THREADS=1 LSAN_OPTIONS="suppressions=$ROOT/tools/sanitizers/lsan.supp" \
     ASAN_OPTIONS="allocator_may_return_null=1" IVPOST_FUZZ_RAW_TORCH="$RAW_TORCH" \
     "$BUILD/fuzz/fuzz_$t" -max_total_time="$TIME" -seed="$SEED" \
     -rss_limit_mb=2048 -timeout=10 -print_final_stats=1 -artifact_prefix="$dir/artifacts/" \
     "$dir/corpus" "${extra[@]}") >"$dir.log" 2>&1
}

# report TARGET RC: one summary line; on failure the log's tail and the reproducer.
report() {
  local t="$1" rc="$2" dir="$SCRATCH/$1"
  local runs rate
  runs="$(sed -n 's/^stat::number_of_executed_units: *//p' "$dir.log" | tail -1)"
  rate="$(sed -n 's/^stat::average_exec_per_sec: *//p' "$dir.log" | tail -1)"
  if [ "$rc" -eq 0 ]; then
    printf 'fuzz_%s: ok, %s runs in %s s (%s exec/s), corpus %s -> %s files\n' "$t" "${runs:-?}" \
      "$TIME" "${rate:-?}" "$(find "$ROOT/fuzz/corpus/$t" -type f | wc -l)" \
      "$(find "$dir/corpus" -type f | wc -l)"
    return 0
  fi
  echo "fuzz_$t: FAILED (exit $rc); the end of its log:" >&2
  tail -n 60 "$dir.log" >&2
  mkdir -p "$KEEP/$t"
  local f found=0
  for f in "$dir"/artifacts/*; do
    [ -f "$f" ] || continue
    cp "$f" "$KEEP/$t/"
    found=1
    echo "fuzz_$t: reproducer: $KEEP/$t/$(basename "$f")" >&2
    echo "  rerun: (cd $ROOT && $BUILD/fuzz/fuzz_$t $KEEP/$t/$(basename "$f"))" >&2
  done
  [ "$found" -eq 1 ] || echo "fuzz_$t: no reproducer was written (see the log above)" >&2
  return 1
}

status=0
pending=("${TARGETS[@]}")
while [ ${#pending[@]} -gt 0 ]; do
  batch=("${pending[@]:0:$JOBS}")
  pending=("${pending[@]:$JOBS}")
  pids=()
  for t in "${batch[@]}"; do
    run_one "$t" &
    pids+=($!)
  done
  for i in "${!batch[@]}"; do
    rc=0
    wait "${pids[$i]}" || rc=$?
    report "${batch[$i]}" "$rc" || status=1
  done
  [ "$status" -eq 0 ] || break
done
exit "$status"
