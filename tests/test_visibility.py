"""Free-space consistency of registered pairs (mdgd_pyg.frontend.visibility, docs/method.md §17)."""

import numpy as np
import pytest

from mdgd_pyg.frontend.visibility import free_space_violation


@pytest.fixture(scope="module")
def room():
    from mdgd_pyg.synth import generate_scene
    from mdgd_pyg.synth.overlap import voxel_downsample

    scene = generate_scene("room", 1000, n_scans=6)
    v = 0.05
    return [voxel_downsample(np.asarray(s, np.float64), v) for s in scene.scans], scene.gt_poses, v


def test_true_pose_agrees_and_a_pushed_scan_violates(room):
    pts, gt, v = room
    z = np.zeros(3)
    true = [free_space_violation(pts[i], z, pts[i + 1], z, np.linalg.inv(gt[i]) @ gt[i + 1], v) for i in range(5)]
    assert max(true) < 0.05, true
    # Scan i+1 pushed 0.6 m toward scan i's camera: its walls stand in the space scan i saw through.
    push = np.eye(4)
    push[:3, 3] = [0.0, 0.0, -0.6]  # the cameras look along +z
    wrong = [free_space_violation(pts[i], z, pts[i + 1], z, push @ np.linalg.inv(gt[i]) @ gt[i + 1], v)
             for i in range(5)]
    assert min(wrong) > 0.2, wrong


def test_no_common_directions_gives_zero():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(500, 3)) * 0.1 + [0, 0, 3]  # in front of a's sensor
    b = rng.normal(size=(500, 3)) * 0.1 + [0, 0, 3]
    T = np.eye(4)
    T[:3, 3] = [0, 0, -6]  # b's points behind a's sensor, a's behind b's: no shared direction cell
    assert free_space_violation(a, np.zeros(3), b, np.zeros(3), T, 0.05) == 0.0


def test_pair_flag_applies_the_threshold_only_when_on():
    from mdgd_pyg.config import PipelineConfig
    from mdgd_pyg.frontend.jobs import PairRegistration
    from mdgd_pyg.pipeline.stages import pair_flag

    reg = PairRegistration(np.eye(4), 0.5, 0.1, 100, True, free_space=0.2)
    assert pair_flag(reg, PipelineConfig(), 0.05) == ""
    assert pair_flag(reg, PipelineConfig(free_space=0.05), 0.05) == "free-space conflict"
    assert pair_flag(PairRegistration(np.eye(4), 0.5, 0.1, 100, True, free_space=0.01),
                     PipelineConfig(free_space=0.05), 0.05) == ""
    unmeasured = PairRegistration(np.eye(4), 0.5, 0.1, 100, True)
    assert pair_flag(unmeasured, PipelineConfig(free_space=0.05), 0.05) == ""
    with pytest.raises(ValueError, match="free_space"):
        PipelineConfig(free_space=1.5)


def test_features_keep_the_viewpoint_and_registrations_measure(room):
    from mdgd_pyg.frontend.descriptors import compute_features
    from mdgd_pyg.frontend.jobs import register_job
    from mdgd_pyg.frontend.matching import mutual_nn

    pts, gt, v = room
    fa = compute_features(pts[0], v, 2000, viewpoint=np.zeros(3))
    fb = compute_features(pts[1], v, 2000, viewpoint=np.zeros(3))
    np.testing.assert_array_equal(fa.viewpoint, np.zeros(3))
    reg = register_job(fa, fb, mutual_nn(fa.descriptors, fb.descriptors), v, seed=0)
    assert reg.ok and reg.free_space is not None and 0.0 <= reg.free_space < 0.05
    unoriented = compute_features(pts[1], v, 2000)
    assert unoriented.viewpoint is None
    assert register_job(fa, unoriented, mutual_nn(fa.descriptors, unoriented.descriptors), v, seed=0).free_space is None


def test_register_scans_refuses_free_space_without_viewpoints():
    from mdgd_pyg.pipeline import register_scans

    scans = [np.random.default_rng(k).normal(size=(200, 3)) for k in range(3)]
    with pytest.raises(ValueError, match="free_space needs"):
        register_scans(scans, viewpoints=None, free_space=0.05, progress=False)


def test_the_stage_measures_only_when_the_test_is_on(room):
    from mdgd_pyg.config import PipelineConfig
    from mdgd_pyg.frontend.descriptors import compute_features
    from mdgd_pyg.frontend.matching import mutual_nn
    from mdgd_pyg.frontend.stages import register_scene_pairs

    pts, _, v = room
    feats = [compute_features(pts[k], v, 2000, viewpoint=np.zeros(3)) for k in (0, 1)]
    matches = {(0, 1): mutual_nn(feats[0].descriptors, feats[1].descriptors)}
    off = register_scene_pairs(feats, matches, [(0, 1)], v, PipelineConfig(progress=False, free_space=0.0))
    on = register_scene_pairs(feats, matches, [(0, 1)], v, PipelineConfig(progress=False, free_space=0.05))
    auto = register_scene_pairs(feats, matches, [(0, 1)], v, PipelineConfig(progress=False))
    assert off[(0, 1)].free_space is None and on[(0, 1)].free_space is not None
    assert auto[(0, 1)].free_space == on[(0, 1)].free_space
    np.testing.assert_array_equal(off[(0, 1)].T, on[(0, 1)].T)


def _reg(n_inliers: int, violation: float | None):
    from mdgd_pyg.frontend.jobs import PairRegistration

    return PairRegistration(np.eye(4), 0.5, 0.1, n_inliers, True, free_space=violation)


def test_auto_free_space_turns_on_only_where_the_strong_pairs_agree_with_the_viewpoints():
    from mdgd_pyg.config import FREE_SPACE_FLOOR, FREE_SPACE_SPREAD, PipelineConfig
    from mdgd_pyg.pipeline.stages import FREE_SPACE_MIN_STRONG, calibrate_free_space

    config = PipelineConfig()
    laser = {(0, k): _reg(100, 0.01 + 0.002 * k) for k in range(1, 11)}  # strong pairs, median 0.021
    laser[(1, 2)] = _reg(12, 0.30)  # a weak wrong pair does not enter the calibration
    laser[(1, 3)] = _reg(40, 0.25)  # one wrong strong pair (a sparse LiDAR subset had one in 9) moves it little
    cal = calibrate_free_space(laser, config)
    median = float(np.median([0.01 + 0.002 * k for k in range(1, 11)] + [0.25]))
    assert cal.n_strong == 11 and cal.median == pytest.approx(median)
    assert cal.threshold == pytest.approx(max(FREE_SPACE_FLOOR, FREE_SPACE_SPREAD * median)) and "on at" in cal.note()
    obj = {(0, k): _reg(100, 0.05 * k) for k in range(1, 11)}  # an object's frame: right pairs violate a lot
    assert calibrate_free_space(obj, config).threshold == 0.0
    few = dict(list(laser.items())[: FREE_SPACE_MIN_STRONG - 1])
    assert calibrate_free_space(few, config).threshold == 0.0 and "too few" in calibrate_free_space(few, config).note()
    assert calibrate_free_space(obj, config.replace(free_space=0.2)).threshold == 0.2  # a number is kept


def test_a_weak_link_that_passes_the_free_space_test_joins_two_groups():
    from mdgd_pyg.config import PipelineConfig
    from mdgd_pyg.pipeline.stages import RegisteredPairs, verify_links

    strong = [(0, 1), (1, 2), (3, 4), (4, 5)]  # two groups of three
    regs = {p: _reg(100, 0.01) for p in strong}
    regs[(2, 3)] = _reg(15, 0.03)  # the one weak link between them, measured and clean
    flags = dict.fromkeys(regs, "")
    pairs = RegisteredPairs(regs, flags)
    on = verify_links(6, pairs, list(regs), PipelineConfig(free_space=0.05), 0.1)
    off = verify_links(6, pairs, list(regs), PipelineConfig(free_space=0.0), 0.1)
    assert on.flags[(2, 3)] == "" and off.flags[(2, 3)] == "unverified link"
    regs[(2, 3)] = _reg(15, 0.0)  # 0: too little shared view to judge, no evidence
    assert verify_links(6, RegisteredPairs(regs, flags), list(regs), PipelineConfig(free_space=0.05),
                        0.1).flags[(2, 3)] == "unverified link"


def test_of_two_disagreeing_links_the_free_space_test_passed_the_stronger_is_kept():
    """Two weak links between the same two groups that disagree, each passed by the free-space test (the LiDAR
    half in *.pcd order: the right one with 29 inliers, one turned by 180 degrees with 20): support ties, and the
    link with more inliers wins; verify_solution then judges it against the other pairs across."""
    from mdgd_pyg.config import PipelineConfig
    from mdgd_pyg.frontend.jobs import PairRegistration
    from mdgd_pyg.pipeline.stages import RegisteredPairs, verify_links

    strong = [(0, 1), (1, 2), (3, 4), (4, 5)]
    regs = {p: _reg(100, 0.01) for p in strong}
    turned = np.diag([-1.0, -1.0, 1.0, 1.0])
    regs[(0, 3)] = PairRegistration(turned, 0.5, 0.1, 20, True, free_space=0.02)  # listed first, weaker
    regs[(2, 5)] = _reg(29, 0.04)
    flags = dict.fromkeys(regs, "")
    out = verify_links(6, RegisteredPairs(regs, flags), list(regs), PipelineConfig(free_space=0.08), 0.1)
    assert out.flags[(2, 5)] == "" and out.flags[(0, 3)] == "unverified link"
