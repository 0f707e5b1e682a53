r"""End-to-end multiview registration of a set of scans: :func:`register_scans`, a composition of stages.

1. **read** (:mod:`~mdgd_pyg.pipeline.inputs`): files (PLY, PCD, XYZ, NPY), ``(K, 3)`` arrays or Open3D point
   clouds; bad inputs skipped with a warning (or raised).
2. **features** (:func:`~mdgd_pyg.frontend.stages.compute_scene_features`): keypoints + FPFH per scan.
3. **candidates** (:func:`~mdgd_pyg.pipeline.stages.candidate_pairs`): all pairs (up to 60 scans by default),
   the seeds of the grown candidates above (``candidates``), or each scan's best partners by a global descriptor
   and a matching screen; **matching** (:func:`~mdgd_pyg.frontend.stages.match_scene_pairs`): mutual nearest
   neighbours of the candidate pairs, their statistics and a pose-free consistency clique (grown candidates: then
   the strong partners of each scan's strong partners too, round after round).
4. **overlap**: a per-pair score that ranks the pairs (``"count"``, ``"learned"`` or a callable).
5. **graph**: which pairs to register (top-k per scan, or all).
6. **pairwise**: RANSAC + Procrustes + point-to-plane ICP of the chosen pairs, bridging groups the top-k pairs
   left apart.
7. **init**: the pose graph of the usable pairs and its maximum-spanning-tree initialiser.
8. **sync**: motion synchronisation (``"mdgd"``, the shipped learned synchroniser, or any method of
   :func:`mdgd_pyg.sync.synchronize`).
9. **fine** (``fine="joint"``, the default; :mod:`mdgd_pyg.fine`): every overlapping pair, coarse to fine down to
   the data's own spacing, all poses optimised together on a robust point-to-plane objective; or **refine**
   (``fine="pairwise"``): ICP of the used pairs from the synchronised poses, then synchronise again (``refine``
   rounds).

A scan is *placed* when it belongs to a connected component of at least two scans; each component has its own
world frame (its tree root; component 0 is the largest). docs/architecture.md draws the stages and what each
consumes and produces.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mdgd_pyg.config import PipelineConfig
from mdgd_pyg.errors import GraphError, ScanReadError
from mdgd_pyg.pipeline.result import PairRecord, RegistrationResult

__all__ = ["register_scans"]


class _StageTimes(dict):
    """Seconds per stage: ``with times("read"): ...``."""

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self[stage] = self.get(stage, 0.0) + time.perf_counter() - t0


def _warn(notes: Sequence[str]) -> None:
    for msg in notes:  # the CLI prints warnings as single lines
        warnings.warn(msg, stacklevel=3)


def _check(scans: Sequence[Any], config: PipelineConfig, **per_scan: Sequence | None) -> None:
    """Fail before any work: an unknown synchroniser, or per-scan inputs of the wrong length."""
    from mdgd_pyg.config import SYNC_METHODS

    if config.sync not in SYNC_METHODS:
        from mdgd_pyg.sync import METHODS  # torch and PyG: only for a method added with register_method

        if config.sync not in METHODS:
            raise GraphError(f"unknown synchronisation method {config.sync!r}; choose one of "
                             f"{', '.join(sorted(METHODS))}")
    for what, seq in per_scan.items():
        if seq is not None and len(seq) != len(scans):
            raise ValueError(f"{len(seq)} {what} for {len(scans)} scans; give one per scan")


def _features(inputs, scans, config: PipelineConfig, features, viewpoints, executor, cache):
    """The features stage: ``(inputs of the scans that have features, their features, voxel size, cache keys,
    notes, point spacing or None)``."""
    from mdgd_pyg.frontend.descriptors import load_features_npz
    from mdgd_pyg.frontend.stages import compute_scene_features

    if features is not None:
        feats = [load_features_npz(features[k]) if isinstance(features[k], (str, Path)) else features[k]
                 for k in inputs.kept]
        voxel = config.voxel_size if config.voxel_size is not None else float(np.median([f.voxel_size for f in feats]))
        return inputs, feats, float(voxel), None, [], _median_spacing(inputs)
    vps = [viewpoints[k] for k in inputs.kept] if viewpoints is not None else None
    measured = inputs.voxel_and_spacing() if config.voxel_size is None else None
    scene = compute_scene_features(inputs.sources, config, vps, inputs.normals, executor, cache, measured,
                                   inputs.digests)
    notes = []
    for pos, err in scene.failed:  # e.g. a degenerate scan: too few points left after down-sampling
        label = str(scans[inputs.kept[pos]]) if isinstance(scans[inputs.kept[pos]], (str, Path)) else inputs.names[pos]
        if config.on_bad_input == "raise":
            raise ScanReadError(f"{label}: {err}") from err
        inputs.skipped.append((label, str(err)))
        notes.append(f"skipped {label}: {err}")
    if len(scene.kept) < 2:
        _warn(notes)
        raise ScanReadError(f"need at least 2 usable scans to register, got {len(scene.kept)} after computing "
                            "features")
    spacing = scene.spacing if scene.spacing is not None else _median_spacing(inputs)
    return inputs.select(scene.kept), scene.features, scene.voxel_size, scene.keys, notes, spacing


def _median_spacing(inputs) -> float | None:
    """The median point spacing the read stage measured, or ``None`` when it measured none."""
    try:
        return inputs.voxel_and_spacing()[1]
    except ScanReadError:
        return None


def _records(pairs, stats, score, chosen, registered, transforms) -> list[PairRecord]:
    """One :class:`PairRecord` per candidate pair, from the stages' outputs."""
    from mdgd_pyg.pipeline.stages import GROUND_SEARCHED, REVOTED

    chosen, bridges = set(chosen), set(registered.bridges)
    out = []
    for i, j in pairs:
        p = (i, j)
        rec = PairRecord(i, j, int(stats.n_matches[i, j]), float(stats.consistency[i, j]), float(score[i, j]),
                         chosen=p in chosen or p in bridges, bridge=p in bridges)
        r = registered.registrations.get(p)
        if r is not None:
            flag = registered.flags[p]
            ok = flag in ("", "pruned")
            rec = replace(rec, T_ij=transforms.get(p, r.T), icr=r.icr, ipr=r.ipr, n_inliers=r.n_inliers, ok=ok,
                          residual=r.residual if ok else None, flag=flag, free_space=r.free_space,
                          revoted=r.reason == REVOTED, ground_searched=r.reason == GROUND_SEARCHED)
        out.append(rec)
    return out


def _link_notes(names: Sequence[str], registered) -> list[str]:
    """One warning naming the weak pairs :func:`~mdgd_pyg.pipeline.stages.verify_links` left out, if any."""
    links = sorted(p for p, f in registered.flags.items() if f == "unverified link")
    if not links:
        return []
    regs = registered.registrations
    listed = ", ".join(f"{names[i]}-{names[j]} ({regs[(i, j)].n_inliers} inliers)" for i, j in links[:10])
    more = f" and {len(links) - 10} more" if len(links) > 10 else ""
    return [f"{len(links)} weak pair(s) would alone have joined groups of scans, and no second pair agreed on how: "
            f"{listed}{more}; left out (the groups stay apart; if they do overlap, more scans of the overlap or a "
            "larger --max-keypoints can join them)"]


def _group_notes(names: Sequence[str], placed: np.ndarray, component: np.ndarray) -> list[str]:
    notes = []
    if not placed.all():
        lonely = [names[i] for i in np.flatnonzero(~placed)]
        notes.append(f"could not place {len(lonely)} scan(s), no registered overlap with the others: "
                     + ", ".join(lonely))
    sizes = np.bincount(component, minlength=len(names))
    if component[placed].max(initial=0) > 0:
        parts = [[names[i] for i in np.flatnonzero(component == c)] for c in range(component.max() + 1)
                 if sizes[c] >= 2]
        notes.append(f"the scans form {len(parts)} separately registered groups (each in its own frame): "
                     + " | ".join(", ".join(p) for p in parts))
    return notes


def _dropped(registered, check):
    """``registered`` with the flags of the pairs the verification left out: ``"contradicted"`` for a contradicted
    join's pairs, ``"unconfirmed bridge"`` for a weak bridge nothing confirms, ``"free-space conflict at the
    solution"`` for a cut."""
    cut = {p for c in check.conflicts for p in c.cut}
    lone = {b.bridge for b in check.bridges}
    flags = dict(registered.flags)
    for p in check.drop:
        flags[p] = ("free-space conflict at the solution" if p in cut else "unconfirmed bridge" if p in lone
                    else "contradicted")
    return replace(registered, flags=flags)


def _free_space_record(calibration) -> dict:
    """``report.json``'s account of the free-space test: threshold (0: off), strong pairs, their median, a note."""
    if calibration is None:
        return {}
    median = calibration.median if np.isfinite(calibration.median) else None
    return {"threshold": calibration.threshold, "n_strong": calibration.n_strong, "median": median,
            "note": calibration.note()}


def _ground_truth(gt) -> np.ndarray | None:
    """The caller's ``(len(scans), 4, 4)`` ground truth as float64, checked before any work."""
    if gt is None:
        return None
    gt = np.asarray(gt, dtype=np.float64)
    if gt.ndim != 3 or gt.shape[1:] != (4, 4):
        raise ValueError(f"ground_truth must be (N, 4, 4) scan->world poses, got shape {gt.shape}")
    return gt


def _settle(scans: Sequence[Any], config: PipelineConfig | None, settings: dict, names, features, viewpoints, cache,
            ground_truth):
    """``(config, cache, viewpoints, ground_truth)`` checked before any work: ``config`` with ``settings`` applied,
    a folder made a :class:`~mdgd_pyg.frontend.cache.JobCache`, ``"origin"`` made one ``(3,)`` zero viewpoint per
    scan, the ground truth ``(N, 4, 4)`` float64 (or ``None``)."""
    config = (config or PipelineConfig()).replace(**settings)
    if cache is not None and not hasattr(cache, "get"):
        from mdgd_pyg.frontend.cache import JobCache

        cache = JobCache(cache)
    if isinstance(viewpoints, str):
        if viewpoints != "origin":
            raise ValueError(f"viewpoints must be 'origin', None or one position per scan, got {viewpoints!r}")
        viewpoints = [np.zeros(3)] * len(scans)
    _check(scans, config, names=names, features=features, viewpoints=viewpoints, ground_truth=ground_truth)
    if config.free_space != "auto" and config.free_space > 0 and (viewpoints is None or features is not None):
        raise ValueError("free_space needs each scan's sensor position: leave viewpoints='origin' (scans in sensor "
                         "coordinates) or give one per scan, and let the pipeline compute the features; or set "
                         "free_space=0")
    return config, cache, viewpoints, _ground_truth(ground_truth)


@dataclass(frozen=True)
class _Matched:
    """The front end's outputs for the ``N`` scans with features: the candidate pairs (grown ones included), their
    ``Matches`` and ``PairStatistics``, the ``(N, N)`` overlap ``score`` and ``conf_score``, the chosen pairs and
    their ``RegisteredPairs``."""

    candidates: list
    matches: dict
    stats: Any
    score: np.ndarray
    conf_score: np.ndarray
    chosen: list
    registered: Any


def _match_and_register(feats, voxel: float, keys, config: PipelineConfig, executor, cache,
                        times: _StageTimes) -> _Matched:
    """Stages candidates, matching, overlap, graph and pairwise on the ``N`` scans' features (each timed)."""
    from mdgd_pyg.frontend.stages import match_scene_pairs
    from mdgd_pyg.pipeline import stages

    with times("candidates"):
        candidates, grow = stages.candidate_pairs(feats, config, voxel, executor)
    with times("matching"):
        matches, stats = match_scene_pairs(feats, candidates, voxel, config, executor, cache, keys, grow=grow)
        candidates = list(matches)  # grown: the seeds and what grew from them
    with times("overlap"):
        score, conf_score = stages.overlap_scores(stats, feats, config)
    with times("graph"):
        chosen = stages.choose_pairs(score, candidates, config)
    with times("pairwise"):
        registered = stages.register_pairs(feats, matches, chosen, score, voxel, config, executor, cache, keys)
    return _Matched(candidates, matches, stats, score, conf_score, chosen, registered)


@dataclass(frozen=True)
class _Synced:
    """The global stage's state: the used pairs, their ``T_ij`` (``(4, 4)`` by pair), the ``PoseGraph``, the
    ``(N, 4, 4)`` synchronised poses and the ``RegisteredPairs`` (flags updated by the verification)."""

    used: list
    transforms: dict
    graph: Any
    poses: np.ndarray
    registered: Any


def _resync(n: int, used, transforms, registered, m: _Matched, voxel: float, config: PipelineConfig) -> _Synced:
    """The pose graph of ``used`` with ``transforms`` rebuilt and synchronised again (``(N, 4, 4)`` poses)."""
    from mdgd_pyg.pipeline import stages

    graph = stages.pose_graph(n, used, transforms, registered, m.score, m.conf_score, voxel, config)
    return _Synced(used, transforms, graph, stages.synchronise(graph, config), registered)


def _global_poses(n: int, m: _Matched, voxel: float, config: PipelineConfig, times: _StageTimes) -> _Synced:
    """Stages init (the pose graph of the usable pairs) and sync (``(N, 4, 4)`` poses), each timed; raises
    :class:`GraphError` when no chosen pair registered."""
    from mdgd_pyg.pipeline import stages

    with times("init"):
        used = m.registered.used(m.chosen)
        if not used:
            raise GraphError(
                f"none of the {len(m.registered.registrations)} registered pairs succeeded: the scans do not overlap, "
                f"or the voxel size ({voxel:g}) does not suit them; try --voxel-size or --graph full"
            )
        transforms = {p: m.registered.registrations[p].T for p in used}
        graph = stages.pose_graph(n, used, transforms, m.registered, m.score, m.conf_score, voxel, config)
    with times("sync"):
        poses = stages.synchronise(graph, config)
    return _Synced(used, transforms, graph, poses, m.registered)


def _refine_pairs(g: _Synced, feats, m: _Matched, voxel: float, config: PipelineConfig, executor,
                  times: _StageTimes) -> _Synced:
    """Stage refine (``fine="pairwise"``): up to ``config.refine`` rounds of ICP of the used pairs from the poses,
    each followed by synchronising again."""
    from mdgd_pyg.pipeline import stages

    with times("refine"):
        for _ in range(config.refine):
            refined = stages.refine_pairs(feats, g.used, g.poses, voxel, config, executor)
            if not refined:
                break
            g = _resync(len(feats), g.used, {**g.transforms, **refined}, g.registered, m, voxel, config)
    return g


def _verify(g: _Synced, feats, m: _Matched, voxel: float, config: PipelineConfig, names,
            times: _StageTimes) -> tuple[_Synced, list[str]]:
    """Stage verify: ``(state, notes)``; what the scans contradict is split off and the rest synchronised again
    (unless that would leave no pair)."""
    from mdgd_pyg.pipeline import stages

    with times("verify"):
        check = stages.verify(feats, g.poses, g.used, g.transforms, g.registered, voxel, config, m.matches)
        notes = check.notes(names)
        if check.drop and len(check.drop) < len(g.used):
            used = [p for p in g.used if p not in check.drop]
            g = _resync(len(feats), used, g.transforms, _dropped(g.registered, check), m, voxel, config)
    return g, notes


def _fine_stage(inputs, poses: np.ndarray, voxel: float, spacing, component: np.ndarray, placed: np.ndarray,
                used, config: PipelineConfig, executor, given: bool, ground_truth, times: _StageTimes):
    """Stages fine (``fine="joint"``) and quality, each timed: ``(fine result or None, poses (N, 4, 4), quality,
    notes of a skipped stage)``. Each group is refined at its own scans' resolution, or all at the voxel given
    (``given``: the caller's voxel size or features'); a file changed since it was read skips the stage."""
    from mdgd_pyg.pipeline import stages

    res = stages.group_resolutions(component, placed, inputs.voxels, inputs.spacings,
                                   (voxel, spacing) if given else None)
    try:
        with times("fine"):
            fine, clouds = stages.fine_joint(inputs.sources, poses, voxel, component, placed, inputs.names,
                                             used, config, executor, spacing, res)
    except ScanReadError as err:  # a file changed or vanished since it was read: keep the global poses
        return None, poses, {}, [f"fine stage skipped, the poses are the global stage's: {err}"]
    with times("quality"):  # the merged cloud's crispness: a measurement of the result, not registration
        gt = None if ground_truth is None else ground_truth[inputs.kept]
        fine = stages.fine_quality(fine, clouds, poses, voxel if res is None else res[min(res)][0],
                                   component, placed, config, gt)
        quality = {"crispness": fine.crispness_after}
        if fine.crispness_gt:
            quality["crispness_gt"] = fine.crispness_gt
    return fine, fine.poses, quality, []


def _result(scans, inputs, feats, voxel: float, config: PipelineConfig, cache, m: _Matched, g: _Synced,
            poses: np.ndarray, placed: np.ndarray, component: np.ndarray, fine, quality: dict, notes: list[str],
            times: _StageTimes) -> RegistrationResult:
    """The :class:`RegistrationResult` of the stages' outputs (``poses (N, 4, 4)``, ``notes`` the warnings)."""
    return RegistrationResult(
        names=inputs.names, poses=poses, placed=placed, component=component,
        pairs=_records(m.candidates, m.stats, m.score, m.chosen, g.registered, g.transforms),
        edges=g.graph.edge_index.numpy().copy(), times=dict(times), graph=g.graph,
        points=[np.asarray(f.points if getattr(f, "points", None) is not None else f.keypoints) for f in feats],
        voxel_size=float(voxel), scale=float(g.graph.scale.item()), overlap=m.score, skipped=inputs.skipped,
        warnings=notes, config=config,
        sources=[str(Path(scans[k]).expanduser().resolve()) if isinstance(scans[k], (str, Path)) else None
                 for k in inputs.kept],
        cache_dir=None if cache is None else str(Path(cache.root).resolve()), fine=fine, quality=quality,
        free_space=_free_space_record(g.registered.free_space),
    )  # fmt: skip


def _preload_sync_model() -> None:
    from mdgd_pyg.sync.learned import preload_default_sync_model

    preload_default_sync_model()


def register_scans(
    scans: Sequence[Any],
    config: PipelineConfig | None = None,
    *,
    names: Sequence[str] | None = None,
    features: Sequence[Any] | None = None,
    viewpoints: Sequence[np.ndarray | None] | Literal["origin"] | None = "origin",
    executor: Any = None,
    cache: Any = None,
    ground_truth: np.ndarray | None = None,
    **settings: Any,
) -> RegistrationResult:
    """Register scans into one frame (see the module docstring for the stages).

    Args:
        scans: file paths, ``(K, 3)`` arrays or Open3D point clouds (legacy or tensor; their normals are used),
            mixed as you like, ``N >= 2`` usable ones.
        config: the run's :class:`~mdgd_pyg.config.PipelineConfig` (default settings when ``None``).
        names: one name per input (default: file names, ``scan_<k>`` for arrays and clouds).
        features: precomputed :class:`~mdgd_pyg.frontend.descriptors.ScanFeatures` or ``.npz`` paths, one per
            input (then no FPFH is computed).
        viewpoints: where to orient each scan's normals toward before FPFH. ``"origin"`` (default): the origin of
            the scan's own frame, where the sensor sits for scans in sensor coordinates (RGB-D fragments, laser
            scans, the synthetic scans the networks were trained on). A sequence: one sensor position per scan in
            its frame (``None`` entries: unoriented). ``None``: unoriented normals, whose arbitrary signs make FPFH
            ambiguous (on a synthetic room with similar opposite walls, 180°-flipped matches then won every
            cross-room pair; oriented, all 45 pairs were within 2°).
        executor: runs the per-scan and per-pair jobs: ``None`` (in order, in this process) or any object with a
            ``concurrent.futures``-style ``map(fn, *iterables)`` (:mod:`mdgd_pyg.executors`, a
            ``ProcessPoolExecutor``, ...).
        cache: a :class:`~mdgd_pyg.frontend.cache.JobCache` or a folder for one: features, matches and pairwise
            registrations computed by an earlier run with the same scans and settings are read back (a re-run, an
            interrupted run, or old scans plus new ones), with the same poses as computing them.
        ground_truth: ``(len(scans), 4, 4)`` scan->world poses, one per input, when known: the result's
            ``quality`` then also gives the merged cloud's crispness at them (``fine="joint"``).
        **settings: :class:`~mdgd_pyg.config.PipelineConfig` fields overriding ``config`` (``voxel_size=0.05``,
            ``graph="full"``, ``sync="hr-irls"``, ...).

    Returns:
        :class:`~mdgd_pyg.pipeline.result.RegistrationResult`.

    Raises:
        ScanReadError: fewer than two usable scans (or any bad scan with ``on_bad_input="raise"``).
        GraphError: an unknown synchroniser, or no pair could be registered at all.
    """
    # Every warning is issued here (_warn's stacklevel names the caller's line), in the order the stages find them.
    # No torch before the features stage: mdgd register imports it on a background thread meanwhile (preload).
    import mdgd_pyg.preload as preload
    from mdgd_pyg.pipeline.inputs import read_inputs

    config, cache, viewpoints, ground_truth = _settle(scans, config, settings, names, features, viewpoints, cache,
                                                      ground_truth)
    times, t_all = _StageTimes(), time.perf_counter()
    background = preload.running()
    if config.sync == "mdgd" and not background:  # the network builds while the scans are read (0.3 s a process)
        _preload_sync_model()
    with times("read"):  # each input read, checked and measured (voxel size, spacing), then only its path kept
        inputs = read_inputs(scans, names, config.on_bad_input, measure=features is None or config.fine == "joint",
                             executor=executor, threads=config.job_threads(executor), progress=config.progress)
        _warn(inputs.notes)
        inputs.check_enough()
    with times("features"):
        inputs, feats, voxel, keys, notes, spacing = _features(inputs, scans, config, features, viewpoints, executor,
                                                               cache)
        _warn(notes)
    if background:  # the stages from here on use torch: let its import finish first (see mdgd_pyg.preload)
        preload.wait()
        if config.sync == "mdgd":  # the network builds while the pairs are matched
            _preload_sync_model()
    n = len(feats)
    m = _match_and_register(feats, voxel, keys, config, executor, cache, times)
    link_notes = _link_notes(inputs.names, m.registered)
    _warn(link_notes)
    g = _global_poses(n, m, voxel, config, times)
    if config.fine == "pairwise" and config.refine > 0:
        g = _refine_pairs(g, feats, m, voxel, config, executor, times)
    g, verify_notes = _verify(g, feats, m, voxel, config, inputs.names, times)
    _warn(verify_notes)
    from mdgd_pyg.pipeline import stages

    component = stages.components(n, g.used)
    placed = np.bincount(component, minlength=n)[component] >= 2
    poses = g.poses
    poses[~placed] = np.eye(4)
    fine, quality, fine_notes = None, {}, []
    if config.fine == "joint":
        fine, poses, quality, fine_notes = _fine_stage(inputs, poses, voxel, spacing, component, placed, g.used, config,
                                                       executor, config.voxel_size is not None or features is not None,
                                                       ground_truth, times)
        _warn(fine.notes if fine else fine_notes)
    times["total"] = time.perf_counter() - t_all
    group_notes = _group_notes(inputs.names, placed, component)
    _warn(group_notes)
    return _result(scans, inputs, feats, voxel, config, cache, m, g, poses, placed, component, fine, quality,
                   [*inputs.notes, *notes, *link_notes, *verify_notes, *group_notes,
                    *(fine.notes if fine else fine_notes)], times)
