#!/usr/bin/env bash
# The ten-task run of 2026-12-16 (2-core Xeon, 24 GiB, no GPU), every step resumable; wall times measured with
# nothing else on the cores except where noted.
set -euo pipefail
cd "$(dirname "$0")/../.." && source .venv/bin/activate
export OMP_NUM_THREADS=1
D=runs/data/libero10; R=runs/l10
# 43 min for the 100 demos added to the pilot's 60 (same command and seeds: the first 6 per task are the pilot's);
# 171 attempts, 160 kept; described by artifacts/data/libero10-16.manifest.json
mapvla collect --tasks 0 1 2 3 4 5 6 7 8 9 --demos-per-task 16 --workers 2 --out $D
python scripts/dataset_manifest.py $D artifacts/data/libero10-16.manifest.json --verify
# 23 min: 14 demos per task train, the last 2 of each task held out (chosen checkpoint: step 6000, the last)
mapvla train --data $D --out $R/policy --holdout-per-task 2 --train.steps 6000 \
  --train.warmup_steps 300 --train.eval_every 1000 --train.select heldout --train.num_threads 2
# 12 min
mapvla build-memory --policy $R/policy/checkpoint_best --data $D --out $R/memory \
  --holdout-per-task 2 --memory.tune.steps 500 --memory.tune.select heldout --memory.tune.eval_every 100
# 32 min per 10 init states: 10 tasks x init states 0-9 x seed 7, base and MAP-VLA paired (200 episodes);
# then init states 10-19 added to the same folder
mapvla evaluate --policy $R/policy/checkpoint_best --library $R/memory --modes base mapvla \
  --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.trials 10 --protocol.seeds 7 --workers 2 --out $R/eval/main
mapvla evaluate --policy $R/policy/checkpoint_best --library $R/memory --modes base mapvla \
  --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.trials 20 --protocol.seeds 7 --workers 2 --out $R/eval/main
# the committed copies: artifacts/pi0tiny-libero10x16/checkpoint (= $R/policy/checkpoint_best),
# artifacts/memory-libero10x16 (= $R/memory), results/libero10x16/eval (= $R/eval/main)
mapvla report --main results/libero10x16/eval --library artifacts/memory-libero10x16 --out results/libero10x16
