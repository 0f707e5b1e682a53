"""Voxel size rule, FPFH features, user .npz features."""

from pathlib import Path

import numpy as np
import pytest

from mdgd_pyg.errors import FormatError, ScanReadError
from mdgd_pyg.frontend.descriptors import ScanFeatures, compute_features, default_voxel_size, load_features_npz

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
KITCHEN = DATA / "3dmatch_redkitchen_frag0-5" / "PointCloud"
BUNNY = DATA / "stanford_bunny" / "data"


def _box_surface(n: int, size: float, seed: int = 0) -> np.ndarray:
    """Points on the surface of an axis-aligned box (a closed surface, so FPFH has neighbours everywhere)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, size, (n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = rng.integers(0, 2, n) * size
    return p


def test_voxel_size_follows_the_rule_on_a_grid():
    h, n = 0.01, 101  # a flat 1 m x 1 m grid with 1 cm spacing
    g = np.stack(np.meshgrid(np.arange(n) * h, np.arange(n) * h, indexing="ij"), -1).reshape(-1, 2)
    pts = np.concatenate((g, np.zeros((len(g), 1))), 1)
    lo, hi = np.percentile(pts, [1, 99], axis=0)
    expected = max(np.sqrt(np.linalg.norm(hi - lo) / 100 * 5 * h), 2 * h)
    assert default_voxel_size(pts) == pytest.approx(expected, rel=1e-6)


def test_voxel_size_scales_with_the_data():
    pts = _box_surface(20000, 1.0)
    v = default_voxel_size(pts)
    assert default_voxel_size(pts * 0.05) == pytest.approx(0.05 * v, rel=1e-6)


def test_voxel_size_rejects_degenerate_input():
    with pytest.raises(ScanReadError):
        default_voxel_size(np.zeros((100, 3)))
    with pytest.raises(ScanReadError):
        default_voxel_size(np.ones((5, 3)))


@pytest.mark.skipif(not KITCHEN.is_dir() or not BUNNY.is_dir(), reason="shared data folder absent")
def test_voxel_size_on_real_rooms_and_objects():
    import open3d as o3d

    for k in (0, 5):
        pts = np.asarray(o3d.io.read_point_cloud(str(KITCHEN / f"cloud_bin_{k}.ply")).points)
        assert 0.025 <= default_voxel_size(pts) <= 0.05
    for name in ("bun000", "chin"):
        pts = np.asarray(o3d.io.read_point_cloud(str(BUNNY / f"{name}.ply")).points)
        assert 0.002 <= default_voxel_size(pts) <= 0.003


def test_compute_features_shapes_norms_and_seed():
    pts = _box_surface(30000, 1.0)
    f = compute_features(pts, voxel_size=0.03, max_keypoints=500, seed=3)
    assert isinstance(f, ScanFeatures)
    assert f.keypoints.shape == (500, 3) and f.keypoints.dtype == np.float32
    assert f.descriptors.shape == (500, 33) and f.descriptors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)
    assert f.voxel_size == 0.03 and f.points.shape == f.normals.shape and len(f.points) > 500
    # keypoints are down-sampled points
    assert np.isin(f.keypoints.view("f4,f4,f4"), f.points.view("f4,f4,f4")).all()
    again = compute_features(pts, voxel_size=0.03, max_keypoints=500, seed=3)
    np.testing.assert_array_equal(f.keypoints, again.keypoints)
    other = compute_features(pts, voxel_size=0.03, max_keypoints=500, seed=4)
    assert not np.array_equal(f.keypoints, other.keypoints)


def test_keypoint_fpfh_equals_the_whole_cloud_fpfh_and_skips_isolated_points():
    import open3d as o3d

    rng = np.random.default_rng(2)
    pts = np.concatenate((_box_surface(20000, 1.0), rng.uniform(10, 60, (40, 3))))  # 40 isolated far points
    f = compute_features(pts, voxel_size=0.04, max_keypoints=300, seed=1)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(0.04)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.08, max_nn=30))
    full = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=0.2, max_nn=100)).data).T
    down = np.asarray(pcd.points, dtype=np.float32)
    row = {tuple(p): k for k, p in enumerate(down)}
    idx = np.array([row[tuple(p)] for p in f.keypoints])
    ref = full[idx] / np.linalg.norm(full[idx], axis=1, keepdims=True)
    np.testing.assert_allclose(f.descriptors, ref, atol=1e-6)
    assert (f.keypoints < 5).all()  # no isolated point is a keypoint (its FPFH would be zero)
    everything = compute_features(pts, voxel_size=0.04, max_keypoints=10**6)
    assert len(everything) == int((np.linalg.norm(full, axis=1) > 0).sum())


def test_compute_features_keeps_all_points_below_the_cap_and_drops_nans():
    pts = _box_surface(5000, 1.0)
    pts[:10] = np.nan
    f = compute_features(pts, voxel_size=0.05, max_keypoints=100000)
    assert len(f) == len(f.points) and np.isfinite(f.keypoints).all()


def test_normals_face_the_viewpoint():
    pts = _box_surface(20000, 1.0)
    vp = np.array([3.0, 0.5, 0.5])
    f = compute_features(pts, voxel_size=0.05, viewpoint=vp)
    assert ((f.normals * (vp - f.points)).sum(1) >= -1e-6).all()


def test_load_features_npz_roundtrip_and_errors(tmp_path):
    kp = np.random.default_rng(0).normal(size=(50, 3))
    desc = np.random.default_rng(1).normal(size=(50, 32))
    np.savez(tmp_path / "ok.npz", keypoints=kp, descriptors=desc, voxel_size=0.1)
    f = load_features_npz(tmp_path / "ok.npz")
    np.testing.assert_allclose(f.keypoints, kp, rtol=1e-6)
    assert f.descriptors.shape == (50, 32) and f.voxel_size == pytest.approx(0.1) and f.points is None
    np.savez(tmp_path / "bad.npz", keypoints=kp)
    with pytest.raises(FormatError, match=r"bad\.npz.*'descriptors'"):
        load_features_npz(tmp_path / "bad.npz")
    np.savez(tmp_path / "short.npz", keypoints=kp, descriptors=desc[:10])
    with pytest.raises(FormatError, match="short.npz"):
        load_features_npz(tmp_path / "short.npz")
    with pytest.raises(FormatError, match="missing.npz"):
        load_features_npz(tmp_path / "missing.npz")
