r"""The learned camera-rotation synchroniser as method ``"mdgd-rot"`` of :func:`mdgd_pyg.sync.synchronize`
(docs/method.md §22).

Per connected component: a classical initialisation (``init``, default ``"l1-irls"``: a maximum-weight spanning
tree, then L1 IRLS; the way RAGO and NeuRoRA start from a classical estimate), then
:class:`~mdgd_pyg.nn.RotationSyncNet` (its shipped weights, :func:`mdgd_pyg.weights.load_rot_net`, unless
``model=`` is given) refines the rotations, fed per measurement its cycle consistency
(:func:`~mdgd_pyg.sync.cycles.cycle_features`) and the log degrees of its cameras, per camera its log degree; the
residual to the current estimate is recomputed every round inside the network. Translations, if any, are weighted
LS with the weights of the IRLS methods (the prior times ``min(1, (inlier_deg / e)^4)`` of the final rotation
residual ``e``) times the last round's learned gate. A camera graph needs nothing else: no point clouds
and no ``edge_conf``.

``polish=K`` (default 0) adds ``K`` rounds of L1/2 IRLS from the network's rotations with its weights as priors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from mdgd_pyg.geometry import matrix_to_quaternion, quaternion_to_matrix
from mdgd_pyg.sync.api import register_method
from mdgd_pyg.sync.cycles import cycle_features, log_angle
from mdgd_pyg.sync.problem import SyncOutput, SyncProblem

__all__ = ["RotationInputs", "rotation_inputs", "initial_rotations", "default_rot_model", "set_default_rot_model",
           "INITS"]

INITS = ("l1-irls", "tree", "rotavg", "hara")
_DEFAULT: dict[str, torch.nn.Module] = {}


@dataclass
class RotationInputs:
    """What :class:`~mdgd_pyg.nn.RotationSyncNet` reads, float32 tensors: ``q0 (N, 4)``, ``edge_index (2, E)``
    ``[i; j]``, ``q_rel (E, 4)`` of ``R_ij``, ``edge_static (E, 7)``, ``node_static (N, 1)``."""

    q0: Tensor
    edge_index: Tensor
    q_rel: Tensor
    edge_static: Tensor
    node_static: Tensor

    def args(self) -> tuple[Tensor, ...]:
        return self.q0, self.edge_index, self.q_rel, self.edge_static, self.node_static


def rotation_inputs(n: int, i: np.ndarray, j: np.ndarray, R: np.ndarray, R_init: np.ndarray, seed: int = 0
                    ) -> RotationInputs:
    """Features of measurements ``R_ij ~ R_i^T R_j`` (``(E, 3, 3)``) and an initial estimate ``R_init (n, 3, 3)``
    scan -> world (module docstring)."""
    i = np.asarray(i, dtype=np.int64)
    j = np.asarray(j, dtype=np.int64)
    cyc = cycle_features(n, i, j, R, seed=seed)
    cyc[:, 1:4] = log_angle(cyc[:, 1:4])
    deg = np.bincount(i, minlength=n) + np.bincount(j, minlength=n)
    ldeg = (np.log1p(deg) / math.log(1000.0)).astype(np.float32)
    edge_static = np.concatenate((cyc, ldeg[i, None], ldeg[j, None]), 1).astype(np.float32)
    return RotationInputs(
        q0=torch.as_tensor(np.asarray(matrix_to_quaternion(np.asarray(R_init, np.float64))), dtype=torch.float32),
        edge_index=torch.from_numpy(np.stack((i, j))),
        q_rel=torch.as_tensor(np.asarray(matrix_to_quaternion(np.asarray(R, np.float64))), dtype=torch.float32),
        edge_static=torch.from_numpy(edge_static),
        node_static=torch.from_numpy(ldeg[:, None]),
    )


def initial_rotations(n: int, i: np.ndarray, j: np.ndarray, R: np.ndarray, w: np.ndarray, root: int = 0,
                      init: str = "l1-irls") -> np.ndarray:
    """``(n, 3, 3)`` scan -> world rotations of the classical initialiser ``init`` (one of :data:`INITS`)."""
    from mdgd_pyg.sync.irls import irls_rotations, l1ra, spanning_tree_rotations

    if init not in INITS:
        raise ValueError(f"mdgd-rot init must be one of {INITS}, not {init!r}")
    if init == "hara":
        from mdgd_pyg.sync.hara import hara_rotations

        return hara_rotations(n, i, j, R, w, root=root)[0]
    R0 = spanning_tree_rotations(n, i, j, R, w, root)
    if init == "tree":
        return R0
    if init == "rotavg":
        R0 = l1ra(n, i, j, R, w, R0, root, iters=10, tol=1e-3)
        return irls_rotations(n, i, j, R, w, R0, root, "l1/2", 5.0, 100, 1e-3)[0]
    return irls_rotations(n, i, j, R, w, R0, root, "l1", 5.0, 100, 1e-3)[0]


def default_rot_model() -> torch.nn.Module:
    """The shipped :class:`~mdgd_pyg.nn.RotationSyncNet` (eval mode), loaded on first use."""
    if "rot" not in _DEFAULT:
        from mdgd_pyg.weights import load_rot_net

        _DEFAULT["rot"] = load_rot_net()
    return _DEFAULT["rot"]


def set_default_rot_model(model: torch.nn.Module | None) -> None:
    """Use ``model`` wherever ``"mdgd-rot"`` gets no ``model=``; ``None`` goes back to the shipped weights."""
    _DEFAULT.pop("rot", None)
    if model is not None:
        _DEFAULT["rot"] = model


@register_method("mdgd-rot")
def _mdgd_rot(prob: SyncProblem, init: str = "l1-irls", model: torch.nn.Module | None = None, polish: int = 0,
              threads: int = 1, seed: int = 0, inlier_deg: float = 5.0, robust_translation: int = 0,
              translation_scale: float = 0.1) -> SyncOutput:
    """Classical ``init`` + learned refinement (module docstring) + weighted LS translations."""
    from mdgd_pyg.sync.methods import _irls_trans_weight, _with_translation

    R0 = initial_rotations(prob.n, prob.i, prob.j, prob.R, prob.w, prob.root, init)
    net = model if model is not None else default_rot_model()
    inputs = rotation_inputs(prob.n, prob.i, prob.j, prob.R, R0, seed=seed)
    prev = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with torch.no_grad():
            q, weights = net(*inputs.args())
    finally:
        torch.set_num_threads(prev)
    R_abs = np.asarray(quaternion_to_matrix(q.double()).numpy())
    w = weights[-1].double().numpy() if weights else np.ones(prob.num_edges)
    if polish:
        from mdgd_pyg.sync.irls import irls_rotations

        R_abs = irls_rotations(prob.n, prob.i, prob.j, prob.R, prob.w * np.maximum(w, 1e-6), R_abs, prob.root,
                               "l1/2", 5.0, polish, 1e-4, unweighted_start=False)[0]
    R_abs = R_abs[prob.root].T[None] @ R_abs  # the root at the identity (R_i^T R_j is unchanged)
    # Translations as the IRLS methods weigh them (methods._irls_trans_weight), times the learned gate.
    wt, _ = _irls_trans_weight(prob, R_abs, inlier_deg)
    P = _with_translation(prob, R_abs, wt * w, robust_translation, translation_scale)
    return SyncOutput(P, weight=w, info={"init": init})
