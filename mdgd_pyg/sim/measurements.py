r"""Simulated pairwise registration outcomes on real GT poses and overlaps (the semi-real benchmark).

For each pair ``(i, j)`` with GT overlap ``o`` (the model and its fit: ``docs/semireal_benchmark.md``):

* **Success or failure**: the registration succeeds with probability
  ``p = p_max * sigmoid((o - o_mid) / o_width + node_sigma * (z_i + z_j)) * min(1, o / o_min)``:
  it fails on low overlap, and ``z_i ~ N(0, 1)`` per scan makes some scans (flat walls, repeated
  structure) hard to register with any partner.
* **Success** (inlier): ``T = T_gt [so3_exp(omega) | dt]``, ``omega ~ N(0, rot_noise^2 I)`` (radians, per
  axis), ``dt ~ N(0, trans_noise^2 I)`` (metres, per axis). By default the noise does not depend on the pair;
  ``noise_overlap_exp = a > 0`` scales both standard deviations by ``clip((o / 0.5)^-a, 0.25, 4)``, the
  heteroscedastic variant: a real front end registers low-overlap pairs less precisely (on the training scenes'
  FPFH registrations the median inlier rotation error falls from 1.44 deg at overlap ~0.3 to 0.38 deg at ~0.9,
  a log-log slope of -1.1; translation -0.8).
* **Failure** (outlier): with probability ``planar_outliers`` a "planar" failure (dominant planes matched,
  floor kept): ``T = T_gt [R_y(phi) | d]`` with ``R_y`` about scan ``j``'s camera y axis (roughly
  vertical), ``phi ~ U(-planar_max_deg, planar_max_deg)``, ``d ~ N(0, outlier_trans^2)`` in x, z and a
  tenth of that in y; otherwise a Haar-random rotation and the GT translation plus
  ``N(0, outlier_trans^2 I)``. With probability ``consistent_outliers`` the failure is instead blamed on the
  harder scan ``k`` of the pair (smaller ``z_k``), which has one fixed wrong pose ``P_k E_k`` (``E_k``
  planar as above): self-similar scans fail *consistently*, so their wrong registrations agree with each
  other, the case robust averaging cannot fix.
* **Confidence inputs** (columns ``EDGE_CONF_NAMES = (overlap, icr, ipr)``), correlated with success as in
  a real front end, but never a perfect oracle:

  - overlap estimate ``clip(o + N(0, overlap_noise^2), 0.01, 1)`` (a predicted overlap sees overlap, not
    success);
  - ``#inliers``: log-normal, median ``inl_base + inl_per_overlap * o`` on success, ``inl_fail`` on failure;
  - ICR = ``#inliers / #mutual matches``, ``#mutual`` log-normal around ``n_mutual``;
  - IPR (fraction of inliers on the dominant plane): ``Beta`` with a higher mean on failures (degenerate
    planar alignments are a common RANSAC failure).

:func:`simulate_sigma` gives the Pruned rule's ``sigma_ij`` (median NN distance after the estimated
transform) from the measurement's actual error, see its docstring.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from mdgd_pyg.geometry import (
    geodesic_angle,
    make_se3,
    quaternion_to_matrix,
    relative_pose,
    se3_inverse,
    so3_exp,
)

__all__ = [
    "MeasurementParams",
    "SimulatedPairs",
    "simulate_measurements",
    "simulate_sigma",
    "pair_errors",
    "success_probability",
]


@dataclass(frozen=True)
class MeasurementParams:
    """Parameters of the measurement model (defaults: the fit to the published 3DMatch numbers)."""

    rot_noise_deg: float = 1.2  # per-axis std of inlier rotation noise (degrees)
    trans_noise: float = 0.035  # per-axis std of inlier translation noise (m)
    p_max: float = 0.97  # success probability at high overlap
    o_mid: float = 0.14  # overlap at which the success probability is p_max / 2
    o_width: float = 0.04  # width of the logistic success curve (overlap units)
    o_min: float = 0.02  # below this overlap the success probability falls linearly to 0
    node_sigma: float = 2.5  # per-scan difficulty, std in logit units (each pair gets z_i + z_j)
    outliers: bool = True  # False: every pair succeeds
    outlier_trans: float = 0.5  # std of an outlier's translation offset (m)
    planar_outliers: float = 1.0  # fraction of outliers that keep the vertical axis (planar failures)
    consistent_outliers: float = 0.8  # fraction of outliers explained by one wrong pose of the harder scan
    planar_max_deg: float = 30.0  # planar failures turn by phi ~ U(-planar_max_deg, planar_max_deg)
    noise_overlap_exp: float = 0.0  # > 0: inlier noise std * clip((o / 0.5)^-exp, 0.25, 4) (heteroscedastic variant)
    overlap_noise: float = 0.15  # std of the overlap estimate
    n_mutual: float = 1500.0  # median number of mutual matches
    inl_base: float = 10.0  # median #inliers of a success = inl_base + inl_per_overlap * o
    inl_per_overlap: float = 300.0
    inl_fail: float = 30.0  # median #inliers of a failure
    inl_spread: float = 0.6  # log-normal sigma of #inliers and #mutual
    ipr_success: tuple[float, float] = (2.0, 5.0)  # Beta(a, b) of IPR on success (mean 0.29)
    ipr_fail: tuple[float, float] = (5.0, 3.0)  # Beta(a, b) of IPR on failure (mean 0.63)
    # Pruned rule (simulate_sigma)
    sigma_floor: float = 0.012  # median NN distance of a perfect alignment (sampling, sensor noise), m
    sigma_slide: float = 0.3  # fraction of a misalignment that survives as NN distance (sliding on surfaces)
    sigma_overlap: float = 0.02  # extra median distance at zero overlap (non-overlap points within 0.2 m)
    scene_radius: float = 1.0  # RMS distance of fragment points from the fragment origin (m)
    sigma_cap: float = 0.12  # saturation of sigma (a median of distances below 0.2 m), m
    sigma_spread: float = 0.25  # log-normal sigma of sigma

    @classmethod
    def noise_free(cls) -> MeasurementParams:
        """Every pair measured exactly (tests, sanity checks)."""
        return cls(rot_noise_deg=0.0, trans_noise=0.0, outliers=False)

    def replace(self, **changes) -> MeasurementParams:
        return replace(self, **changes)

    def as_dict(self) -> dict:
        return asdict(self)


class SimulatedPairs(NamedTuple):
    """Outcome per pair ``p`` of ``pairs (2, P)``: ``rel_pose (P, 4, 4)`` the measured ``T_ij`` (maps ``j``
    into ``i``), ``edge_conf (P, 3)`` = (overlap estimate, ICR, IPR), ``is_outlier (P,)`` bool,
    ``n_inliers (P,)`` long."""

    rel_pose: Tensor
    edge_conf: Tensor
    is_outlier: Tensor
    n_inliers: Tensor


def success_probability(overlap: np.ndarray, params: MeasurementParams, offset: np.ndarray | float = 0.0
                        ) -> np.ndarray:
    """``p_max * sigmoid((o - o_mid) / o_width + offset) * min(1, o / o_min)``; 1 without outliers."""
    if not params.outliers:
        return np.ones_like(np.asarray(overlap, dtype=np.float64))
    o = np.asarray(overlap, dtype=np.float64)
    z = (o - params.o_mid) / params.o_width + offset
    # Easy scans cannot make up for missing overlap: no shared surface, no registration.
    return params.p_max / (1.0 + np.exp(-z)) * np.clip(o / params.o_min, 0.0, 1.0)


def simulate_measurements(
    gt_poses: Tensor | np.ndarray,
    pairs: Tensor | np.ndarray,
    gt_overlap: Tensor | np.ndarray,
    rng: np.random.Generator,
    params: MeasurementParams | None = None,
) -> SimulatedPairs:
    """Simulate one registration per pair (see the module docstring).

    Args:
        gt_poses: ``(N, 4, 4)`` scan->world GT poses (finite for every node in ``pairs``).
        pairs: ``(2, P)`` node pairs ``(i, j)``.
        gt_overlap: ``(N, N)`` GT overlap ratios (only ``[i, j]`` is read).
        rng: the random source (``np.random.default_rng(seed)``); the draw order is fixed, so a seed fixes
            everything.
        params: model parameters (default :class:`MeasurementParams`).

    Returns:
        :class:`SimulatedPairs`, float64 / bool / long tensors.
    """
    p = params or MeasurementParams()
    P_gt = torch.as_tensor(np.asarray(gt_poses), dtype=torch.float64)
    pr = torch.as_tensor(np.asarray(pairs), dtype=torch.long).reshape(2, -1)
    i, j = pr[0], pr[1]
    n = pr.shape[1]
    o = np.asarray(gt_overlap, dtype=np.float64)[i.numpy(), j.numpy()]
    T_gt = relative_pose(P_gt[i], P_gt[j])
    if not torch.isfinite(T_gt).all():
        bad = int(torch.nonzero(~torch.isfinite(T_gt).all(-1).all(-1))[0])
        raise ValueError(
            f"pair ({int(i[bad])}, {int(j[bad])}) has a non-finite GT pose: drop unreached nodes first"
        )

    # Fixed draw order: every draw happens whatever the parameters, so changing one keeps the others' noise.
    u_fail = rng.random(n)
    omega = rng.standard_normal((n, 3)) * np.radians(p.rot_noise_deg)
    dt = rng.standard_normal((n, 3)) * p.trans_noise
    q_out = rng.standard_normal((n, 4))
    t_out = rng.standard_normal((n, 3)) * p.outlier_trans
    o_noise = rng.standard_normal(n) * p.overlap_noise
    z_inl = rng.standard_normal(n)
    z_mut = rng.standard_normal(n)
    ipr_s = rng.beta(*p.ipr_success, size=n)
    ipr_f = rng.beta(*p.ipr_fail, size=n)
    z_node = rng.standard_normal(P_gt.shape[0])
    u_planar = rng.random(n)
    phi = rng.uniform(-1.0, 1.0, n) * np.radians(p.planar_max_deg)
    u_cons = rng.random(n)
    phi_node = rng.uniform(-1.0, 1.0, P_gt.shape[0]) * np.radians(p.planar_max_deg)
    d_node = rng.standard_normal((P_gt.shape[0], 3)) * p.outlier_trans * np.array([1.0, 0.1, 1.0])

    offset = p.node_sigma * (z_node[i.numpy()] + z_node[j.numpy()])
    outlier = u_fail >= success_probability(o, p, offset)
    if p.noise_overlap_exp > 0:
        f = np.clip((np.maximum(o, 1e-6) / 0.5) ** -p.noise_overlap_exp, 0.25, 4.0)[:, None]
        omega, dt = omega * f, dt * f
    noise = make_se3(so3_exp(torch.from_numpy(omega)), torch.from_numpy(dt))
    T_in = T_gt @ noise
    R_out = quaternion_to_matrix(torch.from_numpy(q_out))
    T_out = make_se3(R_out, T_gt[:, :3, 3] + torch.from_numpy(t_out))
    axis_y = torch.zeros(n, 3, dtype=torch.float64)
    axis_y[:, 1] = torch.from_numpy(phi)
    d_planar = torch.from_numpy(t_out * np.array([1.0, 0.1, 1.0]))
    T_planar = T_gt @ make_se3(so3_exp(axis_y), d_planar)
    T_out = torch.where(torch.from_numpy(u_planar < p.planar_outliers)[:, None, None], T_planar, T_out)
    ax_node = torch.zeros(P_gt.shape[0], 3, dtype=torch.float64)
    ax_node[:, 1] = torch.from_numpy(phi_node)
    E = make_se3(so3_exp(ax_node), torch.from_numpy(d_node))  # wrong pose P_k E_k of a self-similar scan k
    blame_j = torch.from_numpy(z_node[j.numpy()] <= z_node[i.numpy()])[:, None, None]  # lower z: harder
    # T'_ij = P_i^{-1} P_j E_j  (j blamed)  or  E_i^{-1} P_i^{-1} P_j  (i blamed)
    T_cons = torch.where(blame_j, T_gt @ E[j], se3_inverse(E[i]) @ T_gt)
    T_out = torch.where(torch.from_numpy(u_cons < p.consistent_outliers)[:, None, None], T_cons, T_out)
    out_t = torch.from_numpy(outlier)
    rel = torch.where(out_t[:, None, None], T_out, T_in)

    o_hat = np.clip(o + o_noise, 0.01, 1.0)  # a predicted overlap is never exactly 0 (a sigmoid)
    med_inl = np.where(outlier, p.inl_fail, p.inl_base + p.inl_per_overlap * o)
    n_mut = np.maximum(np.round(p.n_mutual * np.exp(p.inl_spread * z_mut)), 3)
    n_inl = np.clip(np.round(med_inl * np.exp(p.inl_spread * z_inl)), 3, n_mut)
    icr = n_inl / n_mut
    ipr = np.where(outlier, ipr_f, ipr_s)
    conf = torch.from_numpy(np.stack((o_hat, icr, ipr), 1))
    return SimulatedPairs(rel, conf, out_t, torch.from_numpy(n_inl).long())


def pair_errors(rel_pose: Tensor, gt_poses: Tensor | np.ndarray, pairs: Tensor | np.ndarray):
    """Rotation (radians) and translation (m) error of measured ``T_ij`` against the GT: two ``(P,)``."""
    P_gt = torch.as_tensor(np.asarray(gt_poses), dtype=torch.float64)
    pr = torch.as_tensor(np.asarray(pairs), dtype=torch.long).reshape(2, -1)
    T_gt = relative_pose(P_gt[pr[0]], P_gt[pr[1]])
    rel = torch.as_tensor(rel_pose, dtype=torch.float64)
    return geodesic_angle(T_gt[:, :3, :3], rel[:, :3, :3]), (T_gt[:, :3, 3] - rel[:, :3, 3]).norm(dim=-1)


def simulate_sigma(
    rel_pose: Tensor,
    gt_poses: Tensor | np.ndarray,
    pairs: Tensor | np.ndarray,
    gt_overlap: Tensor | np.ndarray,
    rng: np.random.Generator,
    params: MeasurementParams | None = None,
) -> Tensor:
    r"""Simulated Pruned-rule statistic ``sigma_ij`` (m) per pair ``(P,)``, from the measurement's error.

    No point clouds here, so a model of the median NN distance (over distances < 0.2 m) after the estimated
    transform: ``s = sqrt(sigma_floor^2 + (sigma_slide * d)^2) + sigma_overlap * (1 - o)^2`` with
    ``d = sqrt(|dt|^2 + (theta * scene_radius)^2)`` the RMS point displacement of the error (``theta`` rad,
    ``dt`` m); a median of distances below 0.2 m saturates, so ``sigma = sigma_cap * tanh(s / sigma_cap)``,
    times a log-normal factor. The Pruned graph keeps ``sigma < 0.05 m``: small errors in the model's terms.
    """
    p = params or MeasurementParams()
    theta, dt = pair_errors(rel_pose, gt_poses, pairs)
    pr = torch.as_tensor(np.asarray(pairs), dtype=torch.long).reshape(2, -1)
    o = np.asarray(gt_overlap, dtype=np.float64)[pr[0].numpy(), pr[1].numpy()]
    z = rng.standard_normal(pr.shape[1])
    d = np.sqrt(dt.numpy() ** 2 + (theta.numpy() * p.scene_radius) ** 2)
    s = np.sqrt(p.sigma_floor**2 + (p.sigma_slide * d) ** 2) + p.sigma_overlap * (1 - o) ** 2
    return torch.from_numpy(p.sigma_cap * np.tanh(s / p.sigma_cap) * np.exp(p.sigma_spread * z))
