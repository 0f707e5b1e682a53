"""The fine stage as the pipeline runs it: pyramids (one job per scan) and :func:`~mdgd_pyg.fine.joint.joint_refine`
(:func:`refine_jointly`), then the merged cloud's crispness at the global and at the fine poses
(:func:`measure_crispness`, timed by the pipeline as its own ``quality`` stage: a measurement, not registration;
docs/method.md §15)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from mdgd_pyg.fine.clouds import SPACING_SAMPLE, fine_scales, pyramid_job
from mdgd_pyg.fine.joint import JointSettings, joint_refine
from mdgd_pyg.fine.result import FineResult
from mdgd_pyg.frontend.descriptors import point_spacing
from mdgd_pyg.io.sources import ScanSource, load_points

__all__ = ["MAX_POINTS", "gauge_roots", "FineClouds", "refine_jointly", "group_job", "refine_groups",
           "measure_crispness", "fine_registration"]

MAX_POINTS = 100000  # points per scan and level (thinned evenly beyond it): a 3 x 3 m fragment at 1.4 cm
NORMALS_PER_SAMPLE = 40  # a level of at most this many points per sample point gets all its normals up front


def gauge_roots(poses: np.ndarray, group: np.ndarray, placed: np.ndarray) -> list[int]:
    """One held scan per group of placed scans: the one the synchroniser put at the identity (its root)."""
    out = []
    for c in np.unique(group[placed]):
        members = np.flatnonzero((group == c) & placed)
        out.append(int(members[np.argmin(np.abs(poses[members] - np.eye(4)).sum((1, 2)))]))
    return out


@dataclass
class FineClouds:
    """What the crispness needs from a refinement: each scan's finest cloud ``points[k] (K_k, 3)`` float64 in its
    frame and ``cache`` (scan -> its KD-tree and normals, filled by the solver's finest level)."""

    points: list[np.ndarray]
    cache: dict


def refine_jointly(points: Sequence[ScanSource], poses: np.ndarray, voxel_size: float, group: np.ndarray,
                   placed: np.ndarray, names: Sequence[str] | None = None,
                   graph_pairs: set[tuple[int, int]] | None = None, executor: Any = None, threads: int = 1,
                   settings: JointSettings | None = None, levels: int = 4, progress: bool = False,
                   spacing: float | None = None, solve_threads: int | None = None,
                   resolutions: dict[int, tuple[float, float]] | None = None) -> tuple[FineResult, FineClouds]:
    """Joint fine registration of the scans' own ``points`` (``N`` arrays ``(K_i, 3)``, or
    :class:`~mdgd_pyg.io.sources.ScanFile` sources that the pyramid jobs read) from ``poses``: the result and the
    finest clouds (for :func:`measure_crispness`).

    Resolutions: ``v, v/2, ...`` down to the data's point spacing ``spacing`` (by default the median of three
    placed scans', :func:`~mdgd_pyg.fine.clouds.fine_scales`; the pipeline passes the one its voxel size came
    from). ``resolutions`` (group -> ``(v, spacing)``, every group of placed scans): each group is refined on
    its own at its own resolutions instead (:func:`refine_groups`). ``threads`` run each pyramid job;
    ``solve_threads`` associate the pairs of the joint solve, which runs in this process while the ``executor``
    idles (default: ``threads`` without an executor, else 1)."""

    cfg = settings or JointSettings()
    placed = np.asarray(placed, dtype=bool)
    if solve_threads is None:
        solve_threads = threads if executor is None else 1
    if resolutions is not None:
        return refine_groups(points, poses, resolutions, group, placed, names, graph_pairs, executor, threads, cfg,
                             levels, progress, solve_threads)
    if spacing is None:
        probe = np.flatnonzero(placed)
        probe = probe[np.linspace(0, len(probe) - 1, min(3, len(probe))).round().astype(int)]
        spacing = float(np.median([point_spacing(load_points(points[i]), SPACING_SAMPLE, cfg.seed) for i in probe]))
    scales = fine_scales(voxel_size, spacing, levels)
    normals = _level_normals(scales, cfg)
    pyramids = _pyramids(points, scales, threads, normals, cfg.normal_neighbours, executor, progress)
    roots = gauge_roots(poses, group, placed)
    cache: dict = {}  # the finest level's trees and normals, for the crispness too
    res = joint_refine(pyramids, poses, scales, group, placed, roots, names, graph_pairs, cfg, cache,
                       threads=solve_threads)
    return res, FineClouds([p.points[-1].astype(np.float64) for p in pyramids], cache)


def _pyramids(points: Sequence[ScanSource], scales: tuple[float, ...], threads: int, normals: tuple[int, ...],
              neighbours: int, executor: Any = None, progress: bool = False) -> list:
    """:func:`~mdgd_pyg.fine.clouds.pyramid_job` of each scan: on the ``executor`` (``threads`` each), else
    ``threads`` at once on threads here, with ``threads`` Open3D threads each. Reading, the voxel sort and its
    bincounts release the GIL (0.50 -> 0.34 s for the six kitchen fragments on two cores, a one-off timing); Open3D's
    normal estimation holds it, so there every core serves one job at a time: the 36 turntable views' pyramids took
    1.5 s instead of 2.3 s with one Open3D thread per job (the kitchen's 0.32 s instead of 0.34-0.38 s; the same
    clouds and normals, which do not depend on the thread count)."""
    from mdgd_pyg.frontend.jobmap import map_jobs, thread_split

    pool, _ = thread_split(threads, executor)
    return map_jobs(pyramid_job, [(p, scales, MAX_POINTS, threads, normals, neighbours) for p in points], executor,
                    progress, "fine", pool, threads)


def _level_normals(scales: tuple[float, ...], settings: JointSettings) -> tuple[int, ...]:
    """Per level, the size up to which :func:`pyramid_job` estimates every normal (40 per sample point)."""
    return tuple(NORMALS_PER_SAMPLE * (settings.samples_fine if k == len(scales) - 1 else settings.samples)
                 for k in range(len(scales)))


def _solve_group(pyramids: Sequence, poses: np.ndarray, scales: tuple[float, ...], names: Sequence[str],
                 graph_pairs: set[tuple[int, int]], settings: JointSettings, solve_threads: int, keep_clouds: bool):
    m = len(pyramids)
    one, cache = np.ones(m, dtype=bool), {}
    res = joint_refine(pyramids, poses, scales, np.zeros(m, dtype=np.int64), one,
                       gauge_roots(poses, np.zeros(m, dtype=np.int64), one), names, graph_pairs, settings, cache,
                       threads=solve_threads)
    return res, (FineClouds([p.points[-1].astype(np.float64) for p in pyramids], cache) if keep_clouds else None)


def group_job(sources: Sequence[ScanSource], poses: np.ndarray, scales: tuple[float, ...], names: Sequence[str],
              graph_pairs: set[tuple[int, int]], settings: JointSettings, threads: int = 1,
              solve_threads: int = 1, keep_clouds: bool = False):
    """One group's fine stage as a job an executor can run: the pyramids of its ``sources`` (``M`` scans) at
    ``scales`` and their :func:`~mdgd_pyg.fine.joint.joint_refine` from ``poses (M, 4, 4)``, held at the scan the
    synchroniser put at the identity. Returns ``(FineResult of the M scans, FineClouds or None)``: the finest clouds
    and KD-trees only with ``keep_clouds`` (the main group's, for the crispness)."""
    pyramids = _pyramids(sources, scales, threads, _level_normals(scales, settings), settings.normal_neighbours)
    return _solve_group(pyramids, poses, scales, names, graph_pairs, settings, solve_threads, keep_clouds)


def refine_groups(points: Sequence[ScanSource], poses: np.ndarray, resolutions: dict[int, tuple[float, float]],
                  group: np.ndarray, placed: np.ndarray, names: Sequence[str] | None, graph_pairs, executor: Any,
                  threads: int, settings: JointSettings, levels: int, progress: bool,
                  solve_threads: int) -> tuple[FineResult, FineClouds]:
    """:func:`refine_jointly` of each group of placed scans on its own, at its own ``resolutions[g] = (v,
    spacing)`` (docs/method.md §15.1: a folder of unrelated scan sets, an object and a room, has no one right
    resolution), merged into one result for all ``N`` scans. Groups never share a pair, so this is the same
    objective. The main group (the lowest number) is solved in this process, which keeps its finest clouds and
    KD-trees for :func:`measure_crispness`. Without an ``executor`` each group is a :func:`group_job` here, one
    after another. With one, the main group's pyramids are built on it first; then each other group is a
    :func:`group_job` on it (its pyramids built and dropped in the worker) while this process solves the main
    group. So the stage's memory is that of its largest groups, not of the folder, and the poses do not depend
    on the executor. The other scans' finest clouds are empty, as are those of scans outside the placed groups
    (status ``not placed``)."""
    import threading

    from mdgd_pyg.frontend.jobmap import progress_bar, release_memory

    n = len(points)
    group = np.asarray(group)
    names = list(names) if names is not None else [f"scan_{k}" for k in range(n)]
    members = {int(g): np.flatnonzero(placed & (group == g)) for g in sorted(resolutions)}
    members = {g: m for g, m in members.items() if len(m)}
    main = min(members) if members else 0
    scales = {g: fine_scales(resolutions[g][0], resolutions[g][1], levels) for g in members}

    def job(g: int, pool: bool) -> tuple:
        m = members[g]
        local = {int(i): k for k, i in enumerate(m)}
        sub_pairs = {(local[a], local[b]) for a, b in (graph_pairs or ()) if a in local and b in local}
        return ([points[i] for i in m], poses[m], scales[g], [names[i] for i in m], sub_pairs, settings,
                1 if pool else threads, 1 if pool else solve_threads, g == main)

    others = sorted((g for g in members if g != main), key=lambda g: -len(members[g]))  # largest first
    done: dict[int, tuple] = {}
    if executor is None or not others:
        for g in progress_bar(list(members), progress, "fine"):
            done[g] = group_job(*job(g, False))
            release_memory()  # the group's pyramids and trees
    else:
        src, P, sc, nm, pairs_main, *_ = job(main, False)
        pyramids = _pyramids(src, sc, threads, _level_normals(sc, settings), settings.normal_neighbours, executor,
                             progress)
        failed: list[BaseException] = []

        def run_others() -> None:
            try:
                done.update(zip(others, executor.map(group_job, *zip(*[job(g, True) for g in others], strict=True)),
                                strict=True))
            except BaseException as err:  # re-raised in this thread below
                failed.append(err)

        runner = threading.Thread(target=run_others, daemon=True)
        runner.start()
        done[main] = _solve_group(pyramids, P, sc, nm, pairs_main, settings, solve_threads, True)
        del pyramids
        runner.join()
        if failed:
            raise failed[0]
    out_poses = np.array(poses, dtype=np.float64, copy=True)
    moved_deg, moved = np.zeros(n), np.zeros(n)
    status = ["not placed"] * n
    pairs, notes = [], []
    finest, cache = [np.zeros((0, 3))] * n, {}
    iterations = rejected = 0
    for g, m in members.items():
        res, clouds = done[g]
        out_poses[m], moved_deg[m], moved[m] = res.poses, res.moved_deg, res.moved
        for k, i in enumerate(m):
            status[i] = res.status[k]
            if clouds is not None:
                finest[i] = clouds.points[k]
                if k in clouds.cache:
                    cache[int(i)] = clouds.cache[k]
        pairs += [replace(p, i=int(m[p.i]), j=int(m[p.j])) for p in res.pairs]
        notes += res.notes
        iterations, rejected = iterations + res.iterations, rejected + res.rejected
    result = FineResult(mode="joint", poses=out_poses, moved_deg=moved_deg, moved=moved, status=status,
                        pairs=sorted(pairs, key=lambda p: (p.i, p.j)), scales=scales.get(main, ()),
                        iterations=iterations, rejected=rejected, notes=notes,
                        group_scales={g: list(s) for g, s in scales.items()})
    return result, FineClouds(finest, cache)


def measure_crispness(res: FineResult, clouds: FineClouds, poses: np.ndarray, voxel_size: float,
                      group: np.ndarray, placed: np.ndarray, settings: JointSettings | None = None,
                      ground_truth: np.ndarray | None = None) -> FineResult:
    """``res`` with the crispness (:func:`mdgd_pyg.metrics.crispness` within ``voxel_size``, on the finest clouds
    of the main group) at the input ``poses`` and at the refined ones, and the per-point residuals of up to
    ``settings.report_points`` points per scan; with ``ground_truth`` poses ``(N, 4, 4)``, also the crispness at
    those (``crispness_gt``)."""
    from mdgd_pyg.metrics import crispness

    cfg = settings or JointSettings()
    pts = clouds.points
    main = np.asarray(placed, dtype=bool) & (np.asarray(group) == 0)
    kw = dict(max_distance=voxel_size, use=main, max_queries=cfg.report_points, seed=cfg.seed, cache=clouds.cache)
    before = crispness(pts, None, poses, **kw)  # normals from the cache the finest level filled
    after = crispness(pts, None, res.poses, **kw)
    gt = {} if ground_truth is None else crispness(pts, None, ground_truth, **kw).as_dict()
    idx = [q if main[i] else q[:0] for i, q in enumerate(after.queried)]
    return replace(res, points=[p[k] for p, k in zip(pts, idx, strict=True)],
                   residual=[a[k] for a, k in zip(after.per_point, idx, strict=True)],
                   crispness_before=before.as_dict(), crispness_after=after.as_dict(), crispness_gt=gt)


def fine_registration(points: Sequence[ScanSource], poses: np.ndarray, voxel_size: float, group: np.ndarray,
                      placed: np.ndarray, names: Sequence[str] | None = None,
                      graph_pairs: set[tuple[int, int]] | None = None, executor: Any = None, threads: int = 1,
                      settings: JointSettings | None = None, levels: int = 4, progress: bool = False,
                      ground_truth: np.ndarray | None = None, spacing: float | None = None) -> FineResult:
    """:func:`refine_jointly` then :func:`measure_crispness`: the refined poses with the merged cloud's crispness
    before and after (and at ``ground_truth`` when given)."""
    res, clouds = refine_jointly(points, poses, voxel_size, group, placed, names, graph_pairs, executor, threads,
                                 settings, levels, progress, spacing)
    return measure_crispness(res, clouds, poses, voxel_size, group, placed, settings, ground_truth)
