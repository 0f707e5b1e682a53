"""Checking a synchronised solution against the scans (mdgd_pyg.graph.verify, docs/method.md §21)."""

import numpy as np
import pytest

from mdgd_pyg.geometry import se3_inverse
from mdgd_pyg.graph.verify import EDGE_DEG, edge_residuals, verify_solution


def _rel(P, i, j):
    return se3_inverse(P[i]) @ P[j]


def _turn(deg):
    a = np.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


def test_exact_pairs_hold_and_a_turned_pair_does_not():
    P = np.stack([np.eye(4)] * 3)
    P[1, :3, 3], P[2, :3, 3] = [1, 0, 0], [2, 0, 0]
    T = {(0, 1): _rel(P, 0, 1), (1, 2): _rel(P, 1, 2) @ _turn(2 * EDGE_DEG)}
    res = {r.pair: r for r in edge_residuals(P, T, 0.05)}
    assert res[(0, 1)].holds and res[(0, 1)].deg < 1e-6 and res[(0, 1)].dist < 1e-9
    assert not res[(1, 2)].holds and res[(1, 2)].deg == pytest.approx(2 * EDGE_DEG, abs=1e-6)


def test_a_scan_no_pair_agrees_with_is_split_off_and_named():
    P = np.stack([np.eye(4)] * 4)
    for k in range(4):
        P[k, :3, 3] = [k, 0, 0]
    T = {(0, 1): _rel(P, 0, 1), (1, 2): _rel(P, 1, 2), (0, 2): _rel(P, 0, 2),
         (2, 3): _rel(P, 2, 3) @ _turn(30), (1, 3): _rel(P, 1, 3) @ _turn(-40)}  # scan 3: both of its pairs disagree
    ver = verify_solution(P, T, dict.fromkeys(T, 50), 0.05)
    assert ver.unsupported == [3] and ver.drop == {(2, 3), (1, 3)}
    (note,) = ver.notes(["a", "b", "c", "d"])
    assert note.startswith("d: its registered pairs disagree with where the others put it") and "30.0 deg" in note
    T[(2, 3)] = _rel(P, 2, 3)  # one pair that agrees is support enough
    assert verify_solution(P, T, dict.fromkeys(T, 50), 0.05).unsupported == []


def _two_cores(weak):
    """Scans 0-1 and 2-3 bound by strong pairs; ``weak``: ``{pair: (inliers, turn in degrees)}`` between them."""
    P = np.stack([np.eye(4)] * 4)
    for k in range(4):
        P[k, :3, 3] = [k, 0, 0]
    T = {(0, 1): _rel(P, 0, 1), (2, 3): _rel(P, 2, 3)}
    inliers = {(0, 1): 300, (2, 3): 250}
    for p, (n, deg) in weak.items():
        T[p], inliers[p] = _rel(P, *p) @ _turn(deg), n
    return P, T, inliers


def test_a_join_that_follows_weaker_evidence_against_stronger_is_split():
    # sparse object views: the solution follows a 15-inlier pair while a 19-inlier one says it is 80 deg off
    P, T, inliers = _two_cores({(0, 2): (15, 0.0), (1, 3): (19, 80.0)})
    ver = verify_solution(P, T, inliers, 0.05, strong_inliers=30)
    (sp,) = ver.splits
    assert (sp.side_a, sp.side_b, sp.agree, sp.against) == ((0, 1), (2, 3), ((0, 2),), ((1, 3),))
    assert ver.drop == {(0, 2), (1, 3)} and ver.unsupported == []
    assert "contradict each other" in ver.notes(["a", "b", "c", "d"])[0]
    # the same followed the other way (the bunny with the learned ranking): 19 against 15 is no margin either
    P, T, inliers = _two_cores({(0, 2): (19, 0.0), (1, 3): (15, 80.0)})
    assert verify_solution(P, T, inliers, 0.05, strong_inliers=30).drop == {(0, 2), (1, 3)}
    # one weak pair the solution follows with twice the inliers of the one that disagrees: kept
    P, T, inliers = _two_cores({(0, 2): (25, 0.0), (1, 3): (12, 80.0)})
    assert not verify_solution(P, T, inliers, 0.05, strong_inliers=30).drop
    P, T, inliers = _two_cores({(0, 2): (15, 20.0), (1, 3): (15, -20.0)})  # averaged: neither holds
    assert verify_solution(P, T, inliers, 0.05, strong_inliers=30).drop == {(0, 2), (1, 3)}


@pytest.fixture(scope="module")
def room():
    from mdgd_pyg.synth import generate_scene
    from mdgd_pyg.synth.overlap import voxel_downsample

    scene = generate_scene("room", 1000, n_scans=6)
    v = 0.05
    return [voxel_downsample(np.asarray(s, np.float64), v) for s in scene.scans], scene.gt_poses, v


def _blocks(gt, shift):
    """Scans 0-2 and 3-5 as two blocks of strong pairs, joined by weak pairs that agree on ``shift`` of 3-5."""
    P = gt.copy()
    P[3:] = shift @ P[3:]
    strong = [(0, 1), (1, 2), (0, 2), (3, 4), (4, 5), (3, 5)]
    weak = [(2, 3), (1, 4)]
    T = {p: _rel(P, *p) for p in strong + weak}  # every pair agrees with the solution: no residual shows it
    inliers = {p: (200 if p in strong else 15) for p in T}
    return P, T, inliers


def test_a_block_joined_wrongly_by_weak_pairs_that_agree_is_cut_off(room):
    pts, gt, v = room
    shift = np.eye(4)
    shift[:3, 3] = [0.0, 0.0, -0.6]  # scans 3-5 pushed 0.6 m: their walls in the free space of scans 0-2
    P, T, inliers = _blocks(gt, gt[0] @ shift @ se3_inverse(gt[0]))
    vps = [np.zeros(3)] * 6
    ver = verify_solution(P, T, inliers, v, pts, vps, free_space=0.05, strong_inliers=30)
    assert all(r.holds for r in ver.residuals) and ver.unsupported == []
    assert ver.conflicts and set(ver.drop) == {(2, 3), (1, 4)}
    assert "left out" in ver.notes([f"s{k}" for k in range(6)])[0]
    assert not verify_solution(P, T, inliers, v, pts, vps, free_space=0.0).drop  # no free-space test: no evidence
    strong = {p: 200 for p in T}  # the same join made of strong pairs is named, not cut
    named = verify_solution(P, T, strong, v, pts, vps, free_space=0.05, strong_inliers=30)
    assert named.conflicts and not named.drop and "though strong pairs join them" in named.notes(
        [f"s{k}" for k in range(6)])[0]


def test_the_right_solution_has_no_conflict(room):
    pts, gt, v = room
    P, T, inliers = _blocks(gt, np.eye(4))
    ver = verify_solution(P, T, inliers, v, pts, [np.zeros(3)] * 6, free_space=0.05, strong_inliers=30)
    assert not ver.conflicts and not ver.drop and not ver.notes([f"s{k}" for k in range(6)])


def _keypoint_pairs(P, n_kp=200, seed=0):
    """Keypoints of each scan in its frame (one shared set of world points seen by all) and, for every pair, the
    mutual matches a chance alignment leaves: the true correspondences of 20 % of the points."""
    from mdgd_pyg.frontend.matching import Matches

    rng = np.random.default_rng(seed)
    world = rng.uniform(-2, 2, (n_kp, 3))
    kps = [(world - P[k][:3, 3]) @ P[k][:3, :3] for k in range(len(P))]  # scan frame: R^T (x - t)
    idx = np.arange(n_kp // 5)
    matches = {(i, j): Matches(idx, idx, np.zeros(len(idx), np.float32))
               for i in range(len(P)) for j in range(i + 1, len(P))}
    return kps, matches


def test_a_weak_bridge_no_other_pair_confirms_is_left_out_and_a_confirmed_one_stays():
    from mdgd_pyg.geometry import se3_inverse

    gt = np.stack([np.eye(4)] * 5)
    for k in range(5):
        gt[k, :3, 3] = [0.3 * k, 0, 0]
    kps, matches = _keypoint_pairs(gt)
    strong = [(0, 1), (1, 2), (0, 2)]
    # scans 3-4 hang on (2, 3), 12 inliers: placed right, every pair across has its true matches
    T = {p: se3_inverse(gt[p[0]]) @ gt[p[1]] for p in [*strong, (2, 3), (3, 4)]}
    inliers = {**dict.fromkeys(strong, 200), (2, 3): 12, (3, 4): 40}
    ok = verify_solution(gt, T, inliers, 0.05, keypoints=kps, matches=matches, min_inliers=10)
    assert not ok.bridges and not ok.drop
    # the same bridge turned by 180 degrees: scans 3-4 placed wrong together; no other pair across fits
    P = gt.copy()
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    P[3:] = P[2] @ flip @ se3_inverse(P[2]) @ P[3:]
    T = {p: se3_inverse(P[p[0]]) @ P[p[1]] for p in T}
    ver = verify_solution(P, T, inliers, 0.05, keypoints=kps, matches=matches, min_inliers=10)
    assert [b.bridge for b in ver.bridges] == [(2, 3)] and ver.drop == {(2, 3)}  # (3, 4) stays: their own group
    assert "alone joins" in ver.notes([f"s{k}" for k in range(5)])[0]
    # a single scan on a weak pair is not judged this way (its other pairs are often too weak to confirm it)
    P = gt.copy()
    P[4] = P[3] @ flip @ se3_inverse(P[3]) @ P[4]
    T = {p: se3_inverse(P[p[0]]) @ P[p[1]] for p in T}
    inliers[(3, 4)] = 12
    assert not verify_solution(P, T, inliers, 0.05, keypoints=kps, matches=matches, min_inliers=10).bridges


def test_a_weak_bridge_is_confirmed_by_geometry_where_the_free_space_test_is_on(room):
    """No other pair across a weak bridge has matches that fit it, but at the right solution other pairs across lie
    on each other with neither in the other's free space: the bridge stays. Turned wrong, or with the test off, or
    with the bridge's own pose failing the test, it is left out."""
    from mdgd_pyg.frontend.matching import Matches

    pts, gt, v = room
    rng = np.random.default_rng(1)
    kps = [rng.uniform(-2, 2, (100, 3)) for _ in range(6)]  # matches that fit no pose
    matches = {(i, j): Matches(np.arange(50), np.arange(50, 100), np.zeros(50, np.float32))
               for i in range(6) for j in range(i + 1, 6)}
    strong = [(0, 1), (1, 2), (0, 2), (3, 4), (4, 5), (3, 5)]
    inliers = {**dict.fromkeys(strong, 200), (2, 3): 12}
    vps = [np.zeros(3)] * 6
    measured = {(2, 3): 0.01}

    def check(P, free_space=0.05, seen=measured):
        T = {p: _rel(P, *p) for p in inliers}
        return verify_solution(P, T, inliers, v, pts, vps, free_space=free_space, strong_inliers=30,
                               measured=seen, keypoints=kps, matches=matches, min_inliers=10)

    ok = check(gt)
    assert not ok.bridges and not ok.drop
    assert check(gt, free_space=0.0).drop == {(2, 3)}  # no free-space test: matches alone decide
    assert check(gt, seen={(2, 3): 0.2}).drop == {(2, 3)}  # the bridge's own pose failed the test
    wrong = gt.copy()
    wrong[3:] = gt[2] @ _turn(180.0) @ se3_inverse(gt[2]) @ gt[3:]
    assert (2, 3) in check(wrong).drop


def _floor_scans(shared_structure: bool, seed: int = 0):
    """Six scans of one floor (z = 0, 6 m across, seen from 1.5 m above the centre), each with a block of points
    under the floor's centre (hidden from the viewpoint, so no free-space conflict): the same block in every scan
    (``shared_structure``) or a block of its own, 1 m from the others'."""
    rng = np.random.default_rng(seed)
    scans = []
    for k in range(6):
        floor = np.c_[rng.uniform(-3, 3, (3000, 2)), np.zeros(3000)]
        x0 = 0.0 if shared_structure else 1.0 * k - 2.5
        block = np.c_[rng.uniform(x0 - 0.3, x0 + 0.3, 600), rng.uniform(-0.3, 0.3, 600), rng.uniform(-1.0, -0.4, 600)]
        scans.append(np.vstack([floor, block]))
    return scans


@pytest.mark.parametrize("shared_structure", [True, False])
def test_a_weak_bridge_is_not_confirmed_by_overlap_on_a_plane_alone(shared_structure):
    """Pairs across a weak bridge that lie on each other only on a shared floor do not confirm it (a floor or the
    ground lies on itself under many wrong poses); the same pairs with shared structure off the floor do."""
    from mdgd_pyg.frontend.matching import Matches
    from mdgd_pyg.graph.verify import off_plane

    pts = _floor_scans(shared_structure)
    v = 0.05
    assert off_plane(pts[0], 2 * v).sum() == 600  # the block, and none of the floor
    P = np.stack([np.eye(4)] * 6)
    rng = np.random.default_rng(1)
    kps = [rng.uniform(-2, 2, (100, 3)) for _ in range(6)]  # matches that fit no pose
    matches = {(i, j): Matches(np.arange(50), np.arange(50, 100), np.zeros(50, np.float32))
               for i in range(6) for j in range(i + 1, 6)}
    strong = [(0, 1), (1, 2), (0, 2), (3, 4), (4, 5), (3, 5)]
    inliers = {**dict.fromkeys(strong, 200), (2, 3): 12}
    T = {p: _rel(P, *p) for p in inliers}
    vps = [np.array([0.0, 0.0, 1.5])] * 6
    out = verify_solution(P, T, inliers, v, pts, vps, free_space=0.05, strong_inliers=30, measured={(2, 3): 0.01},
                          keypoints=kps, matches=matches, min_inliers=10)
    assert ((2, 3) in out.drop) is (not shared_structure)


def test_overwhelming_conflicts_cut_a_join_with_strong_pairs():
    """Two look-alike rooms joined by strong pairs (docs/method.md §23.1): heavy conflicts between the two sides
    cut the join whatever its pairs, when there are enough of them and each side keeps 3 scans."""
    from mdgd_pyg.graph.verify import STRONG_CUT_CONFLICTS, _overwhelming_cut

    inside = [(0, 1), (1, 2), (2, 3), (0, 2), (4, 5), (5, 6), (6, 7), (4, 6)]
    across = [(1, 5), (3, 7)]  # strong, consistent: what look-alike rooms give
    inliers = {**dict.fromkeys(inside, 200), **dict.fromkeys(across, 40)}
    pairs = inside + across
    heavy = [(0.6, 0, 4), (0.4, 0, 6), (0.3, 2, 6)]  # connected through shared scans, as on the floor
    cut, n = _overwhelming_cut(8, pairs, inliers, heavy)
    assert cut == ((1, 5), (3, 7)) and n == 3
    assert _overwhelming_cut(8, pairs, inliers, heavy[: STRONG_CUT_CONFLICTS - 1]) == ((), 0)
    # the conflicts would only cut off one scan (a side of fewer than 3): named, not cut
    assert _overwhelming_cut(8, pairs, inliers, [(0.6, 0, 1), (0.5, 0, 2), (0.4, 0, 3)]) == ((), 0)
    # conflicts that do not split into two sides (a triangle) are not two places: named, not cut
    assert _overwhelming_cut(8, pairs, inliers, [(0.6, 0, 4), (0.5, 4, 6), (0.4, 0, 6)]) == ((), 0)
