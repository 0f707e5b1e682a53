"""How far from the optimum the joint fine stage still converges: generated scenes, every scan but the first
moved off its GT pose by a random rotation of ``--deg`` and a translation of ``--dist`` voxels, then refined.

Scenes: ``synth.generate_scene(kind, seed, n_scans=6)`` for the objects of seeds 3, 5, 7, 11 and the rooms of seeds
3, 5, 8, each from three random starts (21 runs). A run **fails** when its worst pair is off by more than 0.5 deg
(the start's pairs are off by up to 2 deg); the table gives the failures and the geometric means of the other runs'
median pair errors (rotation in degrees, translation in voxels). Each ``--try`` is a set of
:class:`~mdgd_pyg.fine.joint.JointSettings` overrides (``fine_settings.py`` syntax), run on the same starts.

Run:  OMP_NUM_THREADS=1 .venv/bin/python benchmarks/fine_basin.py --try "" "normal_neighbours=10"
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

SCENES = (("object", 3), ("object", 5), ("object", 7), ("object", 11), ("room", 3), ("room", 5), ("room", 8))
STARTS = (1, 2, 3)
FAIL_DEG = 0.5


def perturbed(gt: np.ndarray, deg: float, dist: float, seed: int) -> np.ndarray:
    """``gt (N, 4, 4)`` with every pose but the first left-multiplied by a random rotation of ``deg`` degrees and
    a random translation of length ``dist``."""
    from mdgd_pyg.geometry import so3_exp

    rng = np.random.default_rng(seed)
    out = gt.copy()
    for k in range(1, len(gt)):
        axis, t = rng.normal(size=3), rng.normal(size=3)
        d = np.eye(4)
        d[:3, :3] = so3_exp(np.radians(deg) * axis / np.linalg.norm(axis))
        d[:3, 3] = dist * t / np.linalg.norm(t)
        out[k] = d @ gt[k]
    return out


def geomean(x: list[float]) -> float:
    return float(np.exp(np.mean(np.log(x)))) if x else float("nan")


def main(argv: list[str] | None = None) -> int:
    from fine_settings import parse_try

    from mdgd_pyg.fine.joint import JointSettings
    from mdgd_pyg.fine.stage import fine_registration
    from mdgd_pyg.metrics import relative_errors
    from mdgd_pyg.synth import generate_scene

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--try", dest="tries", nargs="+", default=[""], help="JointSettings overrides, one row each")
    ap.add_argument("--deg", type=float, default=1.0, help="rotation of each start, degrees")
    ap.add_argument("--dist", type=float, default=2.0, help="translation of each start, voxels")
    args = ap.parse_args(argv)
    scenes = []
    for kind, seed in SCENES:
        s = generate_scene(kind, seed, n_scans=6)
        scenes.append((f"{kind} {seed}", s, np.linalg.inv(s.gt_poses[0]) @ s.gt_poses))
    print(f"| settings | failures (worst pair > {FAIL_DEG} deg) of {len(scenes) * len(STARTS)} | re median deg | "
          "te median / voxel | seconds |")
    print("|---|---|---|---|---|")
    for text in args.tries:
        cfg, fails, re_m, te_m = JointSettings(**parse_try(text)), [], [], []
        t0 = time.perf_counter()
        for label, s, gt in scenes:
            n, v = len(s.scans), s.voxel_size
            for start in STARTS:
                res = fine_registration(s.scans, perturbed(gt, args.deg, args.dist * v, start), v,
                                        np.zeros(n, dtype=np.int64), np.ones(n, dtype=bool), settings=cfg)
                re, te = relative_errors(res.poses, gt)
                if re.max() > FAIL_DEG:
                    fails.append(f"{label}/{start}")
                else:
                    re_m.append(np.median(re))
                    te_m.append(np.median(te) / v)
        print(f"| {text or 'defaults'} | {len(fails)} ({', '.join(fails) or 'none'}) | {geomean(re_m):.4f} | "
              f"{geomean(te_m):.4f} | {time.perf_counter() - t0:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
