"""Synthetic scenes: generation time, points per scan, GT overlap histogram; FPFH + RANSAC on the demo.

    python benchmarks/bench_synth.py [--seeds 5] [--register]

Times are wall clock and process CPU time of one ``generate_scene`` call (the machine may be shared: CPU time
is the fairer number). ``--register`` runs Open3D FPFH (radius 5 v) + RANSAC (1.5 v) on every pair of
``demo_scene(0)`` with GT overlap >= 0.3 and counts pairs within 15 deg / 0.3 m of the GT relative pose.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mdgd_pyg.synth import demo_scene, generate_scene, voxel_downsample

BINS = [0.0, 0.01, 0.1, 0.3, 0.5, 0.8, 1.0001]


def bench_generation(n_seeds: int) -> None:
    print(
        "| scene | scans | wall s | CPU s | raw pts/scan min/med/max | voxel m |"
        " pts/scan after voxel min/med/max |"
        " overlap 0-.01 / .01-.1 / .1-.3 / .3-.5 / .5-.8 / .8-1 |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for kind in ("room", "object"):
        for seed in range(n_seeds):
            t0, c0 = time.perf_counter(), time.process_time()
            s = generate_scene(kind, seed)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            raw = [len(x) for x in s.scans]
            ds = [len(voxel_downsample(x, s.voxel_size)) for x in s.scans]
            hist = np.histogram(s.gt_overlap[np.triu_indices(s.n_scans, 1)], BINS)[0]
            print(
                f"| {s.name} | {s.n_scans} | {wall:.2f} | {cpu:.2f} | {min(raw)} / {int(np.median(raw))} / "
                f"{max(raw)} | {s.voxel_size} | {min(ds)} / {int(np.median(ds))} / {max(ds)} | "
                f"{' / '.join(str(h) for h in hist)} |"
            )


def bench_register(seed: int = 0) -> None:
    import open3d as o3d

    reg = o3d.pipelines.registration
    s = demo_scene(seed)
    v = s.voxel_size

    def prep(X):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(X.astype(np.float64))).voxel_down_sample(v)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
        pc.orient_normals_towards_camera_location(np.zeros(3))
        return pc, reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100))

    o3d.utility.random.seed(0)
    feats = [prep(X) for X in s.scans]
    print(f"\n{s.name}: FPFH + RANSAC on pairs with GT overlap >= 0.3 (voxel {v} m)\n")
    print("| pair | GT overlap | rot err deg | trans err m | ok |")
    print("|---|---|---|---|---|")
    ok = tot = 0
    for i in range(s.n_scans):
        for j in range(i + 1, s.n_scans):
            if s.gt_overlap[i, j] < 0.3:
                continue
            r = reg.registration_ransac_based_on_feature_matching(
                feats[j][0],
                feats[i][0],
                feats[j][1],
                feats[i][1],
                True,
                1.5 * v,
                reg.TransformationEstimationPointToPoint(False),
                3,
                [reg.CorrespondenceCheckerBasedOnDistance(1.5 * v)],
                reg.RANSACConvergenceCriteria(100_000, 0.999),
            )
            E = np.linalg.inv(np.linalg.inv(s.gt_poses[i]) @ s.gt_poses[j]) @ r.transformation
            re = float(np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))))
            te = float(np.linalg.norm(E[:3, 3]))
            good = re < 15 and te < 0.3
            ok, tot = ok + good, tot + 1
            print(f"| {i}-{j} | {s.gt_overlap[i, j]:.2f} | {re:.2f} | {te:.3f} | {'yes' if good else 'no'} |")
    print(f"\n{ok} / {tot} pairs registered")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--register", action="store_true")
    args = ap.parse_args()
    bench_generation(args.seeds)
    if args.register:
        bench_register()


if __name__ == "__main__":
    main()
