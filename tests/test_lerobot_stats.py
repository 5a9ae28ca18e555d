"""Feature statistics: ``meta/stats.json`` as LeRobot keeps it, and the statistics functions against
brute-force references."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from lerobot_demos import write_demo_dataset
from mapvla.data.lerobot.stats import QUANTILES, image_stats, numeric_stats


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    return write_demo_dataset(tmp_path_factory.mktemp("ds") / "demo")


def test_stats_json(written):
    root, eps, _, _ = written
    stats = json.loads((root / "meta/stats.json").read_text())
    assert np.array(stats["observation.images.wrist"]["mean"]).shape == (3, 1, 1)
    assert set(stats["action"]) >= {"min", "max", "mean", "std", "count", "q01", "q99"}
    np.testing.assert_allclose(stats["action"]["mean"], np.concatenate([e.actions for e in eps]).mean(0), rtol=1e-5)


def test_per_episode_stats_in_the_episodes_table(written):
    import pyarrow.parquet as pq

    root, eps, _, _ = written
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    for e, row in zip(eps, episodes, strict=True):
        assert row["stats/observation.state/count"] == [len(e)]


finite = st.floats(-1e6, 1e6, allow_nan=False, width=32)


@settings(max_examples=40, deadline=None)
@given(arrays(np.float32, st.tuples(st.integers(1, 30), st.integers(1, 4)), elements=finite))
def test_numeric_stats_match_a_per_column_reference(x):
    s = numeric_stats(x)
    for j in range(x.shape[1]):
        col = sorted(float(v) for v in x[:, j])  # plain Python reference
        n = len(col)
        assert s["min"][j] == col[0] and s["max"][j] == col[-1]
        assert s["mean"][j] == pytest.approx(sum(col) / n, rel=1e-9, abs=1e-6)
        for name, q in QUANTILES.items():
            pos = q * (n - 1)  # linear interpolation between order statistics
            lo, hi = int(np.floor(pos)), int(np.ceil(pos))
            ref = col[lo] + (col[hi] - col[lo]) * (pos - lo)
            assert s[name][j] == pytest.approx(ref, rel=1e-9, abs=1e-6), name
    assert s["count"].tolist() == [len(x)]


def test_scalar_features_get_one_element_stats():
    s = numeric_stats(np.arange(5))
    assert {k: v.shape for k, v in s.items()} == {k: (1,) for k in s}
    assert s["q50"].tolist() == [2.0] and s["std"].tolist() == [pytest.approx(np.sqrt(2.0))]


@settings(max_examples=20, deadline=None)
@given(arrays(np.uint8, st.tuples(st.integers(1, 50), st.just(3))), st.booleans())
def test_image_stats_are_per_channel_in_unit_range(pixels, quantiles):
    s = image_stats(pixels, count=7, quantiles=quantiles)
    assert s["count"].tolist() == [7]
    assert ("q50" in s) == quantiles
    for name, v in s.items():
        if name != "count":
            assert v.shape == (3, 1, 1)
    for c in range(3):
        assert s["max"][c, 0, 0] == pixels[:, c].max() / 255.0
        assert s["mean"][c, 0, 0] == pytest.approx(pixels[:, c].mean() / 255.0)
