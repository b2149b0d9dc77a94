#!/usr/bin/env bash
# The main job on the built-in default scene: datagen -> nerf train -> eval psnr / mesh / geometry
# -> nerf render --path orbit -> eval report (RUN/report.html, printed last).
# Usage: bash scripts/demo.sh [OUT_DIR]      (default: demo/; set MINUTES=3 to train longer)
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
PY=.venv/bin/python
OUT=${1:-demo}
MINUTES=${MINUTES:-2}
mkdir -p "$OUT"
T0=$(date +%s)
$PY -m datagen make-scene --preset primitives --out "$OUT/data" --overwrite true
T1=$(date +%s)
$PY -m nerf train --data "$OUT/data" --out "$OUT/run" --minutes "$MINUTES" --overwrite
T2=$(date +%s)
$PY -m eval psnr --run "$OUT/run" --split test
T3=$(date +%s)
$PY -m eval mesh --run "$OUT/run" --out "$OUT/run/mesh.ply" --res 192
T4=$(date +%s)
$PY -m eval geometry --run "$OUT/run"
T5=$(date +%s)
rm -rf "$OUT/run/spiral"
$PY -m nerf render --run "$OUT/run" --path orbit --out "$OUT/run/spiral" --frames 24
T6=$(date +%s)
$PY -m eval report --run "$OUT/run"
T7=$(date +%s)
echo
echo "stage times (s): datagen $((T1-T0)), train $((T2-T1)), eval psnr $((T3-T2)), eval mesh $((T4-T3)), eval geometry $((T5-T4)), spiral $((T6-T5)), report $((T7-T6))"
echo "dataset:           $OUT/data (RGBA PNGs, depth .npy, mesh.ply)"
echo "validation renders: $OUT/run/val/"
echo "test-view pictures: $OUT/run/eval_test/ (ground truth | render | error | depth), metrics.json"
echo "extracted mesh:     $OUT/run/mesh.ply (open it in MeshLab)"
echo "geometry report:    $OUT/run/geometry.json and geometry.png"
echo "orbit render:       $OUT/run/spiral/video.gif"
echo "report (open it in a browser, no server needed):"
echo "$OUT/run/report.html"
