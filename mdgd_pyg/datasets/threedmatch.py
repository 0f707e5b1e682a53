r"""Ground truth of the 3DMatch / 3DLoMatch benchmark and of the small real scans in ``../shared/data``.

Layout read (verbatim copies of the public benchmark files, see ``../shared/data/README.md``)::

    <root>/3DMatch/<scene>/{gt.log, gt.info, gt_overlap.log}      pairs with > 30 % overlap
    <root>/3DLoMatch/<scene>/{gt.log, gt.info, gt_overlap.log}    pairs with 10-30 % overlap

The benchmark ships only relative poses. Absolute scan->world poses come from a breadth-first search over
the union of both logs from fragment 0 (``P_0 = I``, ``P_j = P_i T_ij``). Every logged pair then agrees with
``P_i^{-1} P_j`` to < 1e-6 degrees and < 2e-5 m, except 0.5 mm in ``7-scenes-redkitchen`` (its source poses
are slightly non-orthonormal); :class:`BenchmarkScene` reports the figures. A fragment in no pair (``mit_lab``
fragment 12) has a NaN pose and ``reached[i] = False``.
"""

from __future__ import annotations

import os
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mdgd_pyg.errors import FormatError, MdgdError
from mdgd_pyg.geometry import geodesic_angle, relative_pose, se3_inverse
from mdgd_pyg.io.logs import PairLog, read_gt_info, read_gt_log, read_gt_overlap
from mdgd_pyg.io.scans import read_stanford_conf

__all__ = [
    "BENCHMARKS",
    "BenchmarkScene",
    "DataNotFoundError",
    "default_data_root",
    "list_benchmark_scenes",
    "load_benchmark_scene",
    "poses_from_pairs",
    "KitchenFragments",
    "load_kitchen_fragments",
    "BunnyScans",
    "load_bunny",
    "KitchenScene",
    "load_kitchen_scene",
    "LidarSequence",
    "load_lidar_sequence",
]

BENCHMARKS = ("3DMatch", "3DLoMatch")


class DataNotFoundError(MdgdError):
    """A data folder or file of a dataset is missing."""


def default_data_root() -> Path:
    """The shared data folder: ``$MDGD_DATA`` if set, else ``../shared/data`` next to the repository."""
    env = os.environ.get("MDGD_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2].parent / "shared" / "data"


def _folder(root: str | Path | None, name: str) -> Path:
    path = default_data_root() / name if root is None else Path(root)
    if not path.is_dir():
        raise DataNotFoundError(
            f"{path}: no such data folder; pass root= or set MDGD_DATA to the folder holding {name}/"
        )
    return path


# ---------------------------------------------------------------------------------------------------------
# 3DMatch benchmark
# ---------------------------------------------------------------------------------------------------------
@dataclass
class BenchmarkScene:
    """Ground truth of one 3DMatch test scene.

    Attributes:
        name: full scene name, e.g. ``"7-scenes-redkitchen"``.
        num_fragments: ``N``.
        gt_poses: ``(N, 4, 4)`` scan->world poses, ``P_0 = I``; NaN for fragments in no pair.
        reached: ``(N,)`` bool, fragments whose pose the logs determine.
        rot_inconsistency_deg, trans_inconsistency: largest rotation angle (degrees) / translation distance
            (m) between ``P_i^{-1} P_j`` and the logged ``T_ij`` over every pair of both logs.
        gt_overlap: ``(N, N)`` symmetric GT overlap ratio from ``gt_overlap.log``, zero diagonal.
        logs, infos: ``{"3DMatch": PairLog, "3DLoMatch": PairLog}`` of ``gt.log`` / ``gt.info``.
    """

    name: str
    num_fragments: int
    gt_poses: np.ndarray
    reached: np.ndarray
    rot_inconsistency_deg: float
    trans_inconsistency: float
    gt_overlap: np.ndarray
    logs: dict[str, PairLog] = field(default_factory=dict)
    infos: dict[str, PairLog] = field(default_factory=dict)

    @property
    def unreached(self) -> list[int]:
        """Fragments in no logged pair (their pose is NaN)."""
        return np.flatnonzero(~self.reached).tolist()

    def num_nonconsecutive(self, benchmark: str = "3DMatch") -> int:
        """Number of pairs with ``|i - j| > 1`` in a benchmark's log (the registration-recall denominator)."""
        return sum(abs(i - j) > 1 for i, j in self.logs[benchmark].matrices)


def _merge(logs: list[PairLog]) -> dict[tuple[int, int], np.ndarray]:
    merged: dict[tuple[int, int], np.ndarray] = {}
    for log in logs:
        for k, T in log.matrices.items():
            merged.setdefault(k, T)  # the two benchmarks are disjoint; keep the first if a pair repeats
    return merged


def poses_from_pairs(pairs: dict[tuple[int, int], np.ndarray], num_nodes: int, root: int = 0):
    """Absolute poses by BFS over relative poses ``T_ij`` (``p_i = T_ij p_j``) from ``P_root = I``.

    Returns ``(poses (N, 4, 4), reached (N,))``; nodes outside the root's component have NaN poses.
    """
    adj: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(num_nodes)]
    for (i, j), T in pairs.items():
        adj[i].append((j, T))  # P_j = P_i T_ij
        adj[j].append((i, se3_inverse(T)))  # P_i = P_j T_ij^{-1}
    poses = np.full((num_nodes, 4, 4), np.nan)
    reached = np.zeros(num_nodes, dtype=bool)
    poses[root], reached[root] = np.eye(4), True
    queue = deque([root])
    while queue:
        u = queue.popleft()
        for v, T_uv in adj[u]:
            if not reached[v]:
                poses[v], reached[v] = poses[u] @ T_uv, True
                queue.append(v)
    return poses, reached


def _inconsistency(poses: np.ndarray, pairs: dict[tuple[int, int], np.ndarray]) -> tuple[float, float]:
    if not pairs:
        return 0.0, 0.0
    ij = np.array(list(pairs), dtype=np.int64)
    T_log = np.stack(list(pairs.values()))
    T_bfs = relative_pose(poses[ij[:, 0]], poses[ij[:, 1]])
    rot = np.degrees(geodesic_angle(T_log[:, :3, :3], T_bfs[:, :3, :3]))
    trans = np.linalg.norm(T_log[:, :3, 3] - T_bfs[:, :3, 3], axis=-1)
    return float(rot.max()), float(trans.max())


def _overlap_matrix(path: Path, n: int, drop_outside: bool = False) -> np.ndarray:
    """``(n, n)`` symmetric overlap; pairs beyond ``n`` are an error unless ``drop_outside`` (a sub-scene)."""
    O = np.zeros((n, n))
    for (i, j), o in read_gt_overlap(path).items():
        if i >= n or j >= n:
            if drop_outside:
                continue
            raise FormatError(f"{path}: pair ({i}, {j}) refers to a fragment >= {n} = number of fragments")
        O[i, j] = O[j, i] = o
    return O


def list_benchmark_scenes(root: str | Path | None = None) -> list[str]:
    """Sorted names of the scenes present in both ``3DMatch/`` and ``3DLoMatch/`` of the benchmark folder.

    ``root`` is the ``3dmatch_benchmark_gt`` folder (default: under :func:`default_data_root`).
    """
    base = _folder(root, "3dmatch_benchmark_gt")
    names = [
        {p.name for p in (base / b).iterdir() if p.is_dir()} if (base / b).is_dir() else set()
        for b in BENCHMARKS
    ]
    return sorted(names[0] & names[1])


def load_benchmark_scene(root: str | Path | None, scene: str) -> BenchmarkScene:
    """Load the logs of one scene and derive its absolute GT poses (see the module docstring).

    Args:
        root: the ``3dmatch_benchmark_gt`` folder, or ``None`` for the one under :func:`default_data_root`.
        scene: full scene name (one of :func:`list_benchmark_scenes`).
    """
    base = _folder(root, "3dmatch_benchmark_gt")
    logs, infos = {}, {}
    for b in BENCHMARKS:
        d = base / b / scene
        if not d.is_dir():
            raise DataNotFoundError(
                f"{d}: no such scene folder; known scenes: {', '.join(list_benchmark_scenes(base))}"
            )
        logs[b] = read_gt_log(d / "gt.log")
        infos[b] = read_gt_info(d / "gt.info")
    overlap_path = base / BENCHMARKS[0] / scene / "gt_overlap.log"
    merged = _merge(list(logs.values()))
    n = max([lg.num_fragments for lg in logs.values()] + [1 + max(k) for k in merged])
    poses, reached = poses_from_pairs(merged, n)
    rot, trans = _inconsistency(poses, merged)
    return BenchmarkScene(
        name=scene,
        num_fragments=n,
        gt_poses=poses,
        reached=reached,
        rot_inconsistency_deg=rot,
        trans_inconsistency=trans,
        gt_overlap=_overlap_matrix(overlap_path, n),
        logs=logs,
        infos=infos,
    )


# ---------------------------------------------------------------------------------------------------------
# The six real kitchen fragments and the Stanford bunny
# ---------------------------------------------------------------------------------------------------------
class KitchenFragments(NamedTuple):
    """3DMatch ``7-scenes-redkitchen`` fragments 0-5: ``paths`` (6 PLYs), ``gt_poses (6, 4, 4)`` with
    ``P_0 = I``, ``gt_overlap (6, 6)`` (symmetric, zero diagonal)."""

    paths: list[Path]
    gt_poses: np.ndarray
    gt_overlap: np.ndarray


def load_kitchen_fragments(root: str | Path | None = None) -> KitchenFragments:
    """The 6 kitchen fragments of ``3dmatch_redkitchen_frag0-5`` with GT.

    ``P_j = T_0j`` from the records ``0 j`` of the scene's merged benchmark logs (all five are logged), so
    every pair, including (2, 4) which neither log lists, is the composition ``P_i^{-1} P_j``.
    """
    base = _folder(root, "3dmatch_redkitchen_frag0-5")
    paths = [base / "PointCloud" / f"cloud_bin_{k}.ply" for k in range(6)]
    for p in paths:
        if not p.is_file():
            raise DataNotFoundError(f"{p}: missing kitchen fragment")
    merged = _merge([read_gt_log(base / "benchmark_gt" / b / "gt.log") for b in BENCHMARKS])
    poses = np.stack([np.eye(4)] + [merged.get((0, j), np.full((4, 4), np.nan)) for j in range(1, 6)])
    if not np.isfinite(poses).all():
        lacking = [j for j in range(1, 6) if (0, j) not in merged]
        raise FormatError(f"{base / 'benchmark_gt'}: no gt.log record '0 j' for fragments {lacking}")
    overlap = _overlap_matrix(base / "benchmark_gt" / BENCHMARKS[0] / "gt_overlap.log", 6, drop_outside=True)
    return KitchenFragments(paths, poses, overlap)


class BunnyScans(NamedTuple):
    """Stanford Bunny range scans: ``paths`` (10 PLYs), ``gt_poses (10, 4, 4)`` scan->world, ``names`` (file
    stems), in the order of ``bun.conf``."""

    paths: list[Path]
    gt_poses: np.ndarray
    names: list[str]


def load_bunny(root: str | Path | None = None) -> BunnyScans:
    """The 10 Stanford Bunny scans and their GT from ``<root>/data/bun.conf``.

    ``root`` is the ``stanford_bunny`` folder (default under :func:`default_data_root`). Poses are scan->world
    in metres, ``p_world = R(q)^T p + t`` (see :func:`mdgd_pyg.io.scans.read_stanford_conf`).
    """
    base = _folder(root, "stanford_bunny")
    conf = read_stanford_conf(base / "data" / "bun.conf")
    paths = [base / "data" / f for f in conf]
    for p in paths:
        if not p.is_file():
            raise DataNotFoundError(f"{p}: listed in bun.conf but missing")
    return BunnyScans(paths, np.stack(list(conf.values())), [p.stem for p in paths])



# ---------------------------------------------------------------------------------------------------------
# The first 20 kitchen fragments and the BALM LiDAR sequence
# ---------------------------------------------------------------------------------------------------------
KITCHEN_SCENE = "7-scenes-redkitchen"


class KitchenScene(NamedTuple):
    """3DMatch ``7-scenes-redkitchen`` fragments ``0 .. n-1`` (at most 20 are on disk).

    ``paths`` (``n`` PLYs), ``names`` (``cloud_bin_k``), ``gt_poses (n, 4, 4)`` scan->world with ``P_0 = I``,
    ``gt_overlap (n, n)`` (symmetric, zero diagonal, from ``gt_overlap.log``), and ``logs`` / ``infos``:
    ``{"3DMatch": PairLog, "3DLoMatch": PairLog}`` of ``gt.log`` / ``gt.info`` restricted to the pairs among the
    ``n`` fragments (``num_fragments = n``), in file order."""

    paths: list[Path]
    names: list[str]
    gt_poses: np.ndarray
    gt_overlap: np.ndarray
    logs: dict[str, PairLog]
    infos: dict[str, PairLog]


def _kitchen_fused_poses(path: Path) -> dict[int, np.ndarray]:
    """``poses.txt`` of the fused fragments: blocks of a line ``k`` then the 4x4 fragment->world pose."""
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) % 5:
        raise FormatError(f"{path}: {len(lines)} non-empty lines is not a multiple of 5 (k + 4x4 blocks)")
    out = {}
    try:
        for b in range(0, len(lines), 5):
            out[int(lines[b][0])] = np.array([[float(v) for v in ln] for ln in lines[b + 1 : b + 5]])
    except ValueError as err:
        raise FormatError(f"{path}: block at line {b + 1} is not 'k' + a 4x4 matrix: {err}") from err
    return out


def load_kitchen_scene(root: str | Path | None = None, n: int = 20) -> KitchenScene:
    """The first ``n`` (<= 20) fragments of the kitchen with the benchmark's GT.

    ``root`` is the shared data folder holding ``3dmatch_redkitchen_frag0-5`` (fragments 0-5 in ``PointCloud/``),
    ``3dmatch_redkitchen_frag6-19_fused`` and ``3dmatch_benchmark_gt`` (default :func:`default_data_root`).
    The poses are the whole scene's (:func:`load_benchmark_scene`, spanning tree of both logs from fragment 0)
    restricted to the first ``n``; the fused fragments' own ``poses.txt`` is checked against them (relative poses
    within 0.01 deg / 1 mm, else :class:`~mdgd_pyg.errors.FormatError`).
    """
    if not 2 <= n <= 20:
        raise ValueError(f"n must be in 2..20 (the fragments on disk), got {n}")
    base = default_data_root() if root is None else Path(root)
    first = _folder(base / "3dmatch_redkitchen_frag0-5", "3dmatch_redkitchen_frag0-5")
    paths = [first / "PointCloud" / f"cloud_bin_{k}.ply" for k in range(min(n, 6))]
    fused = None
    if n > 6:
        fused = _folder(base / "3dmatch_redkitchen_frag6-19_fused", "3dmatch_redkitchen_frag6-19_fused")
        paths += [fused / f"cloud_bin_{k}.ply" for k in range(6, n)]
    for p in paths:
        if not p.is_file():
            raise DataNotFoundError(f"{p}: missing kitchen fragment")
    scene = load_benchmark_scene(base / "3dmatch_benchmark_gt", KITCHEN_SCENE)
    poses = scene.gt_poses[:n].copy()
    if fused is not None:
        world = _kitchen_fused_poses(fused / "poses.txt")
        ks = [k for k in range(6, n) if k in world]
        if len(ks) != n - 6:
            raise FormatError(f"{fused / 'poses.txt'}: lacks fragments {sorted(set(range(6, n)) - set(ks))}")
        W = np.stack([world[k] for k in ks])
        ii, jj = np.triu_indices(len(ks), k=1)
        T_txt, T_log = relative_pose(W[ii], W[jj]), relative_pose(poses[ks][ii], poses[ks][jj])
        rot = np.degrees(geodesic_angle(T_txt[:, :3, :3], T_log[:, :3, :3])).max(initial=0.0)
        trans = np.linalg.norm(T_txt[:, :3, 3] - T_log[:, :3, 3], axis=-1).max(initial=0.0)
        if rot > 0.01 or trans > 1e-3:
            raise FormatError(
                f"{fused / 'poses.txt'} disagrees with the benchmark logs by {rot:.3g} deg / {trans:.3g} m"
            )
    logs, infos = {}, {}
    for b in BENCHMARKS:
        keep = [k for k in scene.logs[b].pairs() if max(k) < n]
        logs[b] = PairLog({k: scene.logs[b].matrices[k] for k in keep}, n)
        infos[b] = PairLog({k: scene.infos[b].matrices[k] for k in keep if k in scene.infos[b].matrices}, n)
    overlap = scene.gt_overlap[:n, :n].copy()
    lo = base / "3dmatch_benchmark_gt" / "3DLoMatch" / KITCHEN_SCENE / "gt_overlap.log"
    if lo.is_file():  # the two benchmark folders ship the same file; take the larger value should they differ
        overlap = np.maximum(overlap, _overlap_matrix(lo, scene.num_fragments)[:n, :n])
    return KitchenScene(paths, [p.stem for p in paths], poses, overlap, logs, infos)


class LidarSequence(NamedTuple):
    """The BALM outdoor LiDAR scans: ``paths`` (``fullK.pcd`` in increasing ``K``), ``names`` (``fullK``),
    ``gt_poses (N, 4, 4)`` scan->world (LiDAR odometry, ``p_world = R p + t``), ``timestamps (N,)`` seconds."""

    paths: list[Path]
    names: list[str]
    gt_poses: np.ndarray
    timestamps: np.ndarray


def _balm_poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``alidarPose.csv``: blocks of 4 comma-separated rows per scan, the last ``0, 0, 0, timestamp``."""
    rows = [[float(v) for v in ln.replace(",", " ").split()] for ln in path.read_text().splitlines() if ln.strip()]
    if len(rows) % 4 or any(len(r) != 4 for r in rows):
        raise FormatError(f"{path}: expected blocks of 4 rows of 4 values, got {len(rows)} rows")
    M = np.array(rows).reshape(-1, 4, 4)
    stamps = M[:, 3, 3].copy()
    if np.abs(M[:, 3, :3]).max(initial=0.0) > 0:
        raise FormatError(f"{path}: a block's last row is not '0, 0, 0, timestamp'")
    M[:, 3, 3] = 1.0
    return M, stamps


def load_lidar_sequence(root: str | Path | None = None) -> LidarSequence:
    """The scans of ``balm_lidar_scans0-88`` and their poses: scan ``fullK.pcd`` has block ``K`` of
    ``alidarPose.csv`` (``root``: that folder, default under :func:`default_data_root`)."""
    base = _folder(root, "balm_lidar_scans0-88")
    found = sorted((int(p.stem[4:]), p) for p in base.glob("full*.pcd") if p.stem[4:].isdigit())
    if not found:
        raise DataNotFoundError(f"{base}: no fullK.pcd scans")
    csv = base / "alidarPose.csv"
    if not csv.is_file():
        raise DataNotFoundError(f"{csv}: missing pose file")
    blocks, stamps = _balm_poses(csv)
    ks = [k for k, _ in found]
    if ks[-1] >= len(blocks):
        raise FormatError(f"{csv}: {len(blocks)} pose blocks, but there is a scan full{ks[-1]}.pcd")
    return LidarSequence([p for _, p in found], [p.stem for _, p in found], blocks[ks], stamps[ks])
