#!/usr/bin/env bash
# Annotation accuracy benchmark (issue 4): simulate N virtual-lab takes of every category,
# label them with each take's own (true) rig calibration, and compare the labels with the
# lab's ground truth. Prints the per-joint table and the figures against the goals.
#
#   scripts/bench-annotate-accuracy.sh [TAKES=55] [OUT=target/bench-annotate-accuracy] [FPS=15]
#
# ANNOTATE_CONFIG=FILE labels with those annotation settings (`annotate batch --config`), e.g. a
# YAML file `track: {edge_refinement: true}`; give each setting its own OUT, since finished
# labels are skipped.
#
# Resumable: finished takes and labels are kept and skipped. About 20 s per take on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
takes="${1:-55}"
out="${2:-target/bench-annotate-accuracy}"
fps="${3:-15}"
cargo build --release --quiet
pokenet=./target/release/pokenet
"$pokenet" sim --out-dir "$out/takes" --count "$takes" --fps "$fps" --color-encoding mono8
"$pokenet" annotate batch --recordings "$out/takes" --out "$out/labels" \
    ${ANNOTATE_CONFIG:+--config "$ANNOTATE_CONFIG"} || true
"$pokenet" annotate eval --labels "$out/labels" --truth "$out/takes" "${@:4}"
