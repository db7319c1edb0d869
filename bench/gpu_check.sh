#!/usr/bin/env bash
# Every GPU check of docs/performance.md in one go, for a machine with a CUDA GPU and the project's
# environment (bash run.sh test --collect-only sets it up; not run on a GPU yet):
#   bash bench/gpu_check.sh [OUT_DIR]          (default runs/gpu_check; PY=python to use another interpreter)
# 1. the gpu-marked tests; 2. bench/update_speed.py on the CPU and the GPU (256 + 128, 1024 + 128 and
# 4096 rows); 3. push-ours with a GPU learner for 2 epochs (10,000 env steps per collecting worker) fed by
# the async collector, by one Ray worker and by one Ray worker per free core; prints env steps/s and
# updates/s of each.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
out=${1:-runs/gpu_check}
PY=${PY:-.venv/bin/python}
mkdir -p "$out"
if ! "$PY" -c 'import sys, torch; sys.exit(not torch.cuda.is_available())'; then
  echo "gpu_check: $PY sees no CUDA device (torch.cuda.is_available() is False)" >&2
  exit 1
fi
"$PY" -c 'import torch; print("GPU:", torch.cuda.get_device_name(0), "| torch", torch.__version__)' | tee "$out/device.txt"
"$PY" -m pytest -q -rs -m gpu 2>&1 | tee "$out/gpu_tests.txt"
"$PY" bench/update_speed.py --devices cpu cuda 2>&1 | tee "$out/update_speed.txt"
workers=$(( $(nproc) > 3 ? $(nproc) - 2 : 1 ))
for collector in async ray1 "ray$workers"; do
  case $collector in
    async) flags=(--train.collector async) ;;
    *) flags=(--train.collector ray --ray.workers "${collector#ray}") ;;
  esac
  "$PY" -m recipes.train push-ours --train.epochs 2 --train.device cuda "${flags[@]}" --log.no-progress \
    --log.group gpu-check --log.run-name "push-ours-cuda-$collector" \
    --log.tracking-uri "sqlite:///$out/mlflow.db" --log.out-dir "$out/runs" 2>&1 | tee "$out/train_$collector.txt"
done
"$PY" - "$out" <<'PY'
import json, sys
from pathlib import Path
for path in sorted(Path(sys.argv[1], "runs").glob("*/metrics.jsonl")):
    last = [json.loads(line) for line in path.read_text().splitlines()][-1]
    name = json.loads((path.parent / "tracking.json").read_text()).get("run_name", path.parent.name) if (path.parent / "tracking.json").exists() else path.parent.name
    print(f"{name}: {last['time/steps_per_second']:.0f} env steps/s, {last['time/updates_per_second']:.0f} updates/s, "
          f"success {last['eval/success_rate']:.2f} after {last['train/env_steps']:.0f} env steps")
PY
