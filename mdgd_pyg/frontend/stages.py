"""The front end of one scene as three stages over the jobs of :mod:`mdgd_pyg.frontend.jobs`:
features per scan, matching statistics per pair, registration per pair.

The pipeline (:func:`mdgd_pyg.pipeline.register_scans`) and the training cache (:mod:`mdgd_pyg.train.cache`) both
run these, with the same :class:`~mdgd_pyg.config.PipelineConfig`, so the networks are trained on what inference
computes. Each stage maps one job function over its items with :func:`~mdgd_pyg.frontend.jobmap.map_jobs`: in
order, in this process, or on any ``executor`` with a ``concurrent.futures``-style ``map(fn, *iterables)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np

from mdgd_pyg.config import PipelineConfig
from mdgd_pyg.errors import ScanReadError
from mdgd_pyg.frontend.descriptors import ScanFeatures
from mdgd_pyg.frontend.jobmap import TRIM_EVERY, cached_map_jobs, map_jobs, progress_bar, release_memory, thread_split
from mdgd_pyg.frontend.jobs import PairMatch, PairRegistration, features_job, match_job, register_job
from mdgd_pyg.io.sources import ScanSource, load_points, source_digest

if TYPE_CHECKING:  # torch: reading and the features need none (docs/architecture.md, background import)
    from mdgd_pyg.frontend.matching import Matches

# map_jobs, thread_split, cached_map_jobs, progress_bar, release_memory and TRIM_EVERY live in frontend.jobmap (which
# frontend.retrieval imports without this module); they are re-exported here for the callers that import them from here
__all__ = ["map_jobs", "thread_split", "cached_map_jobs", "progress_bar", "release_memory", "TRIM_EVERY",
           "SceneFeatures", "PairStatistics", "scene_voxel_and_spacing", "median_voxel_and_spacing",
           "compute_scene_features", "match_scene_pairs", "register_scene_pairs", "Pair"]

Pair = tuple[int, int]  # an unordered pair of scan indices, i < j


def _capture(fn: Callable, *args) -> Any:
    """Run a job, returning a :class:`ScanReadError` instead of raising it (one bad scan must not stop the map)."""
    try:
        return fn(*args)
    except ScanReadError as err:
        return err


def scene_voxel_and_spacing(points: Sequence[ScanSource], workers: int = 1) -> tuple[float, float]:
    """The scene's voxel size and point spacing: medians of the per-scan
    :func:`~mdgd_pyg.frontend.descriptors.voxel_and_spacing` (one nearest-neighbour query per scan, on ``workers``
    threads; degenerate scans skipped: they are reported when their features fail). The pipeline's read stage
    measures the same per scan (:func:`mdgd_pyg.pipeline.inputs.read_job`)."""
    from mdgd_pyg.frontend.descriptors import voxel_and_spacing

    sizes, spacings = [], []
    for p in points:
        try:
            v, d = voxel_and_spacing(load_points(p), workers=workers)
        except ScanReadError:
            continue
        sizes.append(v)
        spacings.append(d)
    return median_voxel_and_spacing(sizes, spacings)


def median_voxel_and_spacing(voxels: Sequence[float], spacings: Sequence[float]) -> tuple[float, float]:
    """The scene's voxel size and point spacing from per-scan ones: medians over the scans that have both (NaN
    marks a scan without: not measured, or degenerate).

    Raises:
        ScanReadError: no scan has them.
    """
    v = np.asarray(voxels, dtype=np.float64)
    d = np.asarray(spacings, dtype=np.float64)
    ok = np.isfinite(v) & np.isfinite(d)
    if not ok.any():
        raise ScanReadError("no scan has enough spread to derive a voxel size; pass voxel_size (--voxel-size)")
    return float(np.median(v[ok])), float(np.median(d[ok]))


@dataclass
class SceneFeatures:
    """Features of the scans that gave some: ``features[k]`` is scan ``kept[k]`` of the input; ``failed`` holds
    ``(input index, ScanReadError)`` for the others."""

    features: list[ScanFeatures]
    kept: list[int]
    voxel_size: float
    failed: list[tuple[int, ScanReadError]] = field(default_factory=list)
    keys: list[str] | None = None  # cache keys of ``features`` (content + settings), when a cache is used
    spacing: float | None = None  # the scans' median point spacing, when the voxel size was derived from it


def compute_scene_features(points: Sequence[ScanSource], config: PipelineConfig,
                           viewpoints: Sequence[np.ndarray | None] | None = None,
                           normals: Sequence[np.ndarray | None] | None = None,
                           executor: Any = None, cache: Any = None,
                           voxel_spacing: tuple[float, float] | None = None,
                           digests: Sequence[str] | None = None) -> SceneFeatures:
    """Keypoints + FPFH of every scan (scan ``i`` sampled with seed ``config.seed + i``), at ``config.voxel_size``
    or the :func:`scene_voxel_and_spacing` (or the ``voxel_spacing`` the caller measured already).

    ``points``: one source per scan, its points or a :class:`~mdgd_pyg.io.sources.ScanFile` that the job reads.
    Scans whose features fail are listed in ``failed``, not raised. ``cache``: a
    :class:`~mdgd_pyg.frontend.cache.JobCache` (features keyed by the scan's content, ``digests`` when given,
    and the settings)."""
    n = len(points)
    if config.voxel_size is not None:
        voxel, spacing = float(config.voxel_size), None
    else:
        voxel, spacing = voxel_spacing or scene_voxel_and_spacing(points, config.job_threads())
    vps = list(viewpoints) if viewpoints is not None else [None] * n
    nrm = list(normals) if normals is not None else [None] * n
    threads = config.job_threads(executor)
    job = partial(_capture, features_job)
    items = [(points[i], voxel, config.max_keypoints, config.seed + i, vps[i], nrm[i], threads) for i in range(n)]
    keys = None
    if cache is not None:
        from mdgd_pyg.frontend.cache import digest

        content = list(digests) if digests is not None else [source_digest(p) for p in points]
        keys = [digest("features", content[i], voxel, config.max_keypoints, config.seed + i,
                       None if vps[i] is None else np.asarray(vps[i], dtype=np.float64),
                       None if nrm[i] is None else np.asarray(nrm[i])) for i in range(n)]
    out = cached_map_jobs(job, items, keys, "features", cache, executor, config.progress, "features")
    ok = [i for i, r in enumerate(out) if not isinstance(r, ScanReadError)]
    return SceneFeatures([out[i] for i in ok], ok, voxel,
                         [(i, r) for i, r in enumerate(out) if isinstance(r, ScanReadError)],
                         None if keys is None else [keys[i] for i in ok], spacing)


@dataclass
class PairStatistics:
    """The matching statistics of a scene's pairs, the input of every overlap score (``(N, N)`` symmetric, zero
    where a pair was not matched).

    Attributes:
        n_matches: ``(N, N)`` float64 mutual matches ``|C_uv|``.
        consistency: ``(N, N)`` float64 greedy-clique size of the matches.
        match_stats: ``(N, N, 8)`` float32 :data:`~mdgd_pyg.frontend.matching.MATCH_STAT_NAMES`.
        n_keypoints: ``(N,)`` keypoints per scan.
        ecdf_thresholds: ``(4,)`` the scene's eCDF thresholds (from its pooled match distances).
        matched: ``(N, N)`` bool, the pair was matched.

    Indexing by name (``stats["n_matches"]``) and ``keys()`` read the attributes, as overlap scorers written for the
    earlier dict do.
    """

    n_matches: np.ndarray
    consistency: np.ndarray
    match_stats: np.ndarray
    n_keypoints: np.ndarray
    ecdf_thresholds: np.ndarray
    matched: np.ndarray

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self.keys():
            raise KeyError(name)
        return getattr(self, name)

    def keys(self) -> tuple[str, ...]:
        return tuple(f.name for f in fields(self))

    @property
    def n(self) -> int:
        return len(self.n_keypoints)


def _pair_keys(kind: str, keys: Sequence[str] | None, pairs: Sequence[Pair], *settings: Any) -> list[str] | None:
    if keys is None:
        return None
    from mdgd_pyg.frontend.cache import digest

    return [digest(kind, keys[i], keys[j], *settings) for i, j in pairs]


def match_scene_pairs(features: Sequence[ScanFeatures], pairs: Sequence[Pair], voxel_size: float,
                      config: PipelineConfig, executor: Any = None, cache: Any = None,
                      keys: Sequence[str] | None = None, grow: bool = False,
                      ) -> tuple[dict[Pair, Matches], PairStatistics]:
    """Mutual matches and their statistics for ``pairs`` (eCDF thresholds from the scene's own pooled distances:
    FPFH distances are far below MDGD's YOHO values, docs/method.md §14.3). ``cache`` and ``keys`` (the features'
    cache keys, :attr:`SceneFeatures.keys`): matches of pairs computed before are read back.

    ``grow``: ``pairs`` are only the seeds (:func:`~mdgd_pyg.frontend.retrieval.seed_pairs`); after each round of
    matching, the strong partners of each scan's strong partners by the count score are matched too
    (:func:`~mdgd_pyg.frontend.retrieval.grow_matches`), for up to ``GROW_ROUNDS`` rounds or until no pair is added
    (docs/method.md §16.1). The matched pairs are the keys of the returned dict (sorted when ``grow``)."""
    from mdgd_pyg.frontend.matching import MATCH_STAT_NAMES, count_overlap_score, ecdf_thresholds, match_statistics

    n = len(features)
    # the matches do not depend on the threads; one-thread jobs on threads here: 2x faster than 2 torch threads a job
    pool, per_job = thread_split(config.job_threads(executor), executor)
    n_matches, consistency = np.zeros((n, n)), np.zeros((n, n))
    matched = np.zeros((n, n), dtype=bool)
    matches: dict[Pair, Matches] = {}
    sizes = np.array([len(f) for f in features])

    def match(todo: list[Pair]) -> None:
        items = [(features[i], features[j], voxel_size, per_job) for i, j in todo]
        found: list[PairMatch] = cached_map_jobs(match_job, items, _pair_keys("match", keys, todo, voxel_size),
                                                 "match", cache, executor, config.progress, "matching", pool)
        for (i, j), r in zip(todo, found, strict=True):
            matches[(i, j)] = r.matches
            n_matches[i, j] = n_matches[j, i] = len(r.matches)
            consistency[i, j] = consistency[j, i] = r.clique_size
            matched[i, j] = matched[j, i] = True

    if grow:
        from mdgd_pyg.frontend.retrieval import grow_matches

        def match_and_score(todo: list[Pair]) -> np.ndarray:  # the growth ranks by the count score
            match(todo)
            return count_overlap_score(n_matches, consistency, sizes)

        grow_matches(pairs, n, match_and_score)
        matches = dict(sorted(matches.items()))
    else:
        match(list(pairs))
    pooled = [m.dist for m in matches.values() if len(m)]
    thresholds = ecdf_thresholds(pooled) if pooled else np.zeros(len(MATCH_STAT_NAMES) - 4)
    match_stats = np.zeros((n, n, len(MATCH_STAT_NAMES)), dtype=np.float32)
    for (i, j), m in matches.items():
        match_stats[i, j] = match_stats[j, i] = match_statistics(m, len(features[i]), len(features[j]), thresholds)
    stats = PairStatistics(n_matches, consistency, match_stats, sizes,
                           np.asarray(thresholds), matched)
    return matches, stats


def register_scene_pairs(features: Sequence[ScanFeatures], matches: dict[Pair, Matches], pairs: Sequence[Pair],
                         voxel_size: float, config: PipelineConfig, executor: Any = None,
                         desc: str = "pairwise", cache: Any = None,
                         keys: Sequence[str] | None = None) -> dict[Pair, PairRegistration]:
    """RANSAC (+ ICP) of each pair ``(i, j)``: scan j onto scan i (all with RANSAC seed ``config.seed``); the
    Pruned residual too when ``config.graph == "pruned"``. ``cache`` / ``keys`` as :func:`match_scene_pairs`."""
    residual_range = config.prune_range_voxels * voxel_size if config.graph == "pruned" else None
    settings = (voxel_size, config.seed, config.icp, config.ransac_iterations, config.ransac_confidence,
                residual_range)
    from mdgd_pyg.frontend import pairwise

    free = config.measures_free_space()  # measured only when it is used (10-40 ms a pair)
    # no ICP on a RANSAC pose that cannot reach the graph (pairwise.ICP_GATE)
    gate = math.ceil(pairwise.ICP_GATE * config.min_inliers) if config.icp else 0
    below = 3 * config.min_inliers  # sc2="weak": re-check the poses that are not strong (pipeline.stages.LINK_STRONG)
    items = [(features[i], features[j], matches[(i, j)], *settings, config.threads, free, gate, config.sc2, below)
             for i, j in pairs]
    pool = config.job_threads() if executor is None and config.threads == 1 else 1  # one-thread jobs, on threads
    sc2 = () if config.sc2 == "off" else ("sc2", config.sc2, below)  # keys without SC² stay as before it existed
    done = cached_map_jobs(register_job, items, _pair_keys("register", keys, pairs, *settings, free, gate, *sc2),
                           "register", cache, executor, config.progress, desc, pool)
    return dict(zip(pairs, done, strict=True))
