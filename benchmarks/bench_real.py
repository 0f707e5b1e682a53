"""The real-data suite: mdgd's pipeline (three settings) and Open3D's multiway recipe on real scans and their subsets.

Sets (../shared/data, see its README):

* ``kitchen6``  -- 3DMatch ``7-scenes-redkitchen`` fragments 0-5 (RGB-D fragments, metres);
* ``kitchen20`` -- fragments 0-19 of the same scene (6-19 fused from the 7-Scenes frames as 3DMatch made its own);
* ``bunny``     -- the 10 Stanford bunny range scans (metres, millimetre detail);
* ``lidar``     -- 30 outdoor LiDAR scans of the BALM sequence (every 3rd of scans 0-88; odometry poses as GT).

Subsets of each set (``--subsets``): ``<set>/every<k>`` -- every k-th scan from scan 0, k = 2..6, left out when it
has fewer than 3 scans; ``<set>/rand<r>`` -- r = 1..3, random scans (``--subset-seed``), their count drawn in 5..8
and capped at the set's size. Each subset is scored as a scene of its own, against the GT restricted to it.

Methods, on the same files (``--methods``):

* ``default``          -- ``register_scans(paths, cache=..., progress=False, seed=...)``, the library defaults;
* ``overlap-learned``  -- the same with ``overlap="learned"`` (the OverlapNet ranks the pairs);
* ``hr-irls``          -- the same with ``sync="hr-irls"``;
* ``sc2``              -- the same with ``sc2="all"`` (the SC² pose competes with RANSAC's in every pair);
* ``sc2-off``          -- the same with ``sc2="off"`` (RANSAC alone; ``"weak"``, the re-check of the pairs RANSAC
  leaves under 30 inliers, is the default since 2026-12-23);
* ``open3d``           -- Open3D's multiway registration recipe (docs/method.md §14.9, after its tutorial): voxel
  per set (kitchen 5 cm, bunny 3 mm, LiDAR 0.5 m), normals (radius 2v, 30 nn), FPFH (radius 5v, 100 nn),
  ``registration_ransac_based_on_feature_matching`` on every pair (mutual filter, 1.5v, 3 points, edge-length +
  distance checkers, 100k iterations, confidence 0.999), point-to-plane ICP (15v then 1.5v), a ``PoseGraph`` with
  consecutive files as odometry edges and the rest as uncertain loop closures, ``global_optimization`` (LM, line
  process, prune 0.25, reference node 0). Every pair is registered, so its time grows as N^2: sets of more than
  ``--open3d-max-scans`` (12) scans are skipped (on the 30 LiDAR scans it did not finish in 40 minutes). The
  LiDAR voxel, 0.5 m, leaves about 4,000 points of a scan, as 5 cm leaves about 5,000 of a kitchen fragment; FPFH
  then describes 2.5 m of a street (walls, poles, kerbs), and the 0.75 m correspondence distance covers the odometry
  GT's drift (0.1-0.2 m).

All mdgd runs share one job cache (``--cache-dir``): features, matches and pairwise registrations computed for one
method or subset are read back by the next whenever the scans and settings agree (the reported seconds then
include those savings; use a fresh folder to time a method on its own).

Metrics, per run (thresholds per set kind in ``KINDS``):

* ``groups``: connected components of >= 2 placed scans (``result.component``); ``placed``: scans placed.
* ``within``: fraction of all N(N-1)/2 scan pairs that are placed in the same group with a relative pose within
  (re, te) of the GT: kitchen 3 deg / 0.2 m, bunny 2 deg / 2 mm, LiDAR 2 deg / 0.3 m.
* ``3DMatch RR``, ``3DLoMatch RR`` (kitchen sets): 3DMatch registration recall (gt.info RMSE <= 0.2 m) over the
  scene's gt.log pairs whose two fragments are in the subset and are not consecutive in the scene (|i - j| > 1 in
  the scene's numbering), re-indexed to the subset; a pair with an unplaced scan or scans in two groups fails.
* ``wrong``: wrong-but-placed pairs, pairs in the same reported group whose relative pose is more than 5 deg or more
  than a set's bound (kitchen 0.5 m, bunny 2 cm, LiDAR 2 m) off the GT: what a user would take for a registration
  and is not. They are listed below the table with their errors.
* ``connected``: whether the subset's GT view graph (pairs of GT overlap >= 0.2) is connected: the kitchen's from
  gt_overlap.log, the bunny's and LiDAR's computed from the GT poses (``gt_floor.gt_overlap``, SGHR overlap at
  1.5 mm / 0.3 m, radius 3 voxels; cached in the cache folder). A subset that is not connected cannot be one group.
* ``s``: ``result.times["total"]`` (mdgd), the recipe's total (Open3D); ``warnings``: ``len(result.warnings)``.

A run that raises gets a row with its error and the suite goes on. ``--floor`` adds the GT-ICP floor of each full set
(``gt_floor.gt_icp_floor``: point-to-plane ICP of every pair of GT overlap >= 0.3 started at the GT, at twice the
data's point spacing): how far the best geometric alignment sits from the GT.

Run (from the repository root; every set, subset and method; ``--out`` overwrites its file, so write a new one and
copy the table into benchmarks/results/real.md):

    .venv/bin/python benchmarks/bench_real.py --out /tmp/real_suite.md --json /tmp/real_suite.json

With ``--floor``, set ``OMP_NUM_THREADS=1`` (Open3D's ICP is reproducible with one thread only).

Pieces:  ``--sets kitchen6 bunny --subsets none --methods default open3d``; ``--subsets every|rand|all|none``;
``--sets lidar --only lidar/every6 lidar/rand2`` (named subsets only).
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import math
import platform
import shlex
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # gt_floor, next to this file
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

SETS = ("kitchen6", "kitchen20", "bunny", "lidar")
METHODS = ("default", "overlap-learned", "hr-irls", "sc2", "sc2-off", "open3d")
#: register_scans settings of each mdgd method (on top of paths, cache, progress=False, seed).
MDGD_METHODS = {"default": {}, "overlap-learned": {"overlap": "learned"}, "hr-irls": {"sync": "hr-irls"},
                "sc2": {"sc2": "all"}, "sc2-off": {"sc2": "off"}}
EVERY = range(2, 7)  # every k-th scan, k = 2..6
MIN_SUBSET = 3  # smaller every-k subsets are left out
RAND_SUBSETS, RAND_SIZES = 3, (5, 8)  # 3 random subsets of 5..8 scans (capped at the set size)
CONNECT_OVERLAP = 0.2  # GT view graph: pairs of GT overlap >= this
FLOOR_OVERLAP = 0.3  # GT-ICP floor: pairs of GT overlap >= this


class Kind(NamedTuple):
    """Per-set-kind constants: the ``within`` thresholds, the wrong-but-placed bounds, Open3D's voxel, the voxel of
    the computed GT overlap (``None``: read from the data) and of the floor's overlap."""

    within_deg: float
    within_te: float
    wrong_deg: float
    wrong_te: float
    open3d_voxel: float
    overlap_voxel: float | None
    floor_overlap_voxel: float


KINDS = {
    "kitchen": Kind(3.0, 0.2, 5.0, 0.5, 0.05, None, 0.025),
    "bunny": Kind(2.0, 0.002, 5.0, 0.02, 0.003, 0.0015, 0.0015),
    "lidar": Kind(2.0, 0.3, 5.0, 2.0, 0.5, 0.3, 0.3),
}


@dataclass
class ScanSet:
    """A set or subset: its files, GT poses (scan->world), GT overlap and, for the kitchen, the benchmark logs
    (``{"3DMatch": (gt.log, gt.info)}`` as PairLogs, re-indexed to the subset)."""

    name: str
    base: str
    kind: str
    paths: list[Path]
    names: list[str]
    gt: np.ndarray
    overlap: np.ndarray
    logs: dict = field(default_factory=dict)
    index: list[int] = field(default_factory=list)  # scans of the base set


# ---------------------------------------------------------------------------------------------------------------
# Set loaders
# ---------------------------------------------------------------------------------------------------------------
def load_kitchen(n: int) -> ScanSet:
    """Kitchen fragments 0..n-1 with the 3DMatch / 3DLoMatch logs among them."""
    from mdgd_pyg.datasets import load_kitchen_scene

    k = load_kitchen_scene(DATA, n=n)
    logs = {b: (k.logs[b], k.infos[b]) for b in k.logs}
    return ScanSet(f"kitchen{n}", f"kitchen{n}", "kitchen", k.paths, k.names, k.gt_poses, k.gt_overlap, logs,
                   list(range(n)))  # fmt: skip


def computed_overlap(name: str, paths: list[Path], gt: np.ndarray, voxel: float, cache_dir: Path) -> np.ndarray:
    """GT overlap from the GT poses (``gt_floor.gt_overlap``), stored under ``cache_dir/gt_overlap`` (it is slow)."""
    from gt_floor import gt_overlap

    from mdgd_pyg.io.scans import read_scan

    key = hashlib.sha1(repr(([str(p) for p in paths], np.round(gt, 9).tolist(), voxel)).encode()).hexdigest()[:16]
    path = cache_dir / "gt_overlap" / f"{name}_{key}.npy"
    if path.is_file():
        return np.load(path)
    t0 = time.perf_counter()
    O = gt_overlap([read_scan(p) for p in paths], gt, voxel)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, O)
    print(f"[{name}] GT overlap at {voxel:g} computed in {time.perf_counter() - t0:.0f} s -> {path}", file=sys.stderr)
    return O


def load_bunny_set(cache_dir: Path) -> ScanSet:
    from mdgd_pyg.datasets import load_bunny

    b = load_bunny(DATA / "stanford_bunny")
    O = computed_overlap("bunny", b.paths, b.gt_poses, KINDS["bunny"].overlap_voxel, cache_dir)
    return ScanSet("bunny", "bunny", "bunny", b.paths, b.names, b.gt_poses, O, {}, list(range(len(b.paths))))


def load_lidar_set(cache_dir: Path) -> ScanSet:
    from mdgd_pyg.datasets import load_lidar_sequence

    s = load_lidar_sequence(DATA / "balm_lidar_scans0-88")
    O = computed_overlap("lidar", s.paths, s.gt_poses, KINDS["lidar"].overlap_voxel, cache_dir)
    return ScanSet("lidar", "lidar", "lidar", s.paths, s.names, s.gt_poses, O, {}, list(range(len(s.paths))))


def load_set(name: str, cache_dir: Path) -> ScanSet:
    if name == "kitchen6":
        return load_kitchen(6)
    if name == "kitchen20":
        return load_kitchen(20)
    if name == "bunny":
        return load_bunny_set(cache_dir)
    if name == "lidar":
        return load_lidar_set(cache_dir)
    raise ValueError(f"unknown set {name!r}; known: {', '.join(SETS)}")


# ---------------------------------------------------------------------------------------------------------------
# Subsets
# ---------------------------------------------------------------------------------------------------------------
def restrict_logs(logs: dict, index: list[int]) -> dict:
    """The gt.log / gt.info pairs among ``index`` that are non-consecutive in the scene, re-indexed to the subset."""
    from mdgd_pyg.io.logs import PairLog

    pos = {k: a for a, k in enumerate(index)}
    out = {}
    for bench, (log, info) in logs.items():
        keep = [(i, j) for i, j in log.pairs() if i in pos and j in pos and abs(i - j) > 1]
        out[bench] = (PairLog({(pos[i], pos[j]): log.matrices[i, j] for i, j in keep}, len(index)),
                      PairLog({(pos[i], pos[j]): info.matrices[i, j] for i, j in keep}, len(index)))  # fmt: skip
    return out


def subset(s: ScanSet, label: str, index: list[int]) -> ScanSet:
    ix = np.asarray(index)
    return ScanSet(f"{s.base}/{label}", s.base, s.kind, [s.paths[k] for k in index], [s.names[k] for k in index],
                   s.gt[ix], s.overlap[np.ix_(ix, ix)], restrict_logs(s.logs, index) if s.logs else {},
                   list(index))  # fmt: skip


def subsets(s: ScanSet, which: str, seed: int) -> list[ScanSet]:
    """The set itself, then its every-k and random subsets (``which``: all, none, every, rand)."""
    n = len(s.paths)
    out = [subset(s, "", list(range(n)))]
    out[0].name = s.base
    if which in ("all", "every"):
        out += [subset(s, f"every{k}", list(range(0, n, k))) for k in EVERY if len(range(0, n, k)) >= MIN_SUBSET]
    if which in ("all", "rand"):
        rng = np.random.default_rng(seed)  # one stream per set: adding a set changes no other set's subsets
        for r in range(1, RAND_SUBSETS + 1):
            size = min(int(rng.integers(RAND_SIZES[0], RAND_SIZES[1] + 1)), n)
            out.append(subset(s, f"rand{r}", sorted(int(k) for k in rng.choice(n, size, replace=False))))
    return out


# ---------------------------------------------------------------------------------------------------------------
# Methods
# ---------------------------------------------------------------------------------------------------------------
class Run(NamedTuple):
    """What a method returns: scan->world poses (identity where unplaced), placed mask, group per scan, seconds
    per stage (with ``total``), warnings, and a label (the voxel used)."""

    poses: np.ndarray
    placed: np.ndarray
    component: np.ndarray
    times: dict
    warnings: list
    label: str
    marked: tuple = ()  # (i, j, how, flag, T_ij): pairs re-voted (§23) or ground-searched (§24), in the graph or not


def run_mdgd(s: ScanSet, method: str, seed: int, cache_dir: Path) -> Run:
    from mdgd_pyg.pipeline import register_scans

    res = register_scans(s.paths, cache=cache_dir, progress=False, seed=seed, **MDGD_METHODS[method])
    marked = tuple((p.i, p.j, "re-voted" if p.revoted else "ground-searched", p.flag or "used", np.asarray(p.T_ij))
                   for p in res.pairs if p.revoted or p.ground_searched)
    return Run(np.asarray(res.poses), np.asarray(res.placed, bool), np.asarray(res.component), dict(res.times),
               list(res.warnings), f"v={res.voxel_size:.3g}", marked)  # fmt: skip


def open3d_multiway(paths: list[Path], voxel: float, seed: int = 0) -> tuple[np.ndarray, dict[str, float]]:
    """Open3D's recipe on the scan files (module docstring): scan->world poses ``(N, 4, 4)`` and seconds per stage."""
    import open3d as o3d

    from mdgd_pyg.io.scans import read_scan  # the same reader as mdgd, so both start from identical points

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    times = {}
    t0 = time.perf_counter()
    points = [read_scan(p) for p in paths]
    times["read"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pcds, feats = [], []
    for p in points:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).voxel_down_sample(voxel)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        feats.append(reg.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel,
                                                                                        max_nn=100)))
        pcds.append(pcd)
    times["features"] = time.perf_counter() - t0

    n = len(points)
    dist = 1.5 * voxel
    t_ransac = t_icp = 0.0
    graph = reg.PoseGraph()
    odometry = np.eye(4)
    graph.nodes.append(reg.PoseGraphNode(odometry))
    for s in range(n):
        for t in range(s + 1, n):
            t0 = time.perf_counter()
            ransac = reg.registration_ransac_based_on_feature_matching(
                pcds[s], pcds[t], feats[s], feats[t], True, dist,
                reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
                reg.RANSACConvergenceCriteria(100000, 0.999),
            )  # fmt: skip
            t_ransac += time.perf_counter() - t0
            t0 = time.perf_counter()
            coarse = reg.registration_icp(pcds[s], pcds[t], 15 * voxel, ransac.transformation,
                                          reg.TransformationEstimationPointToPlane())
            fine = reg.registration_icp(pcds[s], pcds[t], dist, coarse.transformation,
                                        reg.TransformationEstimationPointToPlane())
            T_ts = fine.transformation  # maps s into t
            info = reg.get_information_matrix_from_point_clouds(pcds[s], pcds[t], dist, T_ts)
            t_icp += time.perf_counter() - t0
            if t == s + 1:  # odometry: chain the poses, as in the tutorial
                odometry = T_ts @ odometry
                graph.nodes.append(reg.PoseGraphNode(np.linalg.inv(odometry)))
                graph.edges.append(reg.PoseGraphEdge(s, t, T_ts, info, uncertain=False))
            else:
                graph.edges.append(reg.PoseGraphEdge(s, t, T_ts, info, uncertain=True))
    times["ransac"] = t_ransac
    times["icp"] = t_icp
    t0 = time.perf_counter()
    option = reg.GlobalOptimizationOption(max_correspondence_distance=dist, edge_prune_threshold=0.25,
                                          reference_node=0)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    times["optimise"] = time.perf_counter() - t0
    times["total"] = sum(times.values())
    return np.stack([np.asarray(nd.pose) for nd in graph.nodes]), times


def run_open3d(s: ScanSet, seed: int) -> Run:
    """The recipe places every scan in one group (its pose graph is a chain of odometry edges)."""
    voxel = KINDS[s.kind].open3d_voxel
    poses, times = open3d_multiway(s.paths, voxel, seed)
    n = len(poses)
    return Run(poses, np.ones(n, bool), np.zeros(n, int), times, [], f"v={voxel:g}")


# ---------------------------------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------------------------------
def gt_connected(overlap: np.ndarray, min_overlap: float = CONNECT_OVERLAP) -> bool:
    """Whether the pairs of GT overlap >= ``min_overlap`` connect every scan."""
    from scipy.sparse.csgraph import connected_components

    return connected_components(overlap >= min_overlap, directed=False)[0] == 1


def count_groups(placed: np.ndarray, component: np.ndarray) -> int:
    """Connected components of >= 2 placed scans."""
    ids, counts = np.unique(component[placed], return_counts=True)
    return int(np.sum(counts >= 2))


def grouped_pairs(placed: np.ndarray, component: np.ndarray) -> np.ndarray:
    """``(N, N)`` bool: ``i`` and ``j`` both placed in the same group."""
    return placed[:, None] & placed[None, :] & (component[:, None] == component[None, :])


def pair_errors(run: Run, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pair ``i < j``: ``(pairs (P, 2), re_deg (P,), te (P,))`` of ``P_i^-1 P_j`` against the GT."""
    from mdgd_pyg.metrics import relative_errors

    ii, jj = np.triu_indices(len(gt), k=1)
    re, te = relative_errors(run.poses, gt, np.stack([ii, jj], 1))
    return np.stack([ii, jj], 1), re, te


def within_fraction(run: Run, s: ScanSet) -> float:
    """Fraction of all pairs placed in one group within the set's (re, te) of the GT."""
    k = KINDS[s.kind]
    pairs, re, te = pair_errors(run, s.gt)
    same = grouped_pairs(run.placed, run.component)[pairs[:, 0], pairs[:, 1]]
    return float(np.mean(same & (re <= k.within_deg) & (te <= k.within_te))) if len(pairs) else math.nan


def wrong_but_placed(run: Run, s: ScanSet) -> list[dict]:
    """Pairs in one reported group more than ``wrong_deg`` or ``wrong_te`` off the GT."""
    k = KINDS[s.kind]
    pairs, re, te = pair_errors(run, s.gt)
    same = grouped_pairs(run.placed, run.component)[pairs[:, 0], pairs[:, 1]]
    bad = same & ((re > k.wrong_deg) | (te > k.wrong_te))
    return [{"i": s.names[i], "j": s.names[j], "re_deg": float(re[p]), "te": float(te[p])}
            for p, (i, j) in enumerate(pairs) if bad[p]]  # fmt: skip


def recall(run: Run, log, info) -> dict:
    """3DMatch registration recall on the subset's logs; pairs across groups or with an unplaced scan fail."""
    from mdgd_pyg.metrics import registration_recall

    P = run.poses.astype(float).copy()
    P[~run.placed] = np.nan
    r = registration_recall(P, log, info, min_gap=1)  # the logs hold the scene's non-consecutive pairs only
    if r.n_pairs == 0:
        return {"recall": math.nan, "success": 0, "pairs": 0}
    same = grouped_pairs(run.placed, run.component)[r.pairs[:, 0], r.pairs[:, 1]]
    ok = int(np.sum(r.success & same))
    return {"recall": ok / r.n_pairs, "success": ok, "pairs": r.n_pairs}


def score(run: Run, s: ScanSet) -> dict:
    out = {"scans": len(s.paths), "groups": count_groups(run.placed, run.component), "placed": int(run.placed.sum()),
           "within": within_fraction(run, s), "wrong": wrong_but_placed(run, s),
           "connected": bool(gt_connected(s.overlap)), "seconds": float(run.times["total"]),
           "warnings": len(run.warnings), "marked": marked_pairs(run, s)}  # fmt: skip
    for bench, (log, info) in s.logs.items():
        out[f"RR_{bench}"] = recall(run, log, info)
    return out


# ---------------------------------------------------------------------------------------------------------------
# Runner and output
# ---------------------------------------------------------------------------------------------------------------
def run_one(s: ScanSet, method: str, args) -> dict:
    """One (set, method) run, scored; a run that raises gives a record with its error."""
    rec = {"set": s.name, "base": s.base, "method": method, "scans": len(s.paths), "names": s.names,
           "index": s.index, "connected": bool(gt_connected(s.overlap))}  # fmt: skip
    if method == "open3d" and len(s.paths) > args.open3d_max_scans:
        rec["skipped"] = f"{len(s.paths)} scans > --open3d-max-scans {args.open3d_max_scans}"
        return rec
    try:
        if method == "open3d":
            run = run_open3d(s, args.seed)
        else:
            run = run_mdgd(s, method, args.seed, args.cache_dir)
        rec.update(score(run, s))
        rec.update({"label": run.label, "times": run.times, "warning_lines": run.warnings,
                    "poses": run.poses.tolist(), "placed_mask": run.placed.tolist(),
                    "component": run.component.tolist()})  # fmt: skip
    except Exception as err:  # noqa: BLE001 -- one failing run must not stop the suite
        rec["error"] = f"{type(err).__name__}: {err}"
        rec["traceback"] = traceback.format_exc()
        print(f"[{s.name} {method}] {rec['error']}", file=sys.stderr)
    return rec


def _rr(r: dict | None) -> str:
    if r is None:
        return "-"
    if not r["pairs"]:
        return "n/a (0 pairs)"
    return f"{r['recall']:.2f} ({r['success']}/{r['pairs']})"


def table(records: list[dict]) -> list[str]:
    lines = ["| set | method | scans | groups | placed | within | 3DMatch RR | 3DLoMatch RR | wrong | connected | s "
             "| warnings |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in records:
        head = f"| {r['set']} | {r['method']} | {r['scans']} |"
        if "skipped" in r or "error" in r:
            what = f"skipped: {r['skipped']}" if "skipped" in r else f"**error**: {r['error']}"
            lines.append(f"{head} {what} | | | | | | {'yes' if r['connected'] else 'no'} | | |")
            continue
        lines.append(f"{head} {r['groups']} | {r['placed']} | {r['within']:.2f} | {_rr(r.get('RR_3DMatch'))} | "
                     f"{_rr(r.get('RR_3DLoMatch'))} | {len(r['wrong'])} | {'yes' if r['connected'] else 'no'} | "
                     f"{r['seconds']:.1f} | {r['warnings']} |")  # fmt: skip
    return lines


def marked_pairs(run: Run, s: ScanSet) -> list[dict]:
    """Each re-voted or ground-searched pair's own pose against the GT (not the solution's)."""
    from mdgd_pyg.geometry import geodesic_angle

    out = []
    for i, j, how, flag, T in run.marked:
        E = np.linalg.inv(np.linalg.inv(s.gt[i]) @ s.gt[j]) @ T
        out.append({"i": s.names[i], "j": s.names[j], "how": how, "flag": flag,
                    "re_deg": float(np.degrees(geodesic_angle(E[:3, :3], np.eye(3)))),
                    "te": float(np.linalg.norm(E[:3, 3]))})  # fmt: skip
    return out


def marked_table(records: list[dict]) -> list[str]:
    """Per run with any: the re-voted and ground-searched pairs, used or not, and the worst error of the used."""
    lines = ["| set | method | re-voted: used / all | ground-searched: used / all | worst used (deg, m) | left out |",
             "|---|---|---|---|---|---|"]
    for r in records:
        m = r.get("marked") or []
        if not m:
            continue
        used = [x for x in m if x["flag"] == "used"]
        count = {h: (sum(x["how"] == h for x in used), sum(x["how"] == h for x in m)) for h in ("re-voted",
                                                                                                 "ground-searched")}
        worst = (f"{max(x['re_deg'] for x in used):.2f}, {max(x['te'] for x in used):.3g}" if used else "-")
        out = ", ".join(f"{x['i']}-{x['j']} {x['flag']} ({x['re_deg']:.1f} deg, {x['te']:.2g} m)" for x in m
                        if x["flag"] != "used") or "-"
        lines.append(f"| {r['set']} | {r['method']} | {count['re-voted'][0]} / {count['re-voted'][1]} | "
                     f"{count['ground-searched'][0]} / {count['ground-searched'][1]} | {worst} | {out} |")
    return lines if len(lines) > 2 else ["none"]


def wrong_lists(records: list[dict]) -> list[str]:
    lines = []
    for r in records:
        if r.get("wrong"):
            errs = ", ".join(f"{w['i']}-{w['j']} ({w['re_deg']:.1f} deg, {w['te']:.3g} m)" for w in r["wrong"])
            lines.append(f"* {r['set']} {r['method']} ({r['label']}): {errs}")
    return lines or ["none"]


def floor_table(sets: list[ScanSet]) -> list[str]:
    """The GT-ICP floor of each full set (module docstring)."""
    from gt_floor import data_spacing, gt_icp_floor, gt_overlap, overlapping_pairs

    from mdgd_pyg.io.scans import read_scan

    lines = ["| set | floor voxel | pairs (GT overlap >= 0.3) | re median deg | re mean deg | te median m | "
             "te mean m | s |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for s in sets:
        scans = [read_scan(p) for p in s.paths]
        voxel = 2.0 * float(np.median([data_spacing(x, 5000) for x in scans[:: max(1, len(scans) // 3)]]))
        pairs = overlapping_pairs(gt_overlap(scans, s.gt, KINDS[s.kind].floor_overlap_voxel), FLOOR_OVERLAP)
        f = gt_icp_floor(scans, s.gt, pairs, voxel, scales=(2.0, 1.0))
        lines.append(f"| {s.name} | {voxel:.3g} | {len(pairs)} | {np.nanmedian(f['re_deg']):.3f} | "
                     f"{np.nanmean(f['re_deg']):.3f} | {np.nanmedian(f['te']):.4f} | {np.nanmean(f['te']):.4f} | "
                     f"{float(f['seconds']):.0f} |")  # fmt: skip
    return lines


def header(argv: list[str]) -> list[str]:
    import torch

    try:
        import open3d

        o3d_version = open3d.__version__
    except ImportError:
        o3d_version = "absent"
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, check=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
        commit += " (uncommitted changes)" if dirty else ""
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
    return ["# Real-data suite", "", "```bash", "python benchmarks/bench_real.py " + shlex.join(argv), "```", "",
            f"{now}; commit {commit}; {platform.platform()}, {platform.processor() or platform.machine()}, "
            f"Python {platform.python_version()}, torch {torch.__version__} ({torch.get_num_threads()} threads), "
            f"open3d {o3d_version}", ""]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sets", nargs="+", choices=SETS, default=list(SETS))
    ap.add_argument("--subsets", choices=("all", "none", "every", "rand"), default="all")
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    ap.add_argument("--seed", type=int, default=0, help="registration seed (mdgd and Open3D)")
    ap.add_argument("--subset-seed", type=int, default=0, help="seed of the random subsets")
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run only these sets / subsets (e.g. lidar/every6)")
    ap.add_argument("--open3d-max-scans", type=int, default=12, help="skip Open3D on sets with more scans")
    ap.add_argument("--cache-dir", type=Path, default=Path(tempfile.gettempdir()) / "mdgd_bench_real_cache",
                    help="the job cache all mdgd runs share (and the computed GT overlaps)")  # fmt: skip
    ap.add_argument("--out", type=Path, help="also write the markdown to this file")
    ap.add_argument("--json", type=Path, help="write the raw per-run records to this file")
    ap.add_argument("--floor", action="store_true", help="add the GT-ICP floor of each full set")
    args = ap.parse_args(argv)
    if not DATA.is_dir():
        print(f"real data not found at {DATA}", file=sys.stderr)
        return 1
    args.cache_dir.mkdir(parents=True, exist_ok=True)

    out = header(argv)
    n_head = len(out)
    print("\n".join(out), flush=True)
    records, full_sets = [], []
    t_suite = time.perf_counter()
    for name in args.sets:
        try:
            base = load_set(name, args.cache_dir)
        except Exception as err:  # noqa: BLE001 -- a missing set must not stop the others
            records.append({"set": name, "base": name, "method": "-", "scans": 0, "connected": False,
                            "error": f"loading: {type(err).__name__}: {err}"})  # fmt: skip
            print(f"[{name}] cannot load: {err}", file=sys.stderr)
            continue
        full_sets.append(base)
        for s in subsets(base, args.subsets, args.subset_seed):
            if args.only and s.name not in args.only:
                continue
            for method in args.methods:
                rec = run_one(s, method, args)
                records.append(rec)
                print(table([rec])[-1], file=sys.stderr, flush=True)  # progress
    out += table(records)
    out += ["", f"Suite time {time.perf_counter() - t_suite:.0f} s. Thresholds: "
            + "; ".join(f"{k} within {v.within_deg:g} deg / {v.within_te:g} m, wrong > {v.wrong_deg:g} deg or "
                        f"> {v.wrong_te:g} m" for k, v in KINDS.items()), "",
            "## Wrong-but-placed pairs", ""] + wrong_lists(records)  # fmt: skip
    out += ["", "## Re-voted and ground-searched pairs (docs/method.md §23, §24), each pair's own pose", ""]
    out += marked_table(records)
    if args.floor and full_sets:
        out += ["", "## GT-ICP floor (full sets)", ""] + floor_table(full_sets)
    print("\n".join(out[n_head:]))
    if args.out:
        args.out.write_text("\n".join(out) + "\n")
    if args.json:
        raw = {"argv": argv, "header": out[:n_head], "records": records}
        args.json.write_text(json.dumps(raw, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
