"""SC² pose estimation (mdgd_pyg.frontend.compatibility): accuracy at low inlier ratios, the matrices, failure flags."""

import numpy as np
import pytest
import torch

from mdgd_pyg.frontend.compatibility import SC2Result, compatibility_matrix, sc2_matrix, sc2_register
from mdgd_pyg.frontend.matching import Matches
from mdgd_pyg.frontend.pairwise import register_pair
from mdgd_pyg.geometry import geodesic_angle, random_rotation


def _synthetic(n_in, n_out, seed=0, noise=0.002, offset=5.0):
    """Random points in a unit cube (far from the origin), a known motion, ``n_in`` correct matches (noisy) and
    ``n_out`` matches to random other points; random descriptor distances (the correct ones not favoured)."""
    rng = np.random.default_rng(seed)
    kp_b = rng.uniform(0, 1, (n_in + n_out, 3)) + offset
    R = random_rotation(1, torch.Generator().manual_seed(seed))[0].numpy()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.3, -0.2, 0.5]
    kp_a = kp_b @ R.T + T[:3, 3] + noise * rng.normal(size=kp_b.shape)
    idx_b = np.arange(n_in + n_out)
    idx_b[n_in:] = rng.permutation(idx_b[n_in:])
    perm = rng.permutation(n_in + n_out)  # match k pairs kp_a[perm[k]] with kp_b[idx_b[perm[k]]]: inliers not first
    dist = rng.uniform(0, 1, n_in + n_out).astype(np.float32)
    return kp_a[perm], kp_b, Matches(np.arange(n_in + n_out), idx_b[perm], dist), T, perm < n_in


def _errors(T_est, T):
    ang = np.degrees(geodesic_angle(torch.from_numpy(T_est[:3, :3]), torch.from_numpy(T[:3, :3])).item())
    return ang, float(np.linalg.norm(T_est[:3, 3] - T[:3, 3]))


@pytest.mark.parametrize(("n_in", "n_out", "seed"), [(100, 900, 0), (60, 540, 1), (30, 970, 2), (25, 1475, 3)])
def test_sc2_recovers_the_motion_at_low_inlier_ratios(n_in, n_out, seed):
    kp_a, kp_b, m, T, _ = _synthetic(n_in, n_out, seed)
    r = sc2_register(kp_a, kp_b, m, voxel_size=0.005)
    assert isinstance(r, SC2Result) and r.ok and r.reason == ""
    ang, te = _errors(r.T, T)
    assert ang < 0.5 and te < 0.02
    # the correct matches are inliers; chance ones among the outliers add a few
    assert n_in - 2 <= r.n_inliers <= n_in + 10 and r.n_matches == n_in + n_out and r.n_seeds >= 1
    assert r.T.dtype == np.float64 and r.T.shape == (4, 4) and np.isfinite(r.T).all()


def test_sc2_beats_a_small_ransac_budget():
    """At 2 % inliers a 2000-sample RANSAC misses the motion; SC² finds it (the reason for the estimator)."""
    kp_a, kp_b, m, T, _ = _synthetic(20, 980, 4)
    r = sc2_register(kp_a, kp_b, m, 0.005)
    assert r.ok and _errors(r.T, T)[0] < 0.5
    low = register_pair(kp_a, kp_b, m, 0.005, max_iterations=2000)
    assert not (low.ok and _errors(low.T, T)[0] < 0.5)
    both = register_pair(kp_a, kp_b, m, 0.005, max_iterations=2000, sc2=True)  # the SC² pose as a hypothesis
    assert both.ok and _errors(both.T, T)[0] < 0.5 and both.n_inliers >= r.n_inliers


def test_compatibility_matrix_equals_a_loop():
    rng = np.random.default_rng(0)
    p, q = rng.normal(size=(12, 3)), rng.normal(size=(12, 3))
    q[:6] = p[:6] @ random_rotation(1, torch.Generator().manual_seed(1))[0].numpy().T  # 6 consistent matches
    d = 0.5
    C = compatibility_matrix(torch.from_numpy(p), torch.from_numpy(q), d).numpy()
    ref = np.zeros((12, 12))
    for i in range(12):
        for j in range(12):
            if i != j and abs(np.linalg.norm(p[i] - p[j]) - np.linalg.norm(q[i] - q[j])) < d:
                ref[i, j] = 1.0
    np.testing.assert_array_equal(C, ref)
    assert ref[:6, :6].sum() == 30  # the consistent block is fully compatible
    S = sc2_matrix(torch.from_numpy(C)).numpy()
    ref2 = np.zeros((12, 12))
    for i in range(12):
        for j in range(12):
            if ref[i, j]:
                ref2[i, j] = sum(ref[i, k] * ref[k, j] for k in range(12))
    np.testing.assert_array_equal(S, ref2)
    assert (S[:6, :6][~np.eye(6, dtype=bool)] >= 4).all()  # each consistent pair shares the other 4


@pytest.mark.parametrize("n", [0, 1, 2])
def test_too_few_matches_is_flagged_not_nan(n):
    kp = np.random.default_rng(0).normal(size=(5, 3))
    m = Matches(np.arange(n), np.arange(n), np.zeros(n, np.float32))
    r = sc2_register(kp, kp, m, 0.01)
    assert not r.ok and "need >= 3" in r.reason and r.n_inliers == 0 and r.n_matches == n
    np.testing.assert_array_equal(r.T, np.eye(4))


def test_incompatible_matches_are_flagged():
    """Matches whose lengths all disagree give no seed: ok=False with a reason, identity, no NaN."""
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 3, 0], [0, 0, 7]], dtype=np.float64)
    q = np.array([[0, 0, 0], [5, 0, 0], [0, 11, 0], [0, 0, 30]], dtype=np.float64)
    m = Matches(np.arange(4), np.arange(4), np.zeros(4, np.float32))
    r = sc2_register(p, q, m, 0.01)
    assert not r.ok and "compatible" in r.reason and np.isfinite(r.T).all()


def test_sc2_is_deterministic_and_caps_the_matrix():
    kp_a, kp_b, m, T, _ = _synthetic(40, 1960, 5)
    r1 = sc2_register(kp_a, kp_b, m, 0.005, max_matches=500)
    r2 = sc2_register(kp_a, kp_b, m, 0.005, max_matches=500)
    np.testing.assert_array_equal(r1.T, r2.T)
    assert (r1.n_inliers, r1.n_seeds, r1.ok, r1.reason) == (r2.n_inliers, r2.n_seeds, r2.ok, r2.reason)
    assert r1.n_seeds <= 50  # 0.1 of the 500 capped matches


def test_the_pipeline_setting_reaches_every_pair_registration():
    """``PipelineConfig.sc2`` goes through the register jobs: at a RANSAC budget too small for 2 % inliers, the
    stage finds the motion only with it on."""
    from mdgd_pyg.config import PipelineConfig
    from mdgd_pyg.frontend.descriptors import ScanFeatures
    from mdgd_pyg.frontend.stages import register_scene_pairs

    kp_a, kp_b, m, T, _ = _synthetic(30, 1470, seed=4)
    feats = [ScanFeatures(kp, np.zeros((len(kp), 33), np.float32), 0.005) for kp in (kp_a, kp_b)]
    config = PipelineConfig(progress=False, ransac_iterations=200, icp=False, free_space=0.0, sc2="off")
    off = register_scene_pairs(feats, {(0, 1): m}, [(0, 1)], 0.005, config)[(0, 1)]
    on = register_scene_pairs(feats, {(0, 1): m}, [(0, 1)], 0.005, config.replace(sc2="all"))[(0, 1)]
    weak = register_scene_pairs(feats, {(0, 1): m}, [(0, 1)], 0.005, config.replace(sc2="weak"))[(0, 1)]
    assert on.n_inliers >= 25 and on.n_inliers > off.n_inliers and weak.n_inliers >= 25
    assert _errors(on.T, T)[0] < 0.5 and _errors(weak.T, T)[0] < 0.5
    with pytest.raises(ValueError, match="sc2"):
        config.replace(sc2=True)
