"""The turntable and handheld-sequence scenes and their RGB-D sensor model (mdgd_pyg.synth, small sizes)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from mdgd_pyg.synth import KINECT_SENSOR, STRUCTURED_LIGHT_SENSOR, generate_scene
from mdgd_pyg.synth.scanner import capture_rgbd, look_at, raycaster

QUIET = dict(flying_prob=0.0, outlier_frac=0.0, dropout_frac=0.0)


@pytest.fixture(scope="module")
def turntable():
    return generate_scene("turntable", 3, n_scans=12)


@pytest.fixture(scope="module")
def handheld():
    return generate_scene("handheld", 3, n_scans=10, frames_per_fragment=2, sweep_deg=360.0)


def _rigid(P: np.ndarray) -> None:
    R = P[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_array_equal(P[:, 3], np.broadcast_to([0, 0, 0, 1.0], (len(P), 4)))


@pytest.mark.parametrize("which,n", [("turntable", 12), ("handheld", 10)])
def test_counts_and_poses(which, n, request):
    s = request.getfixturevalue(which)
    assert s.kind == which and s.name == f"synth_{which}_3"
    assert s.n_scans == n and s.gt_poses.shape == (n, 4, 4) and s.gt_overlap.shape == (n, n)
    _rigid(s.gt_poses)
    assert all(x.dtype == np.float32 and x.ndim == 2 and x.shape[1] == 3 and len(x) > 1000 for x in s.scans)
    assert all(np.isfinite(x).all() for x in s.scans)


def test_default_counts():
    from mdgd_pyg.synth.generate import _DEFAULT_SCANS

    assert _DEFAULT_SCANS["turntable"] == (36, 36) and _DEFAULT_SCANS["handheld"][0] >= 40


def test_turntable_is_a_rig(turntable):
    """Views on one circle, 360 / N apart, at one elevation and distance, all looking at the same centre."""
    eye = turntable.gt_poses[:, :3, 3]
    fwd = turntable.gt_poses[:, :3, 2]
    centre = eye + fwd * np.linalg.norm(eye - eye.mean(0), axis=1, keepdims=True)  # approximately the target
    c = centre.mean(0)
    r = np.linalg.norm(eye - c, axis=1)
    np.testing.assert_allclose(r, r[0], rtol=1e-6)
    np.testing.assert_allclose(eye[:, 2], eye[0, 2], atol=1e-9)
    az = np.unwrap(np.arctan2(eye[:, 1] - c[1], eye[:, 0] - c[0]))
    np.testing.assert_allclose(np.diff(az), 2 * np.pi / 12, atol=1e-6)
    two = generate_scene("turntable", 3, n_scans=4, second_ring_deg=50.0)
    assert len(np.unique(two.gt_poses[:, 2, 3].round(9))) == 2


@pytest.mark.parametrize("which", ["turntable", "handheld"])
def test_consecutive_overlap_higher_than_distant(which, request):
    s = request.getfixturevalue(which)
    O, n = s.gt_overlap, s.n_scans
    near = np.array([O[i, i + 1] for i in range(n - 1)])
    far = np.array([O[i, (i + n // 2) % n] for i in range(n)])
    assert near.min() > 0.3 and np.median(near) > np.median(far) + 0.3


def test_noise_grows_with_depth():
    """On a frontal wall the spread of the depths is the model's sigma(z) (quantisation aside), larger far away."""
    import open3d as o3d

    wall = o3d.geometry.TriangleMesh.create_box(20.0, 20.0, 0.01)
    wall.translate((-10.0, -10.0, 0.0))
    scene = raycaster(wall)
    sensor = dataclasses.replace(KINECT_SENSOR, disparity_step=0.0, depth_unit=0.0, lateral=(0.0, 0.0), **QUIET)
    stds = []
    for z in (1.0, 2.5):
        P = look_at([0.0, 0.0, 0.01 + z], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
        pts = capture_rgbd(scene, sensor, P, np.random.default_rng(0))
        std = float(np.std(pts[:, 2] - z))
        assert std == pytest.approx(float(sensor.sigma_axial(z)), rel=0.15)
        stds.append(std)
    assert stds[1] > 2 * stds[0]
    # Kinect quantisation: the depths of a wall at 2.5 m take few distinct values, 1/8-pixel disparity steps.
    P = look_at([0.0, 0.0, 2.51], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    q = capture_rgbd(scene, dataclasses.replace(KINECT_SENSOR, **QUIET), P, np.random.default_rng(0))
    steps = np.diff(np.unique(q[:, 2].round(6)))
    assert np.median(steps) > 0.01  # 2.5^2 / (8 * 43.5) = 1.8 cm


def test_flying_pixels_at_depth_edges():
    """A box in front of a wall: mixed depths between the two appear only with flying pixels on."""
    import open3d as o3d

    wall = o3d.geometry.TriangleMesh.create_box(20.0, 20.0, 0.01)
    wall.translate((-10.0, -10.0, 0.0))
    box = o3d.geometry.TriangleMesh.create_box(0.6, 0.6, 0.6)
    box.translate((-0.3, -0.3, 0.01))
    scene = raycaster(wall + box)
    P = look_at([0.0, 0.0, 2.5], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    counts = []
    for prob in (0.0, 1.0):
        sensor = dataclasses.replace(KINECT_SENSOR, **{**QUIET, "flying_prob": prob})
        z = capture_rgbd(scene, sensor, P, np.random.default_rng(0))[:, 2]
        counts.append(int(np.sum((z > 1.95) & (z < 2.40))))  # box top at 1.89 m, wall at 2.49 m
    assert counts[0] == 0 and counts[1] > 20


def test_structured_light_is_finer_than_kinect():
    z = 0.5
    assert STRUCTURED_LIGHT_SENSOR.sigma_axial(z) < 0.25 * KINECT_SENSOR.sigma_axial(z)
    assert KINECT_SENSOR.sigma_axial(3.0, np.radians(70)) > KINECT_SENSOR.sigma_axial(3.0)  # grazing is noisier


def test_fragments_drift_inside():
    """With drift, a fragment fused from several frames departs from the surface more than without."""
    import open3d as o3d

    exact = dataclasses.replace(KINECT_SENSOR, axial=(0.0, 0.0, 0.0, 0.0), lateral=(0.0, 0.0), disparity_step=0.0,
                                depth_unit=0.0, **QUIET)
    kw = dict(n_scans=3, frames_per_fragment=4, sensor=exact)
    dists = []
    for drift in (0.0, 1.0):
        s = generate_scene("handheld", 5, drift_deg=drift, drift_m=0.01 * drift, **kw)
        scene = raycaster(s.mesh)
        X = s.scans[1].astype(np.float64)[::5]
        W = X @ s.gt_poses[1, :3, :3].T + s.gt_poses[1, :3, 3]
        dists.append(float(np.median(scene.compute_distance(o3d.core.Tensor(W.astype(np.float32))).numpy())))
    assert dists[0] < 1e-3 and dists[1] > 3 * dists[0]


@pytest.mark.parametrize("kind", ["turntable", "handheld"])
def test_seeded_determinism(kind):
    kw = dict(n_scans=3) if kind == "turntable" else dict(n_scans=3, frames_per_fragment=2)
    a, b, c = generate_scene(kind, 11, **kw), generate_scene(kind, 11, **kw), generate_scene(kind, 12, **kw)
    np.testing.assert_array_equal(a.gt_poses, b.gt_poses)
    for x, y in zip(a.scans, b.scans, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a.gt_poses, c.gt_poses)


def test_gt_icp_floor_recovers_exact_gt():
    """Noise-free copies of one cloud: ICP started at the GT stays there (the floor is ~0)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from gt_floor import gt_icp_floor, overlapping_pairs, pair_errors

    rng = np.random.default_rng(0)
    u, v = rng.uniform(-1, 1, (2, 4000))
    surf = np.stack([u, v, 0.2 * np.sin(3 * u) * np.cos(2 * v)], 1)  # a curved sheet, no sliding direction
    P = np.stack([np.eye(4), look_at([0.1, 0.2, 3.0], [0.0, 0.0, 0.0])])
    scans = [surf, (surf - P[1, :3, 3]) @ P[1, :3, :3]]  # scan 1 in its own frame
    pairs = overlapping_pairs(np.array([[0.0, 1.0], [1.0, 0.0]]), 0.5)
    f = gt_icp_floor(scans, P, pairs, voxel=0.03)
    assert f["re_deg"][0] < 0.05 and f["te"][0] < 1e-3 and f["fitness"][0] > 0.9
    re, te = pair_errors(P, P, pairs)
    assert re[0] == pytest.approx(0.0, abs=1e-4) and te[0] == pytest.approx(0.0, abs=1e-9)
