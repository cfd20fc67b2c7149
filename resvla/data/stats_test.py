"""LeRobot-style stats: exact against numpy, in LeRobot's shapes and sampling."""

import json

import numpy as np
import pytest

from resvla.data import stats as st


def test_vector_stats_match_numpy():
    x = np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32)
    s = st.vector_stats(x)
    assert list(s) == list(st.STAT_KEYS)
    ref = x.astype(np.float64)
    np.testing.assert_allclose(s["mean"], ref.mean(0), rtol=1e-12)
    np.testing.assert_allclose(s["std"], ref.std(0), rtol=1e-12)
    np.testing.assert_array_equal(s["min"], ref.min(0))
    for key, q in zip(st.QUANTILE_KEYS, st.QUANTILES):
        np.testing.assert_allclose(s[key], np.quantile(ref, q, axis=0), rtol=1e-12)
    assert s["count"].tolist() == [500]


def test_scalar_feature_gives_shape_one():
    s = st.vector_stats(np.arange(7, dtype=np.int64))
    assert all(v.shape == (1,) for v in s.values())
    assert s["max"].tolist() == [6.0] and s["mean"].tolist() == [3.0]


@pytest.mark.parametrize("shape", [(5, 7, 9, 3), (1, 2, 2, 3)])
def test_image_stats_match_numpy(shape):
    frames = np.random.default_rng(1).integers(0, 256, shape, dtype=np.uint8)
    frames[0, 0, 0] = (0, 128, 255)
    s = st.image_stats(frames)
    px = frames.reshape(-1, 3).astype(np.float64) / 255
    assert all(v.shape == (3, 1, 1) for k, v in s.items() if k != "count")
    assert s["count"].tolist() == [shape[0]]
    np.testing.assert_allclose(s["mean"].ravel(), px.mean(0), rtol=1e-12)
    np.testing.assert_allclose(s["std"].ravel(), px.std(0), rtol=1e-12)
    np.testing.assert_allclose(s["min"].ravel(), px.min(0))
    np.testing.assert_allclose(s["max"].ravel(), px.max(0))
    for key, q in zip(st.QUANTILE_KEYS, st.QUANTILES):
        np.testing.assert_allclose(s[key].ravel(), np.quantile(px, q, axis=0), rtol=1e-12, atol=1e-15)


def test_sample_indices_follow_lerobot():
    # LeRobot's estimate_num_samples: all frames below 100, then max(100, n**0.75) (1000 → 177).
    assert st.sample_indices(40).tolist() == list(range(40))
    idx = st.sample_indices(1000)
    assert len(idx) == 177 and idx[0] == 0 and idx[-1] == 999
    assert len(st.sample_indices(300)) == 100


def test_json_round_trip():
    s = {"a": st.vector_stats(np.ones((3, 2))), "img": st.image_stats(np.zeros((2, 4, 4, 3), np.uint8))}
    back = st.from_json(json.loads(json.dumps(st.to_json(s))))
    for f in s:
        for k in s[f]:
            np.testing.assert_array_equal(back[f][k], s[f][k])
