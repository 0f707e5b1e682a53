"""Ground-plane search of pairs without usable matches (mdgd_pyg.frontend.ground_search, docs/method.md §24)."""

import numpy as np
import pytest

from mdgd_pyg.config import PipelineConfig
from mdgd_pyg.frontend.descriptors import ScanFeatures
from mdgd_pyg.frontend.ground_search import fit_ground, ground_search
from mdgd_pyg.frontend.jobs import PairRegistration
from mdgd_pyg.frontend.matching import Matches
from mdgd_pyg.pipeline.stages import (
    GROUND_MIN_UNIQUENESS,
    GROUND_SEARCHED,
    RegisteredPairs,
    ground_search_bridges,
    pair_flag,
)

VOXEL = 0.1


def _rot(axis: int, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _box(rng, centre, size, n):
    """``n`` points on the surface of an axis-aligned box."""
    p = rng.uniform(-0.5, 0.5, size=(n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.sign(p[np.arange(n), axis]) * 0.5
    return np.asarray(centre) + p * np.asarray(size)


def _scans(world, sensors, rng):
    """Each sensor ``(position (3,), R (3, 3) scan -> world)`` sees the world points within 15 m that no box
    hides (no occlusion model: the scenes are sparse); returns features (sensor at the origin, Open3D normals
    toward it, 100 random matches between the two) and the scan -> world poses."""
    import open3d as o3d

    feats, P = [], []
    for c, R in sensors:
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R, c
        near = world[np.linalg.norm(world[:, :2] - c[:2], axis=1) < 15.0]
        pts = ((near - c) @ R).astype(np.float64)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(VOXEL)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=5 * VOXEL, max_nn=30))
        pc.orient_normals_towards_camera_location(np.zeros(3))
        x, nrm = np.asarray(pc.points, np.float32), np.asarray(pc.normals, np.float32)
        kp = x[::10].copy()
        feats.append(ScanFeatures(kp, np.zeros((len(kp), 1), np.float32), VOXEL, x, nrm, np.zeros(3)))
        P.append(pose)
    m = Matches(np.sort(rng.integers(0, len(feats[0]), 100)), rng.integers(0, len(feats[1]), 100),
                np.ones(100, np.float32))
    return feats, P, m


def _yard(rng):
    """Ground (20 x 20 m) and buildings, cars and a pole placed without symmetry."""
    ground = np.c_[rng.uniform(-10, 10, 40000), rng.uniform(-10, 10, 40000), rng.normal(0, 0.005, 40000)]
    things = [_box(rng, c, s, n) for c, s, n in (
        ([6.0, 4.0, 2.0], [3.0, 5.0, 4.0], 6000), ([-5.0, 6.5, 1.5], [6.0, 2.0, 3.0], 6000),
        ([-6.0, -4.0, 0.75], [4.2, 1.8, 1.5], 3000), ([2.0, -6.0, 0.75], [1.8, 4.2, 1.5], 3000),
        ([-1.0, 1.5, 2.0], [0.3, 0.3, 4.0], 800), ([7.5, -5.0, 1.0], [1.0, 1.0, 2.0], 1500))]
    return np.concatenate([ground, *things])


@pytest.fixture(scope="module")
def yard():
    rng = np.random.default_rng(3)
    world = _yard(rng)
    # two hand-held sensors 1.6 m up, 5 m apart, turned 140 degrees, tilted 12 and 7 degrees off level
    sensors = [(np.array([-2.0, -1.0, 1.6]), _rot(2, 20.0) @ _rot(0, 12.0)),
               (np.array([2.5, 1.0, 1.6]), _rot(2, 160.0) @ _rot(1, -7.0))]
    feats, P, m = _scans(world, sensors, rng)
    return feats, np.linalg.inv(P[0]) @ P[1], m, P


def _errors(T, T_gt):
    E = np.linalg.inv(T_gt) @ T
    return np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))), np.linalg.norm(E[:3, 3])


def test_fit_ground_finds_the_tilted_ground_under_the_sensor(yard):
    feats, _, _, P = yard
    for f, pose in zip(feats, P, strict=True):
        g = fit_ground(f.points, f.viewpoint, VOXEL)
        assert g is not None
        up = pose[:3, :3].T @ [0.0, 0.0, 1.0]  # the world's up in the scan frame
        assert np.degrees(np.arccos(np.clip(g.normal @ up, -1, 1))) < 1.0  # toward the sensor: up, not down
        assert g.height == pytest.approx(1.6, abs=0.05) and g.share > 0.3
        L = g.levelling()  # ground at z = 0, the sensor at its height
        assert np.allclose(L[:3, :3] @ g.normal, [0, 0, 1], atol=1e-9)
        assert L[2, 3] == pytest.approx(g.height)


def test_fit_ground_refuses_a_scan_without_one():
    rng = np.random.default_rng(0)
    blob = rng.normal(0, 1.0, size=(5000, 3))  # no plane holds 10 % of it
    assert fit_ground(blob, np.zeros(3), VOXEL) is None
    floor_above = np.c_[rng.uniform(-5, 5, (5000, 2)), np.full(5000, 2.0)]  # the viewpoint on the far side
    floor_above = np.concatenate([floor_above, rng.uniform(-5, 5, (500, 3)) + [0, 0, 8.0]])
    assert fit_ground(floor_above, np.zeros(3), VOXEL) is None  # the points mostly beyond the plane


def test_ground_search_recovers_a_turned_and_tilted_pair_without_matches(yard):
    feats, T_gt, m, _ = yard
    ga, gb = (fit_ground(f.points, f.viewpoint, VOXEL) for f in feats)
    c = ground_search(feats[0], feats[1], ga, gb, m, VOXEL)
    deg, dist = _errors(c.T, T_gt)
    assert deg < 0.5 and dist < 0.05
    assert c.uniqueness > 1.5 and c.overlap > 0.5
    assert c.free_space is not None and c.free_space < 0.05
    assert c.n_inliers <= 5  # random matches: the pose owes them nothing


def test_a_fourfold_symmetric_place_is_not_unique():
    rng = np.random.default_rng(4)
    ground = np.c_[rng.uniform(-10, 10, 40000), rng.uniform(-10, 10, 40000), np.zeros(40000)]
    pillars = [_box(rng, [x, y, 2.0], [0.8, 0.8, 4.0], 1500) for x in (-5.0, 5.0) for y in (-5.0, 5.0)]
    world = np.concatenate([ground, *pillars])
    sensors = [(np.array([0.0, 0.0, 1.6]), _rot(2, 0.0)), (np.array([0.0, 0.0, 1.6]), _rot(2, 30.0))]
    feats, _, m = _scans(world, sensors, rng)
    ga, gb = (fit_ground(f.points, f.viewpoint, VOXEL) for f in feats)
    c = ground_search(feats[0], feats[1], ga, gb, m, VOXEL)
    assert c.uniqueness < GROUND_MIN_UNIQUENESS  # four yaws fit alike


def _failed_pair(m):
    reg = PairRegistration(np.eye(4), 0.0, 1.0, 2, True, "", None, 0.4)
    return {(0, 1): m}, {(0, 1): reg}


def test_the_stage_joins_a_split_pair_only_with_the_free_space_test_on(yard):
    feats, T_gt, m, _ = yard
    matches, regs = _failed_pair(m)
    config = PipelineConfig(free_space=0.1)
    flags = {(0, 1): pair_flag(regs[(0, 1)], config, VOXEL)}
    assert flags[(0, 1)] == "too few inliers"
    done = RegisteredPairs(regs, flags)
    score = np.array([[0.0, 0.3], [0.3, 0.0]])
    out = ground_search_bridges(done, feats, matches, [(0, 1)], score, VOXEL, config)
    reg = out.registrations[(0, 1)]
    assert out.flags[(0, 1)] == "" and reg.reason == GROUND_SEARCHED and (0, 1) in out.bridges
    assert reg.n_inliers < config.min_inliers and _errors(reg.T, T_gt)[0] < 0.5
    assert out.used([(0, 1)]) == [(0, 1)]
    # free-space test off (objects in their own frame, or origins that are not viewpoints): nothing happens
    off = ground_search_bridges(done, feats, matches, [(0, 1)], score, VOXEL, PipelineConfig(free_space=0.0))
    assert off is done
    # a stage switched off leaves the pair out
    assert not PipelineConfig(ground_search=False).ground_search


def test_cuts_are_the_groups_and_the_weak_pairs_that_alone_hold_a_group_together():
    from mdgd_pyg.pipeline.stages import LINK_STRONG, _ground_cuts

    config = PipelineConfig()
    strong, weak = LINK_STRONG * config.min_inliers, config.min_inliers

    def reg(n):
        return PairRegistration(np.eye(4), 0.5, 0.1, n, True)

    # scans 0-1-2 | 3-4 joined by the weak pair 2-3; scan 5 alone; 0-1, 1-2 strong, 3-4 strong
    used = [(0, 1), (1, 2), (2, 3), (3, 4)]
    regs = {(0, 1): reg(strong), (1, 2): reg(strong), (2, 3): reg(weak), (3, 4): reg(strong)}
    cuts = {frozenset((tuple(np.flatnonzero(a)), tuple(np.flatnonzero(b)))) for a, b in _ground_cuts(6, used, regs,
                                                                                                      config)}
    assert cuts == {frozenset(((5,), (0, 1, 2, 3, 4))), frozenset(((3, 4), (0, 1, 2)))}
    # the same join by a strong pair is no cut; a second pair across it makes 2-3 no bridge
    regs[(2, 3)] = reg(strong)
    assert len(_ground_cuts(6, used, regs, config)) == 1
    regs[(2, 3)], regs[(1, 4)] = reg(weak), reg(weak)
    assert len(_ground_cuts(6, used + [(1, 4)], regs, config)) == 1
