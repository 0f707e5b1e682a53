"""Mutual NN, match statistics, eCDF thresholds, geometric consistency."""

import numpy as np
import pytest
import torch

from mdgd_pyg.frontend.matching import (
    MATCH_STAT_NAMES,
    Matches,
    ecdf_thresholds,
    geometric_consistency,
    match_statistics,
    mutual_nn,
)
from mdgd_pyg.geometry import random_rotation


def _reference_mnn(a: np.ndarray, b: np.ndarray):
    d = np.linalg.norm(a[:, None].astype(np.float64) - b[None].astype(np.float64), axis=2)
    nab, nba = d.argmin(1), d.argmin(0)
    ia = np.flatnonzero(nba[nab] == np.arange(len(a)))
    return ia, nab[ia], d[ia, nab[ia]]


@pytest.mark.parametrize("chunk", [1, 7, 128, 10000])
def test_mutual_nn_matches_brute_force(chunk):
    rng = np.random.default_rng(0)
    a = rng.normal(size=(300, 33)).astype(np.float32)
    b = np.concatenate((a[:150] + 0.05 * rng.normal(size=(150, 33)), rng.normal(size=(170, 33)))).astype(np.float32)
    m = mutual_nn(a, b, chunk=chunk)
    ia, ib, d = _reference_mnn(a, b)
    np.testing.assert_array_equal(m.idx_a, ia)
    np.testing.assert_array_equal(m.idx_b, ib)
    np.testing.assert_allclose(m.dist, d, rtol=1e-5, atol=1e-6)
    assert len(m) >= 150 and m.idx_a.dtype == np.int64 and m.dist.dtype == np.float32


def test_mutual_nn_accepts_torch_and_breaks_ties_to_the_lowest_index():
    a = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    b = torch.tensor([[0.0, 1.0], [1.0, 0.0], [1.0, 0.0]])
    m = mutual_nn(a, b, chunk=1)
    assert m.idx_a.tolist() == [0, 2] and m.idx_b.tolist() == [1, 0]


def test_mutual_nn_empty_and_shape_errors():
    assert len(mutual_nn(np.zeros((0, 33)), np.ones((5, 33)))) == 0
    with pytest.raises(ValueError):
        mutual_nn(np.zeros((4, 33)), np.zeros((4, 32)))


def test_match_statistics_by_hand():
    d = np.array([0.1, 0.2, 0.3, 0.4], dtype=np.float32)
    m = Matches(np.arange(4), np.arange(4), d)
    s = match_statistics(m, n_a=10, n_b=8, thresholds=[0.15, 0.25, 0.35, 0.45])
    assert s.shape == (len(MATCH_STAT_NAMES),) == (8,)
    np.testing.assert_allclose(s, [4 / 8, 0.25, 0.5, 0.75, 1.0, 0.25, 0.25, np.std(d)], rtol=1e-6)
    # strict '<': a distance equal to the threshold is not counted
    assert match_statistics(m, 10, 8, [0.1, 0.2, 0.3, 0.4])[1] == 0.0


def test_match_statistics_without_matches_is_zero_not_nan():
    empty = Matches(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))
    s = match_statistics(empty, 100, 100, [0.1, 0.2, 0.3, 0.4])
    assert np.isfinite(s).all() and not s.any()
    with pytest.raises(ValueError):
        match_statistics(empty, 1, 1, [0.1, 0.2])


def test_ecdf_thresholds_pool_pairs():
    t = ecdf_thresholds([np.array([0.0, 1.0]), np.array([2.0, 3.0, 4.0])], quantiles=(0.25, 0.5, 0.75))
    np.testing.assert_allclose(t, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError):
        ecdf_thresholds([np.zeros(0)])


def _pair(n_in: int, n_out: int, seed: int = 0, noise: float = 0.002):
    rng = np.random.default_rng(seed)
    kp_b = rng.uniform(0, 1, (n_in + n_out, 3))
    R = random_rotation(1, torch.Generator().manual_seed(seed))[0].numpy()
    kp_a = kp_b @ R.T + np.array([0.3, -0.2, 0.5]) + noise * rng.normal(size=kp_b.shape)
    idx_b = np.arange(n_in + n_out)
    idx_b[n_in:] = rng.permutation(idx_b[n_in:])  # outliers: wrong partners
    dist = rng.uniform(0, 1, n_in + n_out).astype(np.float32)
    return kp_a, kp_b, Matches(np.arange(n_in + n_out), idx_b, dist), R


def test_geometric_consistency_finds_the_inliers():
    kp_a, kp_b, m, _ = _pair(60, 300)
    c = geometric_consistency(kp_a, kp_b, m, voxel_size=0.01)
    inlier = m.idx_b[c.clique] == m.idx_a[c.clique]
    assert c.clique_size == len(c.clique) >= 50 and inlier.mean() >= 0.9
    assert c.spectral > 20
    few = geometric_consistency(*_pair(0, 360)[:3], voxel_size=0.01)
    assert few.clique_size < 10 and few.spectral < c.spectral / 3


def test_geometric_consistency_caps_and_handles_empty():
    kp_a, kp_b, m, _ = _pair(60, 300)
    c = geometric_consistency(kp_a, kp_b, m, voxel_size=0.01, max_matches=100)
    kept = np.sort(np.argsort(m.dist)[:100])
    assert np.isin(c.clique, kept).all()
    e = geometric_consistency(kp_a, kp_b, Matches(np.zeros(0, np.int64), np.zeros(0, np.int64),
                                                  np.zeros(0, np.float32)), 0.01)
    assert e.clique_size == 0 and e.spectral == 0.0
