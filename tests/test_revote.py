"""Translation re-vote of pairs the free-space test rejected (mdgd_pyg.frontend.revote, docs/method.md §23)."""

import numpy as np
import pytest

from mdgd_pyg.config import PipelineConfig
from mdgd_pyg.frontend.descriptors import ScanFeatures
from mdgd_pyg.frontend.jobs import PairRegistration
from mdgd_pyg.frontend.matching import Matches
from mdgd_pyg.frontend.revote import revote_translation, translation_peaks
from mdgd_pyg.frontend.visibility import free_space_violation
from mdgd_pyg.pipeline.stages import REVOTED, revote_conflicts

PERIOD = 4.0  # metres between the street's identical pillars


def _rot_z(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_peaks_rank_translations_by_their_matches():
    rng = np.random.default_rng(0)
    R = _rot_z(30.0)
    src = rng.uniform(-10, 10, size=(200, 3))
    t_many, t_few = np.array([4.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0])
    dst = src @ R.T + rng.uniform(-20, 20, size=(200, 3))  # outliers
    dst[:45] = src[:45] @ R.T + t_many + rng.normal(0, 0.02, (45, 3))
    dst[45:75] = src[45:75] @ R.T + t_few + rng.normal(0, 0.02, (30, 3))
    peaks = translation_peaks(src, dst, R, 0.2, 3)
    assert [v for v, _ in peaks[:2]] == [45, 30]
    assert np.allclose(peaks[0][1], t_many, atol=0.02) and np.allclose(peaks[1][1], t_few, atol=0.02)
    assert peaks[2][0] <= 3  # the rest are chance


def _box(rng, centre, size, n):
    """``n`` points on the surface of an axis-aligned box."""
    p = rng.uniform(-0.5, 0.5, size=(n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.sign(p[np.arange(n), axis]) * 0.5
    return centre + p * size


@pytest.fixture(scope="module")
def street():
    """A street: ground, a wall with a pillar every PERIOD metres, and a few unique objects (parked cars); two
    scans 2 m apart, each in its sensor frame with the sensor at its origin, and their matched keypoints: 30
    right matches, 45 of the pillars one period off (what repetition gives FPFH), 150 outliers."""
    rng = np.random.default_rng(1)
    ground = np.c_[rng.uniform(-16, 16, 6000), rng.uniform(-4, 6, 6000), np.zeros(6000)]
    wall = np.c_[rng.uniform(-16, 16, 4000), np.full(4000, 6.0), rng.uniform(0, 4, 4000)]
    pillars = np.concatenate([_box(rng, [x, 5.6, 2.0], [0.6, 0.8, 4.0], 300) for x in np.arange(-16, 17, PERIOD)])
    cars = np.concatenate([_box(rng, [x, y, 0.75], [4.0, 1.8, 1.5], 1500)
                           for x, y in ((-7.0, 3.5), (1.5, 3.0), (9.0, 3.8))])
    world = np.concatenate((ground, wall, pillars, cars))
    sensors = [np.array([0.0, 0.0, 1.8]), np.array([2.0, -0.5, 1.8])]
    P = []
    scans = []
    for c, yaw in zip(sensors, (0.0, 15.0), strict=True):
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = _rot_z(yaw), c  # scan -> world
        P.append(pose)
        near = world[np.linalg.norm(world[:, :2] - c[:2], axis=1) < 14.0]
        scans.append(((near - c) @ pose[:3, :3]).astype(np.float32))  # world -> scan: R^T (x - c)
    T_gt = np.linalg.inv(P[0]) @ P[1]  # maps scan 1 into scan 0
    feats = []
    for pts in scans:
        normals = np.tile([0.0, 0.0, 1.0], (len(pts), 1)).astype(np.float32)
        feats.append(ScanFeatures(pts[::5].copy(), np.zeros((len(pts[::5]), 1), np.float32), 0.1, pts, normals,
                                  np.zeros(3)))
    # matches: keypoint k of scan 1 <-> keypoint of scan 0 nearest to where a pose maps it
    from scipy.spatial import cKDTree

    kp0, kp1 = feats[0].keypoints.astype(np.float64), feats[1].keypoints.astype(np.float64)
    tree = cKDTree(kp0)
    slide = np.eye(4)
    slide[:3, 3] = (P[0][:3, :3].T @ [PERIOD, 0.0, 0.0])  # one period along the street, in scan 0's frame
    T_slid = slide @ T_gt
    pillar_b = np.flatnonzero(np.abs((kp1 @ T_gt[:3, :3].T + T_gt[:3, 3])[:, 1] - 5.6) < 0.5)
    others = np.setdiff1d(np.arange(len(kp1)), pillar_b)
    idx_b = np.concatenate((rng.choice(others, 30, replace=False), rng.choice(pillar_b, 45, replace=False),
                            rng.choice(len(kp1), 150, replace=False)))
    idx_a = np.concatenate((tree.query(kp1[idx_b[:30]] @ T_gt[:3, :3].T + T_gt[:3, 3])[1],
                            tree.query(kp1[idx_b[30:75]] @ T_slid[:3, :3].T + T_slid[:3, 3])[1],
                            rng.choice(len(kp0), 150)))
    order = np.argsort(idx_a, kind="stable")
    m = Matches(idx_a[order].astype(np.int64), idx_b[order].astype(np.int64), np.zeros(len(order), np.float32))
    return feats, m, T_gt, T_slid


def _err(T, T_gt):
    D = np.linalg.inv(T_gt) @ T
    return np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))), np.linalg.norm(D[:3, 3])


def test_the_slid_pose_violates_free_space_and_the_true_one_does_not(street):
    feats, _, T_gt, T_slid = street
    a, b = feats
    assert free_space_violation(a.points, a.viewpoint, b.points, b.viewpoint, T_gt, 0.1) < 0.02
    assert free_space_violation(a.points, a.viewpoint, b.points, b.viewpoint, T_slid, 0.1) > 0.1


def test_revote_finds_the_true_translation_at_the_slid_rotation(street):
    feats, m, T_gt, T_slid = street
    cands = revote_translation(feats[0], feats[1], m, T_slid, 0.1, icp=False)
    assert cands, "no candidate"
    for c in cands:  # the rejected pose's own peak is not offered again
        assert np.linalg.norm(c.T[:3, 3] - T_slid[:3, 3]) > 0.4
    best = max(cands, key=lambda c: c.n_inliers)
    rot, te = _err(best.T, T_gt)
    assert rot < 1.5 and te < 0.2, (rot, te)  # matched to the nearest keypoint: a few cm of noise
    assert best.n_inliers >= 20 and best.free_space is not None and best.free_space < 0.05


def _registration(T, n):
    return PairRegistration(T, n / 225, 0.5, n, True, "", None, 0.3)


def test_revote_conflicts_replaces_only_a_confirmed_candidate(street):
    feats, m, T_gt, T_slid = street
    config = PipelineConfig(free_space=0.05, icp=False, progress=False)
    regs = {(0, 1): _registration(T_slid, 45)}
    flags = {(0, 1): "free-space conflict"}
    new_regs, new_flags = revote_conflicts(feats, {(0, 1): m}, regs, flags, 0.1, config)
    assert flags == {(0, 1): "free-space conflict"} and regs[(0, 1)].T is T_slid  # inputs are not edited
    assert new_flags[(0, 1)] == ""
    r = new_regs[(0, 1)]
    assert r.reason == REVOTED and r.n_inliers >= 20
    rot, te = _err(r.T, T_gt)
    assert rot < 1.5 and te < 0.2, (rot, te)  # matched to the nearest keypoint: a few cm of noise
    # Without the true matches there is nothing to confirm: the pair stays rejected.
    keep = np.ones(len(m), bool)
    src = feats[1].keypoints[m.idx_b].astype(np.float64)
    dst = feats[0].keypoints[m.idx_a].astype(np.float64)
    keep &= np.linalg.norm(src @ T_gt[:3, :3].T + T_gt[:3, 3] - dst, axis=1) > 0.5
    m2 = Matches(m.idx_a[keep], m.idx_b[keep], m.dist[keep])
    _, flags2 = revote_conflicts(feats, {(0, 1): m2}, regs, flags, 0.1, config)
    assert flags2[(0, 1)] == "free-space conflict"
    # A pair with any other flag is left as it is.
    _, flags3 = revote_conflicts(feats, {(0, 1): m}, regs, {(0, 1): "too few inliers"}, 0.1, config)
    assert flags3[(0, 1)] == "too few inliers"


def test_a_re_voted_link_is_not_confirmed_by_the_test_that_chose_it():
    """The free-space test picks the re-voted pose among several candidates, so it cannot also be the second view
    that confirms a weak link between two groups (verify_links). On a generated floor of four look-alike rooms
    (100 scans) two cross-room pairs were re-voted and one joined two rooms until this rule (2026-12-24)."""
    from dataclasses import replace

    from mdgd_pyg.pipeline.stages import RegisteredPairs, verify_links

    strong = [(0, 1), (1, 2), (3, 4), (4, 5)]  # two groups of three
    regs = {p: PairRegistration(np.eye(4), 0.3, 0.3, 100, True, "", None, 0.01) for p in strong}
    regs[(2, 3)] = PairRegistration(np.eye(4), 0.05, 0.3, 15, True, "", None, 0.03)  # one weak, clean link
    flags = dict.fromkeys(regs, "")
    config = PipelineConfig(free_space=0.05)
    assert verify_links(6, RegisteredPairs(regs, flags), list(regs), config, 0.1).flags[(2, 3)] == ""
    regs[(2, 3)] = replace(regs[(2, 3)], reason=REVOTED)
    assert verify_links(6, RegisteredPairs(regs, flags), list(regs), config, 0.1).flags[(2, 3)] == "unverified link"
