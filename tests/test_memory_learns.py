"""The memory learns, on the committed policy and real demonstrations, and the gain reaches held-out demos.

The committed policy (``artifacts/pi0tiny-libero10/checkpoint``) was trained on every demonstration of the
committed dataset, held-out ones included, so on the unchanged data its loss is already at its own fit and
there is nothing for a prompt to learn that transfers: ``benchmarks/tuning_lr.py`` measures the held-out
loss of tuned stage prompts at +0.3% to +1.5% over the base (training loss -2% to -3%). A test of
learning therefore needs something the frozen policy cannot know: here each task's demonstrations carry
a constant offset on the commanded vertical motion (as a recalibrated arm would), +1 std for task 5 and
-1 std for task 6, on tuning and held-out demonstrations alike. Real images, real prefixes, real stage
labels (segmentation and DTW alignment of the real trajectories), the real tuning code:

- the tuned stage prompts lower the held-out loss of their own stages below the base loss (by over 20% per
  task, and in at least 80% of the stages one by one: 22 of 23 when this was written);
- the other task's prompts (same stage index, clipped) raise the held-out loss: what a prompt learnt is
  that task's, not a generic improvement;
- a prompt that gets no gradient (tuning broken) leaves the loss at the base and fails the first check.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "artifacts" / "data" / "libero10-t5t6"
POLICY = ROOT / "artifacts" / "pi0tiny-libero10" / "checkpoint"

pytestmark = pytest.mark.skipif(not (DATA.is_dir() and POLICY.is_dir()), reason="committed artifacts not present")

TASKS = (5, 6)
DEMOS_PER_TASK = 5  # the first 5 of each task: 4 for tuning, the last 1 held out
SHIFT = {5: 1.0, 6: -1.0}  # offset of action dim 2 (vertical motion), in action std units
DIM = 2


def offset(frames, task_of_frame, std):
    from mapvla.data.frames import FrameSet

    acts = frames.actions.copy()
    for t, s in SHIFT.items():
        acts[task_of_frame == t, DIM] += s * std
    return FrameSet(
        images=frames.images,
        states=frames.states,
        actions=acts,
        episode=frames.episode,
        frame=frames.frame,
        task=frames.task,
        instructions=frames.instructions,
        episode_ids=frames.episode_ids,
        episode_tasks=frames.episode_tasks,
        stages=frames.stages,
    )


@pytest.fixture(scope="module")
def run():
    from mapvla.data.frames import FrameSet
    from mapvla.data.lerobot import open_dataset
    from mapvla.experiments.splits import split_episodes
    from mapvla.offline.build import MemoryConfig, group_by_task, label_heldout, segment_tasks
    from mapvla.offline.prompts import PromptLayout
    from mapvla.offline.tuning import FixedEval, PrefixCache, TuneConfig, tune_prompts
    from mapvla.policies.pi0tiny import Pi0TinyPolicy

    torch.set_num_threads(1)
    ds = open_dataset(DATA)
    metas = sorted(ds.iter_meta(), key=lambda m: m.episode_index)
    chosen = [m for t in TASKS for m in [x for x in metas if x.task_id == t][:DEMOS_PER_TASK]]
    split = split_episodes(chosen, 1)
    policy = Pi0TinyPolicy.from_pretrained(POLICY)
    cams, fr = policy.config.cameras, policy.frame_transform()
    train = [ds.episode(i, images=True, resize=fr) for i in split.train_ids]
    held = [ds.episode(i, images=True, resize=fr) for i in split.heldout_ids]
    mcfg = MemoryConfig()
    grouped = group_by_task(train)
    ordered = [ep for eps in grouped.values() for ep in eps]
    memories = segment_tasks(ordered, mcfg)
    task_ids = np.array([m.task_id for m in memories])
    ep_pos = np.concatenate([np.full(len(eps), t, dtype=np.int64) for t, eps in enumerate(grouped.values())])
    frames = FrameSet.from_episodes(ordered, cams)
    f_pos, f_stage = ep_pos[frames.episode], np.concatenate([lab for m in memories for lab in m.labels])
    h_pos, h_labels = label_heldout(memories, held, mcfg)
    hframes = FrameSet.from_episodes(held, cams)
    hf_pos, hf_stage = h_pos[hframes.episode], np.concatenate(h_labels)
    std = float(policy.action_norm.std[DIM])
    frames, hframes = offset(frames, task_ids[f_pos], std), offset(hframes, task_ids[hf_pos], std)

    stages = tuple(m.num_stages for m in memories)
    lay = PromptLayout("stage", stages)
    cfg = TuneConfig(steps=80, batch_size=16, lr=1e-2, warmup_steps=5, flow_samples=2, log_every=20)
    cache = PrefixCache(policy, frames, progress=False)
    res = tune_prompts(policy, frames, lay.index(f_pos, f_stage), lay.num_prompts, cfg, progress=False, cache=cache)
    # evaluation: every held-out frame, fixed draws, own prompt vs the other task's prompt of the same stage
    # (stage index clipped to the other task's stage count): row (t, k) -> row (1 - t, min(k, K_(1-t) - 1))
    own = lay.index(hf_pos, hf_stage)
    perm = np.concatenate(
        [lay.index(np.full(k, 1 - t), np.minimum(np.arange(k), stages[1 - t] - 1)) for t, k in enumerate(stages)]
    )
    hcache = PrefixCache(policy, hframes, progress=False)
    ev = FixedEval(policy, hframes, own, lay.num_prompts, per_prompt=10**6, draws=4, seed=1, cache=hcache)
    assert np.array_equal(np.sort(ev.idx), np.arange(len(hframes)))
    return {
        "res": res,
        "ev": ev,
        "base": ev.base,
        "own": ev.frame_losses(res.prompts),
        "other": ev.frame_losses(res.prompts[torch.from_numpy(perm)]),
        "hf_pos": hf_pos[ev.idx],
        "own_rows": ev.rows,
        "policy": policy,
    }


def test_own_stage_prompts_lower_heldout_loss(run):
    base, own, rows, pos = run["base"], run["own"], run["own_rows"], run["hf_pos"]
    for t in (0, 1):
        sel = pos == t
        assert own[sel].mean() < 0.8 * base[sel].mean(), (t, own[sel].mean(), base[sel].mean())
    # stage by stage (stages with at least 5 held-out frames): at least 80% of them below their base
    below = [own[rows == p].mean() < base[rows == p].mean() for p in np.unique(rows) if (rows == p).sum() >= 5]
    assert len(below) >= 10 and np.mean(below) >= 0.8, below


def test_other_task_prompt_does_not_help(run):
    base, other = run["base"], run["other"]
    for t in (0, 1):
        sel = run["hf_pos"] == t
        assert other[sel].mean() > base[sel].mean(), (t, other[sel].mean(), base[sel].mean())


def test_tuning_log_pairs_base_and_prompted_loss(run):
    log = run["res"].log
    assert all("base_loss" in r for r in log)
    # the training batches' prompted loss ends clearly below the base loss of the same batches
    assert log[-1]["loss"] < 0.9 * log[-1]["base_loss"], log[-1]
