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
