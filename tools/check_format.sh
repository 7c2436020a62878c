#!/usr/bin/env bash
# Fails if any C++ file under ivpost/, tests/, fuzz/ or examples/ differs from what clang-format
# (the committed .clang-format: Google style, 100 columns) makes of it.
# tools/check_format.sh --fix rewrites them in place instead.
set -euo pipefail
cd "$(dirname "$0")/.."
mapfile -t files < <(git ls-files 'ivpost/*.cc' 'ivpost/*.h' 'tests/*.cc' 'tests/*.h' 'fuzz/*.cc' 'fuzz/*.h' 'examples/*.cc')
if [ "${1:-}" = "--fix" ]; then
  clang-format -i "${files[@]}"
  exit 0
fi
bad=0
for f in "${files[@]}"; do
  if ! clang-format --dry-run --Werror "$f" >/dev/null 2>&1; then
    echo "check_format: $f is not clang-formatted (run tools/check_format.sh --fix)"
    bad=$((bad + 1))
  fi
done
if [ "$bad" -ne 0 ]; then
  echo "check_format: $bad of ${#files[@]} files need formatting"
  exit 1
fi
echo "check_format: ${#files[@]} files formatted"
