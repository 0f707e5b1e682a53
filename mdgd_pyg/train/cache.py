r"""Per-scene front-end cache: every pair of a synthetic scene matched and registered once (docs/method.md §8.1).

The authors re-run the whole pairwise stage on each of 150 randomly re-posed copies of a scene. Descriptors are
rotation invariant and matching is deterministic, so only RANSAC noise differs between copies; here each scene is
registered **once, as scanned** (every scan in its own sensor frame), and re-posed copies are made analytically
from the cached relative poses (:mod:`mdgd_pyg.train.augment`).

The front end is the pipeline's own stages (:mod:`mdgd_pyg.frontend.stages`) with a
:class:`~mdgd_pyg.config.PipelineConfig` (FPFH at the scene's voxel size, normals oriented toward the sensor at the
scan origin, keypoint seed ``seed + i``, mutual NN, the scene's own eCDF thresholds, greedy-clique consistency,
torch RANSAC + Procrustes, point-to-plane ICP when ``config.icp``, ICR, IPR), but on **all** unordered pairs, so
that any graph can be drawn later. Nothing under ``../shared/data`` is used.

Storage: one ``.npz`` per scene (:meth:`SceneCache.save`), named by :func:`cache_name` after everything that
changes its content, so a different keypoint budget or RANSAC setting never reuses a stale file.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from mdgd_pyg.config import PipelineConfig
from mdgd_pyg.errors import FormatError

__all__ = ["TRAINING_CONFIG", "cache_tag", "SceneSpec", "SceneCache", "cache_name", "build_scene_cache", "cache_scenes",
           "load_caches"]

CACHE_VERSION = 2  # 2: the pipeline's own stages (ICP when config.icp), 1: no ICP


# the training pairs as before the free-space test and the SC² re-check existed
TRAINING_CONFIG = PipelineConfig(max_keypoints=2500, progress=False, free_space=0.0, sc2="off")


def cache_tag(config: PipelineConfig) -> str:
    """The part of a cache's file name that names the settings that change its content."""
    return (f"k{config.max_keypoints}_r{config.ransac_iterations}_s{config.seed}_icp{int(config.icp)}"
            f"_v{CACHE_VERSION}")


@dataclass(frozen=True)
class SceneSpec:
    """Which synthetic scene: :func:`mdgd_pyg.synth.generate_scene` ``(kind, seed, n_scans)``."""

    kind: str
    seed: int
    n_scans: int | None = None

    @property
    def name(self) -> str:
        return f"synth_{self.kind}_{self.seed}" + ("" if self.n_scans is None else f"_n{self.n_scans}")


@dataclass
class SceneCache:
    """All-pair front-end results of one scene (``N`` scans).

    Attributes:
        name, kind: scene name and ``"room"`` / ``"object"``.
        voxel_size: the voxel size used (m). extent: median 1-99 % box diagonal of the scans (m), the scene scale.
        gt_pose: ``(N, 4, 4)`` float64 scan->world. gt_overlap: ``(N, N)`` float64 SGHR overlap, zero diagonal.
        n_keypoints: ``(N,)`` keypoints per scan.
        n_matches: ``(N, N)`` mutual matches. consistency: ``(N, N)`` greedy-clique size of the matches.
        match_stats: ``(N, N, 8)`` float32 :data:`~mdgd_pyg.frontend.matching.MATCH_STAT_NAMES` (symmetric).
        ecdf_thresholds: ``(4,)`` the scene's eCDF thresholds.
        rel_pose: ``(N, N, 4, 4)`` float64 estimated ``T_ij`` (maps scan j into scan i), ``[j, i]`` its inverse,
            identity on the diagonal and for failed pairs.
        icr, ipr: ``(N, N)`` float64 (symmetric). n_inliers: ``(N, N)``. ok: ``(N, N)`` bool registration succeeded.
        seconds: wall time of the front end on this scene.
        config: the :class:`~mdgd_pyg.config.PipelineConfig` as a dict.
    """

    name: str
    kind: str
    voxel_size: float
    extent: float
    gt_pose: np.ndarray
    gt_overlap: np.ndarray
    n_keypoints: np.ndarray
    n_matches: np.ndarray
    consistency: np.ndarray
    match_stats: np.ndarray
    ecdf_thresholds: np.ndarray
    rel_pose: np.ndarray
    icr: np.ndarray
    ipr: np.ndarray
    n_inliers: np.ndarray
    ok: np.ndarray
    seconds: float
    config: dict

    @property
    def n(self) -> int:
        return int(self.gt_pose.shape[0])

    def stats(self):
        """The :class:`~mdgd_pyg.frontend.stages.PairStatistics` of the scene, as the pipeline computes them (the
        input of overlap scorers)."""
        from mdgd_pyg.frontend.stages import PairStatistics

        return PairStatistics(self.n_matches.astype(np.float64), self.consistency.astype(np.float64),
                              self.match_stats, self.n_keypoints, self.ecdf_thresholds, ~np.eye(self.n, dtype=bool))

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {f.name: getattr(self, f.name) for f in fields(self) if isinstance(getattr(self, f.name), np.ndarray)}
        meta = {"name": self.name, "kind": self.kind, "voxel_size": self.voxel_size, "extent": self.extent,
                "seconds": self.seconds, "config": self.config, "version": CACHE_VERSION}
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")  # per process: two writers never collide
        np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), **arrays)
        tmp.replace(path)  # atomic: an interrupted run never leaves a truncated cache file
        return path

    @classmethod
    def load(cls, path: str | Path) -> SceneCache:
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                arrays = {k: data[k] for k in data.files if k != "meta"}
        except (OSError, ValueError, KeyError) as err:
            raise FormatError(f"{path}: not a readable scene cache ({err}); delete it to rebuild") from err
        if meta.get("version") != CACHE_VERSION:
            raise FormatError(f"{path}: cache version {meta.get('version')} != {CACHE_VERSION}; delete it to rebuild")
        return cls(name=meta["name"], kind=meta["kind"], voxel_size=float(meta["voxel_size"]),
                   extent=float(meta["extent"]), seconds=float(meta["seconds"]), config=meta["config"], **arrays)


def cache_name(spec: SceneSpec, config: PipelineConfig) -> str:
    """File name of a scene's cache: scene and front-end settings."""
    return f"{spec.name}_{cache_tag(config)}.npz"


def _extent(scans: Sequence[np.ndarray]) -> float:
    diag = [np.linalg.norm(np.subtract(*np.percentile(s, [99, 1], axis=0))) for s in scans]
    return float(np.median(diag))


def build_scene_cache(scene, config: PipelineConfig = TRAINING_CONFIG, progress: bool = False) -> SceneCache:
    """Run the pipeline's front-end stages on every pair of a :class:`~mdgd_pyg.synth.SynthScene` (see the module
    docstring), at the scene's voxel size with normals toward each scan's origin."""
    from mdgd_pyg.frontend.stages import compute_scene_features, match_scene_pairs, register_scene_pairs
    from mdgd_pyg.geometry import se3_inverse

    t0 = time.perf_counter()
    n, v = scene.n_scans, float(scene.voxel_size)
    config = config.replace(voxel_size=v, graph="full", progress=progress)
    feats = compute_scene_features(scene.scans, config, viewpoints=[np.zeros(3)] * n)
    if feats.failed:
        i, err = feats.failed[0]
        raise FormatError(f"{scene.name}: scan {i} gives no features ({err})")
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    matches, st = match_scene_pairs(feats.features, pairs, v, config)
    regs = register_scene_pairs(feats.features, matches, pairs, v, config, desc=f"{scene.name} pairs")
    rel = np.tile(np.eye(4), (n, n, 1, 1))
    icr, ipr = np.zeros((n, n)), np.ones((n, n))
    n_inl = np.zeros((n, n), dtype=np.int64)
    ok = np.zeros((n, n), dtype=bool)
    for (i, j), r in regs.items():
        rel[i, j] = r.T
        rel[j, i] = np.asarray(se3_inverse(r.T))
        icr[i, j] = icr[j, i] = r.icr
        ipr[i, j] = ipr[j, i] = r.ipr
        n_inl[i, j] = n_inl[j, i] = r.n_inliers
        ok[i, j] = ok[j, i] = r.ok
    np.fill_diagonal(ipr, 0.0)
    return SceneCache(
        name=scene.name, kind=scene.kind, voxel_size=v, extent=_extent(scene.scans),
        gt_pose=np.asarray(scene.gt_poses, dtype=np.float64), gt_overlap=np.asarray(scene.gt_overlap, np.float64),
        n_keypoints=st.n_keypoints.astype(np.int64), n_matches=st.n_matches.astype(np.int64),
        consistency=st.consistency.astype(np.int64), match_stats=st.match_stats,
        ecdf_thresholds=np.asarray(st.ecdf_thresholds, dtype=np.float32), rel_pose=rel, icr=icr, ipr=ipr,
        n_inliers=n_inl, ok=ok, seconds=time.perf_counter() - t0, config=config.as_dict(),
    )  # fmt: skip


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)  # one process per core: intra-op threads would only contend


def _build_one(spec: SceneSpec, config: PipelineConfig, path: str) -> tuple[str, float]:
    from mdgd_pyg.synth import generate_scene

    t0 = time.perf_counter()
    scene = generate_scene(spec.kind, spec.seed, n_scans=spec.n_scans)
    cache = build_scene_cache(scene, config)
    cache.seconds = time.perf_counter() - t0  # generation included: what a re-run costs
    cache.name = spec.name
    cache.save(path)
    return path, cache.seconds


def cache_scenes(specs: Sequence[SceneSpec], cache_dir: str | Path = "runs/cache",
                 config: PipelineConfig = TRAINING_CONFIG, workers: int = 2, progress: bool = True) -> list[Path]:
    """Generate and cache every scene of ``specs`` that is not cached yet; returns the cache paths in order.

    ``workers`` processes (spawned, one torch thread each) share the scenes; ``workers <= 1`` runs in-process.
    Spawned workers re-import the caller's main module: call this from under ``if __name__ == "__main__":`` in a
    script (the ``mdgd`` command is).
    """
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    paths = [cache_dir / cache_name(s, config) for s in specs]
    todo = [(s, p) for s, p in zip(specs, paths, strict=True) if not p.exists()]
    bar = None
    if progress and todo:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(todo), desc="front-end cache (scenes)", dynamic_ncols=True)
    if workers <= 1 or len(todo) <= 1:
        for s, p in todo:
            _build_one(s, config, str(p))
            if bar is not None:
                bar.update(1)
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                 initializer=_worker_init) as pool:
            one_each = config.replace(feature_threads=1)  # one process per core: threads would only contend
            futs = [pool.submit(_build_one, s, one_each, str(p)) for s, p in todo]
            for f in as_completed(futs):
                f.result()
                if bar is not None:
                    bar.update(1)
    if bar is not None:
        bar.close()
    return paths


def load_caches(paths: Sequence[str | Path]) -> list[SceneCache]:
    """Load scene caches (see :meth:`SceneCache.load`)."""
    return [SceneCache.load(p) for p in paths]
