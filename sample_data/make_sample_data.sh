#!/usr/bin/env bash
# Regenerate the sample runs in sample_data/ (deterministic: the same commands give identical files).
#
#   bash sample_data/make_sample_data.sh            # uses .venv/bin/python
#   PYTHON=python bash sample_data/make_sample_data.sh
#
# Sizes are kept small for git (<= 40 MB in total): short runs, a thinned lidar (361 beams, 20 lines/s),
# keyframes every 4-6 s, JPEG RGB at 320x240 (640x480 for the climbing wall), world truth at 0.1 m.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
OUT=sample_data
COMMON=(--seed 0 --lidar-beams 361 --lidar-line-rate 20 --truth-resolution 0.1 --overwrite --out "$OUT")

"$PY" -m terrainstudio.cli simulate --world indoor_obstacles --name indoor_obstacles --duration 30 \
    --keyframe-interval 4 --no-features "${COMMON[@]}"
"$PY" -m terrainstudio.cli simulate --world outdoor_flexible --name outdoor_flexible --duration 24 \
    --keyframe-interval 6 --features "${COMMON[@]}"
"$PY" -m terrainstudio.cli simulate --world terrain_patches --name terrain_patches --duration 24 \
    --keyframe-interval 5 --no-features "${COMMON[@]}"
"$PY" -m terrainstudio.cli simulate --world climbing_wall --name climbing_wall --duration 16 \
    --keyframe-interval 4 --no-features --camera-rate 1 "${COMMON[@]}"

for s in indoor_obstacles outdoor_flexible terrain_patches climbing_wall; do
    "$PY" -m terrainstudio.cli validate "$OUT/$s"
done
du -sh "$OUT"/*/ "$OUT"
