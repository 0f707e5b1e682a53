"""Normal orientation in the pipeline: ``register_scans(viewpoints="origin")`` (the default) against unoriented
normals (``viewpoints=None``), on scenes the package generates.

Scenes: synthetic rooms and objects (``mdgd_pyg.synth.generate_scene``; seeds that no training or test set uses),
each scan either in its sensor frame (the sensor at the origin, as RGB-D fragments) or moved by a random rigid motion
(the origin 2 m from the sensor in rooms, 0.2 m for objects: clouds whose origin is not a viewpoint). Everything
else is ``register_scans``'s defaults (learned synchroniser, sparse graph, one refinement round). Reported per run:
share of all pairs within 2° and 5 voxels of GT, median relative rotation error, wall time.

Run:  .venv/bin/python benchmarks/bench_normals.py [--out benchmarks/results/normals.md]   (about 4 min)
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from mdgd_pyg.geometry import make_se3, random_rotation, se3_apply, se3_inverse  # noqa: E402
from mdgd_pyg.metrics import relative_errors  # noqa: E402
from mdgd_pyg.pipeline import register_scans  # noqa: E402
from mdgd_pyg.synth import generate_scene  # noqa: E402

SCENES = (("room", 424242), ("room", 424243), ("room", 424244), ("room", 424245), ("object", 987654),
          ("object", 987655))
FRAMES = ("sensor", "random")


def moved(scene, seed: int) -> tuple[list[np.ndarray], np.ndarray]:
    """Each scan moved by a random rigid motion ``M_i``: ``(scans, gt_poses)`` with ``P'_i = P_i M_i^-1``."""
    rng = np.random.default_rng(seed)
    R = random_rotation(scene.n_scans, torch.Generator().manual_seed(seed)).numpy()
    spread = 2.0 if scene.kind == "room" else 0.2
    M = [make_se3(R[i], rng.normal(0.0, spread, 3)) for i in range(scene.n_scans)]
    scans = [np.asarray(se3_apply(M[i], s.astype(np.float64))) for i, s in enumerate(scene.scans)]
    return scans, np.stack([scene.gt_poses[i] @ se3_inverse(M[i]) for i in range(scene.n_scans)])


def run_one(scans, gt: np.ndarray, voxel: float, viewpoints) -> dict[str, float]:
    t0 = time.perf_counter()
    res = register_scans(scans, progress=False, viewpoints=viewpoints)
    seconds = time.perf_counter() - t0
    P = res.poses.copy()
    P[~res.placed] = np.nan
    re, te = relative_errors(P, gt)
    ok = (re <= 2.0) & (te <= 5 * voxel)
    return {"ok": float(np.mean(ok)), "re_median": float(np.nanmedian(re)), "seconds": seconds}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="write a markdown report")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    t_all = time.perf_counter()
    lines = ["| scene | scan frames | oriented (default): pairs ok % / RE median ° / s | unoriented: pairs ok % / "
             "RE median ° / s |", "|---|---|---|---|"]
    for kind, seed in SCENES:
        scene = generate_scene(kind, seed)
        for frame in FRAMES:
            scans, gt = (list(scene.scans), scene.gt_poses) if frame == "sensor" else moved(scene, seed)
            cells = []
            for vp in ("origin", None):
                r = run_one(scans, gt, scene.voxel_size, vp)
                cells.append(f"{100 * r['ok']:.1f} / {r['re_median']:.2f} / {r['seconds']:.1f}")
            lines.append(f"| {scene.name} ({scene.n_scans} scans) | {frame} | {cells[0]} | {cells[1]} |")
            print(lines[-1], flush=True)
    table = "\n".join(lines)
    total = time.perf_counter() - t_all
    print(f"\ntotal {total:.0f} s")
    if args.out:
        try:
            commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                    check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            commit = "unknown"
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(
            "# Normal orientation in the pipeline\n\n"
            f"Made by `python benchmarks/bench_normals.py --out {args.out}` (commit {commit}, "
            f"{platform.machine()}, {os.cpu_count()} CPUs, torch threads 1, total {total:.0f} s). "
            "Pairs ok: share of all pairs within 2° and 5 voxels of GT. Scan frames: `sensor` = each scan in its "
            "sensor frame; `random` = each scan moved by a random rigid motion, so its origin is not a viewpoint.\n\n"
            f"{table}\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
