r"""Rotations and rigid motions: the one place where the library's conventions live.

Conventions (used everywhere in mdgd_pyg):

* **Rotation matrices act on column vectors**: ``x' = R @ x``. Point sets are stored as rows ``(N, 3)``, so
  applying a rotation to a point set is ``X @ R.T``.
* **Rigid motions** are ``(..., 4, 4)`` homogeneous matrices ``T = [[R, t], [0, 1]]``, ``x' = R x + t``.
* **Absolute pose** ``P_i`` maps scan *i* into the world (scan -> world, like Open3D's ``PoseGraph`` nodes).
* **Relative pose** ``T_ij = P_i^{-1} P_j`` maps points of scan *j* into the frame of scan *i*
  (``x_i = T_ij x_j``): the 3DMatch ``gt.log`` convention. See :func:`relative_pose`.
* **Quaternions** are ``(x, y, z, w)`` (scalar last, as SciPy and Open3D's ``PoseGraph`` JSON), unit norm; the
  canonical sign returned by :func:`matrix_to_quaternion` has ``w >= 0``.
* **6D rotation representation** (Zhou et al., CVPR 2019): the first two *columns* of ``R`` concatenated,
  ``d6 = [R[:, 0], R[:, 1]]`` of shape ``(..., 6)``; decoding is Gram-Schmidt (:func:`rotation_6d_to_matrix`).
* **Axis-angle / so(3)** vectors ``omega = theta * axis`` of shape ``(..., 3)``; ``R = exp([omega]_x)``.

Every function accepts torch tensors with arbitrary leading batch dimensions. NumPy arrays are accepted too and
NumPy arrays are returned for them (computed in float64 unless the input is float32).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import TypeVar

import numpy as np
import torch
from torch import Tensor

from mdgd_pyg.arrays import column_bounds, finite_rows, voxel_keys  # noqa: F401  (re-exported)

__all__ = [
    "rotation_6d_to_matrix",
    "matrix_to_rotation_6d",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "quaternion_multiply",
    "quaternion_conjugate",
    "skew",
    "so3_exp",
    "so3_log",
    "geodesic_angle",
    "project_to_so3",
    "weighted_procrustes",
    "make_se3",
    "se3_inverse",
    "se3_compose",
    "se3_apply",
    "relative_pose",
    "random_rotation",
    "voxel_keys",
    "column_bounds",
    "finite_rows",
]

F = TypeVar("F", bound=Callable)


def _numpy_compat(fn: F) -> F:
    """Let a torch function take NumPy arrays and give NumPy arrays back."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        is_np = any(isinstance(a, np.ndarray) for a in list(args) + list(kwargs.values()))
        if not is_np:
            return fn(*args, **kwargs)

        def conv(a):
            return torch.from_numpy(np.ascontiguousarray(a)) if isinstance(a, np.ndarray) else a

        out = fn(*[conv(a) for a in args], **{k: conv(v) for k, v in kwargs.items()})
        if isinstance(out, tuple):
            return tuple(o.numpy() if isinstance(o, Tensor) else o for o in out)
        return out.numpy() if isinstance(out, Tensor) else out

    return wrapper  # type: ignore[return-value]


def _eps(x: Tensor) -> float:
    return 1e-12 if x.dtype == torch.float64 else 1e-7


# ---------------------------------------------------------------------------------------------------------------
# 6D representation
# ---------------------------------------------------------------------------------------------------------------
@_numpy_compat
def rotation_6d_to_matrix(d6: Tensor) -> Tensor:
    """Decode the 6D representation by Gram-Schmidt: ``(..., 6) -> (..., 3, 3)``.

    ``b1 = a1/|a1|``, ``b2 = normalize(a2 - <b1, a2> b1)``, ``b3 = b1 x b2``; ``R = [b1 | b2 | b3]`` (columns).
    Differentiable; the output is a proper rotation for any input with ``a1``, ``a2`` not parallel.
    """
    a1, a2 = d6[..., :3], d6[..., 3:6]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)


@_numpy_compat
def matrix_to_rotation_6d(R: Tensor) -> Tensor:
    """The first two columns of ``R``: ``(..., 3, 3) -> (..., 6)``; inverse of :func:`rotation_6d_to_matrix`."""
    return torch.cat((R[..., :, 0], R[..., :, 1]), dim=-1)


# ---------------------------------------------------------------------------------------------------------------
# Quaternions (x, y, z, w)
# ---------------------------------------------------------------------------------------------------------------
@_numpy_compat
def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Unit quaternion ``(x, y, z, w)`` to rotation matrix: ``(..., 4) -> (..., 3, 3)``.

    The input is normalised first; ``q`` and ``-q`` give the same matrix.
    """
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(_eps(q))
    x, y, z, w = q.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    rows = (
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    )  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(q.shape[:-1] + (3, 3))


@_numpy_compat
def matrix_to_quaternion(R: Tensor) -> Tensor:
    """Rotation matrix to unit quaternion ``(x, y, z, w)`` with ``w >= 0``: ``(..., 3, 3) -> (..., 4)``.

    Uses the numerically best of the four Shepperd branches per matrix (stable near 180 degrees).
    """
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # Four candidate (unnormalised) quaternions, each well conditioned when its pivot is large.
    cand = torch.stack(
        (
            torch.stack(
                (
                    m[..., 2, 1] - m[..., 1, 2],
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 1, 0] - m[..., 0, 1],
                    1 + tr,
                ),
                -1,
            ),
            torch.stack(
                (
                    1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                    m[..., 0, 1] + m[..., 1, 0],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 2, 1] - m[..., 1, 2],
                ),
                -1,
            ),
            torch.stack(
                (
                    m[..., 0, 1] + m[..., 1, 0],
                    1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
                    m[..., 1, 2] + m[..., 2, 1],
                    m[..., 0, 2] - m[..., 2, 0],
                ),
                -1,
            ),
            torch.stack(
                (
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 1, 2] + m[..., 2, 1],
                    1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
                    m[..., 1, 0] - m[..., 0, 1],
                ),
                -1,
            ),
        ),
        dim=-2,
    )  # (..., 4, 4)
    pivots = torch.stack(
        (
            1 + tr,
            1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
        ),
        -1,
    )
    best = pivots.argmax(-1)
    q = torch.gather(cand, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(_eps(q))
    return torch.where(q[..., 3:4] < 0, -q, q)


@_numpy_compat
def quaternion_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a ⊗ b`` of ``(x, y, z, w)`` quaternions, ``(..., 4) x (..., 4) -> (..., 4)``: the
    quaternion of ``R(a) @ R(b)`` (up to sign). Not normalised."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack((
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ), -1)


@_numpy_compat
def quaternion_conjugate(q: Tensor) -> Tensor:
    """``(x, y, z, w) -> (-x, -y, -z, w)``: the quaternion of ``R(q)^T`` for a unit ``q``."""
    return torch.cat((-q[..., :3], q[..., 3:]), -1)


# ---------------------------------------------------------------------------------------------------------------
# so(3) exp / log and distances
# ---------------------------------------------------------------------------------------------------------------
@_numpy_compat
def skew(v: Tensor) -> Tensor:
    """Cross-product matrix ``[v]_x`` with ``[v]_x w = v x w``: ``(..., 3) -> (..., 3, 3)``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack((o, -z, y, z, o, -x, -y, x, o), -1).reshape(v.shape[:-1] + (3, 3))


@_numpy_compat
def so3_exp(omega: Tensor) -> Tensor:
    """Rodrigues' formula: axis-angle ``(..., 3)`` to rotation ``(..., 3, 3)``; exact near ``theta = 0``."""
    theta2 = (omega * omega).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = theta2 < 1e-8
    # sqrt only of safe values: d sqrt(x)/dx is infinite at 0 and would make the gradient at omega = 0 NaN.
    safe = torch.where(small, torch.ones_like(theta2), theta2).sqrt()
    a = torch.where(small, 1 - theta2 / 6, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(safe)) / (safe * safe))
    K = skew(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand_as(K)
    return eye + a * K + b * (K @ K)


@_numpy_compat
def so3_log(R: Tensor) -> Tensor:
    """Rotation ``(..., 3, 3)`` to axis-angle ``(..., 3)`` with ``theta`` in ``[0, pi]``; safe near 0 and pi.

    Near ``pi`` the axis is read from the symmetric part ``(R + R^T)/2 - cos(theta) I = (1 - cos) a a^T``, its sign
    from the antisymmetric part, so that ``so3_exp(so3_log(R)) == R`` for every rotation.
    """
    cos = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1) / 2).clamp(-1, 1)
    v = 0.5 * torch.stack(
        (R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]), -1
    )
    sin = v.norm(dim=-1)
    theta = torch.atan2(sin, cos)
    # Regular branch: omega = theta / sin(theta) * v  (series near 0).
    small = theta < 1e-4
    scale = torch.where(small, 1 + theta * theta / 6, theta / torch.where(small, torch.ones_like(sin), sin))
    regular = scale[..., None] * v
    # Near-pi branch.
    S = 0.5 * (R + R.transpose(-1, -2))
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    B = S - cos[..., None, None] * eye
    diag = torch.diagonal(B, dim1=-2, dim2=-1)
    k = diag.argmax(-1)
    col = torch.gather(B, -1, k[..., None, None].expand(k.shape + (3, 1))).squeeze(-1)
    axis = torch.nn.functional.normalize(col, dim=-1)
    sign = torch.where((axis * v).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(R.dtype)
    near_pi_vec = sign * axis * theta[..., None]
    near_pi = (theta > math.pi - 1e-3)[..., None]
    return torch.where(near_pi, near_pi_vec, regular)


@_numpy_compat
def geodesic_angle(R1: Tensor, R2: Tensor) -> Tensor:
    """Angle of ``R1^T R2`` in radians, ``(..., 3, 3) x (..., 3, 3) -> (...)``; accurate at 0 and pi (atan2)."""
    D = R1.transpose(-1, -2) @ R2
    cos = (D[..., 0, 0] + D[..., 1, 1] + D[..., 2, 2] - 1) / 2
    v = 0.5 * torch.stack(
        (D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0], D[..., 1, 0] - D[..., 0, 1]), -1
    )
    return torch.atan2(v.norm(dim=-1), cos)


@_numpy_compat
def project_to_so3(M: Tensor) -> Tensor:
    """Nearest rotation in Frobenius norm: ``(..., 3, 3) -> (..., 3, 3)``.

    ``M = U S V^T``; ``R = U diag(1, 1, det(U V^T)) V^T``. The reflection fix flips the singular vector of the
    *smallest* singular value (not a row swap, which is what the reference code does: docs/method.md §2.4).
    """
    U, _, Vh = torch.linalg.svd(M)
    d = torch.linalg.det(U @ Vh)
    D = torch.ones(M.shape[:-1], dtype=M.dtype, device=M.device)
    D = torch.cat((D[..., :2], d[..., None]), -1)
    return (U * D[..., None, :]) @ Vh


@_numpy_compat
def weighted_procrustes(src: Tensor, dst: Tensor, weights: Tensor | None = None) -> Tensor:
    """Weighted Kabsch: the rigid motion ``T`` minimising ``sum_k w_k |R src_k + t - dst_k|^2``.

    Args:
        src: ``(..., K, 3)`` points to move. dst: ``(..., K, 3)`` their targets. weights: ``(..., K)``, >= 0;
            uniform when ``None``.

    Returns:
        ``(..., 4, 4)`` with ``dst ~ R src + t``. With fewer than 3 non-degenerate points the rotation is still a
        proper rotation (the reflection fix) but is not unique.
    """
    if weights is None:
        weights = torch.ones(src.shape[:-1], dtype=src.dtype, device=src.device)
    w = weights[..., None]
    wsum = w.sum(-2, keepdim=True).clamp_min(_eps(src))
    cs = (w * src).sum(-2, keepdim=True) / wsum
    cd = (w * dst).sum(-2, keepdim=True) / wsum
    H = ((src - cs) * w).transpose(-1, -2) @ (dst - cd)  # (..., 3, 3) = sum w (s - cs)(d - cd)^T
    R = project_to_so3(H.transpose(-1, -2))  # argmax tr(R^T H^T) -> nearest rotation to H^T
    t = cd.squeeze(-2) - (R @ cs.squeeze(-2)[..., None]).squeeze(-1)
    return make_se3(R, t)


# ---------------------------------------------------------------------------------------------------------------
# SE(3)
# ---------------------------------------------------------------------------------------------------------------
@_numpy_compat
def make_se3(R: Tensor, t: Tensor) -> Tensor:
    """Assemble ``(..., 4, 4)`` from ``R (..., 3, 3)`` and ``t (..., 3)``."""
    T = torch.zeros(R.shape[:-2] + (4, 4), dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


@_numpy_compat
def se3_inverse(T: Tensor) -> Tensor:
    """Inverse of rigid motions ``(..., 4, 4)`` using ``R^T`` (no general matrix inverse)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = R.transpose(-1, -2)
    return make_se3(Rt, -(Rt @ t[..., None]).squeeze(-1))


@_numpy_compat
def se3_compose(A: Tensor, B: Tensor) -> Tensor:
    """``A @ B``: apply ``B`` first, then ``A``; ``(..., 4, 4)`` each, broadcasting."""
    return A @ B


@_numpy_compat
def se3_apply(T: Tensor, points: Tensor) -> Tensor:
    """Apply ``T (..., 4, 4)`` to row points ``(..., K, 3)``: ``points @ R^T + t``."""
    return points @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


@_numpy_compat
def relative_pose(P_i: Tensor, P_j: Tensor) -> Tensor:
    """``T_ij = P_i^{-1} P_j``: maps scan *j* into scan *i*, from scan->world poses ``(..., 4, 4)``."""
    return se3_inverse(P_i) @ P_j


def random_rotation(n: int, generator: torch.Generator | None = None, dtype=torch.float64) -> Tensor:
    """``n`` rotations uniform on SO(3) (Haar), from normalised Gaussian quaternions: ``(n, 3, 3)``."""
    q = torch.randn(n, 4, generator=generator, dtype=dtype)
    return quaternion_to_matrix(q)
