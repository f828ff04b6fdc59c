#!/usr/bin/env bash
# The README's performance figures for issue 13, in one sitting: this checkout's `graspbag bench
# pipeline` and an older commit's (from a temporary worktree) taking turns, so that the machine's drift
# falls on both; then the variants, the ranking bench and the paper-size model. One JSON line per
# measurement, labelled, on stdout. The older code runs with the process settings it had (no
# OMP_WAIT_POLICY, glibc's default heap trimming), as a user of it would have run it.
# Usage: bash docs/perf-sitting.sh [OLD_COMMIT]   (default eeae2eb, the last stop before this work)
set -euo pipefail
cd "$(dirname "$0")/.."
old=${1:-eeae2eb}
tree=$(mktemp -d /tmp/graspbag-old-XXXXXX)
git worktree add -q --detach "$tree" "$old"
trap 'git worktree remove --force "$tree"' EXIT
last() { tail -n 1; }
for i in 1 2 3; do
  echo "old-$i $(cd /tmp && PYTHONPATH="$tree" python3 -c '
import json
from graspbag.bench import bench_pipeline
print(json.dumps(bench_pipeline(repeats=3, io_threads=(1, 2))))' 2>/dev/null | last)"
  echo "new-$i $(graspbag bench pipeline --json --repeats 3 2>/dev/null | last)"
done
echo "new-heatmaps-none $(graspbag bench pipeline --json --repeats 3 --heatmaps none 2>/dev/null | last)"
echo "new-zstd $(graspbag bench pipeline --json --repeats 3 --compression zstd 2>/dev/null | last)"
echo "ranking $(graspbag bench ranking --json --repeats 30 2>/dev/null | last)"
echo "ranking-noisy $(graspbag bench ranking --json --repeats 30 --noise 0.03 2>/dev/null | last)"
for i in 1 2 3; do
  echo "paper-$i $(graspbag bench pipeline --json --paper-model --repeats 3 2>/dev/null | last)"
done
