#!/usr/bin/env bash
# Peak memory of graspbag run against the number of large frames: it must stay flat (frames in flight
# are bounded in bytes). Writes into a scratch directory; prints frames and max RSS per run.
# Usage: bash docs/memory.sh [SCRATCH_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
dir=${1:-/tmp/graspbag-memory}
mkdir -p "$dir"
for n in 12 30; do
  python3 docs/make_recording.py "$dir/png$n.mcap" --frames $n --size 8000 8000 --format png --same
  /usr/bin/time -f "$n frames of 8000x8000 PNG: max RSS %M kB, %e s" \
    graspbag run "$dir/png$n.mcap" -o "$dir/out$n.mcap" --force >/dev/null 2>"$dir/time$n.txt" || true
  tail -n 1 "$dir/time$n.txt"
done
