"""The free-space violation (``mdgd_pyg.frontend.visibility``) of right and wrong pairs: can it tell look-alike
places joined at a corner from true overlaps, and where does it not apply?

1. **At the GT** of every pair with GT overlap >= 0.3 (``bench_fine.load_dataset``) of the kitchen, the bunny and
   the generated turntable and handheld sequences, each scan's viewpoint at its origin, at the pipeline's voxel
   size; and the same pairs with their pose turned by 30° about the vertical axis and shifted by 10 voxels
   (a wrong pose should violate).
2. **Registered pairs of a generated floor** of separate look-alike rooms (``bench_scale.floor_scene``: 25 scans a
   room, ``--floor`` scans, ``register_scans(..., candidates=30, fine="off")``): the pairs that entered the pose
   graph, split into right same-room pairs (within 2° / 0.1 m of the GT), wrong same-room pairs and cross-room
   pairs (rooms that share no surface), and what each threshold keeps and rejects.

Run:  OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_free_space.py [--only kitchen bunny turntable handheld]
          [--floor 50] [--margin 3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

PCT = (50, 90, 99, 100)
THRESHOLDS = (0.03, 0.05, 0.08, 0.1)


def _rz(deg: float, shift: np.ndarray) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    D = np.eye(4)
    D[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    D[:3, 3] = shift
    return D


def at_ground_truth(names: list[str], margin: float) -> None:
    from bench_fine import load_dataset

    from mdgd_pyg.frontend.descriptors import default_voxel_size
    from mdgd_pyg.frontend.visibility import free_space_violation
    from mdgd_pyg.synth.overlap import voxel_downsample

    print("| data set | voxel | pairs | GT: median / 90 % / 99 % / max | wrong pose (30°, 10 voxels): min / median |")
    print("|---|---|---|---|---|")
    for name in names:
        with tempfile.TemporaryDirectory() as tmp:
            d = load_dataset(name, 0, Path(tmp))
            v = float(np.median([default_voxel_size(np.asarray(s)) for s in d["scans"][:3]]))
            pts = [voxel_downsample(np.asarray(s, dtype=np.float64), v) for s in d["scans"]]
            z, gt, rng = np.zeros(3), d["gt"], np.random.default_rng(0)
            right = [free_space_violation(pts[i], z, pts[j], z, np.linalg.inv(gt[i]) @ gt[j], v, margin)
                     for i, j in d["pairs"]]
            wrong = [free_space_violation(pts[i], z, pts[j], z, _rz(30, rng.normal(size=3) * 10 * v)
                                          @ np.linalg.inv(gt[i]) @ gt[j], v, margin) for i, j in d["pairs"]]
            q = " / ".join(f"{x:.3f}" for x in np.percentile(right, PCT))
            print(f"| {name} | {v:.4g} | {len(right)} | {q} | {np.min(wrong):.3f} / {np.median(wrong):.3f} |",
                  flush=True)


def on_a_floor(n: int, margin: float) -> None:
    from bench_scale import floor_scene

    from mdgd_pyg.frontend.visibility import free_space_violation
    from mdgd_pyg.metrics import relative_errors
    from mdgd_pyg.pipeline import register_scans
    from mdgd_pyg.synth.overlap import voxel_downsample

    scans, gt, room, _ = floor_scene(n, 25)
    v = 0.05
    res = register_scans(scans, voxel_size=v, max_keypoints=2500, candidates=30, fine="off", progress=False)
    pts = [voxel_downsample(np.asarray(s, dtype=np.float64), v) for s in scans]
    kind, viol = [], []
    for p in res.pairs:
        if p.T_ij is None or p.flag != "":
            continue
        if room[p.i] != room[p.j]:
            kind.append("cross-room")
        else:
            re, te = relative_errors(np.stack([np.eye(4), p.T_ij]), gt[[p.i, p.j]], np.array([[0, 1]]))
            kind.append("same room, right" if re[0] <= 2 and te[0] <= 0.1 else "same room, wrong")
        viol.append(free_space_violation(pts[p.i], np.zeros(3), pts[p.j], np.zeros(3), p.T_ij, v, margin))
    kind, viol = np.array(kind), np.array(viol)
    print(f"\nFloor of {n} scans ({len(np.unique(room))} rooms), the {len(viol)} pairs of the pose graph "
          f"(components: {len(np.unique(res.component))}):\n")
    print("| pairs | count | median / 90 % / 99 % / max | " + " | ".join(f"kept at {t}" for t in THRESHOLDS) + " |")
    print("|---|---|---|" + "---|" * len(THRESHOLDS))
    for k in ("same room, right", "same room, wrong", "cross-room"):
        x = viol[kind == k]
        if len(x) == 0:
            continue
        q = " / ".join(f"{y:.3f}" for y in np.percentile(x, PCT))
        print(f"| {k} | {len(x)} | {q} | " + " | ".join(str(int((x <= t).sum())) for t in THRESHOLDS) + " |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=["kitchen", "bunny", "turntable", "handheld"])
    ap.add_argument("--floor", type=int, default=50, help="scans of the generated floor (0: skip)")
    ap.add_argument("--margin", type=float, default=3.0, help="voxels in front of a surface that count")
    args = ap.parse_args(argv)
    if args.only:
        at_ground_truth(args.only, args.margin)
    if args.floor:
        on_a_floor(args.floor, args.margin)
    return 0


if __name__ == "__main__":
    sys.exit(main())
