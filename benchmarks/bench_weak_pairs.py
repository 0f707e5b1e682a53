"""Weak real pairs: RANSAC (as the pipeline runs it) against the SC² estimator (frontend/compatibility.py).

Pairs (../shared/data, see its README):

* ``kitchen``: the 42 3DLoMatch gt.log pairs (GT overlap 10-30 %) among 3DMatch ``7-scenes-redkitchen`` fragments
  0-19 (0-5 as published, 6-19 fused from the 7-Scenes frames), GT ``T_ij`` from the log (``p_i = T_ij p_j``);
* ``bunny``: the Stanford bunny pairs (10 scans) whose GT overlap is at least 0.1 (share of scan b's down-sampled
  points within 2 voxels of scan a's at the GT pose);
* ``lidar``: the BALM outdoor LiDAR scans ``fullK.pcd`` (K = 0, 3, ..., 87), the pairs 3, 6 and 9 scans apart in
  K; GT from ``alidarPose.csv`` (scan->world odometry poses).

Features as the pipeline computes them: one voxel per set (the median of the per-scan
``descriptors.voxel_and_spacing``, as ``compute_scene_features`` derives it), ``features_job`` with the default 5000
keypoints, seed ``i`` for the set's scan ``i``, normals oriented toward the sensor at the origin; ``match_job`` per
pair (mutual FPFH matches). Features are cached under ``/tmp/mdgd_weak_pairs``.

Estimators, each on one thread, no ICP (the pipeline's pairwise ICP refines whatever pose it is given; it does
not turn a wrong pose into a right one at these bounds):

* ``RANSAC``: ``register_pair`` with the pipeline's settings (50000 samples, confidence 0.999, seed 0, tau = 2 v);
* ``SC2``: ``sc2_register`` at its defaults (1000 matches in the matrices); ``SC2 all``: the same with every match
  in the matrices (the cost of not capping);
* ``RANSAC@SC2``: ``register_pair`` with ``max_iterations`` per pair set to the samples the full RANSAC drew in
  the time SC² took on that pair (its measured sampling rate x SC²'s time; at least 100);
* ``RANSAC+SC2``: ``register_pair(sc2=True)``: the SC² pose competes with the sampled hypotheses (a re-check);
* ``RANSAC 500k``: ``register_pair`` with 10 times the pipeline's sample cap (is RANSAC short of samples?).

Success: rotation error <= 5 deg and translation error <= 0.3 m (kitchen), 1 cm (bunny, about 4 voxels), 1 m
(lidar, about 2.5 voxels).

Run:  PYTHONPATH=. .venv/bin/python benchmarks/bench_weak_pairs.py [--only kitchen bunny lidar] [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime
import platform
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
CACHE = Path("/tmp/mdgd_weak_pairs")
BOUNDS = {"kitchen": 0.3, "bunny": 0.01, "lidar": 1.0}
MAX_DEG = 5.0


def kitchen_set():
    from mdgd_pyg.datasets import load_benchmark_scene

    scene = load_benchmark_scene(None, "7-scenes-redkitchen")
    paths = [DATA / "3dmatch_redkitchen_frag0-5" / "PointCloud" / f"cloud_bin_{k}.ply" for k in range(6)]
    paths += [DATA / "3dmatch_redkitchen_frag6-19_fused" / f"cloud_bin_{k}.ply" for k in range(6, 20)]
    pairs = {(i, j): np.asarray(T, dtype=np.float64) for (i, j), T in scene.logs["3DLoMatch"].matrices.items()
             if i < 20 and j < 20}
    return paths, pairs, None


def bunny_set():
    from mdgd_pyg.datasets import load_bunny

    b = load_bunny()
    P = np.asarray(b.gt_poses, dtype=np.float64)
    n = len(P)
    pairs = {(i, j): np.linalg.inv(P[i]) @ P[j] for i in range(n) for j in range(i + 1, n)}
    return list(b.paths), pairs, 0.1


def lidar_set():
    base = DATA / "balm_lidar_scans0-88"
    rows = np.loadtxt(base / "alidarPose.csv", delimiter=",", usecols=(0, 1, 2, 3))
    ks = list(range(0, 88, 3))
    P = {}
    for k in ks:
        T = rows[4 * k: 4 * k + 4].copy()
        T[3] = (0, 0, 0, 1)  # the last row holds the timestamp
        P[k] = T
    paths = [base / f"full{k}.pcd" for k in ks]
    pairs = {}
    for step in (1, 2, 3):  # 3, 6, 9 scans apart in K
        for i in range(len(ks) - step):
            j = i + step
            pairs[(i, j)] = np.linalg.inv(P[ks[i]]) @ P[ks[j]]
    return paths, pairs, None


SETS = {"kitchen": kitchen_set, "bunny": bunny_set, "lidar": lidar_set}


def features(name: str, paths: list[Path]):
    """Per-scan features (cached), the set's voxel."""
    from mdgd_pyg.frontend.descriptors import ScanFeatures, voxel_and_spacing
    from mdgd_pyg.frontend.jobs import features_job
    from mdgd_pyg.io.scans import read_scan

    CACHE.mkdir(parents=True, exist_ok=True)
    files = [CACHE / f"{name}_{i}.npz" for i in range(len(paths))]
    if all(f.is_file() for f in files):
        out = []
        for f in files:
            with np.load(f) as d:
                out.append(ScanFeatures(d["keypoints"], d["descriptors"], float(d["voxel_size"]), d["points"],
                                        d["normals"], d["viewpoint"]))
        return out, out[0].voxel_size
    points = [read_scan(p) for p in paths]
    voxel = float(np.median([voxel_and_spacing(p, workers=2)[0] for p in points]))
    out = []
    for i, p in enumerate(points):
        f = features_job(p, voxel, 5000, i, viewpoint=np.zeros(3), threads=2)
        np.savez(files[i], keypoints=f.keypoints, descriptors=f.descriptors, voxel_size=f.voxel_size,
                 points=f.points, normals=f.normals, viewpoint=f.viewpoint)
        out.append(f)
    return out, voxel


def errors(T: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    c = (np.trace(T[:3, :3].T @ T_gt[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1)))), float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3]))


def overlap(fa, fb, T_ab: np.ndarray, dist: float) -> float:
    from scipy.spatial import cKDTree

    moved = np.asarray(fb.points, dtype=np.float64) @ T_ab[:3, :3].T + T_ab[:3, 3]
    d, _ = cKDTree(np.asarray(fa.points, dtype=np.float64)).query(moved, distance_upper_bound=dist)
    return float(np.isfinite(d).mean())


def _timed(row: dict, key: str, T_gt: np.ndarray, bound: float, fn, *args, **kw):
    """Run ``fn(*args, **kw)``, store its seconds, success, errors and inliers in ``row`` under ``key``."""
    t0 = time.perf_counter()
    r = fn(*args, **kw)
    row[key + "_s"] = time.perf_counter() - t0
    re, te = errors(r.T, T_gt) if r.ok else (180.0, float("inf"))
    row[key] = bool(r.ok) and re <= MAX_DEG and te <= bound
    row[key + "_err"] = (re, te)
    row[key + "_inl"] = int(r.n_inliers)
    return r


def run_set(name: str) -> dict:
    import torch

    from mdgd_pyg.frontend.compatibility import sc2_register
    from mdgd_pyg.frontend.jobs import match_job
    from mdgd_pyg.frontend.pairwise import register_pair

    paths, pairs, min_overlap = SETS[name]()
    feats, voxel = features(name, paths)
    torch.set_num_threads(1)
    if min_overlap is not None:
        pairs = {p: T for p, T in pairs.items() if overlap(feats[p[0]], feats[p[1]], T, 2 * voxel) >= min_overlap}
    bound = BOUNDS[name]
    rows = []
    for (i, j), T_gt in sorted(pairs.items()):
        fa, fb = feats[i], feats[j]
        m = match_job(fa, fb, voxel).matches
        row = {"pair": (i, j), "matches": len(m)}
        kw = dict(seed=0, max_iterations=50000, confidence=0.999)
        args = (fa.keypoints, fb.keypoints, m, voxel)
        r0 = _timed(row, "ransac", T_gt, bound, register_pair, *args, **kw)
        _timed(row, "sc2", T_gt, bound, sc2_register, *args)
        _timed(row, "sc2all", T_gt, bound, sc2_register, *args, max_matches=10**9)
        rate = max(r0.iterations, 1) / max(row["ransac_s"], 1e-9)
        row["budget"] = max(100, int(rate * row["sc2_s"]))
        _timed(row, "ransac_eq", T_gt, bound, register_pair, *args, **{**kw, "max_iterations": row["budget"]})
        _timed(row, "both", T_gt, bound, register_pair, *args, sc2=True, **kw)
        _timed(row, "ransac10", T_gt, bound, register_pair, *args, **{**kw, "max_iterations": 500000})
        rows.append(row)
    return {"name": name, "voxel": voxel, "bound": bound, "rows": rows}


COLS = [("ransac", "RANSAC"), ("sc2", "SC2"), ("sc2all", "SC2 all"), ("ransac_eq", "RANSAC@SC2"),
        ("both", "RANSAC+SC2"), ("ransac10", "RANSAC 500k")]


def table(results: list[dict]) -> str:
    head = ("| set | voxel | pairs | median matches | " + " | ".join(f"{c} ok" for _, c in COLS)
            + " | RANSAC only | SC2 only | " + " | ".join(f"{c} s" for _, c in COLS) + " |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for res in results:
        r = res["rows"]
        ok = {k: np.array([x[k] for x in r]) for k, _ in COLS}
        sec = {k: np.median([x[k + "_s"] for x in r]) for k, _ in COLS}
        lines.append(f"| {res['name']} | {res['voxel']:.4g} | {len(r)} | {int(np.median([x['matches'] for x in r]))} | "
                     + " | ".join(str(int(ok[k].sum())) for k, _ in COLS)
                     + f" | {int((ok['ransac'] & ~ok['sc2']).sum())} | {int((ok['sc2'] & ~ok['ransac']).sum())} | "
                     + " | ".join(f"{sec[k]:.3f}" for k, _ in COLS) + " |")
    return "\n".join(lines)


def weak_table(results: list[dict], cut: int = 30) -> str:
    """Success split by RANSAC's own inlier count (the pipeline's signal of a weak pair)."""
    lines = ["| set | RANSAC inliers | pairs | RANSAC ok | SC2 ok | RANSAC+SC2 ok | SC2 more inliers than RANSAC |",
             "|---|---|---|---|---|---|---|"]
    for res in results:
        r = res["rows"]
        for label, weak in ((f"< {cut}", True), (f">= {cut}", False)):
            s = [x for x in r if (x["ransac_inl"] < cut) == weak]
            lines.append(f"| {res['name']} | {label} | {len(s)} | {sum(x['ransac'] for x in s)} | "
                         f"{sum(x['sc2'] for x in s)} | {sum(x['both'] for x in s)} | "
                         f"{sum(x['sc2_inl'] > x['ransac_inl'] for x in s)} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=list(SETS), choices=list(SETS))
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    results = []
    for name in args.only:
        t0 = time.perf_counter()
        results.append(run_set(name))
        print(f"{name}: {time.perf_counter() - t0:.0f} s", flush=True)
    t1, t2 = table(results), weak_table(results)
    print(t1)
    print()
    print(t2)
    notes = []
    for res in results:  # per-pair lines where the estimators disagree
        for x in res["rows"]:
            if x["ransac"] != x["sc2"] or x["ransac"] != x["both"]:
                (ra, rt), (sa, st) = x["ransac_err"], x["sc2_err"]
                notes.append(f"{res['name']} {x['pair']}: {x['matches']} matches; inliers RANSAC {x['ransac_inl']}, "
                             f"SC2 {x['sc2_inl']}, RANSAC+SC2 {x['both_inl']}; right: {x['ransac']} / {x['sc2']} / "
                             f"{x['both']}; error RANSAC {ra:.1f} deg {rt:.3f}, SC2 {sa:.1f} deg {st:.3f}")
    for res in results:  # pairs no estimator gets right: how far off, how many inliers
        for x in res["rows"]:
            if not any(x[k] for k, _ in COLS):
                print(res["name"], x["pair"], "all wrong; RANSAC err", x["ransac_err"], "inliers", x["ransac_inl"],
                      "SC2 err", x["sc2_err"], "inliers", x["sc2_inl"])
    print("\n".join(notes))
    if args.out is not None:
        import torch

        stamp = datetime.date.today().isoformat()
        body = "\n".join(f"- {n}" for n in notes)
        head = (f"# Weak pairs: RANSAC against SC² (`benchmarks/bench_weak_pairs.py`)\n\n"
                f"Command: `PYTHONPATH=. .venv/bin/python benchmarks/bench_weak_pairs.py --out "
                f"benchmarks/results/weak_pairs.md`  \n{stamp}, {platform.machine()}, 2 cores (shared with other "
                f"jobs: times are noisy, compare within a row), torch {torch.__version__}, every estimator on one "
                f"thread, no ICP.  \nSuccess: rotation error <= {MAX_DEG:g} deg and translation error <= "
                + ", ".join(f"{b:g} m ({k})" for k, b in BOUNDS.items())
                + ". Columns: `ok` = pairs within the bounds, `s` = median seconds a pair; `RANSAC only` / "
                "`SC2 only` = pairs one gets right and the other misses. Method and reading: docs/method.md §20.\n")
        args.out.write_text(f"{head}\n{t1}\n\nBy RANSAC's own inlier count:\n\n{t2}\n\n"
                            f"Pairs where the estimators disagree:\n\n{body}\n")

if __name__ == "__main__":
    main()
