"""Real scans: mdgd's pipeline against Open3D's multiway registration recipe, same process, same scans.

Data (../shared/data, see its README): 3DMatch ``7-scenes-redkitchen`` fragments 0-5 (registration recall over the
non-consecutive 3DMatch + 3DLoMatch gt.log pairs among them, relative re/te over all 15 pairs) and the 10 Stanford
bunny range scans (re/te over all 45 pairs, fraction within 2 deg and 2 mm).

Open3D recipe (docs/method.md §14.9, after Open3D's "multiway registration" tutorial): voxel 5 cm (kitchen) / 3 mm
(bunny), normals (radius 2v, 30 nn), FPFH (radius 5v, 100 nn), ``registration_ransac_based_on_feature_matching`` on
every pair (mutual filter, 1.5v, point-to-point, 3 points, edge-length + distance checkers, 100k iterations, confidence
0.999), point-to-plane ICP (15v then 1.5v), a ``PoseGraph`` with consecutive files as odometry edges and the rest as
uncertain loop closures (information from ``get_information_matrix_from_point_clouds``), and ``global_optimization``
(Levenberg-Marquardt, line process, 1.5v, edge_prune_threshold 0.25, reference node 0).

GT-ICP floor (one row per data set, ``gt_floor.gt_icp_floor``): point-to-plane ICP of every pair started at the GT
relative pose, at twice the data's point spacing (12 mm kitchen, 1 mm bunny; levels 2v then v, correspondence distance
2 voxels): the same re/te columns, no RR, over the pairs with GT overlap >= 0.3 (SGHR overlap at 2.5 cm kitchen /
1.5 mm bunny, radius 3 voxels; as ``bench_fine.py``): ICP of a pair that barely overlaps slides off the GT and says
nothing about it. It is how far the best geometric alignment sits from the GT, the floor of what a geometric method
can show against that GT.

Run:  .venv/bin/python benchmarks/bench_real.py [--seeds 0 1 2] [--only kitchen|bunny] [--skip-open3d]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # gt_floor, next to this file
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


# ---------------------------------------------------------------------------------------------------------------
# Open3D multiway registration recipe
# ---------------------------------------------------------------------------------------------------------------
def open3d_multiway(paths: list[Path], voxel: float, seed: int = 0) -> tuple[np.ndarray, dict[str, float]]:
    """Open3D's recipe on the scan files: scan->world poses ``(N, 4, 4)`` and seconds per stage."""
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


# ---------------------------------------------------------------------------------------------------------------
# Data sets and metrics
# ---------------------------------------------------------------------------------------------------------------
def kitchen_logs():
    """The 3DMatch + 3DLoMatch gt.log/gt.info records among fragments 0-5 (the whole scene has 60)."""
    from mdgd_pyg.io.logs import PairLog, read_gt_info, read_gt_log

    base = DATA / "3dmatch_redkitchen_frag0-5" / "benchmark_gt"
    out = {}
    for bench in ("3DMatch", "3DLoMatch"):
        log, info = read_gt_log(base / bench / "gt.log"), read_gt_info(base / bench / "gt.info")
        keep = [k for k in log.pairs() if max(k) < 6]
        out[bench] = (PairLog({k: log.matrices[k] for k in keep}, 6), PairLog({k: info.matrices[k] for k in keep}, 6))
    return out


def kitchen_metrics(poses: np.ndarray, gt: np.ndarray, logs) -> dict[str, float]:
    from mdgd_pyg.metrics import registration_recall, relative_errors

    rr = [registration_recall(poses, log, info) for log, info in logs.values()]
    n_ok, n = sum(r.n_success for r in rr), sum(r.n_pairs for r in rr)
    re, te = relative_errors(poses, gt)
    return {"RR": n_ok / n, "RR_pairs": n, "re_mean": np.nanmean(re), "re_max": np.nanmax(re),
            "te_mean": np.nanmean(te), "te_max": np.nanmax(te)}


def bunny_metrics(poses: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    from mdgd_pyg.metrics import relative_errors

    re, te = relative_errors(poses, gt)
    ok = (re <= 2.0) & (te <= 0.002)
    return {"within_2deg_2mm": float(np.mean(ok)), "re_median": float(np.nanmedian(re)),
            "re_mean": float(np.nanmean(re)), "te_median": float(np.nanmedian(te)), "te_mean": float(np.nanmean(te))}


def floor_metrics(paths, gt: np.ndarray, metrics_of_errors, overlap_voxel: float):
    """The GT-ICP floor on the pairs with GT overlap >= 0.3 (module docstring): ``(metrics, times, label)``."""
    from gt_floor import data_spacing, gt_icp_floor, gt_overlap, overlapping_pairs

    from mdgd_pyg.io.scans import read_scan

    scans = [read_scan(p) for p in paths]
    voxel = 2.0 * float(np.median([data_spacing(x, 5000) for x in scans[:: max(1, len(scans) // 3)]]))
    pairs = overlapping_pairs(gt_overlap(scans, gt, overlap_voxel), 0.3)
    f = gt_icp_floor(scans, gt, pairs, voxel, scales=(2.0, 1.0))
    m = metrics_of_errors(f["re_deg"], f["te"])
    label = f"GT-ICP floor (v={voxel * 1000:.3g} mm, {len(pairs)} pairs with GT overlap >= 0.3)"
    return m, {"floor": float(f["seconds"]), "total": float(f["seconds"])}, label


def kitchen_error_metrics(re: np.ndarray, te: np.ndarray) -> dict[str, float]:
    """:func:`kitchen_metrics`' keys from per-pair errors (no poses: no RR)."""
    return {"RR": np.nan, "RR_pairs": 0, "re_mean": np.nanmean(re), "re_max": np.nanmax(re),
            "te_mean": np.nanmean(te), "te_max": np.nanmax(te)}


def bunny_error_metrics(re: np.ndarray, te: np.ndarray) -> dict[str, float]:
    """:func:`bunny_metrics`' keys from per-pair errors."""
    ok = (re <= 2.0) & (te <= 0.002)
    return {"within_2deg_2mm": float(np.mean(ok)), "re_median": float(np.nanmedian(re)),
            "re_mean": float(np.nanmean(re)), "te_median": float(np.nanmedian(te)), "te_mean": float(np.nanmean(te))}


def run_mdgd(paths, voxel, seed, **kw):
    """``register_scans`` with the library defaults (normals toward each scan's origin) and ``kw``."""
    from mdgd_pyg.pipeline import register_scans

    res = register_scans(paths, voxel_size=voxel, seed=seed, progress=False, **kw)
    P = res.poses.copy()
    P[~res.placed] = np.nan
    times = dict(res.times)
    return P, times, res


def fmt_times(t: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.2f}" for k, v in t.items() if k != "total") + f" | total {t['total']:.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--only", choices=("kitchen", "bunny"), default=None)
    ap.add_argument("--skip-open3d", action="store_true")
    ap.add_argument("--skip-floor", action="store_true", help="leave out the GT-ICP floor rows")
    ap.add_argument("--kitchen-voxel", type=float, default=None, help="mdgd voxel on the kitchen (default: auto)")
    ap.add_argument("--bunny-voxel", type=float, default=None, help="mdgd voxel on the bunny (default: auto)")
    args = ap.parse_args(argv)
    if not DATA.is_dir():
        print(f"real data not found at {DATA}", file=sys.stderr)
        return 1
    import torch

    from mdgd_pyg.datasets import load_bunny, load_kitchen_fragments

    print(f"torch threads {torch.get_num_threads()}; data {DATA}")
    rows = []
    if args.only in (None, "kitchen"):
        kf = load_kitchen_fragments(DATA / "3dmatch_redkitchen_frag0-5")
        logs = kitchen_logs()
        if not args.skip_floor:
            m, t, label = floor_metrics(kf.paths, kf.gt_poses, kitchen_error_metrics, 0.025)
            rows.append(("kitchen", "-", label, m, t))
        for seed in args.seeds:
            P, t, res = run_mdgd(kf.paths, args.kitchen_voxel, seed)
            rows.append(("kitchen", seed, f"mdgd (v={res.voxel_size:.3g})", kitchen_metrics(P, kf.gt_poses, logs), t))
            if not args.skip_open3d:
                P, t = open3d_multiway(kf.paths, 0.05, seed)
                rows.append(("kitchen", seed, "open3d multiway (v=0.05)", kitchen_metrics(P, kf.gt_poses, logs), t))
    if args.only in (None, "bunny"):
        bn = load_bunny(DATA / "stanford_bunny")
        if not args.skip_floor:
            m, t, label = floor_metrics(bn.paths, bn.gt_poses, bunny_error_metrics, 0.0015)
            rows.append(("bunny", "-", label, m, t))
        for seed in args.seeds:
            P, t, res = run_mdgd(bn.paths, args.bunny_voxel, seed)
            rows.append(("bunny", seed, f"mdgd (v={res.voxel_size:.3g})", bunny_metrics(P, bn.gt_poses), t))
            if not args.skip_open3d:
                P, t = open3d_multiway(bn.paths, 0.003, seed)
                rows.append(("bunny", seed, "open3d multiway (v=0.003)", bunny_metrics(P, bn.gt_poses), t))
    print()
    for data in ("kitchen", "bunny"):
        sel = [r for r in rows if r[0] == data]
        if not sel:
            continue
        keys = list(sel[0][3])
        print(f"## {data}")
        print("| seed | method | " + " | ".join(keys) + " | time total s | stage times s |")
        print("|---|---|" + "---|" * (len(keys) + 2))
        for _, seed, name, m, t in sel:
            vals = " | ".join(f"{m[k]:.4g}" for k in keys)
            print(f"| {seed} | {name} | {vals} | {t['total']:.1f} | {fmt_times(t)} |")
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
