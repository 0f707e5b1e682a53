"""Synthetic scenes: reproducibility, ground-truth poses on the mesh, SGHR overlap."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("open3d")

from mdgd_pyg.synth import (  # noqa: E402
    OBJECT_SENSOR,
    ROOM_SENSOR,
    demo_scene,
    generate_scene,
    make_object,
    make_room,
    overlap_matrix,
    voxel_downsample,
)
from mdgd_pyg.synth.scanner import look_at, raycaster  # noqa: E402


@pytest.fixture(scope="module")
def room():
    return demo_scene(0)


@pytest.fixture(scope="module")
def obj():
    return generate_scene("object", 0)


def _assert_same(a, b):
    assert a.name == b.name and a.n_scans == b.n_scans
    for x, y in zip(a.scans, b.scans, strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.gt_poses, b.gt_poses)
    np.testing.assert_array_equal(a.gt_overlap, b.gt_overlap)
    assert a.voxel_size == b.voxel_size


@pytest.mark.parametrize("kind", ["room", "object"])
def test_same_seed_same_scene(kind):
    _assert_same(generate_scene(kind, 7, n_scans=2), generate_scene(kind, 7, n_scans=2))


def test_different_seed_different_scene():
    a, b = generate_scene("object", 1, n_scans=2), generate_scene("object", 2, n_scans=2)
    assert not np.allclose(a.gt_poses, b.gt_poses)
    assert len(a.mesh.vertices) != len(b.mesh.vertices) or not np.allclose(a.mesh.vertices, b.mesh.vertices)


def test_meshes_reproducible_and_scaled():
    m1, m2 = make_room(np.random.default_rng(3)), make_room(np.random.default_rng(3))
    np.testing.assert_array_equal(np.asarray(m1.vertices), np.asarray(m2.vertices))
    ext = m1.get_axis_aligned_bounding_box().get_extent()
    assert 3.0 <= ext[0] <= 7.0 and 3.0 <= ext[1] <= 6.0 and 2.4 <= ext[2] <= 3.2
    o = make_object(np.random.default_rng(3), size=0.15)
    assert o.get_axis_aligned_bounding_box().get_extent().max() == pytest.approx(0.15)
    np.testing.assert_allclose(o.get_axis_aligned_bounding_box().get_center(), 0.0, atol=1e-9)


def test_look_at_axes():
    P = look_at([1.0, 2.0, 1.5], [1.0, 5.0, 1.5])
    np.testing.assert_allclose(P[:3, 2], [0, 1, 0], atol=1e-12)  # z forward
    np.testing.assert_allclose(P[:3, 1], [0, 0, -1], atol=1e-12)  # y down
    np.testing.assert_allclose(P[:3, 0], [1, 0, 0], atol=1e-12)  # x right
    top = look_at([0, 0, 1.0], [0, 0, 0])  # view parallel to up
    np.testing.assert_allclose(top[:3, :3].T @ top[:3, :3], np.eye(3), atol=1e-12)


@pytest.mark.parametrize("which", ["room", "obj"])
def test_gt_poses_are_rigid(which, request):
    s = request.getfixturevalue(which)
    P = s.gt_poses
    assert P.shape == (s.n_scans, 4, 4) and P.dtype == np.float64
    R = P[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_array_equal(P[:, 3], np.broadcast_to([0, 0, 0, 1.0], (s.n_scans, 4)))


@pytest.mark.parametrize("which,sensor", [("room", ROOM_SENSOR), ("obj", OBJECT_SENSOR)])
def test_scans_lie_on_the_mesh(which, sensor, request):
    """Scan -> world by the GT pose lands on the surface, within the depth noise (outliers aside)."""
    import open3d as o3d

    s = request.getfixturevalue(which)
    scene = raycaster(s.mesh)
    for X, P in zip(s.scans[:4], s.gt_poses[:4], strict=True):
        assert X.dtype == np.float32 and X.ndim == 2 and X.shape[1] == 3 and len(X) > 1000
        X = X[::3]  # a third of the points tells as much, faster
        W = X.astype(np.float64) @ P[:3, :3].T + P[:3, 3]
        dist = scene.compute_distance(o3d.core.Tensor(W.astype(np.float32))).numpy()
        depth = np.linalg.norm(X, axis=1)  # >= z: a conservative bound for the noise of fused frames
        sigma = sensor.sigma_1m * depth**2
        assert np.mean(dist <= 4 * sigma + 2e-4) > 0.99
        assert np.median(dist) < 1.5 * np.median(sigma) + 1e-4
        # Under a slightly wrong pose (3 deg, 10 sigma) the points leave the surface: the test can tell.
        c, s3 = np.cos(np.radians(3.0)), np.sin(np.radians(3.0))
        Rw = np.array([[c, -s3, 0.0], [s3, c, 0.0], [0.0, 0.0, 1.0]])
        Wb = (W - W.mean(0)) @ Rw.T + W.mean(0) + 10 * np.median(sigma)
        dist_bad = scene.compute_distance(o3d.core.Tensor(Wb.astype(np.float32))).numpy()
        assert np.median(dist_bad) > 5 * np.median(dist)


def test_object_scans_in_front_of_sensor(obj):
    for X in obj.scans:
        assert X[:, 2].min() > 0.5 * OBJECT_SENSOR.min_range


@pytest.mark.parametrize("which", ["room", "obj"])
def test_overlap_matrix_properties(which, request):
    s = request.getfixturevalue(which)
    O = s.gt_overlap
    assert O.shape == (s.n_scans, s.n_scans)
    np.testing.assert_array_equal(O, O.T)
    np.testing.assert_array_equal(np.diag(O), 0.0)
    assert O.min() >= 0.0 and O.max() <= 1.0
    o = O[np.triu_indices(s.n_scans, 1)]
    assert np.sum((o > 0.1) & (o < 0.8)) >= s.n_scans // 2  # a spread of partial overlaps
    assert o.max() > 0.4 and o.min() < 0.3
    assert s.overlap_radius == pytest.approx(3 * s.voxel_size)


@pytest.mark.parametrize("which", ["room", "obj"])
def test_voxel_size_gives_thousands_of_points(which, request):
    s = request.getfixturevalue(which)
    n = [len(voxel_downsample(x, s.voxel_size)) for x in s.scans]
    assert 3_000 <= np.median(n) <= 30_000


def test_overlap_matrix_analytic():
    """Two grids shifted by half their width overlap in 6 of 11 columns each; B is given in its own frame."""
    g = np.stack(np.meshgrid(np.linspace(0, 1, 11), np.linspace(0, 1, 11), [0.0]), -1).reshape(-1, 3)
    T = look_at([0.3, -0.2, 2.0], [0.0, 0.0, 0.0])  # B's scan -> world
    B_world = g + [0.5, 0, 0]
    B_scan = (B_world - T[:3, 3]) @ T[:3, :3]
    far = g + [5.0, 0, 0]
    O = overlap_matrix([g, B_scan, far], np.stack([np.eye(4), T, np.eye(4)]), voxel_size=0.0, radius=0.01)
    assert O[0, 1] == pytest.approx(132 / 242)
    assert O[0, 2] == 0.0 and O[1, 2] == 0.0
    # With the identity as B's pose the grids no longer meet.
    O2 = overlap_matrix([g, B_scan], np.stack([np.eye(4), np.eye(4)]), voxel_size=0.0, radius=0.01)
    assert O2[0, 1] < 0.05


def test_bad_arguments():
    with pytest.raises(ValueError, match="kind"):
        generate_scene("kitchen", 0)
    with pytest.raises(ValueError, match="at least 2"):
        generate_scene("object", 0, n_scans=1)


def _overlap_brute(world: list[np.ndarray], r: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    n = len(world)
    O = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            a = np.sum(cKDTree(world[j]).query(world[i], distance_upper_bound=r)[0] <= r)
            b = np.sum(cKDTree(world[i]).query(world[j], distance_upper_bound=r)[0] <= r)
            O[i, j] = O[j, i] = (a + b) / (len(world[i]) + len(world[j]))
    return O


@pytest.mark.parametrize("spread", [1.0, 2000.0])  # 2 km: too many cells, the grid filter switches off
def test_overlap_matrix_matches_brute_force(spread):
    rng = np.random.default_rng(0)
    base = rng.uniform(0, 1, (3000, 3)) * [1, 1, 0.05]
    world = [base + rng.normal(0, 0.01, base.shape) + [0.3 * k, 0, 0] for k in range(4)]
    world.append(base + [spread, 0, 0])
    poses = np.stack([look_at(rng.normal(size=3), rng.normal(size=3)) for _ in world])
    scans = [(w - P[:3, 3]) @ P[:3, :3] for w, P in zip(world, poses, strict=True)]
    O = overlap_matrix(scans, poses, voxel_size=0.0, radius=0.02)
    np.testing.assert_allclose(O, _overlap_brute(world, 0.02), atol=1e-12)
    assert 0.05 < O[0, 1] < 0.95


def test_overlap_matrix_exact_at_the_radius():
    """Neighbours just inside / just outside r along a cell diagonal, where a voxel shortcut would go wrong."""
    rng = np.random.default_rng(1)
    r = 0.01
    ijk = np.stack(np.meshgrid(*[np.arange(20)] * 3, indexing="ij"), -1).reshape(-1, 3)
    A = ijk * 4 * r + rng.uniform(-r, r, ijk.shape)
    u = np.ones(3) / np.sqrt(3.0)
    O = overlap_matrix([A, A + 1.02 * r * u, A + 0.98 * r * u], np.stack([np.eye(4)] * 3), 0.0, r)
    assert O[0, 1] == 0.0 and O[0, 2] == 1.0 and O[1, 2] == 1.0
