"""What :func:`~mdgd_pyg.pipeline.register_scans` returns: :class:`RegistrationResult` and its :class:`PairRecord`s."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["PairRecord", "RegistrationResult"]


@dataclass(frozen=True)
class PairRecord:
    """One unordered pair ``i < j`` of the scene.

    ``T_ij`` (4x4, maps scan j into scan i) and the registration fields are ``None`` for pairs that were not
    registered. ``flag`` is ``""`` for a pair used in the pose graph, otherwise why it was not
    (``"not chosen"``, ``"registration failed"``, ``"too few inliers"``, ``"free-space conflict"``, ``"pruned"``,
    ``"unverified link"``: a weak pair that alone would have joined two groups,
    :func:`~mdgd_pyg.pipeline.stages.verify_links`).
    ``bridge``: registered to join groups the top-k pairs left apart. ``residual``: median NN distance
    (``graph="pruned"`` only). ``free_space``: the fraction of one scan's points that ``T_ij`` puts in the other's
    observed free space (:func:`~mdgd_pyg.frontend.visibility.free_space_violation`; ``None`` unless
    ``free_space > 0`` and the scans have viewpoints). ``revoted``: RANSAC's pose failed the free-space test and
    the pose is the translation re-vote's (:func:`~mdgd_pyg.pipeline.stages.revote_conflicts`). ``ground_searched``:
    the pose is the ground-plane search's, found without matches
    (:func:`~mdgd_pyg.pipeline.stages.ground_search_bridges`).
    """

    i: int
    j: int
    n_matches: int
    consistency: float
    overlap: float
    chosen: bool = False
    T_ij: np.ndarray | None = None
    icr: float | None = None
    ipr: float | None = None
    n_inliers: int | None = None
    ok: bool | None = None
    residual: float | None = None
    bridge: bool = False
    flag: str = "not chosen"
    free_space: float | None = None
    revoted: bool = False
    ground_searched: bool = False

    def as_dict(self, names: Sequence[str] | None = None) -> dict[str, Any]:
        d = {
            "i": self.i, "j": self.j, "n_matches": self.n_matches, "consistency": self.consistency,
            "overlap": self.overlap, "chosen": self.chosen, "icr": self.icr, "ipr": self.ipr,
            "n_inliers": self.n_inliers, "ok": self.ok, "residual": self.residual, "bridge": self.bridge,
            "flag": self.flag, "free_space": self.free_space, "revoted": self.revoted,
            "ground_searched": self.ground_searched,
            "T_ij": None if self.T_ij is None else np.asarray(self.T_ij).tolist(),
        }  # fmt: skip
        if names is not None:
            d["name_i"], d["name_j"] = names[self.i], names[self.j]
        return d


@dataclass
class RegistrationResult:
    """What :func:`~mdgd_pyg.pipeline.register_scans` found.

    Attributes:
        names: ``N`` scan names after skipping bad inputs: file names (``bun000.ply``; the path relative to the
            files' common folder when two share a name), the caller's ``names``, or ``scan_<k>`` for arrays.
        poses: ``(N, 4, 4)`` scan->world; identity for unplaced scans.
        placed: ``(N,)`` bool, the scan is in a registered component of >= 2 scans.
        component: ``(N,)`` int, connected component of the pose graph (0 = the largest).
        pairs: one :class:`PairRecord` per matched (candidate) pair ``i < j``: every pair unless candidate
            retrieval left some out (``candidates``).
        edges: ``(2, E)`` directed edges of the pose graph (``[s, t]``, ``rel_pose = T_ts``).
        times: seconds per stage (``read``, ``features``, ``candidates``, ``matching``, ``overlap``, ``graph``,
            ``pairwise``, ``init``, ``sync``, ``refine`` when on, ``total``).
        graph: the :class:`~mdgd_pyg.data.PoseGraph` that was synchronised (edges of registered pairs).
        points: ``N`` downsampled scans in their own frames, ``(K_i, 3)`` (for the merged cloud and figures).
        voxel_size: the voxel size used (scan units).
        scale: the scene's translation scale (scan units).
        overlap: ``(N, N)`` the score that ranked the pairs.
        skipped: ``(input, reason)`` for every input that was not used.
        warnings: one line per problem (skipped inputs, unplaced scans, identical scans).
        config: the :class:`~mdgd_pyg.config.PipelineConfig` of the run.
        sources: ``N`` absolute paths of the scans' files (``None`` for arrays and clouds), for ``--resume``.
        cache_dir: the job cache's folder when the run used one.
        fine: the joint fine stage's :class:`~mdgd_pyg.fine.FineResult` (``None`` with ``fine="off"`` or
            ``"pairwise"``).
        free_space: how the free-space test was set (``threshold``, 0 when off; ``n_strong``, ``median``, ``note``;
            :func:`~mdgd_pyg.pipeline.stages.calibrate_free_space`), empty when not measured.
        quality: ``{"crispness": {...}}`` (:meth:`mdgd_pyg.metrics.Crispness.as_dict` of the final poses) and, when
            ground truth was given, ``"crispness_gt"``; empty when not computed.
    """

    names: list[str]
    poses: np.ndarray
    placed: np.ndarray
    component: np.ndarray
    pairs: list[PairRecord]
    edges: np.ndarray
    times: dict[str, float]
    graph: Any
    points: list[np.ndarray]
    voxel_size: float
    scale: float
    overlap: np.ndarray = field(repr=False, default=None)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    config: Any = None
    sources: list[str | None] = field(default_factory=list)
    cache_dir: str | None = None
    fine: Any = None
    quality: dict = field(default_factory=dict)
    free_space: dict = field(default_factory=dict)

    @property
    def num_scans(self) -> int:
        return len(self.names)

    def pair(self, i: int, j: int) -> PairRecord:
        """The record of the unordered pair ``{i, j}``."""
        a, b = min(i, j), max(i, j)
        for p in self.pairs:
            if p.i == a and p.j == b:
                return p
        raise KeyError((i, j))

    def unplaced(self) -> list[str]:
        return [n for n, ok in zip(self.names, self.placed, strict=True) if not ok]

    def to_open3d_pose_graph(self, information: np.ndarray | None = None):
        """The pose graph as an ``open3d.pipelines.registration.PoseGraph``: one node per scan (its scan->world
        pose), one edge per registered pair of placed scans (``T_ts`` from source ``s`` to target ``t``).
        ``information``: ``(E, 6, 6)`` per edge of :attr:`edges` (default identity; see
        :func:`mdgd_pyg.io.open3d_interop.edge_information` to compute Open3D's from the scans)."""
        from mdgd_pyg.io.open3d_interop import to_open3d_pose_graph

        return to_open3d_pose_graph(self.poses, self.edges, self.graph.rel_pose.numpy(), self.placed, information)

    def transformed_clouds(self, colors: np.ndarray | None = None) -> list:
        """The placed scans' down-sampled points in world coordinates, one ``open3d.geometry.PointCloud`` per
        placed scan (in :attr:`names` order, unplaced scans left out). ``colors``: ``(N, 3)`` in ``[0, 1]``."""
        from mdgd_pyg.io.open3d_interop import transformed_clouds

        idx = np.flatnonzero(self.placed)
        cols = None if colors is None else np.asarray(colors)[idx]
        return transformed_clouds([self.points[i] for i in idx], self.poses[idx], colors=cols)
