"""What the fine-registration stage returns: :class:`FineResult` and its :class:`FinePair` records."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["FinePair", "FineResult"]


@dataclass(frozen=True)
class FinePair:
    """One overlapping pair ``i < j`` at the finest resolution.

    ``overlap``: fraction of the smaller scan's points with a correspondence; ``n_corr``: correspondences;
    ``before`` / ``after``: median point-to-plane distance (scan units) of the correspondences at the global and at
    the fine poses; ``in_graph``: the pair was an edge of the synchronised pose graph.
    """

    i: int
    j: int
    overlap: float
    n_corr: int
    before: float
    after: float
    in_graph: bool = False

    def as_dict(self) -> dict:
        return {"i": self.i, "j": self.j, "overlap": self.overlap, "n_corr": self.n_corr, "before": self.before,
                "after": self.after, "in_graph": self.in_graph}


@dataclass
class FineResult:
    """The fine stage's output for ``N`` scans.

    Attributes:
        mode: ``"joint"``.
        poses: ``(N, 4, 4)`` scan->world after the stage (the global pose where a scan was kept).
        moved_deg, moved: ``(N,)`` how far each scan moved: rotation (degrees) and translation of its centroid
            (scan units).
        status: ``N`` strings: ``"refined"``, ``"root"`` (held: the gauge), ``"kept: no overlap at the fine
            resolution"``, ``"not placed"``; a degenerate scan adds ``"; degenerate: ..."``.
        pairs: :class:`FinePair` per overlapping pair at the finest scale.
        scales: the resolutions used, coarse to fine (scan units); with a resolution per group, the main group's
            (group 0).
        group_scales: group -> its resolutions, where each group of placed scans was refined at its own (else
            empty).
        iterations: accepted Gauss-Newton steps; rejected: steps refused because they raised the cost.
        points: ``N`` arrays ``(K_i, 3)`` float32: a uniform sample of each scan's points at the finest scale (up
            to ``JointSettings.report_points``, none for scans outside the main group), in the scan's frame.
        residual: ``N`` arrays ``(K_i,)``: the distance of the nearest other scan's point from each of those
            points' tangent plane at the fine poses (``nan``: no other scan near), see
            :func:`mdgd_pyg.metrics.crispness`.
        crispness_before, crispness_after, crispness_gt: :meth:`mdgd_pyg.metrics.Crispness.as_dict` at the
            global poses, the fine poses and the ground truth (empty unless given).
        notes: one line per scan left at its global pose or degenerate.
    """

    mode: str
    poses: np.ndarray
    moved_deg: np.ndarray
    moved: np.ndarray
    status: list[str]
    pairs: list[FinePair]
    scales: tuple[float, ...]
    iterations: int = 0
    rejected: int = 0
    points: list = field(default_factory=list, repr=False)
    residual: list = field(default_factory=list, repr=False)
    crispness_before: dict = field(default_factory=dict)
    crispness_after: dict = field(default_factory=dict)
    crispness_gt: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    group_scales: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """Plain values for ``report.json`` (no clouds)."""
        return {"mode": self.mode, "scales": list(self.scales),
                **({"group_scales": {str(g): list(v) for g, v in self.group_scales.items()}}
                   if self.group_scales else {}),
                "iterations": self.iterations,
                "rejected": self.rejected, "moved_deg": np.asarray(self.moved_deg).tolist(),
                "moved": np.asarray(self.moved).tolist(), "status": list(self.status),
                "pairs": [p.as_dict() for p in self.pairs], "crispness_before": self.crispness_before,
                "crispness_after": self.crispness_after, "crispness_gt": self.crispness_gt,
                "notes": list(self.notes)}
