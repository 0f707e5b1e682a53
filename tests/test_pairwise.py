"""RANSAC + Procrustes registration, ICR/IPR, failure flags, real-data accuracy."""

from pathlib import Path

import numpy as np
import pytest
import torch

from mdgd_pyg.frontend.matching import Matches
from mdgd_pyg.frontend.pairwise import PairResult, kabsch_batched, register_pair
from mdgd_pyg.geometry import geodesic_angle, random_rotation, relative_pose, weighted_procrustes

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def test_kabsch_batched_equals_svd_procrustes():
    g = torch.Generator().manual_seed(0)
    for n in (3, 4, 10):
        R = random_rotation(200, g)
        src = torch.randn(200, n, 3, dtype=torch.float64, generator=g)
        dst = src @ R.transpose(1, 2) + 0.01 * torch.randn(200, n, 3, dtype=torch.float64, generator=g) + 1.0
        Rk, tk = kabsch_batched(src, dst)
        T = weighted_procrustes(src, dst)
        torch.testing.assert_close(Rk, T[:, :3, :3], atol=1e-6, rtol=0)
        torch.testing.assert_close(tk, T[:, :3, 3], atol=1e-6, rtol=0)


def _synthetic(n_in=150, n_out=350, seed=0, noise=0.002, offset=5.0):
    rng = np.random.default_rng(seed)
    kp_b = rng.uniform(0, 1, (n_in + n_out, 3)) + offset  # far from the origin on purpose (float32 precision)
    R = random_rotation(1, torch.Generator().manual_seed(seed))[0].numpy()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.3, -0.2, 0.5]
    kp_a = kp_b @ R.T + T[:3, 3] + noise * rng.normal(size=kp_b.shape)
    idx_b = np.arange(n_in + n_out)
    idx_b[n_in:] = rng.permutation(idx_b[n_in:])
    return kp_a, kp_b, Matches(np.arange(n_in + n_out), idx_b, np.zeros(n_in + n_out, np.float32)), T


@pytest.mark.parametrize("method", ["torch", "open3d"])
def test_register_pair_recovers_the_motion(method):
    kp_a, kp_b, m, T = _synthetic()
    r = register_pair(kp_a, kp_b, m, voxel_size=0.005, method=method)
    assert isinstance(r, PairResult) and r.ok and r.reason == ""
    ang = np.degrees(geodesic_angle(torch.from_numpy(r.T[:3, :3]), torch.from_numpy(T[:3, :3])).item())
    assert ang < 0.5 and np.linalg.norm(r.T[:3, 3] - T[:3, 3]) < 0.01
    assert r.n_matches == 500 and 140 <= r.n_inliers <= 160 and r.icr == pytest.approx(r.n_inliers / 500)
    assert 0.0 <= r.ipr <= 1.0


def test_register_pair_is_seeded():
    kp_a, kp_b, m, _ = _synthetic(n_in=40, n_out=460)
    r1 = register_pair(kp_a, kp_b, m, 0.005, seed=1)
    r2 = register_pair(kp_a, kp_b, m, 0.005, seed=1)
    np.testing.assert_array_equal(r1.T, r2.T)
    assert r1.iterations == r2.iterations


@pytest.mark.parametrize("n", [0, 2])
def test_too_few_matches_is_flagged_not_nan(n):
    kp = np.random.default_rng(0).uniform(size=(10, 3))
    r = register_pair(kp, kp, Matches(np.arange(n), np.arange(n), np.zeros(n, np.float32)), 0.01)
    assert not r.ok and "mutual matches" in r.reason
    assert (r.T == np.eye(4)).all() and r.icr == 0.0 and r.ipr == 1.0 and r.n_matches == n


def test_pure_outliers_give_finite_results():
    kp_a, kp_b, m, _ = _synthetic(n_in=0, n_out=300)
    for method in ("torch", "open3d"):
        r = register_pair(kp_a, kp_b, m, 0.001, method=method, max_iterations=5000)
        assert np.isfinite(r.T).all() and np.isfinite([r.icr, r.ipr]).all() and r.icr < 0.05


def test_bad_method_and_icp_without_clouds():
    kp_a, kp_b, m, _ = _synthetic()
    with pytest.raises(ValueError):
        register_pair(kp_a, kp_b, m, 0.005, method="teaser")
    with pytest.raises(ValueError, match="icp"):
        register_pair(kp_a, kp_b, m, 0.005, icp=True)


def _errors(T, T_gt):
    ang = np.degrees(geodesic_angle(torch.from_numpy(T[:3, :3]), torch.from_numpy(T_gt[:3, :3])).item())
    return ang, float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3]))


@pytest.mark.slow
@pytest.mark.skipif(not (DATA / "3dmatch_redkitchen_frag0-5").is_dir(), reason="shared data folder absent")
def test_kitchen_pairs_register_within_5_deg_10_cm():
    from mdgd_pyg.datasets.threedmatch import load_kitchen_fragments
    from mdgd_pyg.frontend.descriptors import compute_features
    from mdgd_pyg.frontend.matching import mutual_nn
    from mdgd_pyg.io.scans import read_scan

    kit = load_kitchen_fragments(DATA / "3dmatch_redkitchen_frag0-5")
    feats = {k: compute_features(read_scan(kit.paths[k]), 0.033, viewpoint=np.zeros(3)) for k in (0, 1, 3)}
    for i, j in [(0, 1), (1, 3)]:  # GT overlap 0.80, 0.51
        r = register_pair(feats[i].keypoints, feats[j].keypoints, mutual_nn(feats[i].descriptors,
                          feats[j].descriptors), 0.033)
        ang, te = _errors(r.T, relative_pose(kit.gt_poses[i], kit.gt_poses[j]))
        assert r.ok and ang < 5 and te < 0.10, (i, j, ang, te)


@pytest.mark.slow
@pytest.mark.skipif(not (DATA / "stanford_bunny").is_dir(), reason="shared data folder absent")
def test_bunny_pair_registers_within_a_few_degrees():
    from mdgd_pyg.datasets.threedmatch import load_bunny
    from mdgd_pyg.frontend.descriptors import compute_features
    from mdgd_pyg.frontend.matching import mutual_nn
    from mdgd_pyg.io.scans import read_scan

    bun = load_bunny(DATA / "stanford_bunny")
    fa, fb = (compute_features(read_scan(bun.paths[k]), 0.0025) for k in (0, 1))  # bun000, bun045: overlap 0.93
    r = register_pair(fa.keypoints, fb.keypoints, mutual_nn(fa.descriptors, fb.descriptors), 0.0025,
                      icp=True, scan_a=fa, scan_b=fb)
    ang, te = _errors(r.T, relative_pose(bun.gt_poses[0], bun.gt_poses[1]))
    assert r.ok and ang < 3 and te < 0.005, (ang, te)


def test_icp_runs_only_above_the_inlier_gate():
    from mdgd_pyg.frontend.descriptors import compute_features
    from mdgd_pyg.frontend.matching import mutual_nn

    def box(seed):  # points on a unit box's surface; two draws are two scans of it
        rng = np.random.default_rng(seed)
        p = rng.uniform(0, 1, (20000, 3))
        p[np.arange(len(p)), rng.integers(0, 3, len(p))] = rng.integers(0, 2, len(p))
        return p

    t = np.array([0.02, -0.01, 0.015])
    fa, fb = compute_features(box(0), 0.05, 400), compute_features(box(1) - t, 0.05, 400)
    m = mutual_nn(fa.descriptors, fb.descriptors)
    plain = register_pair(fa.keypoints, fb.keypoints, m, 0.05)
    icp = register_pair(fa.keypoints, fb.keypoints, m, 0.05, icp=True, scan_a=fa, scan_b=fb)
    gated = register_pair(fa.keypoints, fb.keypoints, m, 0.05, icp=True, scan_a=fa, scan_b=fb,
                          icp_min_inliers=plain.n_inliers + 1)
    np.testing.assert_array_equal(gated.T, plain.T)  # below the gate: no ICP
    assert np.abs(icp.T - plain.T).max() > 1e-4
    assert np.linalg.norm(icp.T[:3, 3] - t) < np.linalg.norm(plain.T[:3, 3] - t)
    open_gate = register_pair(fa.keypoints, fb.keypoints, m, 0.05, icp=True, scan_a=fa, scan_b=fb,
                              icp_min_inliers=plain.n_inliers)
    np.testing.assert_allclose(open_gate.T, icp.T, atol=1e-6)  # Open3D sums in a thread-dependent order


def test_clique_hypothesis_rescues_a_short_ransac():
    from mdgd_pyg.frontend.matching import geometric_consistency

    kp_a, kp_b, m, T = _synthetic(n_in=25, n_out=975)  # 2.5 % inliers: 200 samples almost never hit 3
    c = geometric_consistency(kp_a, kp_b, m, voxel_size=0.005)
    for method in ("torch", "open3d"):
        plain = register_pair(kp_a, kp_b, m, 0.005, method=method, max_iterations=200)
        seeded = register_pair(kp_a, kp_b, m, 0.005, method=method, max_iterations=200, clique=c.clique)
        ang, te = _errors(seeded.T, T)
        assert seeded.ok and ang < 1 and te < 0.03 and seeded.n_inliers >= 24  # 5 m offset: te ~ ang * 5 m
        assert plain.n_inliers < seeded.n_inliers
