"""Pair scores that rank which pairs to register: the training-free :func:`count_overlap_score` (defined with the
match statistics it scores, in :mod:`mdgd_pyg.frontend.matching`, so the front end's retrieval screen can use it),
symmetrised."""

from __future__ import annotations

import numpy as np

from mdgd_pyg.frontend.matching import count_overlap_score

__all__ = ["count_overlap_score", "symmetric_score"]


def symmetric_score(score: np.ndarray) -> np.ndarray:
    """``(S + S^T) / 2`` with a zero diagonal: ``(N, N)`` float64 (a pair is ranked once, whichever way)."""
    score = np.asarray(score, dtype=np.float64)
    score = 0.5 * (score + score.T)
    np.fill_diagonal(score, 0.0)
    return score
