#!/usr/bin/env bash
# Regenerates samples/model/corpus16: 16 virtual-lab clips (12 frames × 512 points, every object
# in `train`) for the model's integration tests (tests/model.rs). Labels come from the virtual
# lab's truth, so the fixture tests the model, not the annotator.
set -euo pipefail
cd "$(dirname "$0")/.."
POKENET=${POKENET:-target/release/pokenet}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$POKENET" sim --out-dir "$work/takes" --count 16 --fps 10 --color-size 320x180 --seed 100
"$POKENET" corpus truth-labels --takes "$work/takes" --out "$work/labels"
"$POKENET" corpus pack --takes "$work/takes" --labels "$work/labels" --out "$work/corpus" \
  --points 512 --frames 12 --val-percent 0 --test-percent 0
rm -rf samples/model/corpus16
cp -r "$work/corpus" samples/model/corpus16
echo "wrote samples/model/corpus16"
