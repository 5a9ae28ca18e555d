"""The held-out split: a fixed rule, checked against a brute-force restatement of it."""

from dataclasses import dataclass

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapvla.experiments.splits import SplitError, split_episodes


@dataclass(frozen=True)
class M:
    episode_index: int
    task_index: int
    task_id: int | None


def brute(metas, k):
    """Per task, sort its episodes and hold out the k largest indices."""
    tasks = {m.task_id if m.task_id is not None else m.task_index for m in metas}
    held = set()
    for t in tasks:
        ids = sorted(m.episode_index for m in metas if (m.task_id if m.task_id is not None else m.task_index) == t)
        held |= set(ids[len(ids) - k :]) if k else set()
    return sorted(m.episode_index for m in metas if m.episode_index not in held), sorted(held)


@st.composite
def datasets(draw):
    n_tasks = draw(st.integers(1, 4))
    k = draw(st.integers(0, 3))
    sizes = [draw(st.integers(k + 1, k + 6)) for _ in range(n_tasks)]
    tasks = [t for t, n in enumerate(sizes) for _ in range(n)]
    order = draw(st.permutations(list(range(len(tasks)))))
    ids = draw(st.lists(st.integers(0, 10_000), min_size=len(tasks), max_size=len(tasks), unique=True))
    use_id = draw(st.booleans())
    metas = [M(ids[i], tasks[i] + 100, tasks[i] if use_id else None) for i in order]
    return metas, k


@given(datasets())
@settings(max_examples=200, deadline=None)
def test_split_matches_brute_force(data):
    metas, k = data
    s = split_episodes(metas, k)
    train, held = brute(metas, k)
    assert list(s.train_ids) == train and list(s.heldout_ids) == held
    assert not set(s.train_ids) & set(s.heldout_ids)
    assert all(len(v) == k for v in s.heldout_by_task.values())
    # order of the input never matters
    assert split_episodes(list(reversed(metas)), k) == s


def test_default_holds_out_last_four_of_forty():
    metas = [M(i, i // 40, i // 40) for i in range(80)]
    s = split_episodes(metas)
    assert s.heldout_by_task == {0: (36, 37, 38, 39), 1: (76, 77, 78, 79)}
    assert len(s.train_ids) == 72
    assert s.to_dict()["heldout_by_task"]["1"] == [76, 77, 78, 79]


def test_too_few_demos_is_a_clear_error():
    metas = [M(0, 0, 5), M(1, 0, 5), M(2, 1, 6)]
    with pytest.raises(SplitError, match="task 6 has 1 demonstrations; holding out 1 needs at least 2"):
        split_episodes(metas, 1)
    with pytest.raises(SplitError, match="holdout_per_task must be an integer >= 0"):
        split_episodes(metas, -1)
    with pytest.raises(SplitError, match="appears twice"):
        split_episodes([M(0, 0, 0), M(0, 0, 0)], 0)


class FakeDataset:
    """What training_split reads of a dataset: episode metadata, and a task's episodes in dataset order."""

    root = "fake"

    def __init__(self, metas):
        self.metas = metas

    def iter_meta(self):
        return iter(self.metas)

    def episodes_for_task(self, task_id):
        return sorted(m.episode_index for m in self.metas if m.task_id == task_id)


@st.composite
def fewshot_cases(draw):
    n_tasks = draw(st.integers(1, 4))
    counts = draw(st.lists(st.integers(2, 9), min_size=n_tasks, max_size=n_tasks))
    tasks_in_order = [t for t, c in enumerate(counts) for _ in range(c)]
    order = draw(st.permutations(tasks_in_order))  # tasks interleaved in dataset order
    metas = [M(i, t, t) for i, t in enumerate(order)]
    hold = draw(st.integers(0, 1))
    per_task = draw(st.integers(1, 9))
    return metas, hold, per_task


@settings(max_examples=200, deadline=None)
@given(fewshot_cases())
def test_fewshot_split_takes_the_first_n_training_demos_and_keeps_the_heldout_ones(case):
    from mapvla.experiments.pipeline import training_split

    metas, hold, per_task = case
    tasks = tuple(sorted({m.task_id for m in metas}))
    ds = FakeDataset(metas)
    full_train, full_held = brute(metas, hold)
    short = min(sum(1 for i in full_train if metas[i].task_id == t) for t in tasks)
    if per_task > short:
        with pytest.raises(SplitError, match=f"{per_task} demos per task asked"):
            training_split(ds, tasks, per_task, hold)
        return
    split = training_split(ds, tasks, per_task, hold)
    # brute force: per task, its training demos in dataset order, the first per_task of them
    want = sorted(i for t in tasks for i in [j for j in full_train if metas[j].task_id == t][:per_task])
    assert list(split.train_ids) == want
    assert list(split.heldout_ids) == full_held  # the few-shot run is measured on the full run's held-out demos
    assert not set(split.train_ids) & set(split.heldout_ids)


def test_fewshot_counts_are_checked():
    from mapvla.experiments.pipeline import training_split

    ds = FakeDataset([M(i, 0, 0) for i in range(5)])
    for bad in (0, -1, True, 2.0):
        with pytest.raises(SplitError, match="demos per task must be an integer >= 1"):
            training_split(ds, (0,), bad, 1)


def test_a_run_refuses_a_fewshot_count_the_dataset_cannot_give_before_any_work(tmp_path, monkeypatch):
    import mapvla.data.lerobot as lerobot_data
    from mapvla.experiments import pipeline

    ds = FakeDataset([M(i, t, t) for t in (0, 1) for i in range(t * 16, t * 16 + 16)])
    monkeypatch.setattr(pipeline, "ensure_dataset", lambda cfg: "fake")
    monkeypatch.setattr(lerobot_data, "open_dataset", lambda root: ds)

    def no_work(*a, **k):
        raise AssertionError("work started before the few-shot count was checked")

    monkeypatch.setattr(pipeline, "ensure_policy", no_work)
    cfg = pipeline.RunConfig(workdir=str(tmp_path / "w"), tasks=(0, 1), holdout_per_task=2, fewshot=(10, 15))
    with pytest.raises(SplitError, match="15 demos per task asked, task 0 has 14 for training"):
        pipeline.run(cfg)
