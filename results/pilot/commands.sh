#!/usr/bin/env bash
# The ten-task pilot of 2026-12-16 (2-core Xeon, 24 GiB, no GPU), every step resumable; wall times measured.
set -euo pipefail
cd "$(dirname "$0")/../.." && source .venv/bin/activate
export OMP_NUM_THREADS=1
# 27 min (60 demos, 65 attempts; a CI run shared the cores for the first ~8 min)
mapvla collect --tasks 0 1 2 3 4 5 6 7 8 9 --demos-per-task 6 --workers 2 --out runs/data/pilot
python scripts/dataset_manifest.py runs/data/pilot artifacts/data/libero10-pilot.manifest.json --verify
# 12.4 min: 5 demos per task train, the 6th held out
mapvla train --data runs/data/pilot --out runs/pilot/policy --holdout-per-task 1 --train.steps 3000 \
  --train.warmup_steps 300 --train.eval_every 500 --train.select heldout --train.num_threads 2
# 9.7 min
mapvla build-memory --policy runs/pilot/policy/checkpoint_best --data runs/data/pilot --out runs/pilot/memory \
  --holdout-per-task 1 --memory.tune.steps 500 --memory.tune.select heldout --memory.tune.eval_every 100
# 17.4 min: 10 tasks x init states 0-4 x seed 7, base and MAP-VLA paired
mapvla evaluate --policy runs/pilot/policy/checkpoint_best --library runs/pilot/memory --modes base mapvla \
  --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.trials 5 --protocol.seeds 7 --workers 2 --out runs/pilot/eval/main
mapvla report --main runs/pilot/eval/main --library runs/pilot/memory --out runs/pilot/report
