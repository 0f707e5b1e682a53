r"""Cycle consistency of relative rotations: per measurement, how well the triangles through it close
(docs/method.md §22.2). The evidence a camera graph has about each measurement without any estimate.

Library convention: measurement ``e`` says ``R_ij ~ R_i^T R_j`` (``i = i[e]``, ``j = j[e]``). For a third node
``c`` adjacent to both, the triangle error is the angle between ``R_ij`` and ``R_ic R_cj``. An inlier closes most
of its triangles to the noise level whatever the outlier rate, an outlier almost none (unless two outliers agree).

Third nodes are sampled (``samples`` draws of a random neighbour of ``i``, kept when it is also a neighbour of
``j``), so the cost is ``O(E * samples)`` and memory is bounded by ``chunk``: a 5 000-camera graph with 600 k
measurements takes seconds.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["cycle_features", "log_angle", "CYCLE_FEATURES"]

CYCLE_FEATURES = ("found", "min", "q25", "median", "closed")


def _angle(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    c = (np.einsum("...ij,...ij->...", A, B) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def cycle_features(n: int, i: np.ndarray, j: np.ndarray, R: np.ndarray, samples: int = 32, close_deg: float = 5.0,
                   seed: int = 0, chunk: int = 40_000) -> np.ndarray:
    """``(E, 5)`` float32 per measurement: ``found`` (triangles found / ``samples``), ``min``, ``q25`` and
    ``median`` triangle error (degrees; 180 when none was found) and ``closed`` (share of the found triangles
    within ``close_deg``). Parallel measurements of one pair: the lookup uses the last one given."""
    i = np.asarray(i, dtype=np.int64)
    j = np.asarray(j, dtype=np.int64)
    E = i.size
    a = np.concatenate((i, j))
    b = np.concatenate((j, i))
    Rab = np.concatenate((R, R.transpose(0, 2, 1)))
    key = a * n + b
    order = np.argsort(key, kind="stable")
    skey = key[order]
    # CSR of the symmetric graph (neighbours of each node).
    nbr_order = np.argsort(a, kind="stable")
    nbrs = b[nbr_order]
    start = np.searchsorted(a[nbr_order], np.arange(n + 1))
    deg = np.diff(start)
    rng = np.random.default_rng(seed)
    out = np.empty((E, len(CYCLE_FEATURES)), dtype=np.float32)
    for s0 in range(0, E, chunk):
        e = np.arange(s0, min(E, s0 + chunk))
        ii, jj = i[e], j[e]
        c = nbrs[start[ii][:, None] + (rng.random((e.size, samples)) * deg[ii][:, None]).astype(np.int64)]
        kcj = c * n + jj[:, None]
        pos = np.minimum(np.searchsorted(skey, kcj), skey.size - 1)
        ok = (skey[pos] == kcj) & (c != jj[:, None])
        # R_ic from the (i, c) measurement: its key is ii * n + c.
        kic = ii[:, None] * n + c
        pic = np.minimum(np.searchsorted(skey, kic), skey.size - 1)
        ok &= skey[pic] == kic
        err = np.full((e.size, samples), np.inf)
        if ok.any():
            r, k = np.nonzero(ok)
            Ric = Rab[order[pic[r, k]]]
            Rcj = Rab[order[pos[r, k]]]
            err[r, k] = _angle(R[e[r]], Ric @ Rcj)
        found = ok.sum(1)
        srt = np.sort(err, 1)
        for col, p in ((1, 0.0), (2, 0.25), (3, 0.5)):  # quantiles of the found errors, 180 when none
            idx = np.clip(np.floor(p * (found - 1)).astype(np.int64), 0, samples - 1)
            out[e, col] = np.where(found > 0, srt[np.arange(e.size), idx], 180.0)
        out[e, 0] = found / samples
        out[e, 4] = np.where(found > 0, (err <= close_deg).sum(1) / np.maximum(found, 1), 0.0)
    return out


def log_angle(deg: np.ndarray | float) -> np.ndarray:
    """The angle feature the network sees: ``log(1 + deg / 1°) / log(181)`` (0 at 0°, 1 at 180°)."""
    return np.log1p(np.asarray(deg)) / math.log(181.0)
