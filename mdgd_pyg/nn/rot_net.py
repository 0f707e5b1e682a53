r"""RotationSyncNet: learned refinement of camera rotations on a view graph (``mdgd-rot``, docs/method.md §22).

Built from the library's MDGD layers: per round (``rounds`` rounds with shared weights, as MotionSyncNet)

1. the residual of every measurement to the current estimate, ``r_e = ∠(R_ij, R_i^T R_j)``, joins its static
   evidence (cycle consistency, degrees) on the edge;
2. :class:`~mdgd_pyg.nn.AbsoluteUpdate` (creator MLP, :class:`~mdgd_pyg.nn.ConfidenceAttentionConv`, GRU) updates
   each camera's feature and confidence from its measurements, in both directions;
3. :class:`~mdgd_pyg.nn.RelativeUpdate` updates each measurement's feature and confidence from its two cameras;
4. a head turns the measurement's state into a gate ``g_e in (0, 1)`` of its IRLS weight (class docstring), and
   ``steps`` Gauss-Newton steps of weighted rotation averaging move every camera: with the residual
   ``ω_e = log(R_i R_ij R_j^T)`` and the world-frame update ``R_k <- exp([x_k]) R_k``, ``x`` minimises
   ``Σ_e w_e |x_j - x_i - ω_e|^2 + λ |x|^2`` (the linearisation of docs/method.md §11.6), solved by
   ``cg_iters`` Jacobi-preconditioned conjugate-gradient iterations on the weighted graph Laplacian
   (``λ`` = 1e-4 x the mean weighted degree fixes the gauge softly). Every operation is differentiable, so the
   weights are trained end to end on the rotations' errors.

Quaternions are ``(x, y, z, w)`` (:mod:`mdgd_pyg.geometry`), rotations scan -> world (library convention,
``R_j = R_i R_ij``). The output is in the initial estimate's gauge.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from mdgd_pyg.geometry import quaternion_conjugate, quaternion_multiply
from mdgd_pyg.nn.mlp import MLP
from mdgd_pyg.nn.updates import AbsoluteUpdate, RelativeUpdate

__all__ = ["RotationSyncNet", "quaternion_residual_deg", "weighted_gauss_newton", "EDGE_STATIC_DIM"]

EDGE_STATIC_DIM = 7  # cycle features (5) + log degrees of both cameras (2): mdgd_pyg.sync.learned_rot


def quaternion_residual_deg(q: Tensor, q_rel: Tensor, i: Tensor, j: Tensor) -> Tensor:
    """``(E,)`` angle in degrees between ``R_ij`` and ``R_i^T R_j`` (no gradient)."""
    with torch.no_grad():
        pred = quaternion_multiply(quaternion_conjugate(q[i]), q[j])
        d = (pred * q_rel).sum(-1).abs().clamp(max=1.0)
        return torch.rad2deg(2 * torch.acos(d))


def _qlog(m: Tensor) -> Tensor:
    """Axis-angle of unit quaternions ``(..., 4) -> (..., 3)`` (the shorter of ``±m``; smooth at the identity)."""
    v, w = m[..., :3], m[..., 3:]
    nv = torch.sqrt((v * v).sum(-1, keepdim=True) + 1e-12)
    return 2 * torch.atan2(nv, w.abs()) / nv * v * torch.where(w < 0, -1.0, 1.0).to(m.dtype)


def _qexp(x: Tensor) -> Tensor:
    a = torch.sqrt((x * x).sum(-1, keepdim=True) + 1e-12)
    return torch.cat((torch.sin(a / 2) / a * x, torch.cos(a / 2)), -1)


def weighted_gauss_newton(q: Tensor, q_rel: Tensor, i: Tensor, j: Tensor, w: Tensor, cg_iters: int = 25) -> Tensor:
    """One Gauss-Newton step of weighted rotation averaging (module docstring, step 4), differentiable in ``q``
    and ``w``. ``q (N, 4)`` scan -> world, ``q_rel (E, 4)`` of ``R_ij``, ``w (E,)`` >= 0 -> ``q (N, 4)``."""
    om = _qlog(quaternion_multiply(quaternion_multiply(q[i], q_rel), quaternion_conjugate(q[j])))
    wsum = torch.zeros(q.shape[0], dtype=q.dtype, device=q.device).index_add_(0, i, w).index_add_(0, j, w)
    ridge = 1e-4 * wsum.mean() + 1e-9
    wc = w[:, None]

    def lap(x: Tensor) -> Tensor:
        d = wc * (x[j] - x[i])
        return torch.zeros_like(x).index_add_(0, j, d).index_add_(0, i, -d) + ridge * x

    b = om.new_zeros(q.shape[0], 3).index_add_(0, j, wc * om).index_add_(0, i, -wc * om)
    pre = 1.0 / (wsum + ridge)[:, None]
    x = torch.zeros_like(b)
    r = b
    z = pre * r
    p = z
    rz = (r * z).sum()
    for _ in range(cg_iters):
        Ap = lap(p)
        alpha = rz / ((p * Ap).sum() + 1e-30)
        x = x + alpha * p
        r = r - alpha * Ap
        z = pre * r
        rz_new = (r * z).sum()
        p = z + rz_new / (rz + 1e-30) * p
        rz = rz_new
    qn = quaternion_multiply(_qexp(x), q)
    return qn / qn.norm(dim=-1, keepdim=True)


RES_DIM = 4  # residual features: log angle, angle / 20° (capped), below 2°, below 5°


def _angle_feature(deg: Tensor) -> Tensor:
    return torch.stack((torch.log1p(deg) / math.log(181.0), (deg / 20.0).clamp(max=1.0), (deg < 2.0).to(deg.dtype),
                        (deg < 5.0).to(deg.dtype)), -1)


class RotationSyncNet(nn.Module):
    r"""Learned weighted rotation averaging (module docstring).

    The weight of measurement ``e`` in round ``t`` is a learned gate times the classical L1/2 IRLS weight of its
    residual, ``w_e = 2 g_e max(r_e, r_0)^-p`` (``p`` = 1.5, ``r_0`` = 0.5°; docs/method.md §11.6): the head's last
    layer starts at zero (``g = 1/2``), so an untrained network is L1/2 IRLS by Gauss-Newton steps, and training
    learns where the evidence (cycles, degrees, the neighbours' states) should overrule the residual.

    Args:
        dim (int): node and edge feature size. conf_dim (int): confidence size. heads (int): attention heads.
        rounds (int): message-passing rounds (shared weights). steps (int): Gauss-Newton steps per round.
        cg_iters (int): conjugate-gradient iterations per Gauss-Newton step.
        prior_power (float), prior_floor_deg (float): ``p`` and ``r_0`` of the IRLS weight.

    Shapes:
        ``q0 (N, 4), edge_index (2, E) [i; j], q_rel (E, 4), edge_static (E, 7), node_static (N, 1)
        -> q (N, 4), [g_t (E,) in (0, 1) for each round]``
    """

    def __init__(self, dim: int = 32, conf_dim: int = 16, heads: int = 4, rounds: int = 6, steps: int = 1,
                 cg_iters: int = 25, prior_power: float = 1.5, prior_floor_deg: float = 0.5):
        super().__init__()
        self.init_kwargs = dict(dim=dim, conf_dim=conf_dim, heads=heads, rounds=rounds, steps=steps,
                                cg_iters=cg_iters, prior_power=prior_power, prior_floor_deg=prior_floor_deg)
        self.rounds, self.steps, self.cg_iters = rounds, steps, cg_iters
        self.prior_power, self.prior_floor_deg = prior_power, prior_floor_deg
        self.edge_in = MLP(EDGE_STATIC_DIM + RES_DIM, dim, dim + conf_dim)
        self.node_in = MLP(1, dim, dim + conf_dim)
        self.dim, self.conf_dim = dim, conf_dim
        self.absolute = AbsoluteUpdate(dim, dim + RES_DIM, conf_dim, dim, heads, dropout=0.0)
        self.relative = RelativeUpdate(dim, dim, RES_DIM, conf_dim, dim)
        self.head = nn.Sequential(nn.Linear(dim + conf_dim + RES_DIM + EDGE_STATIC_DIM, dim), nn.ReLU(),
                                  nn.Linear(dim, 1))
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def forward(self, q0: Tensor, edge_index: Tensor, q_rel: Tensor, edge_static: Tensor, node_static: Tensor
                ) -> tuple[Tensor, list[Tensor]]:
        i, j = edge_index
        both = torch.cat((edge_index, edge_index.flip(0)), 1)
        q = q0
        d = self.dim
        r = quaternion_residual_deg(q, q_rel, i, j)
        x = self.edge_in(torch.cat((edge_static, _angle_feature(r)), -1))
        e, ce = x[:, :d], x[:, d:]
        y = self.node_in(node_static)
        h, c = y[:, :d], y[:, d:]
        gates = []
        for _ in range(self.rounds):
            r = quaternion_residual_deg(q, q_rel, i, j)
            res = _angle_feature(r)
            ef = torch.cat((e, res), -1)
            h, c = self.absolute(h, c, both, torch.cat((ef, ef)), torch.cat((ce, ce)))
            e, ce = self.relative(e, ce, edge_index, h, c, extra=res)
            g = torch.sigmoid(self.head(torch.cat((e, ce, res, edge_static), -1))).squeeze(-1)
            w = 2 * g * r.clamp_min(self.prior_floor_deg).pow(-self.prior_power)
            for _ in range(self.steps):
                q = weighted_gauss_newton(q, q_rel, i, j, w, self.cg_iters)
            gates.append(g)
        return q, gates
