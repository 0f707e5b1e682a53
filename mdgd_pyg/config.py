"""The settings of one registration run: :class:`PipelineConfig` (no torch import: the CLI parses with it).

The pipeline (:func:`mdgd_pyg.pipeline.register_scans`) and the training cache (:mod:`mdgd_pyg.train.cache`) take
the same object, so the networks are trained on what the pipeline computes at inference.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

__all__ = ["PipelineConfig", "GRAPH_MODES", "FINE_MODES", "MIN_INLIERS", "MIN_POINTS", "AUTO_ALL_PAIRS",
           "FREE_SPACE_TRUST", "FREE_SPACE_FLOOR", "FREE_SPACE_SPREAD"]

GRAPH_MODES = ("sparse", "full", "pruned")
FINE_MODES = ("off", "pairwise", "joint")
MIN_INLIERS = 10  # RANSAC reports success from 3 inliers; chance alignments of FPFH matches reach ~5-8
MIN_POINTS = 10  # fewer points cannot give normals, FPFH or a pose
#: free_space="auto": the test is trusted when the strong pairs' median violation is at most this; the threshold
#: is then max(FREE_SPACE_FLOOR, FREE_SPACE_SPREAD * that median) (docs/method.md §17.1)
FREE_SPACE_TRUST, FREE_SPACE_FLOOR, FREE_SPACE_SPREAD = 0.03, 0.05, 5.0
AUTO_ALL_PAIRS = 60  # candidates="auto": every pair is matched up to this many scans, grown candidates above


# The synchronisers mdgd_pyg.sync registers itself (tests/test_background_import.py checks they equal its METHODS):
# the pipeline checks a name against them before any work without importing torch and PyG; another name is looked
# up in mdgd_pyg.sync.METHODS (methods added with register_method).
SYNC_METHODS = ("mdgd", "lits", "lits-rot", "spectral", "eig-se3", "hr-irls", "rotavg", "l1-irls", "hara", "gtsam",
                "shonan", "mdgd-rot")


@dataclass(frozen=True)
class PipelineConfig:
    """Settings of :func:`~mdgd_pyg.pipeline.register_scans` (all have defaults; override with
    :meth:`replace` or keyword arguments of ``register_scans``).

    Attributes:
        voxel_size: down-sampling voxel in scan units; ``None``: the median of the per-scan
            :func:`~mdgd_pyg.frontend.descriptors.default_voxel_size`.
        max_keypoints: keypoints per scan for matching.
        k: top-k partners per scan for ``graph="sparse"`` (``k_eff = min(k, N / 2)``, at least 1).
        graph: ``"sparse"`` (row-wise top-k of the overlap score), ``"full"`` (all pairs) or ``"pruned"`` (all
            pairs, then those whose registered clouds agree: median NN residual below ``prune_voxels`` voxels).
        sync: a method of :func:`mdgd_pyg.sync.synchronize`: ``"mdgd"`` (the shipped learned synchroniser; its
            ``edge_conf`` overlap is then the OverlapNet's estimate whatever ``overlap`` ranks the pairs) or a
            classical one such as ``"hr-irls"``.
        overlap: the pair ranking: ``"count"`` (training-free), ``"learned"`` (the shipped OverlapNet) or a
            callable ``(stats: PairStatistics, features) -> (N, N)``.
        seed: keypoint sampling (``seed + i`` for scan ``i``) and RANSAC seed.
        on_bad_input: ``"skip"`` (warn and go on) or ``"raise"`` for unreadable / empty / non-finite scans.
        icp: refine each registered pair by point-to-plane ICP on the down-sampled clouds.
        min_inliers: a registered pair enters the pose graph only with at least this many RANSAC inliers.
        free_space: a registered pair whose pose puts more than this fraction of one scan's points in the space the
            other scan's sensor saw through (:mod:`mdgd_pyg.frontend.visibility`, docs/method.md §17) is left out
            of the pose graph ("free-space conflict"). ``"auto"`` (default): measured on every registered pair
            (10-40 ms a pair) and calibrated on the data: the test is on only when the strong pairs (at least
            ``LINK_STRONG * min_inliers`` inliers, nearly always right) agree with their scans' origins as
            viewpoints (median of their violations at most ``FREE_SPACE_TRUST``), with the threshold
            ``max(FREE_SPACE_FLOOR, FREE_SPACE_SPREAD * that median)``; a weak pair that joins two groups and
            passes the test then counts as verified (§19). On the real kitchen and the outdoor LiDAR half it turns
            on (strong pairs' median 0.016 each); on the Stanford bunny, whose origin is not the scanner (0.09), it
            stays off. A number ``F > 0``: always on at ``F``; 0: off, and
            not measured.
        bridge: sparse graph only: when the registered pairs leave the scans in several groups, also try the
            best-scoring pairs between groups (at most ``k_eff`` per group and round).
        ground_search: where the free-space test is on, search pairs across the graph's cuts (groups still apart
            after bridging, joins that rest on one weak pair) whose scans both stand on a ground plane, over yaw and
            ground translation without descriptors (:mod:`mdgd_pyg.frontend.ground_search`, docs/method.md §24); a
            pose enters only when it is unique, overlaps off the ground and passes the free-space test.
        fine: the last stage, from the synchronised poses: ``"joint"`` (default; every overlapping pair, not only
            the graph's, at finer and finer resolution, all poses optimised together on a robust point-to-plane
            objective, :mod:`mdgd_pyg.fine`), ``"pairwise"`` (``refine`` rounds of ICP of the used pairs, then
            synchronise again) or ``"off"``.
        refine: rounds of the pairwise refinement (``fine="pairwise"``); 0 switches it off.
        refine_voxels: the pairwise refinement's ICP correspondence distance, in voxels.
        ransac_iterations, ransac_confidence: RANSAC's stopping rule.
        sc2: second-order spatial compatibility (SC²-PCR, :mod:`mdgd_pyg.frontend.compatibility`, docs/method.md
            §20) in the pairwise registration: ``"off"``; ``"weak"`` (default): it re-checks a RANSAC pose with fewer
            than ``3 * min_inliers`` inliers and replaces it when it finds more; ``"all"``: its pose competes with
            RANSAC's in every pair (about 25 ms a pair). On the real-data suite ``"weak"`` placed one more scan of
            two sparse LiDAR subsets (``lidar/every2`` 0.64 -> 0.75 of pairs within 2° / 0.3 m, ``lidar/every5``
            0.67 -> 1.00) and changed nothing else (``benchmarks/results/real.md``).
        prune_voxels, prune_range_voxels: the Pruned rule (LMPR's 5 cm of 20 cm at 2.5 cm voxels, scaled to the
            voxel size; docs/method.md §12.2).
        candidates: which pairs get matched: ``"auto"`` (default): all pairs up to ``AUTO_ALL_PAIRS`` scans, grown
            candidates above; ``"grow"``: grown candidates at any size (each scan matched with its 5 most similar
            scans by a global descriptor and the next scan in the input order, then, round after round, with the
            strong partners of its strong partners by the full matches: :func:`~mdgd_pyg.frontend.retrieval.grow_pairs`,
            docs/method.md §16.1); ``"all"``: every pair; an int ``m``: each scan's ``m`` best partners by the
            global descriptor and a matching screen (:mod:`mdgd_pyg.frontend.retrieval`), ``O(N m)`` pairs. On a
            generated floor of 8 look-alike rooms (200 scans) the grown candidates kept 0.974 of the overlapping
            pairs of the all-pairs top-k graph and matched 0.11 of all pairs, the screen at ``m = 30`` 0.916 with
            0.18 (and a screened 90-scan shortlist per scan); the floor's 200 scans took 155.9 s against 231.0 s
            (``benchmarks/results/retrieval.md``, ``scale.md``).
        sequential: scan sets taken along a trajectory are numbered in order (0: off). With the screen (an int
            ``candidates``) each scan is also a candidate of the next ``sequential`` scans in the input order: on a
            generated floor of 200 scans, 3 raised the candidates' recall of the pairs with GT overlap >= 0.3 from
            0.79 to 0.86 for 3 % more pairs; a pair whose global descriptors differ (GT overlap 0.68, bag-of-words
            rank 105) split a room. Grown candidates seed with the next scan only (when ``sequential >= 1``): the
            growth reaches further neighbours along the strong pairs between them.
        screen: keypoints per scan of the retrieval's matching screen, which ranks each scan's ``3 m``
            bag-of-words neighbours before its ``m`` candidates are kept (:mod:`mdgd_pyg.frontend.retrieval`); 0: the
            bag of words alone.
        threads: torch and Open3D threads inside each pairwise-registration / ICP job (1: Open3D's ICP is only
            reproducible with one thread).
        feature_threads: threads of each job whose result does not depend on them: features and the fine stage's
            pyramids (normals, FPFH and voxel grids are per point) and matching (a matrix product over 33
            descriptor dimensions and row / column maxima: bit-identical matches with 1 and 2 threads on the
            kitchen, 1.6-1.8x faster with 2); 0: all of the machine's cores for jobs run one after another, 1 on an
            executor (:meth:`job_threads`). Without an executor it is also how many one-thread jobs run at once on
            threads of this process (reading, matching, registration, ICP, the screen, pyramids; not FPFH, which
            holds the GIL): 1 runs every job one after another (docs/architecture.md, "Threads").
        progress: show progress bars (stderr).
    """

    voxel_size: float | None = None
    max_keypoints: int = 5000
    k: int = 10
    graph: str = "sparse"
    sync: str = "mdgd"
    overlap: str | Callable = "count"
    seed: int = 0
    on_bad_input: str = "skip"
    icp: bool = True
    min_inliers: int = MIN_INLIERS
    free_space: float | str = "auto"
    bridge: bool = True
    ground_search: bool = True
    fine: str = "joint"
    refine: int = 1
    refine_voxels: float = 1.0
    ransac_iterations: int = 50000
    ransac_confidence: float = 0.999
    sc2: str = "weak"
    prune_voxels: float = 2.0
    prune_range_voxels: float = 8.0
    candidates: int | str = "auto"
    screen: int = 500
    sequential: int = 3
    threads: int = 1
    feature_threads: int = 0
    progress: bool = True

    def __post_init__(self) -> None:
        if self.graph not in GRAPH_MODES:
            raise ValueError(f"graph must be one of {GRAPH_MODES}, got {self.graph!r}")
        if self.fine not in FINE_MODES:
            raise ValueError(f"fine must be one of {FINE_MODES}, got {self.fine!r}")
        if self.on_bad_input not in ("skip", "raise"):
            raise ValueError(f"on_bad_input must be 'skip' or 'raise', got {self.on_bad_input!r}")
        if not (callable(self.overlap) or self.overlap in ("count", "learned")):
            raise ValueError(f"overlap must be 'count', 'learned' or a callable, got {self.overlap!r}")
        if self.voxel_size is not None and not self.voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0, got {self.voxel_size}")
        if not (self.candidates in ("all", "auto", "grow") or (isinstance(self.candidates, int)
                                                                 and self.candidates >= 1)):
            raise ValueError(f"candidates must be 'all', 'auto', 'grow' or a positive int, got {self.candidates!r}")
        if self.free_space != "auto" and (isinstance(self.free_space, str) or not 0.0 <= self.free_space <= 1.0):
            raise ValueError(f"free_space must be 'auto' or a fraction in [0, 1] (0: off), got {self.free_space!r}")
        if self.sc2 not in ("off", "weak", "all"):
            raise ValueError(f"sc2 must be 'off', 'weak' or 'all', got {self.sc2!r}")
        if self.sequential < 0:
            raise ValueError(f"sequential must be >= 0 scans (0: off), got {self.sequential}")
        if self.screen < 0:
            raise ValueError(f"screen must be >= 0 keypoints (0: no screen), got {self.screen}")
        if self.threads < 1 or self.feature_threads < 0:
            raise ValueError(f"threads must be >= 1 and feature_threads >= 0, got {self.threads}, "
                             f"{self.feature_threads}")

    def replace(self, **changes: Any) -> PipelineConfig:
        """A copy with ``changes`` (unknown names raise ``TypeError`` naming them)."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise TypeError(f"unknown pipeline setting(s): {', '.join(sorted(unknown))}")
        return replace(self, **changes)

    def measures_free_space(self) -> bool:
        """Whether registered pairs get their free-space violation measured (``"auto"`` or a threshold)."""
        return self.free_space == "auto" or self.free_space > 0

    def job_threads(self, executor: Any = None) -> int:
        """Threads of each job whose result does not depend on them (features; without an executor also how many
        one-thread jobs run at once here): ``feature_threads``, or when it is 0 every core in this process and one
        each on an ``executor``'s workers."""
        import os

        return self.feature_threads or (1 if executor is not None else os.cpu_count() or 1)

    def candidate_mode(self, n: int) -> tuple[str, int | None]:
        """How the pairs of ``n`` scans are chosen for matching: ``("all", None)`` every pair, ``("grow", None)``
        grown from seeds (:func:`~mdgd_pyg.frontend.retrieval.grow_pairs`) or ``("screen", m)`` each scan's ``m``
        best by the bag of words and the screen."""
        if self.candidates == "all" or (self.candidates == "auto" and n <= AUTO_ALL_PAIRS):
            return "all", None
        if self.candidates in ("auto", "grow"):
            return ("all", None) if n <= 2 else ("grow", None)
        m = int(self.candidates)
        return ("all", None) if m >= n - 1 else ("screen", m)

    def as_dict(self) -> dict[str, Any]:
        """Plain values (a callable ``overlap`` by its name), e.g. for ``report.json``."""
        d = asdict(self)
        if callable(self.overlap):
            d["overlap"] = getattr(self.overlap, "__name__", repr(self.overlap))
        return d
