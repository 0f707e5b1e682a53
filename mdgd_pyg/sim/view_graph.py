r"""Synthetic camera view graphs with the statistics of 1DSfM scenes (Wilson & Snavely, ECCV 2014): the training
and test data of the learned rotation synchroniser ``mdgd-rot`` (docs/method.md §22).

What a 1DSfM scene looks like, and what this generator draws (per graph, from ``rng``):

* **cameras** photograph one landmark from the ground: a heading (yaw) on an arc of ``arc`` degrees
  (90-360), pitch ``N(0, 8°)``, roll ``N(0, 3°)``; world -> camera rotations ``R_k`` (Bundler's);
* **view graph**: pairs that see the same part of the landmark, i.e. of close heading. A pair's score is
  ``-|Δyaw| / s + 0.5 g`` (``g`` standard Gumbel noise, ``s`` a tenth of the arc); the ``density`` share of all
  pairs with the best scores is kept, plus a chain along the headings and 2 % random long pairs, so the graph is
  connected and not a pure band;
* **inlier noise**: a rotation about a random axis by ``|N(0, sigma)|`` with ``sigma`` 2-5°; a tenth of the
  inliers get 3 x that (1DSfM's error distribution is heavy-tailed);
* **outliers**: a share ``outlier`` (30-40 %) of the measurements is replaced: 70 % by a uniformly random
  rotation, 30 % by the true one composed with a random rotation of 10-180° (symmetric façades give
  structured, not uniform, outliers).

Conventions are :mod:`mdgd_pyg.sim.neurora`'s (``RR_e = R_j R_i^T`` for ``ij[e] = (i, j)``), so
:func:`~mdgd_pyg.sim.neurora.neurora_pose_graph` turns the result into a :class:`~mdgd_pyg.data.PoseGraph`.
"""

from __future__ import annotations

import math

import numpy as np

from mdgd_pyg.geometry import so3_exp
from mdgd_pyg.sim.neurora import RotationGraph

__all__ = ["sfm_view_graph", "sfm_settings"]


def _exp(w: np.ndarray) -> np.ndarray:
    return np.asarray(so3_exp(np.asarray(w, dtype=np.float64)))


def _axis_angle(rng: np.random.Generator, angle_rad: np.ndarray) -> np.ndarray:
    v = rng.normal(size=(angle_rad.size, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True) * angle_rad[:, None]


def _random_rotations(rng: np.random.Generator, m: int) -> np.ndarray:
    q = rng.normal(size=(m, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1).reshape(m, 3, 3)


def sfm_view_graph(rng: np.random.Generator, n: int, density: float, outlier: float, sigma_deg: float,
                   arc_deg: float = 360.0) -> RotationGraph:
    """One view graph of ``n`` cameras with about ``density * n (n - 1) / 2`` measurements (module docstring)."""
    if n < 3:
        raise ValueError(f"sfm_view_graph: n must be >= 3, got {n}")
    yaw = np.sort(rng.uniform(0.0, math.radians(arc_deg), n))
    pitch = rng.normal(0.0, math.radians(8.0), n)
    roll = rng.normal(0.0, math.radians(3.0), n)
    z, x = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    # camera -> world: heading about the vertical, then pitch, then roll about the optical axis.
    Rcw = _exp(yaw[:, None] * z) @ _exp(pitch[:, None] * x) @ _exp(roll[:, None] * z)
    R = Rcw.transpose(0, 2, 1)  # world -> camera (Bundler)

    iu, ju = np.triu_indices(n, 1)
    dyaw = np.abs(yaw[ju] - yaw[iu])
    if arc_deg >= 360.0:
        dyaw = np.minimum(dyaw, 2 * math.pi - dyaw)
    s = math.radians(arc_deg) / 10.0
    score = -dyaw / s + 0.5 * rng.gumbel(size=dyaw.size)
    m = int(round(density * iu.size))
    keep = np.zeros(iu.size, dtype=bool)
    keep[np.argsort(-score, kind="stable")[:m]] = True
    keep[rng.random(iu.size) < 0.02 * density] = True  # a few long pairs
    chain = np.arange(n - 1)  # consecutive headings: pair (k, k+1) sits at this triangular index
    keep[chain * n - chain * (chain + 1) // 2 + 0] = True  # (k, k+1) is the first pair of row k
    pi_, pj = iu[keep], ju[keep]
    perm = rng.permutation(pi_.size)
    pi_, pj = pi_[perm], pj[perm]
    E = pi_.size
    RR = R[pj] @ R[pi_].transpose(0, 2, 1)

    ang = np.abs(rng.normal(size=E)) * math.radians(sigma_deg)
    ang[rng.random(E) < 0.1] *= 3.0
    RR = _exp(_axis_angle(rng, ang)) @ RR
    bad = rng.permutation(E)[: int(round(outlier * E))]
    uniform = rng.random(bad.size) < 0.7
    RR[bad[uniform]] = _random_rotations(rng, int(uniform.sum()))
    sb = bad[~uniform]
    RR[sb] = _exp(_axis_angle(rng, np.radians(rng.uniform(10.0, 180.0, sb.size)))) @ RR[sb]
    inlier = np.ones(E, dtype=bool)
    inlier[bad] = False
    return RotationGraph(R_gt=R, ij=np.stack((pi_, pj), 1), RR=RR, inlier=inlier)


def sfm_settings(rng: np.random.Generator, n_range: tuple[int, int] = (100, 1000),
                 max_edges: int | None = None) -> dict:
    """One draw of the 1DSfM-like settings: ``n`` in ``n_range``, density 5-60 %, outliers 30-40 %, noise 2-5°,
    arc 90-360°. ``max_edges`` lowers the density of a large draw so the graph stays below that many pairs."""
    n = int(rng.integers(n_range[0], n_range[1] + 1))
    density = float(rng.uniform(0.05, 0.6))
    if max_edges is not None:
        density = min(density, max_edges / (n * (n - 1) / 2))
    return {"n": n, "density": density, "outlier": float(rng.uniform(0.3, 0.4)),
            "sigma_deg": float(rng.uniform(2.0, 5.0)), "arc_deg": float(rng.choice([90.0, 180.0, 270.0, 360.0]))}
