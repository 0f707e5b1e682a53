"""Round trips and properties of the rotation / rigid-motion helpers in :mod:`mdgd_pyg.geometry`."""

from __future__ import annotations

import itertools
import math
import zlib

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mdgd_pyg import geometry as G

SETTINGS = settings(max_examples=60, deadline=None)

finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)
vec3 = arrays(np.float64, 3, elements=finite)
quat = arrays(np.float64, 4, elements=st.floats(-1, 1)).filter(lambda q: np.linalg.norm(q) > 0.1)


def rot(q: np.ndarray) -> np.ndarray:
    return G.quaternion_to_matrix(q)


def assert_rotation(R: np.ndarray, atol: float = 1e-9) -> None:
    R = np.asarray(R)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=atol)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=atol)


def rodrigues_reference(omega: np.ndarray) -> np.ndarray:
    """Independent reference: exp of the skew matrix by a truncated power series (|omega| <= 4)."""
    K = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]])
    out, term = np.eye(3), np.eye(3)
    for k in range(1, 60):
        term = term @ K / k
        out = out + term
    return out


# --------------------------------------------------------------------------------------- 6D and quaternions
@SETTINGS
@given(quat)
def test_6d_round_trip(q):
    R = rot(q)
    d6 = G.matrix_to_rotation_6d(R)
    assert d6.shape == (6,)
    np.testing.assert_allclose(d6[:3], R[:, 0])  # first two *columns*
    np.testing.assert_allclose(d6[3:], R[:, 1])
    np.testing.assert_allclose(G.rotation_6d_to_matrix(d6), R, atol=1e-12)


def _well_conditioned(a: np.ndarray) -> bool:
    scale = max(1.0, np.linalg.norm(a[:3]) * np.linalg.norm(a[3:]))
    return np.linalg.norm(np.cross(a[:3], a[3:])) > 1e-2 * scale


@SETTINGS
@given(arrays(np.float64, 6, elements=finite).filter(_well_conditioned))
def test_6d_decode_is_rotation_and_keeps_first_column_direction(a):
    R = G.rotation_6d_to_matrix(a)
    assert_rotation(R)
    np.testing.assert_allclose(R[:, 0], a[:3] / np.linalg.norm(a[:3]), atol=1e-12)
    # The second column lies in the plane of a1, a2 on a2's side.
    assert R[:, 1] @ a[3:] > 0
    assert abs(np.cross(a[:3], a[3:]) @ R[:, 1]) < 1e-9 * np.linalg.norm(np.cross(a[:3], a[3:]))


@SETTINGS
@given(quat)
def test_quaternion_round_trip_canonical_sign(q):
    R = rot(q)
    assert_rotation(R)
    q2 = G.matrix_to_quaternion(R)
    assert q2[3] >= 0
    np.testing.assert_allclose(np.linalg.norm(q2), 1.0, atol=1e-12)
    qn = q / np.linalg.norm(q)
    # Same rotation, and the same quaternion up to sign.
    np.testing.assert_allclose(min(np.abs(q2 - qn).max(), np.abs(q2 + qn).max()), 0, atol=1e-9)
    np.testing.assert_allclose(rot(q2), R, atol=1e-12)


def test_quaternion_order_is_xyzw():
    # 90 degrees about z: q = (0, 0, sin 45, cos 45) must map x to y.
    q = np.array([0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
    np.testing.assert_allclose(rot(q) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    from scipy.spatial.transform import Rotation

    for q in np.random.default_rng(0).normal(size=(20, 4)):
        np.testing.assert_allclose(rot(q), Rotation.from_quat(q).as_matrix(), atol=1e-12)


def test_matrix_to_quaternion_near_180_degrees():
    for axis in np.random.default_rng(1).normal(size=(20, 3)):
        axis /= np.linalg.norm(axis)
        for eps in (0.0, 1e-9, 1e-5):
            R = G.so3_exp(axis * (math.pi - eps))
            q = G.matrix_to_quaternion(R)
            np.testing.assert_allclose(rot(q), R, atol=1e-10)


# ------------------------------------------------------------------------------------------ so(3) exp / log
@SETTINGS
@given(arrays(np.float64, 3, elements=st.floats(-1, 1)).filter(lambda a: np.linalg.norm(a) > 1e-3),
       st.floats(0, math.pi))
def test_so3_exp_matches_power_series_and_log_inverts(axis, theta):
    omega = axis / np.linalg.norm(axis) * theta
    R = G.so3_exp(omega)
    np.testing.assert_allclose(R, rodrigues_reference(omega), atol=1e-12)
    back = G.so3_log(R)
    if theta < math.pi - 1e-6:
        np.testing.assert_allclose(back, omega, atol=1e-8)
    else:  # at pi the axis sign is ambiguous; the rotation is not
        np.testing.assert_allclose(np.linalg.norm(back), theta, atol=1e-8)
    np.testing.assert_allclose(G.so3_exp(back), R, atol=1e-10)


@pytest.mark.parametrize("theta", [0.0, 1e-12, 1e-8, 1e-6, 1e-4, 1e-3, math.pi - 1e-3, math.pi - 1e-5,
                                   math.pi - 1e-9, math.pi])
def test_so3_exp_log_near_0_and_pi(theta):
    rng = np.random.default_rng(2)
    for axis in rng.normal(size=(10, 3)):
        omega = axis / np.linalg.norm(axis) * theta
        R = G.so3_exp(omega)
        assert_rotation(R, atol=1e-12)
        back = G.so3_log(R)
        assert np.linalg.norm(back) <= math.pi + 1e-12
        np.testing.assert_allclose(np.linalg.norm(back), theta, atol=1e-8)
        np.testing.assert_allclose(G.so3_exp(back), R, atol=1e-9)
        if theta < 3:
            np.testing.assert_allclose(back, omega, atol=1e-8 if theta < 1 else 1e-6)


def test_so3_exp_log_float32_and_batch_and_grad():
    omega = torch.nn.functional.normalize(torch.randn(5, 7, 3), dim=-1) * torch.rand(5, 7, 1) * 3
    R = G.so3_exp(omega)
    assert R.shape == (5, 7, 3, 3) and R.dtype == torch.float32
    torch.testing.assert_close(G.so3_log(R), omega, atol=1e-4, rtol=1e-4)
    w = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    G.so3_exp(w).sum().backward()
    assert torch.isfinite(w.grad).all()  # the series branch at 0 is differentiable


# ------------------------------------------------------------------------------------ distances, projection
@SETTINGS
@given(quat, arrays(np.float64, 3, elements=st.floats(-1, 1)).filter(lambda a: np.linalg.norm(a) > 1e-3),
       st.floats(0, math.pi))
def test_geodesic_angle(q, axis, theta):
    R1 = rot(q)
    R2 = R1 @ G.so3_exp(axis / np.linalg.norm(axis) * theta)
    np.testing.assert_allclose(G.geodesic_angle(R1, R2), theta, atol=1e-9)
    np.testing.assert_allclose(G.geodesic_angle(R2, R1), theta, atol=1e-9)  # symmetric
    # left-invariant
    np.testing.assert_allclose(G.geodesic_angle(rot(q[::-1]) @ R1, rot(q[::-1]) @ R2), theta, atol=1e-9)


def test_geodesic_angle_tiny_is_accurate():
    R = G.so3_exp(np.array([1e-9, 0, 0]))
    # arccos of the trace would give 0 or ~2e-8
    np.testing.assert_allclose(G.geodesic_angle(np.eye(3), R), 1e-9, rtol=1e-6)


def _row_swap_fix(M: np.ndarray) -> np.ndarray:
    """The reference code's reflection fix: swap two rows of the SVD product (docs/method.md §2.4)."""
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = R[[1, 0, 2]]
    return R


@SETTINGS
@given(arrays(np.float64, (3, 3), elements=finite).filter(lambda M: abs(np.linalg.det(M)) > 1e-3))
def test_project_to_so3_is_optimal(M):
    R = G.project_to_so3(M)
    assert_rotation(R, atol=1e-9)
    err = np.linalg.norm(R - M)
    # No rotation among the row-swap fix, a random cloud and small perturbations of R is closer to M.
    rng = np.random.default_rng(zlib.crc32(M.tobytes()))
    candidates = [_row_swap_fix(M)] + list(G.random_rotation(200).numpy())
    candidates += [R @ G.so3_exp(w) for w in rng.normal(scale=1e-3, size=(50, 3))]
    for C in candidates:
        assert err <= np.linalg.norm(C - M) + 1e-9


def test_project_to_so3_reflection_input():
    rng = np.random.default_rng(3)
    for _ in range(50):
        Q = G.random_rotation(1).numpy()[0]
        M = Q @ np.diag(rng.uniform(0.5, 2.0, 3)) @ np.diag([1, 1, -1]) @ G.random_rotation(1).numpy()[0]
        assert np.linalg.det(M) < 0
        R = G.project_to_so3(M)
        assert_rotation(R)
        assert np.linalg.norm(R - M) < np.linalg.norm(_row_swap_fix(M) - M) + 1e-12
    # A pure reflection: the nearest rotation flips the axis of the smallest singular value.
    M = np.diag([3.0, 2.0, -1.0])
    np.testing.assert_allclose(G.project_to_so3(M), np.eye(3), atol=1e-12)
    # A rotation is its own projection.
    R = G.random_rotation(4).numpy()
    np.testing.assert_allclose(G.project_to_so3(R), R, atol=1e-12)


# ------------------------------------------------------------------------------------------ Procrustes
def _random_motion(rng: np.random.Generator) -> np.ndarray:
    return G.make_se3(G.quaternion_to_matrix(rng.normal(size=4)), rng.normal(size=3))


@pytest.mark.parametrize("seed", range(5))
def test_weighted_procrustes_noise_free(seed):
    rng = np.random.default_rng(seed)
    T = _random_motion(rng)
    src = rng.normal(size=(30, 3))
    dst = G.se3_apply(T, src)
    np.testing.assert_allclose(G.weighted_procrustes(src, dst), T, atol=1e-10)
    np.testing.assert_allclose(G.weighted_procrustes(src, dst, rng.uniform(0.1, 2, 30)), T, atol=1e-10)


@pytest.mark.parametrize("seed", range(5))
def test_weighted_procrustes_zero_weight_outliers(seed):
    rng = np.random.default_rng(seed)
    T = _random_motion(rng)
    src = rng.normal(size=(40, 3))
    dst = G.se3_apply(T, src)
    out = rng.choice(40, 15, replace=False)
    dst[out] += rng.normal(scale=5, size=(15, 3))
    w = np.ones(40)
    assert np.abs(G.weighted_procrustes(src, dst, w) - T).max() > 1e-2  # the outliers do matter ...
    w[out] = 0
    np.testing.assert_allclose(G.weighted_procrustes(src, dst, w), T, atol=1e-10)  # ... unless weighted out


def test_weighted_procrustes_planar_points_and_batch():
    rng = np.random.default_rng(7)
    T = torch.as_tensor(np.stack([_random_motion(rng) for _ in range(4)]))
    src = torch.as_tensor(rng.normal(size=(4, 20, 3)))
    src[..., 2] = 0  # coplanar: H has rank 2, the reflection fix decides
    dst = G.se3_apply(T, src)
    torch.testing.assert_close(G.weighted_procrustes(src, dst), T, atol=1e-9, rtol=0)


# ------------------------------------------------------------------------------------------ SE(3)
@SETTINGS
@given(quat, vec3, quat, vec3, arrays(np.float64, (5, 3), elements=finite))
def test_se3_compose_inverse_apply(qa, ta, qb, tb, pts):
    A, B = G.make_se3(rot(qa), ta), G.make_se3(rot(qb), tb)
    np.testing.assert_allclose(A[:3, :3], rot(qa))
    np.testing.assert_allclose(A[:3, 3], ta)
    np.testing.assert_allclose(A[3], [0, 0, 0, 1])
    np.testing.assert_allclose(G.se3_inverse(A), np.linalg.inv(A), atol=1e-9)
    np.testing.assert_allclose(G.se3_compose(A, G.se3_inverse(A)), np.eye(4), atol=1e-9)
    # compose(A, B) applies B first
    np.testing.assert_allclose(G.se3_apply(G.se3_compose(A, B), pts), G.se3_apply(A, G.se3_apply(B, pts)),
                               atol=1e-9)
    np.testing.assert_allclose(G.se3_apply(A, pts), pts @ rot(qa).T + ta, atol=1e-9)


def test_relative_pose_maps_j_into_i():
    rng = np.random.default_rng(4)
    P_i, P_j = _random_motion(rng), _random_motion(rng)
    x_j = rng.normal(size=(10, 3))  # points in scan j's frame
    world = G.se3_apply(P_j, x_j)
    x_i = G.se3_apply(G.se3_inverse(P_i), world)  # the same points in scan i's frame
    T_ij = G.relative_pose(P_i, P_j)
    np.testing.assert_allclose(G.se3_apply(T_ij, x_j), x_i, atol=1e-10)
    np.testing.assert_allclose(T_ij, np.linalg.inv(P_i) @ P_j, atol=1e-10)


def test_numpy_in_numpy_out_and_torch_in_torch_out():
    rng = np.random.default_rng(5)
    R = G.quaternion_to_matrix(rng.normal(size=(2, 4)))
    calls = [
        (G.rotation_6d_to_matrix, (rng.normal(size=(2, 6)),)),
        (G.matrix_to_rotation_6d, (R,)),
        (G.quaternion_to_matrix, (rng.normal(size=(2, 4)),)),
        (G.matrix_to_quaternion, (R,)),
        (G.skew, (rng.normal(size=(2, 3)),)),
        (G.so3_exp, (rng.normal(size=(2, 3)),)),
        (G.so3_log, (R,)),
        (G.geodesic_angle, (R, R[::-1])),
        (G.project_to_so3, (rng.normal(size=(2, 3, 3)),)),
        (G.weighted_procrustes, (rng.normal(size=(2, 5, 3)), rng.normal(size=(2, 5, 3)))),
        (G.make_se3, (R, rng.normal(size=(2, 3)))),
        (G.se3_inverse, (G.make_se3(R, np.zeros((2, 3))),)),
        (G.se3_compose, (np.eye(4), np.eye(4))),
        (G.se3_apply, (np.eye(4), rng.normal(size=(5, 3)))),
        (G.relative_pose, (np.eye(4), np.eye(4))),
    ]
    for fn, args in calls:
        out = fn(*args)
        assert isinstance(out, np.ndarray) and out.dtype == np.float64, fn.__name__
        out32 = fn(*[np.asarray(a, dtype=np.float32) for a in args])
        assert isinstance(out32, np.ndarray) and out32.dtype == np.float32, fn.__name__
        tout = fn(*[torch.as_tensor(np.ascontiguousarray(a)) for a in args])
        assert isinstance(tout, torch.Tensor), fn.__name__
        np.testing.assert_allclose(tout.numpy(), out, atol=1e-12)


def test_skew_is_cross_product():
    rng = np.random.default_rng(6)
    for v, w in itertools.islice(zip(rng.normal(size=(10, 3)), rng.normal(size=(10, 3)), strict=True), 10):
        np.testing.assert_allclose(G.skew(v) @ w, np.cross(v, w), atol=1e-12)


def test_random_rotation_is_uniform_enough():
    R = G.random_rotation(4000, generator=torch.Generator().manual_seed(0))
    assert_rotation(R.numpy(), atol=1e-9)
    # Haar measure: E[R] = 0 and the angle has density (1 - cos)/pi, mean pi/2 + 2/pi.
    assert R.mean(0).abs().max() < 0.05
    ang = G.geodesic_angle(torch.eye(3, dtype=R.dtype).expand_as(R), R)
    assert abs(ang.mean().item() - (math.pi / 2 + 2 / math.pi)) < 0.03


def test_column_bounds_and_finite_rows_equal_numpys_row_reductions():
    """The per-column helpers give exactly NumPy's ``min(0)``, ``max(0)`` and ``isfinite(.).all(1)``, dtype kept."""
    from mdgd_pyg.geometry import column_bounds, finite_rows

    rng = np.random.default_rng(0)
    pts = rng.normal(size=(5000, 3)).astype(np.float32)
    lo, hi = column_bounds(pts)
    assert lo.dtype == np.float32 and np.array_equal(lo, pts.min(0)) and np.array_equal(hi, pts.max(0))
    q = rng.integers(-50, 50, (300, 4))
    assert all(np.array_equal(a, b) for a, b in zip(column_bounds(q), (q.min(0), q.max(0)), strict=True))
    bad = pts.astype(np.float64)
    bad[[3, 70, 71]] = [[np.nan, 0, 0], [0, 0, np.inf], [-np.inf, np.nan, 1]]
    ok = finite_rows(bad)
    assert np.array_equal(ok, np.isfinite(bad).all(1)) and ok.sum() == len(bad) - 3


def test_quaternion_product_is_the_matrix_product_and_the_conjugate_its_transpose():
    A, B = G.random_rotation(6), G.random_rotation(6)
    qa, qb = G.matrix_to_quaternion(A), G.matrix_to_quaternion(B)
    assert torch.allclose(G.quaternion_to_matrix(G.quaternion_multiply(qa, qb)), A @ B, atol=1e-12)
    assert torch.allclose(G.quaternion_to_matrix(G.quaternion_conjugate(qa)), A.transpose(1, 2), atol=1e-12)
