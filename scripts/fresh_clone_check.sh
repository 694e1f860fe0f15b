#!/usr/bin/env bash
# What a newcomer meets on a fresh machine: clone the committed main of this repository into a
# new folder and run the README's two commands there, `make test` and `make demo`, with a venv
# of the clone's own (no venv, data or run of this checkout is reused).
#
#   bash scripts/fresh_clone_check.sh [DIR]     (or: make fresh-check)
#
# DIR defaults to a new temporary folder and is kept for inspection; the logs are DIR/test.log and
# DIR/demo.log. Exits non-zero when either command fails or a path the demo printed is missing.
set -uo pipefail
src="$(cd "$(dirname "$0")/.." && pwd)"
dir="${1:-$(mktemp -d -t lago-fresh-XXXXXX)}"
if [ -e "$dir/repo" ]; then
  echo "fresh-check: $dir/repo exists; give an empty folder" >&2
  exit 2
fi
mkdir -p "$dir"
echo "fresh-check: cloning $(git -C "$src" rev-parse --short HEAD) into $dir/repo"
git clone -q "$src" "$dir/repo" || exit 1
cd "$dir/repo" || exit 1
# The shared checkout's shell may carry a venv; the clone must make and use its own.
unset VIRTUAL_ENV

status=0
start=$(date +%s)
echo "fresh-check: make test (log: $dir/test.log)"
if make test >"$dir/test.log" 2>&1; then
  echo "fresh-check: make test passed: $(grep -E '[0-9]+ passed' "$dir/test.log" | tail -1)"
else
  echo "fresh-check: make test FAILED; last lines:"; tail -20 "$dir/test.log"; status=1
fi
echo "fresh-check: make demo (log: $dir/demo.log)"
if make demo >"$dir/demo.log" 2>&1; then
  echo "fresh-check: make demo finished"
else
  echo "fresh-check: make demo FAILED; last lines:"; tail -20 "$dir/demo.log"; status=1
fi
# Every file the demo names on a 'video:' / 'plots:' / 'log:'-style line must exist.
missing=0
while read -r path; do
  [ -e "$path" ] || { echo "fresh-check: the demo printed $path, which does not exist"; missing=1; }
done < <(grep -oE 'runs/[A-Za-z0-9_./-]+' "$dir/demo.log" | sort -u)
[ "$missing" -eq 0 ] || status=1
echo "fresh-check: $([ $status -eq 0 ] && echo passed || echo FAILED) in $(( $(date +%s) - start )) s ($dir)"
exit "$status"
