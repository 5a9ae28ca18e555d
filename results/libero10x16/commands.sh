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
# 32-37 min per block of 10 init states (200 episodes): 10 tasks x seed 7, base and MAP-VLA paired; blocks
# 0-9 and 10-19 on 2026-12-16 afternoon, 20-29, 30-39, 40-49 the same evening (each block its own request into
# the same folder; parts of blocks 20 and 30 shared the cores with test runs and a CI run: outcomes do not
# depend on load, timings do). The evaluation code of all five blocks is that of commit a173d18.
for f in 0 10 20 30 40; do
  mapvla evaluate --policy $R/policy/checkpoint_best --library $R/memory --modes base mapvla \
    --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.first_trial $f --protocol.trials 10 --protocol.seeds 7 \
    --workers 2 --out $R/eval/main
done
# the committed copies: artifacts/pi0tiny-libero10x16/checkpoint (= $R/policy/checkpoint_best),
# artifacts/memory-libero10x16 (= $R/memory), results/libero10x16/eval (= $R/eval/main)
mapvla report --main results/libero10x16/eval --library artifacts/memory-libero10x16 \
  --prompt-losses results/libero10x16/prompt_losses_fresh.json --out results/report
cp results/report/experiment.json results/experiment.json

# Prompt tuning, learning rate and batch by held-out loss on this base (5 min each, 2 threads, cores otherwise
# idle): results/libero10x16/tuning_sweep/, docs/policy.md
python benchmarks/tuning_lr.py --data $D --policy artifacts/pi0tiny-libero10x16/checkpoint \
  --demos-per-task 16 --holdout 2 --lrs 3e-4 1e-3 --batch 32 --steps 540 --eval-every 135 --eval-frames 16 \
  --threads 2 --out results/libero10x16/tuning_sweep/batch32.json
python benchmarks/tuning_lr.py --data $D --policy artifacts/pi0tiny-libero10x16/checkpoint \
  --demos-per-task 16 --holdout 2 --lrs 3e-3 1e-2 --batch 288 --steps 60 --eval-every 15 --eval-frames 16 \
  --threads 2 --out results/libero10x16/tuning_sweep/batch288.json
# The committed prompts on 20 demonstrations that nothing saw (another collection seed; 8.5 min to collect,
# 1.5 min to measure): results/libero10x16/prompt_losses_fresh.json
mapvla collect --tasks 0 1 2 3 4 5 6 7 8 9 --demos-per-task 2 --seed 1000 --workers 2 --out runs/data/libero10-fresh
python scripts/dataset_manifest.py runs/data/libero10-fresh artifacts/data/libero10-fresh2.manifest.json --verify
mapvla diagnose --library artifacts/memory-libero10x16 --policy artifacts/pi0tiny-libero10x16/checkpoint \
  --data runs/data/libero10-fresh --out results/libero10x16/prompt_losses_fresh.json

# The random-prompt control on init states 0-9 (100 episodes, 20 min on 2 workers; the first 9 min shared the
# cores with a CI run): mapvla+random, paired with base and MAP-VLA in the report
mapvla evaluate --policy $R/policy/checkpoint_best --library $R/memory --modes mapvla --prompts random \
  --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.trials 10 --protocol.seeds 7 --workers 2 --out $R/eval/main

# The ablation on init states 0-9 (300 episodes: universal, task and stage prompt; 2 h 0 min on 2 workers,
# 2026-12-21, AMD EPYC 2 cores, 24 GiB, about 2x slower per episode than the Xeon of the earlier blocks; nothing
# else on the cores but a nice-19 pip install and a few minutes of targeted pytest runs). Base and MAP-VLA are the
# main run's episodes on the same pairs. The chosen 10 of the issue's 20 init states: the session's time.
mapvla evaluate --policy $R/policy/checkpoint_best --library $R/memory --modes universal task stage \
  --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.first_trial 0 --protocol.trials 10 --protocol.seeds 7 \
  --workers 2 --out $R/eval/main

# The ablation and the random-prompt control on init states 10-19 (2026-12-22; AMD EPYC 2 cores, 24 GiB, no GPU;
# each mode its own request into the same folder: stage 31 min, task 28 min, universal 29 min, random control
# 33 min on 2 workers, nice 5; a nice-19 pip install of a second environment shared the cores for the first
# 95 min, and a few minutes of targeted pytest and one report run). With the 0-9 block above: 200 pairs per variant.
for m in stage task universal; do
  mapvla evaluate --policy $R/policy/checkpoint_best --library $R/memory --modes $m \
    --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.first_trial 10 --protocol.trials 10 --protocol.seeds 7 \
    --workers 2 --out $R/eval/main
done
mapvla evaluate --policy $R/policy/checkpoint_best --library $R/memory --modes mapvla --prompts random \
  --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.first_trial 10 --protocol.trials 10 --protocol.seeds 7 \
  --workers 2 --out $R/eval/main
# then the report as above (section 2 pairs every variant on the init states it shares with the base and MAP-VLA)

# Prompts rebuilt at lr 3e-4 with no per-prompt step selection (2026-12-22, AMD EPYC 2 cores, 24 GiB, no GPU).
# The dataset first (128 min on 2 workers, nothing else on the cores but ~8 min of targeted pytest; identical,
# episode for episode, to artifacts/data/libero10-16-epyc.manifest.json, the same command's run earlier that day
# on an EPYC: 160 episodes, 53 706 frames; the Xeon's collection drifts from it, docs/datasets.md):
mapvla collect --tasks 0 1 2 3 4 5 6 7 8 9 --demos-per-task 16 --workers 2 --out $D
python scripts/dataset_manifest.py $D artifacts/data/libero10-16-epyc.manifest.json --verify
# then 500 steps at lr 3e-4, every prompt kept at its last step (13 min, 2 threads, cores otherwise idle);
# committed as artifacts/memory-libero10x16-lr3e-4 (without its tuning/ checkpoints), its tuning report and log
# also in results/libero10x16/lr3e-4/
mapvla build-memory --policy $R/policy/checkpoint_best --data $D --out $R/memory-3e4-last \
  --holdout-per-task 2 --memory.tune.steps 500 --memory.tune.select last --memory.tune.lr 3e-4 \
  --memory.tune.eval_every 100 --memory.tune.num_threads 2
# The lr 3e-4 library on 20 demos nothing saw (seed 1000; recollected on the EPYC, 16 min: its episodes differ
# from the Xeon's libero10-fresh2 manifest by the cross-machine drift; 4 min to measure, cores otherwise idle):
mapvla collect --tasks 0 1 2 3 4 5 6 7 8 9 --demos-per-task 2 --seed 1000 --workers 2 --out runs/data/libero10-fresh
mapvla diagnose --library artifacts/memory-libero10x16-lr3e-4 --policy artifacts/pi0tiny-libero10x16/checkpoint \
  --data runs/data/libero10-fresh --out results/libero10x16/lr3e-4/prompt_losses_fresh.json

# The lr 3e-4 library rolled out (2026-12-22, AMD EPYC 2 cores, 24 GiB, no GPU; 2 workers, nice 5; beside it
# a few short pytest runs and one full pytest run during the task mode): every arm on this one machine, into a
# fresh folder, one request per mode (base 35 min, stage 37, mapvla 35, task 46). Committed as
# results/libero10x16/lr3e-4/eval/ with its report.
for m in base stage mapvla task; do
  mapvla evaluate --policy artifacts/pi0tiny-libero10x16/checkpoint --library artifacts/memory-libero10x16-lr3e-4 \
    --modes $m --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.first_trial 0 --protocol.trials 10 \
    --protocol.seeds 7 --workers 2 --out $R/eval/lr3e4
done
mapvla report --main results/libero10x16/lr3e-4/eval --library artifacts/memory-libero10x16-lr3e-4 \
  --prompt-losses results/libero10x16/lr3e-4/prompt_losses_fresh.json --out results/libero10x16/lr3e-4/report
# the same base on the two machines, episode by episode (19 of 100 successes differ: docs/experiments.md)
python scripts/compare_evals.py $R/eval/main $R/eval/lr3e4 --variants base

# 2026-12-23: another host with the same model name ("AMD EPYC"; /proc/cpuinfo: family 26, model 2, stepping 1,
# AVX-512; about 2x faster per episode). Its records part from the 2026-12-22 host's at query 0 (a rerun of the
# base on init 0-9), so it is its own folder: the base on init 0-19, the universal prompt on 0-19, and every other
# arm on 10-19, one request per mode (2 workers, nice 5, nothing else on the cores but a few seconds of targeted
# pytest and ruff; 16-22 min per 100 episodes). Committed as results/libero10x16/lr3e-4/eval-b/. (The universal
# mode of init 0-9 ran first, into a copy of the 2026-12-22 folder; its 100 records were moved here once the
# rerun of the base showed the two hosts differ.)
for spec in "universal 0" "base 0" "base 10" "mapvla 10" "stage 10" "task 10" "universal 10"; do
  set -- $spec
  mapvla evaluate --policy artifacts/pi0tiny-libero10x16/checkpoint --library artifacts/memory-libero10x16-lr3e-4 \
    --modes $1 --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.first_trial $2 --protocol.trials 10 \
    --protocol.seeds 7 --workers 2 --out $R/eval/lr3e4-b
done
python scripts/compare_evals.py results/libero10x16/lr3e-4/eval $R/eval/lr3e4-b --variants base   # 100 of 100 part at query 0
mapvla report --main results/libero10x16/lr3e-4/eval-b --library artifacts/memory-libero10x16-lr3e-4 \
  --prompt-losses results/libero10x16/lr3e-4/prompt_losses_fresh.json --out results/libero10x16/lr3e-4/report-b
# the two hosts' folders pooled, every pair inside its own folder (200 pairs per rung)
python scripts/pool_blocks.py results/libero10x16/lr3e-4/eval results/libero10x16/lr3e-4/eval-b \
  --json results/libero10x16/lr3e-4/pooled.json --markdown results/libero10x16/lr3e-4/pooled.md

# 2026-12-23 evening, the same family-26 host as eval-b (2 workers, nice 5; beside the chain only a few seconds
# of targeted pytest and ruff, and one 30 s end-to-end test during the first perturbation).
# The five perturbations on ten tasks x init states 0-4, seed 7, base vs MAP-VLA with the lr 3e-4 library, one
# request per perturbation into one folder (17-18 min each); committed as results/libero10x16/lr3e-4/perturbations/
for p in smudge defocus gray_table cold warm; do
  mapvla evaluate --policy artifacts/pi0tiny-libero10x16/checkpoint --library artifacts/memory-libero10x16-lr3e-4 \
    --modes base mapvla --perturbations $p --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.first_trial 0 \
    --protocol.trials 5 --protocol.seeds 7 --workers 2 --out $R/eval/pert-lr3e4
done
# smudge extended to init states 5-9 at the end (16 min, cores otherwise idle): smudge has 100 pairs, the others 50
mapvla evaluate --policy artifacts/pi0tiny-libero10x16/checkpoint --library artifacts/memory-libero10x16-lr3e-4 \
  --modes base mapvla --perturbations smudge --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.first_trial 5 \
  --protocol.trials 5 --protocol.seeds 7 --workers 2 --out $R/eval/pert-lr3e4
# the top rung's lever: the ensemble distance over the demos' action std (mapvla+action_std, 19 min), then the
# temperature 0.1 (mapvla+T0.1), init states 10-19, into the eval-b folder: exact pairs with that host's base,
# stage prompt and MAP-VLA (committed as results/libero10x16/lr3e-4/eval-b/)
mapvla evaluate --policy artifacts/pi0tiny-libero10x16/checkpoint --library artifacts/memory-libero10x16-lr3e-4 \
  --modes mapvla --normalize action_std --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.first_trial 10 \
  --protocol.trials 10 --protocol.seeds 7 --workers 2 --out $R/eval/lr3e4-b
mapvla evaluate --policy artifacts/pi0tiny-libero10x16/checkpoint --library artifacts/memory-libero10x16-lr3e-4 \
  --modes mapvla --temperature 0.1 --tag T0.1 --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.first_trial 10 \
  --protocol.trials 10 --protocol.seeds 7 --workers 2 --out $R/eval/lr3e4-b
python scripts/pool_blocks.py results/libero10x16/lr3e-4/eval-b --pairs base:stage base:mapvla stage:mapvla \
  base:mapvla+action_std stage:mapvla+action_std mapvla:mapvla+action_std \
  base:mapvla+T0.1 stage:mapvla+T0.1 mapvla:mapvla+T0.1 \
  --markdown results/libero10x16/lr3e-4/top_rung.md --json results/libero10x16/lr3e-4/top_rung.json
mapvla report --main results/libero10x16/lr3e-4/eval-b --library artifacts/memory-libero10x16-lr3e-4 \
  --prompt-losses results/libero10x16/lr3e-4/prompt_losses_fresh.json --out results/libero10x16/lr3e-4/report-b
# the recorded report, now with the perturbations (lr 3e-4 library) and the lr 3e-4 ablation pooled over both
# hosts' folders beside the main run's own (each section names its policy and library)
mapvla report --main results/libero10x16/eval --perturbations results/libero10x16/lr3e-4/perturbations \
  --ablation-blocks results/libero10x16/lr3e-4/eval results/libero10x16/lr3e-4/eval-b \
  --library artifacts/memory-libero10x16 --prompt-losses results/libero10x16/prompt_losses_fresh.json \
  --out results/report
cp results/report/experiment.json results/experiment.json
# 2026-12-24: the ensemble's choice scored open loop on the 20 held-out demonstrations (the last 2 of each
# task; the dataset rebuilt by its collect command: every episode's arrays match the manifest's checksums,
# the video bytes do not), for the lr 3e-4 library and the main run's (lr 3e-3); 2.3 min each on the
# family-26 EPYC beside the few-shot training
H="14 15 30 31 46 47 62 63 78 79 94 95 110 111 126 127 142 143 158 159"
mapvla diagnose --library artifacts/memory-libero10x16-lr3e-4 --policy artifacts/pi0tiny-libero10x16/checkpoint \
  --data runs/data/libero10 --episodes $H --chunk-choice --out results/libero10x16/lr3e-4/chunk_choice.json
mapvla diagnose --library artifacts/memory-libero10x16 --policy artifacts/pi0tiny-libero10x16/checkpoint \
  --data runs/data/libero10 --episodes $H --chunk-choice --out results/libero10x16/chunk_choice.json
mapvla report --main results/libero10x16/eval --perturbations results/libero10x16/lr3e-4/perturbations \
  --ablation-blocks results/libero10x16/lr3e-4/eval results/libero10x16/lr3e-4/eval-b \
  --library artifacts/memory-libero10x16 --prompt-losses results/libero10x16/prompt_losses_fresh.json \
  --chunk-choice results/libero10x16/chunk_choice.json results/libero10x16/lr3e-4/chunk_choice.json \
  --out results/report
cp results/report/experiment.json results/experiment.json
# the same replay with a noise draw per pass, and its no-prompt control (lr 3e-4 library; 2.3 min each)
mapvla diagnose --library artifacts/memory-libero10x16-lr3e-4 --policy artifacts/pi0tiny-libero10x16/checkpoint \
  --data runs/data/libero10 --episodes $H --chunk-choice --noise independent \
  --out results/libero10x16/lr3e-4/noise/chunk_choice_independent.json
mapvla diagnose --library artifacts/memory-libero10x16-lr3e-4 --policy artifacts/pi0tiny-libero10x16/checkpoint \
  --data runs/data/libero10 --episodes $H --chunk-choice --noise independent --prompts zero \
  --out results/libero10x16/lr3e-4/noise/chunk_choice_independent_zero_prompts.json
# 2026-12-24, few-shot (the issue's 10 demos per task): the dataset rebuilt by its command (67 min, 2 workers;
# every episode's arrays match artifacts/data/libero10-16-epyc.manifest.json, the video and metadata bytes do
# not: 9 files differ, the encoder's and the provenance's), then base and memory trained from the first 10
# training demos of each task (36.8 + 12 min) and evaluated in blocks of init states (a block leaves whole pairs)
export OMP_NUM_THREADS=1 MUJOCO_GL=egl
mapvla collect --tasks 0 1 2 3 4 5 6 7 8 9 --demos-per-task 16 --workers 2 --out runs/data/libero10 --no-progress
python scripts/dataset_manifest.py runs/data/libero10 artifacts/data/libero10-16-epyc.manifest.json --verify
FEWSHOT="--preset default --run.workdir runs/fewshot --run.data runs/data/libero10 --run.demos_per_task 16
  --run.holdout_per_task 2 --run.policy_checkpoint artifacts/pi0tiny-libero10x16/checkpoint
  --run.library artifacts/memory-libero10x16-lr3e-4 --run.experiments fewshot --run.fewshot 10
  --run.train.steps 6000 --run.train.warmup_steps 300 --run.train.eval_every 1000 --run.memory.tune.steps 500
  --run.memory.tune.lr 3e-4 --run.memory.tune.eval_every 100 --run.fewshot_protocol.seeds 7 --run.workers 2"
mapvla run $FEWSHOT --run.fewshot_protocol.first_trial 0 --run.fewshot_protocol.trials 10    # init 0-9
# copies: runs/fewshot/fewshot/10/policy/checkpoint_best -> artifacts/pi0tiny-libero10x16-10shot/checkpoint,
# runs/fewshot/fewshot/10/memory -> artifacts/memory-libero10x16-10shot, runs/fewshot/eval/fewshot -> results/libero10x16/fewshot/eval
# next block, 2026-12-24 03:38-04:12 UTC, the same host (the same command resumed: training and tuning found done)
mapvla run $FEWSHOT --run.fewshot_protocol.first_trial 10 --run.fewshot_protocol.trials 10   # init 10-19
# (the recorded report is regenerated after each block: its command, the same each time, is at the end)
# 2026-12-24, the top rung closed loop: independent noise and its controls, init 10-19, into the eval-b folder
# on the host that ran its base, prompts and MAP-VLA (family-26 EPYC; committed as results/libero10x16/lr3e-4/eval-b/)
L10="--policy artifacts/pi0tiny-libero10x16/checkpoint --library artifacts/memory-libero10x16-lr3e-4
  --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.first_trial 10 --protocol.trials 10 --protocol.seeds 7
  --workers 2 --out runs/l10/eval/lr3e4-b"
mapvla evaluate $L10 --modes mapvla --prompts library zero --noise independent     # 33 min, two variants
mapvla evaluate $L10 --modes mapvla --prompts zero --noise independent --temperature 1e9 --tag T1e9   # 17 min
mapvla evaluate $L10 --modes stage --prompts random                                # 17 min
mapvla evaluate $L10 --modes mapvla --noise independent --temperature 1e9 --tag T1e9   # 17 min
# the two-sample average on init 0-9 as well (pairs with this folder's base 0-9; 21 min; the second
# --protocol.first_trial, after $L10's, is the one argparse keeps)
mapvla evaluate $L10 --modes mapvla --prompts zero --noise independent --temperature 1e9 --tag T1e9 \
  --protocol.first_trial 0
mapvla evaluate $L10 --modes mapvla --noise independent --temperature 1e9 --tag T1e9 --protocol.first_trial 0  # 16 min
python scripts/pool_blocks.py results/libero10x16/lr3e-4/eval-b --pairs base:stage base:mapvla stage:mapvla \
  base:mapvla+independent stage:mapvla+independent mapvla:mapvla+independent base:mapvla+zero+independent \
  stage:mapvla+zero+independent mapvla+zero+independent:mapvla+independent \
  --markdown results/libero10x16/lr3e-4/independent_noise.md --json results/libero10x16/lr3e-4/independent_noise.json
python scripts/pool_blocks.py results/libero10x16/lr3e-4/eval-b --pairs base:mapvla+zero+independent+T1e9 \
  universal:mapvla+zero+independent+T1e9 mapvla+zero+independent+T1e9:mapvla+zero+independent mapvla+zero+independent+T1e9:mapvla+independent \
  mapvla+zero+independent+T1e9:stage mapvla+zero+independent+T1e9:mapvla base:stage+random stage+random:stage \
  base:mapvla+independent+T1e9 mapvla+zero+independent+T1e9:mapvla+independent+T1e9 \
  mapvla+independent+T1e9:mapvla+independent \
  --markdown results/libero10x16/lr3e-4/controls.md --json results/libero10x16/lr3e-4/controls.json
mapvla report --main results/libero10x16/lr3e-4/eval-b --library artifacts/memory-libero10x16-lr3e-4 \
  --prompt-losses results/libero10x16/lr3e-4/prompt_losses_fresh.json --out results/libero10x16/lr3e-4/report-b
# 2026-12-24, 06:02-08:00 UTC (the same family-26 EPYC, 2 workers / 2 processes, nice 5): the sampler's noise
# scaled (--noise-scale), chosen open loop on the held-out demos, then rolled out beside eval-b's arms; and the
# stage prompt at the full method's compute (--first-pass prompted: both passes prompted, plainly averaged)
for S in 0 0.25 0.5 0.75; do   # 2.3-3.2 min each, two at a time
  mapvla diagnose --library artifacts/memory-libero10x16-lr3e-4 --policy artifacts/pi0tiny-libero10x16/checkpoint \
    --data runs/data/libero10 --episodes $H --chunk-choice --noise-scale $S \
    --out results/libero10x16/lr3e-4/noise_scale/chunk_choice_ns$S.json
done
L10="--policy artifacts/pi0tiny-libero10x16/checkpoint --library artifacts/memory-libero10x16-lr3e-4
  --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.trials 10 --protocol.seeds 7 --workers 2 --out runs/l10/eval/lr3e4-b"
# universal+ns0 and task+ns0 stopped at 33 / 32 pairs (06:08-06:41), the other three to 100 (06:41-07:11)
mapvla evaluate $L10 --modes base universal task stage mapvla --noise-scale 0 --protocol.first_trial 10
mapvla evaluate $L10 --modes base stage mapvla --noise-scale 0 --protocol.first_trial 10
for first in 10 0; do   # 07:11-07:45
  mapvla evaluate $L10 --modes mapvla --first-pass prompted --noise independent --temperature 1e9 --tag T1e9 \
    --protocol.first_trial $first
done
mapvla evaluate $L10 --modes stage --protocol.first_trial 0   # 07:44-07:58
python scripts/pool_blocks.py results/libero10x16/lr3e-4/eval-b --pairs base:base+ns0 base+ns0:stage+ns0 \
  base+ns0:mapvla+ns0 stage+ns0:mapvla+ns0 stage:stage+ns0 mapvla:mapvla+ns0 base+ns0:mapvla+zero+independent+T1e9 \
  base+ns0:universal+ns0 base+ns0:task+ns0 universal+ns0:task+ns0 task+ns0:stage+ns0 universal:universal+ns0 \
  task:task+ns0 --markdown results/libero10x16/lr3e-4/noise_scale/closed_loop.md \
  --json results/libero10x16/lr3e-4/noise_scale/closed_loop.json
python scripts/pool_blocks.py results/libero10x16/lr3e-4/eval-b --pairs mapvla+zero+independent+T1e9:mapvla+both+independent+T1e9 \
  stage:mapvla+both+independent+T1e9 base:stage base:mapvla+both+independent+T1e9 mapvla+zero+independent+T1e9:stage \
  mapvla+independent+T1e9:mapvla+both+independent+T1e9 universal:stage mapvla+independent:mapvla+both+independent+T1e9 \
  mapvla:mapvla+both+independent+T1e9 \
  --markdown results/libero10x16/lr3e-4/stage_two_samples.md --json results/libero10x16/lr3e-4/stage_two_samples.json
mapvla report --main results/libero10x16/lr3e-4/eval-b --library artifacts/memory-libero10x16-lr3e-4 \
  --prompt-losses results/libero10x16/lr3e-4/prompt_losses_fresh.json --out results/libero10x16/lr3e-4/report-b
# 08:36-08:52 UTC, cut by `timeout 960` at 92 of 100 episodes: the task prompt on init 0-9 of this host too
mapvla evaluate $L10 --modes task --protocol.first_trial 0
python scripts/pool_blocks.py results/libero10x16/lr3e-4/eval-b --pairs base:task universal:task task:stage \
  --markdown results/libero10x16/lr3e-4/task_rung_b.md --json results/libero10x16/lr3e-4/task_rung_b.json
# 2026-12-24, 09:10-11:06 UTC (the same family-26 EPYC, 2 workers / 2 threads, nice 5 for rollouts): the last
# 8 task-prompt episodes of init 0-9 (09:10-09:12), then prompts tuned for the S = 0 sampler, replayed open loop
# on the held-out demos and rolled out beside eval-b's base+ns0
mapvla evaluate $L10 --modes task --protocol.first_trial 0
T="--policy artifacts/pi0tiny-libero10x16/checkpoint --data runs/data/libero10 --holdout-per-task 2
  --memory.tune.steps 500 --memory.tune.select last --memory.tune.lr 3e-4 --memory.tune.eval_every 100
  --memory.tune.noise_scale 0"
mapvla build-memory $T --memory.tune.num_threads 2 --out runs/l10/memory-3e4-ns0                      # 8.8 min
mapvla build-memory $T --memory.tune.num_threads 2 --memory.tune.objective chunk \
  --memory.tune.flow_samples 1 --memory.tune.eval_flow_samples 1 --out runs/l10/memory-3e4-chunk0      # 15.2 min
mapvla build-memory $T --memory.tune.num_threads 1 --memory.tune.objective chunk --memory.prompt_init coarser \
  --memory.tune.flow_samples 1 --memory.tune.eval_flow_samples 1 --out runs/l10/memory-3e4-c2f-chunk0  # 22.5 min
# committed as artifacts/memory-libero10x16-c2f-chunk0 (without tuning/); tuning reports in noise_scale/{tuned0,chunk0,c2f0}/
for n in ns0:tuned0 chunk0:chunk0 c2f-chunk0:c2f0; do   # 1.5-2.5 min each
  mapvla diagnose --library runs/l10/memory-3e4-${n%%:*} --policy artifacts/pi0tiny-libero10x16/checkpoint \
    --data runs/data/libero10 --episodes $H --chunk-choice --noise-scale 0 \
    --out results/libero10x16/lr3e-4/noise_scale/${n##*:}/chunk_choice_ns0.json
done
E="--policy artifacts/pi0tiny-libero10x16/checkpoint --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.trials 10
  --protocol.seeds 7 --workers 2 --out runs/l10/eval/lr3e4-b --noise-scale 0 --protocol.first_trial 10"
mapvla evaluate $E --library runs/l10/memory-3e4-ns0 --modes stage mapvla --tag tuned0   # stopped after 4 episodes
mapvla evaluate $E --library runs/l10/memory-3e4-chunk0 --modes universal --tag chunk0   # 09:43-10:14
mapvla evaluate $E --library runs/l10/memory-3e4-c2f-chunk0 --modes task stage mapvla --tag c2f0   # 10:14-11:06
B=results/libero10x16/lr3e-4
python scripts/pool_blocks.py $B/eval-b --pairs base+ns0:universal+chunk0+ns0 base+ns0:task+c2f0+ns0 \
  base+ns0:stage+c2f0+ns0 base+ns0:mapvla+c2f0+ns0 universal+chunk0+ns0:task+c2f0+ns0 task+c2f0+ns0:stage+c2f0+ns0 \
  stage+c2f0+ns0:mapvla+c2f0+ns0 universal+chunk0+ns0:stage+c2f0+ns0 stage+ns0:stage+c2f0+ns0 mapvla+ns0:mapvla+c2f0+ns0 \
  base:stage+c2f0+ns0 base:mapvla+c2f0+ns0 stage:stage+c2f0+ns0 mapvla:mapvla+c2f0+ns0 \
  mapvla+zero+independent+T1e9:stage+c2f0+ns0 mapvla+zero+independent+T1e9:mapvla+c2f0+ns0 \
  --markdown $B/noise_scale/tuned_for_sampler.md --json $B/noise_scale/tuned_for_sampler.json
python scripts/pool_blocks.py $B/eval-b --pairs base:universal universal:task task:stage base:task base:stage \
  --markdown $B/task_rung_b.md --json $B/task_rung_b.json
mapvla report --main $B/eval-b --library artifacts/memory-libero10x16-lr3e-4 \
  --prompt-losses $B/prompt_losses_fresh.json --out $B/report-b
# the recorded report (few-shot section, init 0-9, after the first block; re-run after each later one, last
# at 05:31 UTC with few-shot on init 0-19)
mapvla report --main results/libero10x16/eval --perturbations results/libero10x16/lr3e-4/perturbations \
  --fewshot results/libero10x16/fewshot/eval \
  --ablation-blocks results/libero10x16/lr3e-4/eval results/libero10x16/lr3e-4/eval-b \
  --library artifacts/memory-libero10x16 --prompt-losses results/libero10x16/prompt_losses_fresh.json \
  --chunk-choice results/libero10x16/chunk_choice.json results/libero10x16/lr3e-4/chunk_choice.json \
  --out results/report
cp results/report/experiment.json results/experiment.json

# 2026-12-24, 12:16-14:35 UTC (the same family-26 EPYC, 2 workers, 1 thread each, nice 5, cores otherwise idle
# but for short edits): every arm at S = 0 past init 10-19, the same libraries as the block above
# (runs/s27_chain.sh, runs/s27_chain2.sh; times in runs/s27.times)
E="--policy artifacts/pi0tiny-libero10x16/checkpoint --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.trials 10
  --protocol.seeds 7 --workers 2 --out runs/l10/eval/lr3e4-b --noise-scale 0"
C=runs/l10/memory-3e4-c2f-chunk0   # = artifacts/memory-libero10x16-c2f-chunk0 (+ its tuning/ folder)
mapvla evaluate $E --protocol.first_trial 0 --library $C --modes base stage mapvla --tag c2f0    # 12:16-13:06
mapvla evaluate $E --protocol.first_trial 0 --library runs/l10/memory-3e4-chunk0 --modes universal --tag chunk0  # 13:06-13:24
mapvla evaluate $E --protocol.first_trial 0 --library $C --modes task --tag c2f0                # 13:24-13:40
mapvla evaluate $E --protocol.first_trial 20 --library $C --modes base stage mapvla --tag c2f0   # 13:40-14:35
B=results/libero10x16/lr3e-4
python scripts/pool_blocks.py $B/eval-b --pairs base+ns0:universal+chunk0+ns0 base+ns0:task+c2f0+ns0 \
  base+ns0:stage+c2f0+ns0 base+ns0:mapvla+c2f0+ns0 universal+chunk0+ns0:task+c2f0+ns0 task+c2f0+ns0:stage+c2f0+ns0 \
  stage+c2f0+ns0:mapvla+c2f0+ns0 universal+chunk0+ns0:stage+c2f0+ns0 base:stage+c2f0+ns0 base:mapvla+c2f0+ns0 \
  mapvla+zero+independent+T1e9:stage+c2f0+ns0 mapvla+zero+independent+T1e9:mapvla+c2f0+ns0 stage:stage+c2f0+ns0 \
  universal:universal+chunk0+ns0 task:task+c2f0+ns0 base:stage \
  --markdown $B/noise_scale/every_arm_s0.md --json $B/noise_scale/every_arm_s0.json
# per-block and task-4 rows of docs/experiments.md (14:57): the same paired bootstrap on a subset of the records
python -c "import json; from mapvla.eval.stats import compare_variants as c
e=[json.loads(l) for l in open('$B/eval-b/episodes.jsonl')]
print(c([r for r in e if r['trial']<10], 'base+ns0', 'mapvla+c2f0+ns0').to_dict())            # init 0-9
print(c([r for r in e if 20<=r['trial']<30], 'base+ns0', 'mapvla+c2f0+ns0').to_dict())        # init 20-29
print(c([r for r in e if r['task']==4 and r['trial']<20], 'base+ns0', 'task+c2f0+ns0').to_dict())"  # task 4

# 2026-12-24, 15:18-17:50 UTC (the same family-26 EPYC, 2 workers, 1 thread each, nice 5; scripts
# runs/s28_screen.sh, runs/s28_chain.sh, runs/s28_chain3b.sh; times in runs/s28.times): a closed-loop gate on the
# c2f0 library. The screen: base and every granularity on init 40-44 (never evaluated), S = 0, seed 7.
C=runs/l10/memory-3e4-c2f-chunk0   # = artifacts/memory-libero10x16-c2f-chunk0 (byte-identical)
G=runs/l10/memory-3e4-c2f-chunk0-gated   # = artifacts/memory-libero10x16-c2f-chunk0-gated
mapvla evaluate --policy artifacts/pi0tiny-libero10x16/checkpoint --library $C --protocol.tasks 0 1 2 3 4 5 6 7 8 9 \
  --protocol.trials 5 --protocol.first_trial 40 --protocol.seeds 7 --workers 2 --out runs/l10/eval/screen-c2f0 \
  --noise-scale 0 --tag c2f0 --modes base universal task stage                                # 15:18-15:51
mapvla gate-prompts --library $C --screen runs/l10/eval/screen-c2f0 --out $G   # the rule's default, --min-deficit 0.3
# the gated arms on init 0-19 where the gate changed a prompt (tasks 1 2 4 7), one unchanged task as a repeat check,
# c2f0's own universal arm (the gate kept it), then the gated stage and mapvla arms on init 20-29 where they changed
# (with base, stage and mapvla of c2f0 there since 13:40: those three gated arms on init 0-29)
E="--policy artifacts/pi0tiny-libero10x16/checkpoint --protocol.seeds 7 --workers 2 --out runs/l10/eval/lr3e4-b --noise-scale 0"
mapvla evaluate $E --library $G --tag gate --modes task stage mapvla --protocol.tasks 1 2 4 7 --protocol.trials 20  # 15:51-16:30
mapvla evaluate $E --library $G --tag gate --modes stage mapvla --protocol.tasks 0 --protocol.trials 10            # 16:30-16:34
mapvla evaluate $E --library $C --tag c2f0 --modes universal --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.trials 20
E20="$E --library $G --tag gate --protocol.first_trial 20 --protocol.trials 10"
mapvla evaluate $E20 --modes stage mapvla --protocol.tasks 1 4
B=results/libero10x16/lr3e-4
python scripts/gated_ladder.py $B/eval-b --gated artifacts/memory-libero10x16-c2f-chunk0-gated --source-tag c2f0 \
  --gated-tag gate --suffix +ns0 --init 0 19 --markdown $B/screen-c2f0/gated_ladder_0-19.md --json $B/screen-c2f0/gated_ladder_0-19.json
python scripts/gated_ladder.py $B/eval-b --gated artifacts/memory-libero10x16-c2f-chunk0-gated --source-tag c2f0 \
  --gated-tag gate --suffix +ns0 --init 0 29 --markdown $B/screen-c2f0/gated_ladder_0-29.md --json $B/screen-c2f0/gated_ladder_0-29.json
# the per-block and gated-vs-ungated rows of docs/experiments.md (17:23), and the screen's paired rows (17:42)
python -c "import json; from mapvla.eval.stats import compare_variants as c
from mapvla.experiments.screen import compose_gated_arm
e=[json.loads(l) for l in open('$B/eval-b/episodes.jsonl') if json.loads(l)['trial'] < 30]
g=json.load(open('artifacts/memory-libero10x16-c2f-chunk0-gated/library.json')); ids={t['key']: t['task_id'] for t in g['tasks']}
r=[x for x in e if x['variant'] in ('base+ns0', 'stage+c2f0+ns0', 'mapvla+c2f0+ns0')]
for lvl in ('stage', 'mapvla'): r += compose_gated_arm(e, g['settings']['gate'], lvl, lvl+'+c2f0+ns0', lvl+'+gate+ns0', ids, name=lvl+'+gated')[0]
print(c(r, 'mapvla+c2f0+ns0', 'mapvla+gated').to_dict()); print(c(r, 'stage+c2f0+ns0', 'stage+gated').to_dict())
for lo in (0, 10, 20): print(lo, c([x for x in r if lo <= x['trial'] < lo+10], 'base+ns0', 'mapvla+gated').to_dict())
s=[json.loads(l) for l in open('$B/screen-c2f0/episodes.jsonl')]
for v in ('universal', 'task', 'stage'): print(v, c(s, 'base+ns0', v+'+c2f0+ns0').to_dict())"

# 2026-12-24, 18:20-20:15 UTC (the same family-26 EPYC, 2 workers, 1 thread each, nice 5, cores otherwise idle
# but for edits and the table scripts; runs/s29_chain.sh, runs/s29_chain2.sh; times in runs/s29.times): the gated
# library's whole ladder on init 30-39 and base + MAP-VLA on init 45-49, init states no gate decision and no
# earlier evaluation used; the c2f0 arms beside it where the gate changed the prompts
G=artifacts/memory-libero10x16-c2f-chunk0-gated
C=artifacts/memory-libero10x16-c2f-chunk0
E="--policy artifacts/pi0tiny-libero10x16/checkpoint --protocol.first_trial 30 --protocol.trials 10 --protocol.seeds 7
  --workers 2 --out runs/l10/eval/gated-30 --noise-scale 0"
A="--protocol.tasks 0 1 2 3 4 5 6 7 8 9"
mapvla evaluate $E $A --library $G --tag gate --modes base mapvla          # 18:20-18:50
mapvla evaluate $E $A --library $G --tag gate --modes stage                # 18:50-19:07
mapvla evaluate $E $A --library $G --tag gate --modes task                 # 19:07-19:24
mapvla evaluate $E $A --library $G --tag gate --modes universal            # 19:24-19:41
mapvla evaluate $E --protocol.tasks 1 4 --library $C --tag c2f0 --modes mapvla stage   # 19:41-19:50
mapvla evaluate $E --protocol.tasks 1 2 4 7 --library $C --tag c2f0 --modes task       # 19:50-19:57
mapvla evaluate --policy artifacts/pi0tiny-libero10x16/checkpoint --protocol.first_trial 45 --protocol.trials 5 \
  --protocol.seeds 7 --workers 2 --out runs/l10/eval/gated-45 --noise-scale 0 $A --library $G --tag gate \
  --modes base mapvla                                                      # 19:57-20:12
B=results/libero10x16/lr3e-4   # gated-30/ and gated-45/ hold those folders' episodes.jsonl and protocol.json
python scripts/pool_blocks.py $B/gated-30 --pairs base+ns0:universal+gate+ns0 universal+gate+ns0:task+gate+ns0 \
  task+gate+ns0:stage+gate+ns0 stage+gate+ns0:mapvla+gate+ns0 base+ns0:task+gate+ns0 base+ns0:stage+gate+ns0 \
  base+ns0:mapvla+gate+ns0 task+c2f0+ns0:task+gate+ns0 stage+c2f0+ns0:stage+gate+ns0 mapvla+c2f0+ns0:mapvla+gate+ns0 \
  --markdown $B/gated-30/ladder.md --json $B/gated-30/ladder.json
python scripts/pool_blocks.py $B/gated-30 $B/gated-45 --pairs base+ns0:mapvla+gate+ns0 \
  --markdown $B/gated-45/clean_pooled.md --json $B/gated-45/clean_pooled.json
# the pooled rows of docs/experiments.md (20:16): eval-b's init 0-29 (gated arms composed as in the block above) with
# gated-30/ and gated-45/; 'ungated' = the c2f0 arm where the gate changed the prompts, the same prompts elsewhere
python - <<'PY' > $B/gated-45/pooled_0-49.md
import json
from mapvla.eval.stats import compare_variants as c
from mapvla.experiments.screen import compose_gated_arm
B = 'results/libero10x16/lr3e-4'
rd = lambda p: [json.loads(l) for l in open(p)]
g = json.load(open('artifacts/memory-libero10x16-c2f-chunk0-gated/library.json'))
ids = {t['key']: t['task_id'] for t in g['tasks']}; gate = g['settings']['gate']
old = [x for x in rd(f'{B}/eval-b/episodes.jsonl') if x['trial'] < 30]
new = rd(f'{B}/gated-30/episodes.jsonl') + rd(f'{B}/gated-45/episodes.jsonl')
e = old + new
r = [x for x in e if x['variant'] == 'base+ns0']
for lvl in ('stage', 'mapvla'):  # gated: the gate's variant where it changed prompts, c2f0's elsewhere (or gate's)
    r += compose_gated_arm(e, gate, lvl, lvl + '+c2f0+ns0', lvl + '+gate+ns0', ids, name=lvl + '+gated')[0]
    # ungated: c2f0's where the gate changed prompts, else the c2f0 arm, else the gate's (the same prompts)
    r += compose_gated_arm(e, gate, lvl, lvl + '+gate+ns0', lvl + '+c2f0+ns0', ids, name=lvl + '+ungated')[0]
def show(label, rec, a, b):
    x = c(rec, a, b); n = x.pairs
    print(f'| {label} | {n} | {round(x.variant_success*n)} vs {round(x.baseline_success*n)} | '
          f'{100*x.difference:+.1f} [{100*x.ci_low:+.1f}, {100*x.ci_high:+.1f}] | {x.mcnemar_p:.2g} |')
print('| comparison | pairs | success | difference [95% paired bootstrap] | McNemar p |\n|---|---|---|---|---|')
show('gated MAP-VLA vs base, init 30-39 + 45-49', [x for x in r if x['trial'] >= 30], 'base+ns0', 'mapvla+gated')
show('gated MAP-VLA vs base, init 0-39 + 45-49', r, 'base+ns0', 'mapvla+gated')
r40 = [x for x in r if x['trial'] < 40]
show('gated stage vs base, init 0-39', r40, 'base+ns0', 'stage+gated')
show('ungated MAP-VLA vs base, init 0-39', r40, 'base+ns0', 'mapvla+ungated')
show('gated vs ungated MAP-VLA, init 0-39', r40, 'mapvla+ungated', 'mapvla+gated')
show('gated vs ungated MAP-VLA, init 30-39', [x for x in r40 if x['trial'] >= 30], 'mapvla+ungated', 'mapvla+gated')
show('gated MAP-VLA vs gated stage, init 0-39', r40, 'stage+gated', 'mapvla+gated')
PY
# the universal rung over init 0-19 and 30-39 (docs/experiments.md, 20:35): c2f0's universal prompt, which the gate
# kept unchanged, from eval-b (universal+c2f0+ns0) and gated-30 (universal+gate+ns0), against the base
python -c "import json; from mapvla.eval.stats import compare_variants as c
e=[json.loads(l) for l in open('$B/eval-b/episodes.jsonl')]; g=[json.loads(l) for l in open('$B/gated-30/episodes.jsonl')]
e=[x for x in e if x['variant'] in ('base+ns0', 'universal+c2f0+ns0') and x['trial'] < 20]
g=[dict(x, variant='universal+c2f0+ns0') if x['variant'] == 'universal+gate+ns0' else x for x in g if x['variant'] in ('base+ns0', 'universal+gate+ns0')]
print(c(e + g, 'base+ns0', 'universal+c2f0+ns0').to_dict())"
# does a seed change an S = 0 rollout? (20:28 UTC, nothing else running): the base on init 40 at seed 8, against
# seed 7's episodes in screen-c2f0/ (the same on 8 of 10 tasks; tasks 8 and 9, with a stove and a microwave that
# LIBERO places from the seed, differ)
mapvla evaluate --policy artifacts/pi0tiny-libero10x16/checkpoint --library $C --protocol.tasks 0 1 2 3 4 5 6 7 8 9 \
  --protocol.first_trial 40 --protocol.trials 1 --protocol.seeds 8 --workers 2 --out runs/l10/eval/seedcheck \
  --noise-scale 0 --modes base

# 2026-12-24, 21:12-23:50 UTC (the same family-26 EPYC; times in runs/s30.times): the universal rung at S = 0
# retuned. The dataset rebuilt (75 min on 2 workers; a fresh-clone test run on the same cores for its first 11 min;
# every episode's arrays match the manifest, the video bytes do not):
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL=egl
mapvla collect --tasks 0 1 2 3 4 5 6 7 8 9 --demos-per-task 16 --workers 2 --out runs/data/libero10 --no-progress
python scripts/dataset_manifest.py runs/data/libero10 artifacts/data/libero10-16-epyc.manifest.json --verify
# two universal-only prompts, c2f0's settings but batches balanced over tasks (--memory.tune.balance task), each
# kept at its lowest held-out chunk error over 1024 frames (select heldout, every 50 steps); the second with every
# prompt token bounded to 5% of the base token's norm (the language tokens: c2f0's universal moves them by 19%).
# Both at once, 1 thread each (22:33-22:43); committed as artifacts/memory-libero10x16-u-task{,-b05}
U="--policy artifacts/pi0tiny-libero10x16/checkpoint --data runs/data/libero10 --holdout-per-task 2
  --memory.granularities universal --memory.tune.steps 500 --memory.tune.select heldout --memory.tune.lr 3e-4
  --memory.tune.eval_every 50 --memory.tune.eval_frames 1024 --memory.tune.num_threads 1 --memory.tune.noise_scale 0
  --memory.tune.objective chunk --memory.tune.flow_samples 1 --memory.tune.eval_flow_samples 1 --memory.tune.balance task"
mapvla build-memory $U --out runs/l10/memory-u-task
mapvla build-memory $U --memory.tune.prompt_bound 0.05 --out runs/l10/memory-u-task-b05
# each universal prompt per task on the 20 held-out demos, chunk error at S = 0 (22:43-22:46)
H="14 15 30 31 46 47 62 63 78 79 94 95 110 111 126 127 142 143 158 159"
O=results/libero10x16/lr3e-4/universal-retune
for v in u-task u-task-b05; do
  mapvla diagnose --library artifacts/memory-libero10x16-$v --policy artifacts/pi0tiny-libero10x16/checkpoint \
    --data runs/data/libero10 --episodes $H --noise-scale 0 --granularities universal --out $O/${v}_heldout.json
done
mapvla diagnose --library $C --policy artifacts/pi0tiny-libero10x16/checkpoint --data runs/data/libero10 \
  --episodes $H --noise-scale 0 --granularities universal --out $O/c2f0_heldout.json
# the rule, written at 22:37 before either was measured ($B/universal-retune/rule.txt): roll out the one whose largest per-task
# increase is smaller (u-task-b05: +0.8% against +2.4%). Closed loop into copies of eval-b (init 0-19) and gated-30
# (30-39), where the base and c2f0's universal prompt ran (2 workers, nice 5, cores otherwise idle but for edits)
A="--policy artifacts/pi0tiny-libero10x16/checkpoint --library artifacts/memory-libero10x16-u-task-b05 --tag ub05
  --modes universal --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.seeds 7 --workers 2 --noise-scale 0"
mapvla evaluate $A --protocol.first_trial 0 --protocol.trials 20 --out runs/l10/eval/eval-b     # 22:46-23:24
mapvla evaluate $A --protocol.first_trial 30 --protocol.trials 10 --out runs/l10/eval/gated-30b  # 23:25-23:54
# (a fresh-clone `bash scripts/test.sh` shared the cores with the 30-39 rollouts); episodes.jsonl and protocol.json
# copied back to $B/eval-b and $B/gated-30. The init 0-19 ladder (universal-retune/ladder_0-19.md):
# (the same ladder rows and per-task counts now come from one call, since 2026-12-25: python scripts/gated_ladder.py
#  $B/eval-b --gated artifacts/memory-libero10x16-c2f-chunk0-gated --source-tag c2f0 --gated-tag gate --suffix +ns0
#  --init 0 19 --universal universal+ub05+ns0)
python - <<'PY' > $B/universal-retune/ladder_0-19.md
import json
from mapvla.eval.stats import compare_variants as c
from mapvla.experiments.screen import compose_gated_arm
B = 'results/libero10x16/lr3e-4'
rd = lambda p: [json.loads(l) for l in open(p)]
g = json.load(open('artifacts/memory-libero10x16-c2f-chunk0-gated/library.json'))
ids = {t['key']: t['task_id'] for t in g['tasks']}; gate = g['settings']['gate']
e = [x for x in rd(f'{B}/eval-b/episodes.jsonl') if x['trial'] < 20]
r = [x for x in e if x['variant'] in ('base+ns0', 'universal+c2f0+ns0', 'universal+ub05+ns0')]
for lvl in ('task', 'stage', 'mapvla'):
    r += compose_gated_arm(e, gate, lvl, lvl + '+c2f0+ns0', lvl + '+gate+ns0', ids, name=lvl + '+gated')[0]
def show(label, rec, a, b):
    x = c(rec, a, b); n = x.pairs
    print(f'| {label} | {n} | {round(x.variant_success*n)} vs {round(x.baseline_success*n)} | '
          f'{100*x.difference:+.1f} [{100*x.ci_low:+.1f}, {100*x.ci_high:+.1f}] | {x.improved} / {x.worsened} | {x.mcnemar_p:.2g} |')
print('| comparison (init 0-19, S = 0, seed 7) | pairs | success | difference [95% paired bootstrap] | better / worse | McNemar p |\n|---|---|---|---|---|---|')
show('retuned universal (u-task-b05) vs base', r, 'base+ns0', 'universal+ub05+ns0')
show('retuned vs c2f0 universal', r, 'universal+c2f0+ns0', 'universal+ub05+ns0')
show('c2f0 universal vs base', r, 'base+ns0', 'universal+c2f0+ns0')
show('gated task vs retuned universal', r, 'universal+ub05+ns0', 'task+gated')
show('gated stage vs gated task', r, 'task+gated', 'stage+gated')
show('gated MAP-VLA vs gated stage', r, 'stage+gated', 'mapvla+gated')
show('gated MAP-VLA vs base', r, 'base+ns0', 'mapvla+gated')
import collections
pt = collections.defaultdict(lambda: collections.Counter())
for x in r:
    pt[x['variant']][x['task']] += x['success']
print()
for v in ('base+ns0', 'universal+c2f0+ns0', 'universal+ub05+ns0', 'task+gated', 'stage+gated', 'mapvla+gated'):
    print(f'- {v}: ' + ' '.join(str(pt[v][t]) for t in range(10)) + f' (total {sum(pt[v].values())})')
PY
# 30-39 and both blocks (23:55)
python scripts/pool_blocks.py $B/gated-30 --pairs base+ns0:universal+ub05+ns0 universal+gate+ns0:universal+ub05+ns0 \
  universal+ub05+ns0:task+gate+ns0 --markdown $B/universal-retune/ladder_30-39.md --json $B/universal-retune/ladder_30-39.json
python scripts/pool_blocks.py $B/eval-b $B/gated-30 --pairs base+ns0:universal+ub05+ns0 \
  --markdown $B/universal-retune/pooled_300.md --json $B/universal-retune/pooled_300.json

# 2026-12-25, 00:09- UTC (the same family-26 EPYC; runs/s31_*.sh; times in runs/s31.times): one coarse-to-fine
# tuning run for the whole ladder, started from u-task-b05's settings, and a check that eval-b's pairs are exact.
# The rule (written 00:09 and 00:31, before this library was measured): $B/one-chain/rule.txt.
# The chain: u-task-b05's flags for every granularity, task and stage prompts started at the coarser prompt
# (1 thread, 00:09-; its universal prompt came out bit-identical to u-task-b05's: same seed and settings)
mapvla build-memory --policy artifacts/pi0tiny-libero10x16/checkpoint --data runs/data/libero10 --holdout-per-task 2 \
  --memory.granularities universal task stage --memory.prompt_init coarser --memory.tune.steps 500 \
  --memory.tune.select heldout --memory.tune.lr 3e-4 --memory.tune.eval_every 50 --memory.tune.eval_frames 1024 \
  --memory.tune.num_threads 1 --memory.tune.noise_scale 0 --memory.tune.objective chunk --memory.tune.flow_samples 1 \
  --memory.tune.eval_flow_samples 1 --memory.tune.balance task --memory.tune.prompt_bound 0.05 --out runs/l10/memory-c2f-b05
# beside it (1 worker, 00:09-00:29): eval-b's base+ns0 arm on init 0-4 rerun under the current kernel label; every
# one of the 50 episodes is the same to the last chunk sum ($B/kernel-recheck/summary.md)
mapvla evaluate --policy artifacts/pi0tiny-libero10x16/checkpoint --modes base --protocol.tasks 0 1 2 3 4 5 6 7 8 9 \
  --protocol.first_trial 0 --protocol.trials 5 --protocol.seeds 7 --workers 1 --noise-scale 0 --out runs/l10/eval/recheck-b
# the rule's rollouts: the chain's task, stage and mapvla arms into a copy of gated-30 (init 30-39, 01:55 end), then
# into gated-45 (45-49) beside base+ns0 and universal+ub05+ns0 (1 worker, 00:31-00:49); 2 workers, nice 5
L="--policy artifacts/pi0tiny-libero10x16/checkpoint --library runs/l10/memory-c2f-b05 --tag c2fb05 --modes task stage mapvla
  --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.seeds 7 --workers 2 --noise-scale 0 --no-progress"
mapvla evaluate --policy artifacts/pi0tiny-libero10x16/checkpoint --library artifacts/memory-libero10x16-u-task-b05 --tag ub05 \
  --modes universal --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.first_trial 45 --protocol.trials 5 --protocol.seeds 7 \
  --workers 1 --noise-scale 0 --out runs/l10/eval/gated-45 --no-progress
mapvla evaluate $L --protocol.first_trial 30 --protocol.trials 10 --out runs/l10/eval/gated-30b   # 00:49-01:55
mapvla evaluate $L --protocol.first_trial 45 --protocol.trials 5 --out runs/l10/eval/gated-45     # 01:55-02:31
# open loop (1 thread): the chain's prompts, and c2f0's task and stage prompts, on the 20 held-out demos
mapvla diagnose --library runs/l10/memory-c2f-b05 --policy artifacts/pi0tiny-libero10x16/checkpoint --data runs/data/libero10 \
  --episodes $H --noise-scale 0 --out $B/one-chain/c2f-b05_heldout.json
mapvla diagnose --library $C --policy artifacts/pi0tiny-libero10x16/checkpoint --data runs/data/libero10 \
  --episodes $H --noise-scale 0 --granularities task stage --out $B/one-chain/c2f0_heldout_task_stage.json
# tables (episodes.jsonl and protocol.json copied back to $B/gated-30 and $B/gated-45 first; 02:33): the ladder per
# block and pooled; successes per task ($B/one-chain/per_task.md, from the same records); the blend's two chunks
R="base+ns0:universal+ub05+ns0 universal+ub05+ns0:task+c2fb05+ns0 task+c2fb05+ns0:stage+c2fb05+ns0
  stage+c2fb05+ns0:mapvla+c2fb05+ns0 base+ns0:task+c2fb05+ns0 base+ns0:stage+c2fb05+ns0 base+ns0:mapvla+c2fb05+ns0"
O=$B/one-chain
python scripts/pool_blocks.py $B/gated-30 --pairs $R task+gate+ns0:task+c2fb05+ns0 stage+gate+ns0:stage+c2fb05+ns0 \
  mapvla+gate+ns0:mapvla+c2fb05+ns0 --markdown $O/ladder_30-39.md --json $O/ladder_30-39.json
python scripts/pool_blocks.py $B/gated-45 --pairs $R mapvla+gate+ns0:mapvla+c2fb05+ns0 \
  --markdown $O/ladder_45-49.md --json $O/ladder_45-49.json
python scripts/pool_blocks.py $B/gated-30 $B/gated-45 --pairs $R mapvla+gate+ns0:mapvla+c2fb05+ns0 \
  --markdown $O/ladder_pooled.md --json $O/ladder_pooled.json
python scripts/pool_blocks.py $B/eval-b $B/gated-30 $B/gated-45 --pairs base+ns0:universal+ub05+ns0 \
  --markdown $B/universal-retune/pooled_350.md --json $B/universal-retune/pooled_350.json
python - <<'PY' > $O/per_task.md
import json, collections
print('successes per task (tasks 0-9) and in all, S = 0, seed 7\n')
for f, lo, hi in (('results/libero10x16/lr3e-4/gated-30', 30, 39), ('results/libero10x16/lr3e-4/gated-45', 45, 49)):
    e = [json.loads(l) for l in open(f + '/episodes.jsonl')]
    pt = collections.defaultdict(collections.Counter); n = collections.Counter()
    for x in e:
        pt[x['variant']][x['task']] += bool(x['success']); n[x['variant']] += 1
    print(f'init {lo}-{hi}:\n')
    for v in ('base+ns0', 'universal+ub05+ns0', 'task+c2fb05+ns0', 'stage+c2fb05+ns0', 'mapvla+c2fb05+ns0',
              'task+gate+ns0', 'stage+gate+ns0', 'mapvla+gate+ns0'):
        if n[v]:
            print(f'- {v}: ' + ' '.join(str(pt[v][t]) for t in range(10)) + f' ({sum(pt[v].values())} of {n[v]})')
    print()
PY
# (the table from a script since 2026-12-25 06:50, the same rows as the heredoc that first made it)
python scripts/blend_gap.py $B/gated-30 --variants mapvla+c2fb05+ns0 mapvla+gate+ns0 --markdown $B/one-chain/blend.md

# 2026-12-25, 03:21-05:42 UTC (the same family-26 EPYC; runs/s32_*.sh; times in runs/s32.times): the one chain again with
# only its universal prompt bounded, and u-task's (unbounded) universal prompt rolled out.
# The rule (written 03:21, before this library was built): $B/one-chain-ub/rule.txt.
# The chain: the 00:09 block's build line plus --memory.bound_granularities universal (1 thread, 03:21-04:04; its
# universal prompt is bit-identical to u-task-b05's and c2f-b05's); copied to artifacts/memory-libero10x16-c2f-ub05
mapvla build-memory --policy artifacts/pi0tiny-libero10x16/checkpoint --data runs/data/libero10 --holdout-per-task 2 \
  --memory.granularities universal task stage --memory.prompt_init coarser --memory.tune.steps 500 \
  --memory.tune.select heldout --memory.tune.lr 3e-4 --memory.tune.eval_every 50 --memory.tune.eval_frames 1024 \
  --memory.tune.num_threads 1 --memory.tune.noise_scale 0 --memory.tune.objective chunk --memory.tune.flow_samples 1 \
  --memory.tune.eval_flow_samples 1 --memory.tune.balance task --memory.tune.prompt_bound 0.05 \
  --memory.bound_granularities universal --out runs/l10/memory-c2f-ub05
# (the same library, without tuning the universal prompt again, since 7b2d4d7:
#  mapvla build-memory ... --memory.granularities task stage --start-from artifacts/memory-libero10x16-u-task-b05 ...)
# beside it (1 worker, 03:21-04:02): u-task's universal prompt on init 30-39 into a copy of gated-30 (runs/l10/eval/gated-30c)
mapvla evaluate --policy artifacts/pi0tiny-libero10x16/checkpoint --library artifacts/memory-libero10x16-u-task --tag utask \
  --modes universal --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.first_trial 30 --protocol.trials 10 --protocol.seeds 7 \
  --workers 1 --noise-scale 0 --out runs/l10/eval/gated-30c --no-progress
# open loop (1 thread, 04:04-04:09, beside the rollouts); table: runs/s32_openloop.py > $B/one-chain-ub/open_loop.md
mapvla diagnose --library runs/l10/memory-c2f-ub05 --policy artifacts/pi0tiny-libero10x16/checkpoint --data runs/data/libero10 \
  --episodes $H --noise-scale 0 --out $B/one-chain-ub/c2f-ub05_heldout.json
# the rule's rollouts (2 workers, nice 5), one arm at a time, mapvla first: init 30-39 into gated-30c, then 45-49 into
# a copy of gated-45 (runs/l10/eval/gated-45c) until a stop file; a fresh-clone test run beside them 04:04-04:20
L="--policy artifacts/pi0tiny-libero10x16/checkpoint --library runs/l10/memory-c2f-ub05 --tag c2fub05
  --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.seeds 7 --workers 2 --noise-scale 0 --no-progress"
for m in mapvla stage task; do
  mapvla evaluate $L --modes $m --protocol.first_trial 30 --protocol.trials 10 --out runs/l10/eval/gated-30c
done
for m in mapvla stage task; do
  mapvla evaluate $L --modes $m --protocol.first_trial 45 --protocol.trials 5 --out runs/l10/eval/gated-45c
done
# tables (episodes.jsonl and protocol.json of gated-30c and gated-45c copied back to $B/gated-30 and $B/gated-45 first)
python - <<'PY' > $B/one-chain-ub/open_loop.md
import json
B = 'results/libero10x16/lr3e-4'
rows = [('c2f0', f'{B}/universal-retune/c2f0_heldout.json', f'{B}/one-chain/c2f0_heldout_task_stage.json'),
        ('c2f-b05', f'{B}/one-chain/c2f-b05_heldout.json', None), ('c2f-ub05', f'{B}/one-chain-ub/c2f-ub05_heldout.json', None)]
print('Held-out chunk error at S = 0 (`mapvla diagnose --noise-scale 0`, the 20 held-out demos, 2 per task; change\n'
      'against the base on the same frames, 95% bootstrap over demos). c2f0: `artifacts/memory-libero10x16-c2f-chunk0`;\n'
      'c2f-b05: `artifacts/memory-libero10x16-c2f-b05` (every granularity bounded); c2f-ub05: this folder\'s chain\n'
      '(`rule.txt`; `artifacts/memory-libero10x16-c2f-ub05`, the universal prompt bounded, task and stage free).\n')
print('| library | prompt | change [95% CI] | prompts below the base | tasks made worse | largest per-task change |')
print('|---|---|---|---|---|---|')
for name, f, f2 in rows:
    d = json.load(open(f))['prompt_losses']
    if f2:
        d.update({k: v for k, v in json.load(open(f2))['prompt_losses'].items() if k in ('task', 'stage')})
    for g in ('universal', 'task', 'stage'):
        x = d[g]; pt = x['per_task']
        big = max(pt, key=pt.get)
        print(f"| {name} | {g} | {100*x['rel_change']:+.1f}% [{100*x['ci95'][0]:+.1f}, {100*x['ci95'][1]:+.1f}] | "
              f"{x['prompts_below_base']} / {x['prompts_evaluated']} | {sum(v > 0 for v in pt.values())} of 10 | "
              f"{100*pt[big]:+.1f}% ({big}) |")
PY
O=$B/one-chain-ub
R="base+ns0:universal+ub05+ns0 universal+ub05+ns0:task+c2fub05+ns0 task+c2fub05+ns0:stage+c2fub05+ns0
  stage+c2fub05+ns0:mapvla+c2fub05+ns0 base+ns0:task+c2fub05+ns0 base+ns0:stage+c2fub05+ns0 base+ns0:mapvla+c2fub05+ns0
  mapvla+gate+ns0:mapvla+c2fub05+ns0 mapvla+c2fb05+ns0:mapvla+c2fub05+ns0"
X="task+gate+ns0:task+c2fub05+ns0 stage+gate+ns0:stage+c2fub05+ns0 task+c2fb05+ns0:task+c2fub05+ns0
  stage+c2fb05+ns0:stage+c2fub05+ns0"
python scripts/pool_blocks.py $B/gated-30 --pairs $R $X --markdown $O/ladder_30-39.md --json $O/ladder_30-39.json
if grep -q '"mapvla+c2fub05+ns0"' $B/gated-45/episodes.jsonl; then
  python scripts/pool_blocks.py $B/gated-45 --pairs $R --markdown $O/ladder_45-49.md --json $O/ladder_45-49.json
  python scripts/pool_blocks.py $B/gated-30 $B/gated-45 --pairs $R --markdown $O/ladder_pooled.md --json $O/ladder_pooled.json
fi
python scripts/pool_blocks.py $B/gated-30 --pairs base+ns0:universal+utask+ns0 universal+ub05+ns0:universal+utask+ns0 \
  universal+gate+ns0:universal+utask+ns0 --markdown $O/universal_utask_30-39.md --json $O/universal_utask_30-39.json
# (the table from a script since 2026-12-25 06:50, the same rows as the heredoc that first made it)
python scripts/blend_gap.py $B/gated-30 --variants mapvla+c2fub05+ns0 mapvla+c2fb05+ns0 mapvla+gate+ns0 \
  --per-task base+ns0 universal+ub05+ns0 universal+utask+ns0 task+c2fub05+ns0 stage+c2fub05+ns0 mapvla+c2fub05+ns0 \
  task+c2fb05+ns0 stage+c2fb05+ns0 mapvla+c2fb05+ns0 task+gate+ns0 stage+gate+ns0 mapvla+gate+ns0 --markdown $O/blend_30-39.md
python - <<'PY' > $O/per_task_45-49.md
import json, collections
e = [json.loads(l) for l in open('results/libero10x16/lr3e-4/gated-45/episodes.jsonl')]
pt = collections.defaultdict(collections.Counter); n = collections.Counter()
for x in e:
    pt[x['variant']][x['task']] += bool(x['success']); n[x['variant']] += 1
print('successes per task (tasks 0-9) and in all, init 45-49, S = 0, seed 7\n')
for v in ('base+ns0', 'universal+ub05+ns0', 'task+c2fub05+ns0', 'stage+c2fub05+ns0', 'mapvla+c2fub05+ns0',
          'task+c2fb05+ns0', 'stage+c2fb05+ns0', 'mapvla+c2fb05+ns0', 'mapvla+gate+ns0'):
    print(f'- {v}: ' + ' '.join(str(pt[v][t]) for t in range(10)) + f' ({sum(pt[v].values())} of {n[v]})')
PY
# 05:45: universal-retune/pooled_300.* and pooled_350.* regenerated by their own commands (blocks 23:55 and 00:09)
# after pool_blocks keyed exactness on CPU and software (7b57d96): the same figures, the kernel-label warning gone

# 2026-12-25, 06:26-08:35 UTC (the same family-26 EPYC; runs/s33_*.sh; times in runs/s33.times): the two levers on the
# chain with only its universal prompt bounded, each by a rule committed before its run (33db8df, 06:25):
# $B/gate-ub/rule.txt and $B/select-last/rule.txt.
# (1) select last: the chain's task and stage prompts kept at step 500, started from u-task-b05's universal prompt
# (1 thread, 06:26-07:00, beside the screen's first 35 min at 1 worker); copied (without its tuning/ run state) to
# artifacts/memory-libero10x16-c2f-ub05-last (the same digest)
mapvla build-memory --policy artifacts/pi0tiny-libero10x16/checkpoint --data runs/data/libero10 --holdout-per-task 2 \
  --start-from artifacts/memory-libero10x16-u-task-b05 \
  --memory.granularities task stage --memory.prompt_init coarser --memory.tune.steps 500 \
  --memory.tune.select last --memory.tune.lr 3e-4 --memory.tune.eval_every 50 --memory.tune.eval_frames 1024 \
  --memory.tune.num_threads 1 --memory.tune.noise_scale 0 --memory.tune.objective chunk --memory.tune.flow_samples 1 \
  --memory.tune.eval_flow_samples 1 --memory.tune.balance task --out runs/l10/memory-c2f-ub05-last
mapvla diagnose --library runs/l10/memory-c2f-ub05-last --policy artifacts/pi0tiny-libero10x16/checkpoint \
  --data runs/data/libero10 --episodes $H --noise-scale 0 --out $B/select-last/c2f-ub05-last_heldout.json  # 07:00-07:03
python scripts/open_loop_table.py --row c2f0 $B/universal-retune/c2f0_heldout.json $B/one-chain/c2f0_heldout_task_stage.json \
  --row c2f-ub05 $B/one-chain-ub/c2f-ub05_heldout.json --row c2f-ub05-last $B/select-last/c2f-ub05-last_heldout.json \
  --markdown $B/select-last/open_loop.md
# (2) the gate: c2f-ub05's universal, task and stage arms on init 40-44 into a copy of screen-c2f0 (whose base arm
# is the same policy, init states, seed and sampler): 1 worker 06:26-07:00, 2 workers 07:03-07:15
mapvla evaluate --policy artifacts/pi0tiny-libero10x16/checkpoint --library artifacts/memory-libero10x16-c2f-ub05 \
  --tag c2fub05 --modes universal task stage --protocol.tasks 0 1 2 3 4 5 6 7 8 9 --protocol.first_trial 40 \
  --protocol.trials 5 --protocol.seeds 7 --noise-scale 0 --workers 2 --out runs/l10/eval/screen-c2fub05 --no-progress
mapvla gate-prompts --library artifacts/memory-libero10x16-c2f-ub05 --screen runs/l10/eval/screen-c2fub05 \
  --out runs/l10/memory-c2f-ub05-gated > $B/gate-ub/gate.md   # = artifacts/memory-libero10x16-c2f-ub05-gated
# (the screen folder is $B/gate-ub/screen/). The gate changed the stage prompts of tasks 2 and 4 only: the gated
# MAP-VLA and stage arms there, then select-last's arms on all tasks (2 workers, nice 5, one at a time), into
# runs/l10/eval/gated-30c and gated-45c (copies of $B/gated-30 and $B/gated-45, copied back after)
E="--policy artifacts/pi0tiny-libero10x16/checkpoint --protocol.seeds 7 --workers 2 --noise-scale 0 --no-progress"
G30="--protocol.first_trial 30 --protocol.trials 10 --out runs/l10/eval/gated-30c"
G45="--protocol.first_trial 45 --protocol.trials 5 --out runs/l10/eval/gated-45c"
G=artifacts/memory-libero10x16-c2f-ub05-gated
L=artifacts/memory-libero10x16-c2f-ub05-last
mapvla evaluate $E --library $G --tag gateub --modes mapvla --protocol.tasks 2 4 $G30   # 07:15-07:18
mapvla evaluate $E --library $G --tag gateub --modes stage --protocol.tasks 2 4 $G30    # 07:18-07:22
mapvla evaluate $E --library $L --tag c2fublast --modes stage --protocol.tasks 0 1 2 3 4 5 6 7 8 9 $G30   # 07:22-07:43
mapvla evaluate $E --library $G --tag gateub --modes mapvla --protocol.tasks 2 4 $G45   # 07:43-07:45
mapvla evaluate $E --library $G --tag gateub --modes stage --protocol.tasks 2 4 $G45    # 07:45-07:47
mapvla evaluate $E --library $L --tag c2fublast --modes mapvla --protocol.tasks 0 1 2 3 4 5 6 7 8 9 $G30  # 07:47-08:14
mapvla evaluate $E --library $L --tag c2fublast --modes task --protocol.tasks 0 1 2 3 4 5 6 7 8 9 $G30    # 08:14-08:35
# (a fresh-clone `bash scripts/test.sh` beside the rollouts 07:49-08:03). Tables:
GL="--gated $G --source-tag c2fub05 --gated-tag gateub --suffix +ns0 --universal universal+ub05+ns0
  --against mapvla+gate+ns0 mapvla+c2fb05+ns0"
python scripts/gated_ladder.py $B/gated-30 $GL --markdown $B/gate-ub/ladder_30-39.md --json $B/gate-ub/ladder_30-39.json
python scripts/gated_ladder.py $B/gated-45 $GL --markdown $B/gate-ub/ladder_45-49.md --json $B/gate-ub/ladder_45-49.json
python scripts/gated_ladder.py $B/gated-30 $B/gated-45 $GL --markdown $B/gate-ub/ladder_pooled.md \
  --json $B/gate-ub/ladder_pooled.json
S="base+ns0:universal+ub05+ns0 universal+ub05+ns0:task+c2fublast+ns0 task+c2fublast+ns0:stage+c2fublast+ns0
  stage+c2fublast+ns0:mapvla+c2fublast+ns0 base+ns0:stage+c2fublast+ns0 base+ns0:mapvla+c2fublast+ns0
  task+c2fub05+ns0:stage+c2fublast+ns0 stage+c2fub05+ns0:stage+c2fublast+ns0 mapvla+c2fub05+ns0:mapvla+c2fublast+ns0
  task+c2fub05+ns0:task+c2fublast+ns0 mapvla+gate+ns0:mapvla+c2fublast+ns0"
python scripts/pool_blocks.py $B/gated-30 --pairs $S --markdown $B/select-last/ladder_30-39.md --json $B/select-last/ladder_30-39.json
python scripts/blend_gap.py $B/gated-30 --variants mapvla+c2fublast+ns0 mapvla+c2fub05+ns0 mapvla+gate+ns0 \
  --per-task base+ns0 universal+ub05+ns0 task+c2fublast+ns0 stage+c2fublast+ns0 mapvla+c2fublast+ns0 \
  task+c2fub05+ns0 stage+c2fub05+ns0 mapvla+c2fub05+ns0 --markdown $B/select-last/blend_30-39.md

# 2026-12-25, 09:29-12:01 UTC (the same family-26 EPYC; runs/s34_*.sh; times in runs/s34.times): two more levers
# on the chain with only its universal prompt bounded, each by a rule committed before its build:
# $B/select-shared/rule.txt (b0646dd, 08:38) and $B/select-last-sb/rule.txt (0ff1f8b, authored 10:30:39).
# (1) one held-out step per granularity: its task prompts were done at 08:57 (block above); the stage prompts
# 09:29-09:48, 1 thread (runs/s33_shared.sh resumed), beside select-last's 45-49 stage arm at 1 worker (below);
# copied (without tuning/) to artifacts/memory-libero10x16-c2f-ub05-shared (the same digest)
mapvla build-memory --policy artifacts/pi0tiny-libero10x16/checkpoint --data runs/data/libero10 --holdout-per-task 2 \
  --start-from artifacts/memory-libero10x16-u-task-b05 \
  --memory.granularities task stage --memory.prompt_init coarser --memory.tune.steps 500 \
  --memory.tune.select heldout_shared --memory.tune.lr 3e-4 --memory.tune.eval_every 50 --memory.tune.eval_frames 1024 \
  --memory.tune.num_threads 1 --memory.tune.noise_scale 0 --memory.tune.objective chunk --memory.tune.flow_samples 1 \
  --memory.tune.eval_flow_samples 1 --memory.tune.balance task --out runs/l10/memory-c2f-ub05-shared
mapvla diagnose --library runs/l10/memory-c2f-ub05-shared --policy artifacts/pi0tiny-libero10x16/checkpoint \
  --data runs/data/libero10 --episodes $H --noise-scale 0 --out $B/select-shared/c2f-ub05-shared_heldout.json  # 09:48-09:51
# (2) stage-balanced batches at the last step: the same command with --memory.tune.select last
# --memory.tune.balance stage --out runs/l10/memory-c2f-ub05-last-sb (10:30-11:03, 1 thread, beside the rollouts);
# = artifacts/memory-libero10x16-c2f-ub05-last-sb; its diagnosis 11:04-11:07 (1 thread, beside the rollouts)
mapvla diagnose --library runs/l10/memory-c2f-ub05-last-sb --policy artifacts/pi0tiny-libero10x16/checkpoint \
  --data runs/data/libero10 --episodes $H --noise-scale 0 --out $B/select-last-sb/c2f-ub05-last-sb_heldout.json
python scripts/open_loop_table.py --row c2f0 $B/universal-retune/c2f0_heldout.json $B/one-chain/c2f0_heldout_task_stage.json \
  --row c2f-ub05 $B/one-chain-ub/c2f-ub05_heldout.json --row c2f-ub05-last $B/select-last/c2f-ub05-last_heldout.json \
  --row c2f-ub05-shared $B/select-shared/c2f-ub05-shared_heldout.json --markdown $B/select-shared/open_loop.md
python scripts/open_loop_table.py --row c2f0 $B/universal-retune/c2f0_heldout.json $B/one-chain/c2f0_heldout_task_stage.json \
  --row c2f-ub05-last $B/select-last/c2f-ub05-last_heldout.json \
  --row c2f-ub05-last-sb $B/select-last-sb/c2f-ub05-last-sb_heldout.json --markdown $B/select-last-sb/open_loop.md
# Rollouts (S = 0, seed 7, all ten tasks) into runs/l10/eval/gated-30c and gated-45c (copies of $B/gated-30 and
# $B/gated-45, copied back after); 2 workers, nice 5, one arm at a time, except the first (1 worker)
E="--policy artifacts/pi0tiny-libero10x16/checkpoint --protocol.seeds 7 --workers 2 --noise-scale 0 --no-progress"
ALL="--protocol.tasks 0 1 2 3 4 5 6 7 8 9"
G30="--protocol.first_trial 30 --protocol.trials 10 --out runs/l10/eval/gated-30c"
G45="--protocol.first_trial 45 --protocol.trials 5 --out runs/l10/eval/gated-45c"
SH=runs/l10/memory-c2f-ub05-shared
SB=runs/l10/memory-c2f-ub05-last-sb
mapvla evaluate ${E/--workers 2/--workers 1} --library artifacts/memory-libero10x16-c2f-ub05-last --tag c2fublast \
  --modes stage $ALL $G45                                                         # 09:29-09:47 (select-last's rule)
mapvla evaluate $E --library $SH --tag c2fubshared --modes stage $ALL $G30        # 09:51-10:20
mapvla evaluate $E --library $SH --tag c2fubshared --modes mapvla $ALL $G30       # 10:20-10:50
mapvla evaluate $E --library $SH --tag c2fubshared --modes task $ALL $G30         # 10:50-11:19
mapvla evaluate $E --library $SB --tag c2fublastsb --modes stage $ALL $G30        # 11:19-11:39
mapvla evaluate $E --library $SH --tag c2fubshared --modes stage $ALL $G45        # 11:39-11:49
mapvla evaluate $E --library $SH --tag c2fubshared --modes mapvla $ALL $G45       # 11:49-11:59
mapvla evaluate $E --library $SH --tag c2fubshared --modes task $ALL $G45         # 11:59-12:01, stopped: 7 of 50
# not run yet, by the two rules, in this order: the rest of $SH task on $G45; $SB mapvla, task on $G30; $SB stage, mapvla,
# task on $G45; shared's screen on init 40-44 and gate
# Tables (after copying the folders back)
S="base+ns0:universal+ub05+ns0 universal+ub05+ns0:task+c2fubshared+ns0 task+c2fubshared+ns0:stage+c2fubshared+ns0
  stage+c2fubshared+ns0:mapvla+c2fubshared+ns0 base+ns0:task+c2fubshared+ns0 base+ns0:stage+c2fubshared+ns0
  base+ns0:mapvla+c2fubshared+ns0 task+c2fub05+ns0:task+c2fubshared+ns0 stage+c2fub05+ns0:stage+c2fubshared+ns0
  mapvla+c2fub05+ns0:mapvla+c2fubshared+ns0 task+c2fublast+ns0:task+c2fubshared+ns0
  stage+c2fublast+ns0:stage+c2fubshared+ns0 mapvla+c2fublast+ns0:mapvla+c2fubshared+ns0
  mapvla+gate+ns0:mapvla+c2fubshared+ns0"
python scripts/pool_blocks.py $B/gated-30 --pairs $S --markdown $B/select-shared/ladder_30-39.md --json $B/select-shared/ladder_30-39.json
python scripts/blend_gap.py $B/gated-30 --variants mapvla+c2fubshared+ns0 mapvla+c2fub05+ns0 mapvla+c2fublast+ns0 \
  --per-task base+ns0 universal+ub05+ns0 task+c2fubshared+ns0 stage+c2fubshared+ns0 mapvla+c2fubshared+ns0 \
  task+c2fub05+ns0 stage+c2fub05+ns0 mapvla+c2fub05+ns0 task+c2fublast+ns0 stage+c2fublast+ns0 \
  --markdown $B/select-shared/blend_30-39.md
S45="base+ns0:universal+ub05+ns0 base+ns0:stage+c2fubshared+ns0 stage+c2fubshared+ns0:mapvla+c2fubshared+ns0
  base+ns0:mapvla+c2fubshared+ns0 task+c2fub05+ns0:stage+c2fubshared+ns0 stage+c2fub05+ns0:stage+c2fubshared+ns0
  mapvla+c2fub05+ns0:mapvla+c2fubshared+ns0 mapvla+gate+ns0:mapvla+c2fubshared+ns0"   # (its task arm is part-way)
python scripts/pool_blocks.py $B/gated-45 --pairs $S45 --markdown $B/select-shared/ladder_45-49.md --json $B/select-shared/ladder_45-49.json
python scripts/pool_blocks.py $B/gated-30 $B/gated-45 --pairs $S45 --markdown $B/select-shared/ladder_pooled.md \
  --json $B/select-shared/ladder_pooled.json
python scripts/blend_gap.py $B/gated-45 --variants mapvla+c2fubshared+ns0 mapvla+c2fub05+ns0 \
  --per-task base+ns0 universal+ub05+ns0 task+c2fub05+ns0 stage+c2fubshared+ns0 mapvla+c2fubshared+ns0 \
  stage+c2fub05+ns0 mapvla+c2fub05+ns0 stage+c2fublast+ns0 --markdown $B/select-shared/blend_45-49.md
S="stage+c2fublast+ns0:stage+c2fublastsb+ns0 base+ns0:stage+c2fublastsb+ns0 task+c2fublast+ns0:stage+c2fublastsb+ns0
  universal+ub05+ns0:stage+c2fublastsb+ns0 stage+c2fub05+ns0:stage+c2fublastsb+ns0 stage+gate+ns0:stage+c2fublastsb+ns0"
python scripts/pool_blocks.py $B/gated-30 --pairs $S --markdown $B/select-last-sb/ladder_30-39.md --json $B/select-last-sb/ladder_30-39.json
python scripts/blend_gap.py $B/gated-30 --variants mapvla+c2fublast+ns0 --per-task base+ns0 stage+c2fublastsb+ns0 \
  stage+c2fublast+ns0 stage+gate+ns0 task+c2fublast+ns0 --markdown $B/select-last-sb/per_task_30-39.md
