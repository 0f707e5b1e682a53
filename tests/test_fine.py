"""The joint fine-registration stage (mdgd_pyg.fine) and the crispness metric."""

from __future__ import annotations

import numpy as np
import pytest

from mdgd_pyg.fine.clouds import fine_scales, voxel_centroids
from mdgd_pyg.fine.joint import JointSettings
from mdgd_pyg.fine.stage import fine_registration, gauge_roots
from mdgd_pyg.frontend.descriptors import point_spacing
from mdgd_pyg.geometry import so3_exp
from mdgd_pyg.metrics import crispness, relative_errors


def _perturb(poses: np.ndarray, deg: float, dist: float, seed: int, keep: int = 0) -> np.ndarray:
    """Left-multiply every pose but ``keep`` by a random rotation of ``deg`` and translation of ``dist``; then
    re-gauge so that ``keep`` is the identity."""
    rng = np.random.default_rng(seed)
    out = poses.copy()
    for k in range(len(poses)):
        if k == keep:
            continue
        axis = rng.normal(size=3)
        d = np.eye(4)
        d[:3, :3] = so3_exp(np.radians(deg) * axis / np.linalg.norm(axis))
        t = rng.normal(size=3)
        d[:3, 3] = dist * t / np.linalg.norm(t)
        out[k] = d @ poses[k]
    return np.linalg.inv(out[keep]) @ out


@pytest.fixture(scope="module")
def object_scene():
    from mdgd_pyg.synth import generate_scene

    s = generate_scene("object", 3, n_scans=6)
    gt = np.linalg.inv(s.gt_poses[0]) @ s.gt_poses  # scan 0 at the identity, as the synchroniser gauges
    return s, gt


def _run(scans, poses, voxel, **kw):
    n = len(scans)
    return fine_registration(scans, poses, voxel, np.zeros(n, dtype=np.int64), np.ones(n, dtype=bool),
                             [f"s{i}" for i in range(n)], **kw)


def test_fine_scales_halve_down_to_the_data_spacing():
    assert fine_scales(0.04, 0.005) == (0.04, 0.02, 0.01, 0.005)
    assert fine_scales(0.04, 0.008) == (0.04, 0.02, 0.01)  # 0.005 would be finer than the spacing
    assert fine_scales(0.04, 0.0055) == (0.04, 0.02, 0.01)  # ends within two spacings, not at the spacing
    assert fine_scales(0.04, 0.001, levels=3) == (0.04, 0.02, 0.01)
    assert fine_scales(0.01, 0.02) == (0.01,)
    pts = np.stack(np.meshgrid(np.arange(50), np.arange(50), [0]), -1).reshape(-1, 3) * 0.01
    assert point_spacing(pts) == pytest.approx(0.01)


def test_voxel_centroids_are_the_mean_of_each_occupied_cell():
    pts = np.random.default_rng(0).uniform(0, 1, (3000, 3))
    got = voxel_centroids(pts, 0.25)
    cells = np.floor((pts - pts.min(0)) / 0.25).astype(np.int64)
    want = np.array([pts[(cells == c).all(1)].mean(0) for c in np.unique(cells, axis=0)])
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_joint_refinement_recovers_perturbed_poses(object_scene):
    """From poses 1 degree / 2 voxels off, the stage lands within a small fraction of a voxel of the ground truth,
    and the merged cloud is as crisp as at the ground truth."""
    s, gt = object_scene
    v = s.voxel_size
    start = _perturb(gt, 1.0, 2 * v, seed=1)
    re0, te0 = relative_errors(start, gt)
    res = _run(s.scans, start, v, ground_truth=gt)
    re, te = relative_errors(res.poses, gt)
    assert np.median(re) < 0.1 * np.median(re0) and np.median(te) < 0.1 * np.median(te0)
    assert np.median(te) < 0.1 * v
    assert res.status[0] == "root" and all(st == "refined" for st in res.status[1:])
    np.testing.assert_allclose(res.poses[0], start[0], atol=1e-12)  # the gauge is held (to rounding: 4e-50 on AVX2)
    assert res.crispness_after["median"] < 0.5 * res.crispness_before["median"]
    assert res.crispness_after["median"] <= 1.1 * res.crispness_gt["median"]
    assert res.moved_deg[1:].min() > 0.3  # each perturbed scan moved back by about its 1 degree
    assert len(res.pairs) >= 5 and all(not p.after > p.before for p in res.pairs)  # nan: no overlap before
    assert [len(p) for p in res.points] == [len(r) for r in res.residual]


def test_inner_gauss_newton_steps_reach_the_same_accuracy(object_scene):
    """Several Gauss-Newton steps per association (``inner_steps``) reach the same accuracy as one, with more
    accepted steps in all (the extra steps are taken)."""
    from mdgd_pyg.fine.joint import JointSettings

    s, gt = object_scene
    v = s.voxel_size
    start = _perturb(gt, 1.0, 2 * v, seed=1)
    one = _run(s.scans, start, v)
    three = _run(s.scans, start, v, settings=JointSettings(inner_steps=3))
    re1, te1 = relative_errors(one.poses, gt)
    re3, te3 = relative_errors(three.poses, gt)
    assert np.median(te3) < 0.1 * v and np.median(te3) <= 1.2 * np.median(te1)
    assert np.median(re3) <= 1.2 * np.median(re1)
    assert three.iterations > one.iterations  # the extra inner steps were taken


def test_min_fraction_leaves_out_weak_pairs(object_scene):
    """A pair counts only with correspondences for ``min_fraction`` of the matched scan's sample: at 1.0 none
    does, and no scan moves."""
    from mdgd_pyg.fine.joint import JointSettings

    s, gt = object_scene
    start = _perturb(gt, 1.0, 2 * s.voxel_size, seed=1)
    res = _run(s.scans, start, s.voxel_size, settings=JointSettings(min_fraction=1.0))
    np.testing.assert_allclose(res.poses, start, atol=1e-12)
    assert res.iterations == 0 and all(st != "refined" for st in res.status)


def test_strongest_keeps_each_scans_best_pairs():
    from mdgd_pyg.fine.joint import _strongest

    pairs = [(0, 1), (0, 2), (0, 3), (1, 2)]
    # scan 0's best is (0, 2); scan 1's (0, 1); scan 2's (0, 2); scan 3's only pair (0, 3): (1, 2) is nobody's best
    assert _strongest(pairs, [5, 9, 1, 3], 1) == [True, True, True, False]
    assert _strongest(pairs, [5, 9, 1, 3], 0) == [True] * 4
    assert _strongest(pairs, [5, 9, 1, 3], 3) == [True] * 4


def test_max_partners_bounds_the_pairs(object_scene):
    """Every two of the 6 object views overlap (15 pairs); two partners each leave at most 12, and the
    refinement still recovers the poses."""
    s, gt = object_scene
    start = _perturb(gt, 1.0, 2 * s.voxel_size, seed=1)
    full = _run(s.scans, start, s.voxel_size)
    one = _run(s.scans, start, s.voxel_size, settings=JointSettings(max_partners=2))
    assert len(one.pairs) <= 12 < len(full.pairs)
    re, te = relative_errors(one.poses, gt)
    assert np.max(re) < 0.5 and np.max(te) < s.voxel_size, (re, te)


def test_ground_truth_stays_where_it_is(object_scene):
    """Started at the ground truth (noise-free poses), the stage moves no scan by more than its noise allows, and
    the merged cloud is no less crisp (the stage is undone when an independent sample says it is worse)."""
    s, gt = object_scene
    res = _run(s.scans, gt, s.voxel_size)
    re, te = relative_errors(res.poses, gt)
    assert np.max(te) < 0.15 * s.voxel_size and np.max(re) < 0.05
    assert res.crispness_after["median"] <= 1.01 * res.crispness_before["median"]


def test_a_scan_that_overlaps_nothing_keeps_its_pose(object_scene):
    s, gt = object_scene
    scans = [*s.scans[:3], s.scans[3]]
    far = gt[:4].copy()
    far[3, :3, 3] += 50 * s.voxel_size * 100  # placed (same group) but nowhere near the others
    res = _run(scans, far, s.voxel_size)
    assert res.status[3] == "kept: no overlap at the fine resolution"
    np.testing.assert_allclose(res.poses[3], far[3])
    assert any(n.startswith("s3: no overlap") for n in res.notes)


def test_a_plane_does_not_slide_or_spin():
    """Two scans of one noisy plane, the second 2 voxels off along the normal, a bit off in-plane and about the
    normal: the stage removes the normal offset and tilt, holds the in-plane translations and the spin, and says
    the scan is degenerate."""
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, (20000, 2))
    plane = np.c_[xy, rng.normal(0, 0.001, len(xy))]
    v = 0.02
    start = np.tile(np.eye(4), (2, 1, 1))
    start[1, :3, :3] = so3_exp(np.radians(np.array([0.3, 0.0, 2.0])))  # small tilt about x, 2 deg about z
    start[1, :3, 3] = [0.01, -0.015, 2 * v]
    res = _run([plane, plane[::-1].copy()], start, v)
    P = res.poses[1]
    assert abs(P[2, 3]) < 0.1 * v  # the normal offset is gone
    assert abs(P[2, 0]) < 1e-3 and abs(P[2, 1]) < 1e-3  # and the tilt
    np.testing.assert_allclose(P[:2, 3], start[1, :2, 3], atol=2e-3)  # in-plane translation held
    spin = np.degrees(np.arctan2(P[1, 0], P[0, 0]))
    assert spin == pytest.approx(2.0, abs=0.05)  # the rotation about the normal held
    assert "degenerate" in res.status[1]
    assert any("s1: degenerate geometry" in n for n in res.notes)


def test_a_step_that_raises_the_cost_is_rejected(object_scene, monkeypatch):
    """Levenberg-Marquardt refuses steps that do not lower the objective: with a solver that only proposes bad
    steps, no pose changes."""
    import mdgd_pyg.fine.joint as joint

    s, gt = object_scene
    start = _perturb(gt, 0.5, s.voxel_size, seed=2)
    monkeypatch.setattr(joint, "_solve", lambda H, g, free, lam: np.where(free[:, None], 0.05, 0.0) * np.ones_like(g))
    res = _run(s.scans, start, s.voxel_size)
    assert res.iterations == 0 and res.rejected > 0
    np.testing.assert_allclose(res.poses, start, atol=1e-12)


def test_anderson_acceleration_speeds_up_a_slow_fixed_point_iteration():
    """On ``x <- A x + b`` with a slow contraction (eigenvalues up to 0.95), the accelerated iteration reaches
    the fixed point to 1e-8 in under a fifth of the steps the plain one needs (hundreds)."""
    from mdgd_pyg.fine.joint import _Anderson

    rng = np.random.default_rng(0)
    Q = np.linalg.qr(rng.normal(size=(12, 12)))[0]
    A = Q @ np.diag(np.linspace(0.2, 0.95, 12)) @ Q.T
    b = rng.normal(size=12)
    star = np.linalg.solve(np.eye(12) - A, b)

    def steps(m: int) -> int:
        accel, x = _Anderson(m), np.zeros(12)
        for k in range(1, 1000):
            g = A @ x + b
            x = (accel.step(x, g) if m else None)
            x = g if x is None else x
            if np.linalg.norm(x - star) < 1e-8 * np.linalg.norm(star):
                return k
        return 1000

    plain, fast = steps(0), steps(5)
    assert plain > 300 and fast < plain / 5


def test_chart_coordinates_round_trip(object_scene):
    from mdgd_pyg.fine.joint import _chart, _unchart

    s, gt = object_scene
    start = _perturb(gt, 3.0, 0.1, seed=4)
    np.testing.assert_allclose(_unchart(_chart(start, gt), gt), start, atol=1e-12)
    np.testing.assert_allclose(_chart(gt, gt), 0.0, atol=1e-12)


def test_accelerated_refinement_matches_the_plain_one_and_survives_bad_extrapolations(object_scene, monkeypatch):
    """Anderson-accelerated levels (the default, 8 finest iterations) are as accurate as 12 plain iterations;
    an extrapolation that fits worse is taken back, so even one that overshoots every time (ten plain steps at
    once) does not spoil the result; the root stays exactly put."""
    import mdgd_pyg.fine.joint as joint

    s, gt = object_scene
    v = s.voxel_size
    start = _perturb(gt, 1.0, 2 * v, seed=1)
    plain = _run(s.scans, start, v, settings=JointSettings(anderson=0, iterations_fine=12))
    fast = _run(s.scans, start, v)
    re_p, te_p = relative_errors(plain.poses, gt)
    re_f, te_f = relative_errors(fast.poses, gt)
    assert np.median(te_f) <= 1.2 * np.median(te_p) and np.median(re_f) <= 1.2 * np.median(re_p)
    assert np.median(te_f) < 0.1 * v
    np.testing.assert_array_equal(fast.poses[0], plain.poses[0])  # held as exactly as without acceleration

    monkeypatch.setattr(joint._Anderson, "step", lambda self, x, g: x + 10.0 * (g - x))
    wild = _run(s.scans, start, v)
    re_w, te_w = relative_errors(wild.poses, gt)
    assert np.median(te_w) < 0.1 * v and np.median(te_w) <= 1.5 * np.median(te_p)
    assert np.median(re_w) <= 1.5 * np.median(re_p)


def test_groups_keep_their_own_gauge(object_scene):
    s, gt = object_scene
    group = np.array([0, 0, 0, 1, 1, 1])
    poses = gt.copy()
    poses[3:] = np.linalg.inv(gt[3]) @ gt[3:]  # the second group in its own frame (scan 3 at the identity)
    assert gauge_roots(poses, group, np.ones(6, dtype=bool)) == [0, 3]
    res = fine_registration(s.scans, _perturb(poses, 0.3, 0.5 * s.voxel_size, seed=3, keep=0), s.voxel_size, group,
                            np.ones(6, dtype=bool))
    assert all(p.i // 3 == p.j // 3 for p in res.pairs)  # never paired across groups


def test_crispness_measures_the_gap_between_two_copies_of_a_plane():
    rng = np.random.default_rng(0)
    p = np.c_[rng.uniform(0, 1, (4000, 2)), np.zeros(4000)]
    n = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    P = np.tile(np.eye(4), (2, 1, 1))
    P[1, 2, 3] = 0.01
    c = crispness([p, p], [n, n], P, max_distance=0.05)
    assert c.median == pytest.approx(0.01) and c.coverage == 1.0
    assert crispness([p, p], None, P, max_distance=0.05, max_queries=500).median == pytest.approx(0.01, rel=1e-3)
    assert np.isnan(crispness([p, p], [n, n], P, max_distance=0.005).median)  # 1 cm apart: not within 5 mm
    far = P.copy()
    far[1, 0, 3] = 5.0
    assert crispness([p, p], [n, n], far, max_distance=0.05).n_points == 0


def test_crispness_uses_the_measured_points_normal():
    """Each point is measured against its own tangent plane: scan 1's points, whose normals are right, see the 1 cm
    gap exactly even where scan 0's normals are tilted by 60 degrees (and scan 0's points do not)."""
    rng = np.random.default_rng(1)
    p = np.c_[rng.uniform(0, 1, (4000, 2)), np.zeros(4000)]
    up = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    tilted = np.tile([np.sin(np.pi / 3), 0.0, np.cos(np.pi / 3)], (len(p), 1))
    P = np.tile(np.eye(4), (2, 1, 1))
    P[1, 2, 3] = 0.01
    c = crispness([p, p], [tilted, up], P, max_distance=0.05)
    np.testing.assert_allclose(c.per_point[1], 0.01, rtol=1e-9)
    assert not np.allclose(c.per_point[0], 0.01, rtol=0.05)


def test_lazy_normals_take_the_given_neighbour_count():
    """On a noisy plane, 20-neighbour normals are closer to the plane's than 10-neighbour ones, and LazyNormals
    gives what local_normals gives for the same count."""
    from scipy.spatial import cKDTree

    from mdgd_pyg.metrics import LazyNormals, local_normals

    rng = np.random.default_rng(2)
    g = np.stack(np.meshgrid(np.arange(60), np.arange(60)), -1).reshape(-1, 2) * 0.01
    pts = np.c_[g, rng.normal(0, 0.002, len(g))]
    tree, idx = cKDTree(pts), np.arange(500, 3000, 7)
    err = {k: np.degrees(np.arccos(np.abs(LazyNormals(tree, pts, k)[idx][:, 2]))).mean() for k in (10, 20)}
    assert err[20] < 0.8 * err[10]
    np.testing.assert_allclose(LazyNormals(tree, pts, 20)[idx], local_normals(tree, pts, idx, 20))


def test_pipeline_modes(object_scene):
    """``fine="joint"`` (the default) records the stage and the crispness; ``"pairwise"`` and ``"off"`` do not run
    it. The joint stage lands the scans closer than no fine stage and about as close as the pairwise one (on this
    smooth object both reach the noise floor: 0.27 and 0.21 mm median pair translation error)."""
    from mdgd_pyg.pipeline import register_scans

    s, _ = object_scene
    kw = dict(voxel_size=s.voxel_size, max_keypoints=1500, progress=False, ground_truth=s.gt_poses,
              sync="hr-irls")
    joint = register_scans(list(s.scans), **kw)
    pair = register_scans(list(s.scans), fine="pairwise", **kw)
    off = register_scans(list(s.scans), fine="off", **kw)
    assert (joint.component == 0).all()  # one frame, so pair errors mean something
    assert joint.config.fine == "joint" and "fine" in joint.times and joint.fine is not None
    assert "refine" in pair.times and pair.fine is None and not pair.quality
    assert "fine" not in off.times and "refine" not in off.times
    assert set(joint.quality) == {"crispness", "crispness_gt"}
    te = {name: np.median(relative_errors(r.poses, s.gt_poses)[1]) for name, r in
          (("joint", joint), ("pairwise", pair), ("off", off))}
    assert te["joint"] < 0.5 * te["off"] and te["joint"] < 1.5 * te["pairwise"]
    assert joint.quality["crispness"]["median"] <= 1.1 * joint.quality["crispness_gt"]["median"]


def test_sparse_solve_equals_the_dense_one_on_the_free_nodes():
    from mdgd_pyg.fine.joint import _Hessian, _solve

    rng = np.random.default_rng(0)
    n = 5
    J = rng.normal(size=(n, 40, 6))
    diag = np.einsum("kmi,kmj->kij", J, J) + 0.1 * np.eye(6)
    off = {(0, 1): 0.05 * rng.normal(size=(6, 6)), (3, 1): 0.05 * rng.normal(size=(6, 6)),
           (2, 4): 0.05 * rng.normal(size=(6, 6))}
    g = rng.normal(size=(n, 6))
    free = np.array([True, True, False, True, True])  # node 2 held: its blocks leave the system
    dense = np.zeros((n, n, 6, 6))
    for k in range(n):
        dense[k, k] = diag[k]
    for (a, b), B in off.items():
        dense[a, b], dense[b, a] = B, B.T
    idx = np.flatnonzero(free)
    A = dense[np.ix_(idx, idx)].transpose(0, 2, 1, 3).reshape(6 * len(idx), -1)
    lam = 1e-3
    A = A + lam * np.diag(np.diag(A))
    want = np.zeros((n, 6))
    want[idx] = -np.linalg.solve(A, g[idx].ravel()).reshape(-1, 6)
    got = _solve(_Hessian(diag, off), g, free, lam)
    assert np.allclose(got, want, atol=1e-10) and (got[2] == 0).all()


def test_settings_are_frozen():
    with pytest.raises(AttributeError):
        JointSettings().samples = 3


def test_each_group_is_refined_at_its_own_resolution(object_scene):
    """Two groups, the second a copy of the object at twice the size: with ``resolutions``, each group gets the
    result it gets alone at its own voxel and spacing, and the merged result covers every scan."""
    from mdgd_pyg.fine.stage import refine_jointly

    s, gt = object_scene
    v = s.voxel_size
    spacing = float(np.median([point_spacing(p) for p in s.scans[:3]]))
    scans = [*s.scans[:3], *(2.0 * p for p in s.scans[3:6])]
    big = gt[3:6].copy()
    big[:, :3, 3] *= 2.0
    poses = np.concatenate((_perturb(gt[:3], 0.3, 0.5 * v, seed=1), _perturb(np.linalg.inv(big[0]) @ big, 0.3, v,
                                                                             seed=2)))
    group, placed = np.array([0, 0, 0, 1, 1, 1]), np.ones(6, dtype=bool)
    res, clouds = refine_jointly(scans, poses, v, group, placed, [f"s{i}" for i in range(6)],
                                 resolutions={0: (v, spacing), 1: (2 * v, 2 * spacing)})
    assert res.group_scales == {0: list(fine_scales(v, spacing)), 1: list(fine_scales(2 * v, 2 * spacing))}
    assert res.scales == fine_scales(v, spacing) and res.summary()["group_scales"]["1"] == res.group_scales[1]
    assert all(p.i // 3 == p.j // 3 for p in res.pairs) and {p.i // 3 for p in res.pairs} == {0, 1}
    assert [len(p) > 0 for p in clouds.points] == [True] * 3 + [False] * 3  # the main group's, for the crispness
    for members, voxel, sp in (([0, 1, 2], v, spacing), ([3, 4, 5], 2 * v, 2 * spacing)):
        alone, _ = refine_jointly([scans[i] for i in members], poses[members], voxel, np.zeros(3, dtype=np.int64),
                                  np.ones(3, dtype=bool), spacing=sp)
        np.testing.assert_allclose(res.poses[members], alone.poses, atol=1e-12)
        assert [res.status[i] for i in members] == alone.status
    re, _ = relative_errors(res.poses[3:], big)
    assert np.all(re < 0.1), re  # refined from 0.3 deg


def test_groups_on_an_executor_give_the_same_result(object_scene):
    """Three groups: the main one here, the other two as jobs on a process pool, as the serial run."""
    from concurrent.futures import ProcessPoolExecutor

    from mdgd_pyg.fine.stage import refine_jointly

    s, gt = object_scene
    v = s.voxel_size
    sp = float(np.median([point_spacing(p) for p in s.scans[:3]]))
    group = np.array([0, 0, 1, 1, 2, 2])
    poses = gt.copy()
    for g in (1, 2):
        poses[2 * g:2 * g + 2] = np.linalg.inv(gt[2 * g]) @ gt[2 * g:2 * g + 2]
    poses = _perturb(poses, 0.3, 0.5 * v, seed=5)
    for g in (1, 2):  # each group's first scan back at the identity: its gauge
        poses[2 * g + 1] = np.linalg.inv(poses[2 * g]) @ poses[2 * g + 1]
        poses[2 * g] = np.eye(4)
    kw = dict(resolutions={g: (v, sp) for g in range(3)}, threads=1)
    serial, clouds = refine_jointly(s.scans, poses, v, group, np.ones(6, dtype=bool), **kw)
    with ProcessPoolExecutor(2) as pool:
        pooled, pooled_clouds = refine_jointly(s.scans, poses, v, group, np.ones(6, dtype=bool), executor=pool, **kw)
    np.testing.assert_array_equal(pooled.poses, serial.poses)
    assert pooled.status == serial.status and pooled.pairs == serial.pairs and pooled.iterations == serial.iterations
    assert [len(p) for p in pooled_clouds.points] == [len(p) for p in clouds.points]
    assert sorted(pooled_clouds.cache) == sorted(clouds.cache) == [0, 1]  # the main group's trees, for the crispness
    moved = [k for k in range(6) if np.abs(serial.poses[k] - poses[k]).max() > 1e-9]
    assert moved == [1, 3, 5], moved  # each group's held scan stays


def test_a_scan_outside_the_groups_is_left_alone(object_scene):
    from mdgd_pyg.fine.stage import refine_jointly

    s, gt = object_scene
    poses = _perturb(gt, 0.3, 0.5 * s.voxel_size, seed=4)
    group, placed = np.array([0, 0, 0, 1, 1, 2]), np.array([True] * 5 + [False])
    sp = float(np.median([point_spacing(p) for p in s.scans[:3]]))
    res, clouds = refine_jointly(s.scans, poses, s.voxel_size, group, placed,
                                 resolutions={0: (s.voxel_size, sp), 1: (s.voxel_size, sp)})
    assert res.status[5] == "not placed" and len(clouds.points[5]) == 0
    np.testing.assert_array_equal(res.poses[5], poses[5])


def _world_frame_normal_equations(corrs, P: np.ndarray, n: int, c: float):
    """The reference for ``joint._normal_equations``: each pair's residuals ``(R_a n) . (P_b q - P_a p)`` and their
    Jacobians in left (world) perturbations, summed one pair at a time (docs/method.md §15.2)."""
    from mdgd_pyg.fine.joint import _rho, _weight

    Hd, off, g, cost, resid = np.zeros((n, 6, 6)), {}, np.zeros((n, 6)), 0.0, []
    for cr in corrs:
        a, b = cr.a, cr.b
        xa, xb = cr.p @ P[a, :3, :3].T + P[a, :3, 3], cr.q @ P[b, :3, :3].T + P[b, :3, 3]
        nw = cr.n @ P[a, :3, :3].T
        r = np.einsum("ij,ij->i", nw, xb - xa)
        resid.append(r)
        w = _weight(r, c)
        cost += float(_rho(r, c).sum())
        Ja = np.concatenate((np.cross(nw, xb - xa) - np.cross(xa, nw), -nw), 1)  # d r / d xi_a
        Jb = np.concatenate((np.cross(xb, nw), nw), 1)  # d r / d xi_b
        Hd[a] += Ja.T @ (Ja * w[:, None])
        Hd[b] += Jb.T @ (Jb * w[:, None])
        if (b, a) in off:
            off[(b, a)] += Jb.T @ (Ja * w[:, None])
        else:
            off[(a, b)] = off.get((a, b), 0.0) + Ja.T @ (Jb * w[:, None])
        g[a] += (Ja * w[:, None]).T @ r
        g[b] += (Jb * w[:, None]).T @ r
    return Hd, off, g, cost, np.concatenate(resid)


def test_stacked_normal_equations_equal_the_per_pair_world_frame_ones():
    """The stacked, scan-frame linearisation (one set of arrays, blocks mapped to world perturbations) gives the
    same Gauss-Newton system, cost and residuals as summing each pair's world-frame Jacobians."""
    import mdgd_pyg.fine.joint as joint

    rng = np.random.default_rng(0)
    n = 5
    P = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        P[k, :3, :3] = so3_exp(rng.normal(size=3))
        P[k, :3, 3] = 2 * rng.normal(size=3)
    corrs = []
    for a, b in [(0, 1), (1, 0), (1, 3), (3, 1), (2, 4), (0, 4), (4, 0)]:
        m = int(rng.integers(5, 40))
        nrm = rng.normal(size=(m, 3))
        corrs.append(joint._Corr(a, b, rng.normal(size=(m, 3)), nrm / np.linalg.norm(nrm, axis=1, keepdims=True),
                                 rng.normal(size=(m, 3))))
    stack = joint._Stack(corrs)
    H, g, cost = joint._normal_equations(stack, P, n, 0.7)
    diag0, off0, g0, cost0, resid0 = _world_frame_normal_equations(corrs, P, n, 0.7)
    assert cost == pytest.approx(cost0, rel=1e-12)
    np.testing.assert_allclose(H.diag, diag0, rtol=1e-10, atol=1e-10 * np.abs(diag0).max())
    np.testing.assert_allclose(g, g0, rtol=1e-10, atol=1e-10 * np.abs(g0).max())
    assert sorted(H.off) == sorted(off0)
    for key in off0:
        np.testing.assert_allclose(H.off[key], off0[key], atol=1e-10 * np.abs(off0[key]).max())
    np.testing.assert_allclose(stack.residual(P), resid0, atol=1e-12)


def test_the_degenerate_test_measures_rotations_by_the_points_rms_lever_arm():
    """A street scan (ground 10 m across, two walls 8 m apart, a few points of a building 60 m away): its only
    unconstrained direction is the translation along the street. Rotations scaled by the RMS distance of its points
    find exactly that; scaled by half the bounding box's diagonal (the rule before), the far points make the tilts
    look unconstrained too."""
    from mdgd_pyg.fine.clouds import ScanPyramid
    from mdgd_pyg.fine.joint import _degenerate_prior, _lever_arm

    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-5, 5, (4000, 2)), np.zeros(4000)]
    walls = np.c_[rng.choice([-4.0, 4.0], 2000), rng.uniform(-5, 5, 2000), rng.uniform(0, 3, 2000)]
    far = np.c_[rng.uniform(55, 60, 50), rng.uniform(-5, 5, 50), rng.uniform(0, 10, 50)]
    normals = np.r_[np.tile([0.0, 0.0, 1.0], (len(ground), 1)), np.tile([1.0, 0.0, 0.0], (len(walls), 1))]
    surfaces = np.r_[ground, walls]
    J = np.c_[np.cross(surfaces, normals), normals]  # point-to-plane rows over xi = (omega, v)
    H = J.T @ J
    points = np.r_[surfaces, far]
    lo, hi = points.min(0), points.max(0)
    half_diagonal = float(np.linalg.norm(hi - lo) / 2)
    pyramid = ScanPyramid(points=(points.astype(np.float32),), normals=(None,), radius=half_diagonal)
    centre = points.mean(0)

    _, axes = _degenerate_prior(H, centre, _lever_arm(pyramid), 1e-2)
    assert [kind for kind, _ in axes] == ["translation along"]
    assert abs(axes[0][1][1]) > 0.99  # along the street (y)
    _, old_axes = _degenerate_prior(H, centre, pyramid.radius, 1e-2)
    assert sum(kind == "rotation about" for kind, _ in old_axes) >= 1
