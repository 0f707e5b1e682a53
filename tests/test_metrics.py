"""Metrics on synthetic scenes: recall against the true point RMSE, relative / absolute errors, eCDF."""

import math

import numpy as np
import pytest
import torch

from mdgd_pyg.errors import FormatError
from mdgd_pyg.geometry import make_se3, quaternion_to_matrix, relative_pose, se3_apply, so3_exp
from mdgd_pyg.io.logs import PairLog
from mdgd_pyg.metrics import (
    RecallResult,
    absolute_errors,
    align_gauge,
    ecdf_summary,
    registration_recall,
    relative_errors,
    scene_mean_recall,
)


def _random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    R = quaternion_to_matrix(rng.normal(size=(n, 4)))
    return make_se3(R, rng.uniform(-3, 3, size=(n, 3)))


def _info_from_points(pts: np.ndarray) -> np.ndarray:
    """The gt.info construction: sum of J^T J with J = [I, -2 [p]_x] (displacement dt + 2 q x p)."""
    I6 = np.zeros((6, 6))
    for p in pts:
        px = np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]])
        J = np.hstack((np.eye(3), -2 * px))
        I6 += J.T @ J
    return I6


@pytest.fixture(scope="module")
def scene():
    """8 scans, each with 200 points 1-3 m in front of its camera (a depth fragment); all pairs logged."""
    n = 8
    rng = np.random.default_rng(1)
    P = _random_poses(n)
    pts = [np.column_stack((rng.uniform(-1, 1, (200, 2)), rng.uniform(1, 3, 200))) for _ in range(n)]
    log, info = PairLog(num_fragments=n), PairLog(num_fragments=n)
    for i in range(n):
        for j in range(i + 1, n):
            log.matrices[(i, j)] = relative_pose(P[i], P[j])
            info.matrices[(i, j)] = _info_from_points(pts[j])  # dT acts on points of scan j
    return P, pts, log, info


def _true_rmse2(P_pred, P_gt, pts, i, j):
    """Mean squared displacement of scan j's points under dT = T_gt^{-1} T_pred (the proxy's target)."""
    dT = np.linalg.inv(relative_pose(P_gt[i], P_gt[j])) @ relative_pose(P_pred[i], P_pred[j])
    return float(np.mean(np.sum((se3_apply(dT, pts[j]) - pts[j]) ** 2, axis=1)))


def test_gt_scores_one_and_counts_nonconsecutive(scene):
    P, _, log, info = scene
    r = registration_recall(P, log, info)
    n_nc = sum(j - i > 1 for i, j in log.matrices)
    assert r.n_pairs == n_nc == 21
    assert r.recall == 1.0 and r.n_success == n_nc and r.success.all()
    assert np.all(np.abs(r.pairs[:, 1] - r.pairs[:, 0]) > 1)
    assert r.rmse2.max() < 1e-20 and r.re_mean < 1e-5 and r.te_mean < 1e-10
    assert registration_recall(P, log, info, min_gap=1).n_pairs == 28
    # torch input gives the same answer
    assert registration_recall(torch.from_numpy(P), log, info).recall == 1.0


def test_rmse_proxy_matches_point_rmse(scene):
    """Small errors: p = e^T Sigma e / Sigma00 is the squared point RMSE (checks e's order, q's sign)."""
    P, pts, log, info = scene
    rng = np.random.default_rng(2)
    for k in range(1, 8):
        Pp = P.copy()
        delta = make_se3(so3_exp(rng.normal(size=3) * 0.01), rng.normal(size=3) * 0.02)
        Pp[k] = Pp[k] @ delta
        r = registration_recall(Pp, log, info, min_gap=1)
        for (i, j), p in zip(r.pairs, r.rmse2, strict=True):
            if k in (i, j):
                true = _true_rmse2(Pp, P, pts, i, j)
                assert p == pytest.approx(true, rel=0.03)
            else:
                assert p < 1e-20


def test_perturbed_fragment_fails_exactly_its_pairs(scene):
    P, pts, log, info = scene
    k = 3
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    Pp = P.copy()
    Pp[k] = Pp[k] @ make_se3(so3_exp(axis * math.radians(10)), np.zeros(3))  # 10 deg about the camera
    r = registration_recall(Pp, log, info)
    touched = np.any(r.pairs == k, axis=1)
    true = np.array([_true_rmse2(Pp, P, pts, i, j) for i, j in r.pairs])
    assert np.all(true[touched] > 0.2**2)  # points 1-3 m away: the 10 deg error is a real failure
    assert np.array_equal(r.success, ~touched)
    assert r.n_success == r.n_pairs - touched.sum() and r.n_pairs - r.n_success == 5
    np.testing.assert_allclose(r.re_deg[touched], 10.0, atol=1e-9)
    assert math.isnan(r.rre_mean) is False and r.rre_mean < 1e-5


def test_nonfinite_pose_and_degenerate_info_fail(scene):
    P, _, log, info = scene
    Pp = P.copy()
    Pp[5] = np.nan
    r = registration_recall(Pp, log, info)
    touched = np.any(r.pairs == 5, axis=1)
    assert np.array_equal(r.success, ~touched) and np.isinf(r.rmse2[touched]).all()
    assert np.isfinite(r.re_mean)
    zero = PairLog(dict(info.matrices), info.num_fragments)
    zero.matrices[(0, 2)] = np.zeros((6, 6))
    r = registration_recall(P, log, zero)
    assert r.n_success == r.n_pairs - 1 and np.isnan(r.rmse2[0])


def test_skip_first_quirk_and_errors(scene):
    P, _, log, info = scene
    first_nc = PairLog(
        {(0, 5): log.matrices[(0, 5)], (0, 1): log.matrices[(0, 1)], (2, 7): log.matrices[(2, 7)]}
    )
    assert registration_recall(P, first_nc, info).n_pairs == 2
    r = registration_recall(P, first_nc, info, skip_first=True)
    assert r.n_pairs == 1 and r.pairs.tolist() == [[2, 7]]
    first_c = PairLog({(0, 1): log.matrices[(0, 1)], (2, 7): log.matrices[(2, 7)]})
    assert registration_recall(P, first_c, info, skip_first=True).n_pairs == 1
    with pytest.raises(FormatError, match=r"\(2, 7\)"):
        registration_recall(P, first_nc, PairLog({(0, 5): info.matrices[(0, 5)]}))
    with pytest.raises(FormatError, match="node"):
        registration_recall(P[:4], first_nc, info)
    empty = registration_recall(P, PairLog({(0, 1): log.matrices[(0, 1)]}), info)
    assert empty.n_pairs == 0 and math.isnan(empty.recall)


def _rr(n_success: int, n_pairs: int) -> RecallResult:
    z = np.zeros(0)
    return RecallResult(n_success / n_pairs if n_pairs else math.nan, n_pairs, n_success, z, z, z, z, z,
                        0.0, 0.0, 0.0, 0.0)  # fmt: skip


def test_scene_mean_recall_is_not_pooled():
    res = {"a": _rr(1, 1), "b": _rr(0, 3), "empty": _rr(0, 0)}
    assert scene_mean_recall(res) == pytest.approx(0.5)  # pooled would be 0.25
    with pytest.raises(ValueError):
        scene_mean_recall({"empty": _rr(0, 0)})


def test_relative_errors():
    P = _random_poses(6, seed=3)
    re, te = relative_errors(P, P)
    assert re.shape == te.shape == (15,) and re.max() < 1e-5 and te.max() < 1e-12
    Pp = P.copy()
    Pp[2] = Pp[2] @ make_se3(so3_exp(np.array([0, 0, math.radians(7)])), np.array([0.0, 0.0, 0.0]))
    re, te = relative_errors(Pp, P, pairs=[(0, 2), (2, 5), (0, 1)])
    np.testing.assert_allclose(re, [7, 7, 0], atol=1e-9)
    Pp = P.copy()
    Pp[4, :3, 3] += [0.3, 0.4, 0]  # moves scan 4's centre by 0.5 m in the world
    re, te = relative_errors(Pp, P, pairs=np.array([[0, 4], [1, 2]]))
    np.testing.assert_allclose(te, [0.5, 0], atol=1e-12)
    Pp[1] = np.nan
    re, te = relative_errors(Pp, P)
    assert np.isnan(re).sum() == 5 and np.isnan(te).sum() == 5


def test_ecdf_summary_inclusive_and_strict():
    re = np.array([1.0, 3.0, 5.0, 20.0, 50.0, np.nan])
    te = np.array([0.01, 0.05, 0.2, 0.3, 1.0, np.nan])
    s = ecdf_summary(re, te)
    assert s["re@3"] == pytest.approx(2 / 6) and s["re@5"] == pytest.approx(3 / 6)
    assert s["re@10"] == pytest.approx(3 / 6) and s["re@45"] == pytest.approx(4 / 6)
    assert s["te@0.05"] == pytest.approx(2 / 6) and s["te@0.25"] == pytest.approx(3 / 6)
    assert s["te@0.75"] == pytest.approx(4 / 6)
    assert s["re_mean"] == pytest.approx(79 / 5) and s["re_median"] == 5.0 and s["te_median"] == 0.2
    strict = ecdf_summary(re, te, strict=True)
    assert strict["re@3"] == pytest.approx(1 / 6) and strict["te@0.05"] == pytest.approx(1 / 6)
    assert strict["re@10"] == s["re@10"]
    assert set(ecdf_summary(re, te, rot_thresholds=(2.5,), trans_thresholds=())) == {
        "re_mean", "re_median", "te_mean", "te_median", "re@2.5"}  # fmt: skip


@pytest.mark.parametrize("align", ["anchor", "lsq"])
def test_absolute_errors_gauge_invariant(align):
    gt = _random_poses(10, seed=4)
    rng = np.random.default_rng(5)
    noise = make_se3(so3_exp(rng.normal(size=(10, 3)) * 0.05), rng.normal(size=(10, 3)) * 0.1)
    pred = gt @ noise
    rot, trans = absolute_errors(pred, gt, align=align)
    G = make_se3(quaternion_to_matrix(np.array([0.3, -0.2, 0.9, 0.1])), np.array([5.0, -2.0, 1.0]))
    rot_g, trans_g = absolute_errors(G @ pred, gt, align=align)
    np.testing.assert_allclose(rot_g, rot, atol=1e-8)
    np.testing.assert_allclose(trans_g, trans, atol=1e-9)
    assert rot.max() > 0.5 and trans.max() > 0.05  # the noise is visible
    exact_r, exact_t = absolute_errors(G @ gt, gt, align=align)
    assert exact_r.max() < 1e-5 and exact_t.max() < 1e-9
    if align == "anchor":
        assert rot[0] < 1e-5 and trans[0] < 1e-9


def test_absolute_errors_lsq_is_the_least_squares_gauge():
    gt = _random_poses(12, seed=6)
    rng = np.random.default_rng(7)
    pred = make_se3(so3_exp(np.array([0.5, 1.0, -0.3])), np.array([1.0, 2.0, 3.0])) @ gt
    pred = pred @ make_se3(so3_exp(rng.normal(size=(12, 3)) * 0.1), rng.normal(size=(12, 3)) * 0.2)

    def cost(rot_deg, trans):  # chordal distance from the angle: |R_a - R_b|_F^2 = 8 sin^2(theta / 2)
        return np.sum(8 * np.sin(np.radians(rot_deg) / 2) ** 2) + np.sum(trans**2)

    G_best = align_gauge(pred, gt, align="lsq")
    best = cost(*absolute_errors(G_best @ pred, gt, align="none"))
    assert best == pytest.approx(cost(*absolute_errors(pred, gt, align="lsq")))
    assert best < cost(*absolute_errors(pred, gt, align="anchor"))
    for _ in range(10):  # nudging the gauge only makes it worse
        dG = make_se3(so3_exp(rng.normal(size=3) * 0.02), rng.normal(size=3) * 0.02)
        assert cost(*absolute_errors(dG @ G_best @ pred, gt, align="none")) > best
    Pn = pred.copy()
    Pn[3] = np.nan
    rot, trans = absolute_errors(Pn, gt, align="lsq")
    assert np.isnan(rot[3]) and np.isfinite(np.delete(rot, 3)).all()
    with pytest.raises(ValueError, match="align"):
        absolute_errors(pred, gt, align="umeyama")
    with pytest.raises(ValueError, match="anchor"):
        absolute_errors(Pn, gt, anchor=3)
