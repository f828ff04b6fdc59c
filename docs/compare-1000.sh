#!/usr/bin/env bash
# Two README figures: how long graspbag compare takes on 1,000 frames beyond reading the outputs, and
# how much larger an output is than its input. Usage: bash docs/compare-1000.sh [SCRATCH_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
dir=${1:-/tmp/graspbag-compare-1000}
mkdir -p "$dir"
python3 docs/make_recording.py "$dir/k1.mcap" --frames 1000 --size 320 240 --format jpeg
graspbag run "$dir/k1.mcap" -o "$dir/a.mcap" --force > /dev/null 2>&1
graspbag run "$dir/k1.mcap" -o "$dir/b.mcap" --force --score nll > /dev/null 2>&1
graspbag compare "$dir/a.mcap" "$dir/b.mcap" | tail -n 1
fixture=$(mktemp -d)
graspbag run fixtures/foxglove_protobuf.mcap -o "$fixture/f.mcap" > /dev/null 2>&1
python3 -c "
import os, sys
d = sys.argv[1]
print(f\"output / input: fixture {os.path.getsize(sys.argv[2]) / os.path.getsize('fixtures/foxglove_protobuf.mcap'):.2f}, 1,000 frames 320x240 {os.path.getsize(d + '/a.mcap') / os.path.getsize(d + '/k1.mcap'):.2f}\")
" "$dir" "$fixture/f.mcap"
rm -rf "$fixture"
