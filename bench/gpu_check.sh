#!/usr/bin/env bash
# The CUDA check, for a machine with an NVIDIA GPU:
#   1. the tests marked `cuda` (render_rays and a training step on CUDA against the CPU, a short
#      run that stays on the GPU, torchrun with nccl when there are two GPUs);
#   2. a datagen scene (the default preset) and a 2-minute default training with --device cuda;
#   3. steps/s, samples/s (field evaluations per second) and the test PSNR of that run.
# Usage: bash bench/gpu_check.sh [OUT_DIR]     (default: gpu_check/; MINUTES=2, PY=.venv/bin/python)
# The environment's torch must be a CUDA build (scripts/setup.sh installs the CPU build: install a
# CUDA build of the same version into the venv first, e.g. `.venv/bin/pip install torch==2.13.0`
# from an index that serves CUDA wheels).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${1:-gpu_check}
MINUTES=${MINUTES:-2}
[ -x "$PY" ] || bash scripts/setup.sh
if ! command -v nvidia-smi >/dev/null 2>&1; then
  echo "gpu_check: no nvidia-smi: this machine has no NVIDIA driver (nothing to check)" >&2
  exit 1
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
if ! "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  echo "gpu_check: $("$PY" -c 'import torch; print(torch.__version__)') sees no CUDA device: install a CUDA build of torch into the venv" >&2
  exit 1
fi
"$PY" -c "import torch; print('torch', torch.__version__, 'CUDA', torch.version.cuda, torch.cuda.get_device_name(0))"

echo "== tests marked cuda"
"$PY" -m pytest -q -m cuda -rs tests/

echo "== datagen (default preset, 128 px) and ${MINUTES} min of nerf train --device cuda"
mkdir -p "$OUT"
"$PY" -m datagen make-scene --preset primitives --out "$OUT/data" --overwrite true --quiet
"$PY" -m nerf train --data "$OUT/data" --out "$OUT/run" --device cuda --minutes "$MINUTES" \
  --iters 1000000 --val-every 0 --overwrite --no-progress
"$PY" -m eval psnr --run "$OUT/run" --split test >/dev/null

echo "== result"
"$PY" - "$OUT/run" <<'EOF'
import json, sys
from pathlib import Path

run = Path(sys.argv[1])
cfg = json.loads((run / "config.json").read_text())
rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
rows = [r for r in rows if "loss" in r]
last = rows[-1]
steps_s = last["step"] / last["time"]
spr = sum(r["samples_per_ray"] for r in rows) / len(rows)  # field evaluations per ray, mean of the logged steps
test = json.loads((run / "eval_test" / "metrics.json").read_text())
psnr = test["mean"]["psnr"]
print(f"steps: {last['step']} in {last['time']:.1f} s of training -> {steps_s:.2f} steps/s")
print(f"samples/s: {steps_s * cfg['rays'] * spr / 1e6:.2f} M field evaluations/s "
      f"({cfg['rays']} rays/step x {spr:.1f} evaluations/ray)")
print(f"test PSNR: {psnr:.2f} dB  (eval psnr, {run / 'eval_test' / 'metrics.json'})")
EOF
