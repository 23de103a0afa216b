#!/usr/bin/env bash
# Training queue: one variant after the other with a wall-clock budget each, all from the
# same teacher cache. The shipped files came from runs of their own: each one's settings are its
# training_config in clidd_ros/weights/manifest.json.
# Usage: scripts/train_all.sh RUNS_DIR [VARIANT:MINUTES:BATCH:KEYPOINTS ...]
set -euo pipefail
runs=${1:?runs folder}; shift
images=${IMAGES:-../shared/data/images/train}
cache=${CACHE:-$runs/teacher_cache_256.npz}
plan=("$@")
[ ${#plan[@]} -gt 0 ] || plan=(A48:35:4:1024 M64:10:4:1024 U128:10:2:512 N64:8:4:1024
                              T64:8:4:1024 S64:7:4:1024 L64:7:4:1024 G128:7:2:512 E128:7:2:512)
for item in "${plan[@]}"; do
  IFS=: read -r variant minutes batch keypoints <<<"$item"
  .venv/bin/clidd-train --variant "$variant" --images "$images" --out "$runs/$variant" \
    --cache "$cache" --iterations 100000 --minutes "$minutes" --batch-size "$batch" \
    --keypoints "$keypoints" --resume
done
