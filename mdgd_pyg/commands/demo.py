"""``mdgd demo``: generate a synthetic room (:func:`mdgd_pyg.synth.demo_scene`), register its scans with the full
pipeline, print the accuracy against the generated ground truth and write the outputs. Needs no data."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from mdgd_pyg.commands.register import EXIT_OK, EXIT_PARTIAL, add_common_options, print_summary, run_pipeline

if TYPE_CHECKING:  # numpy is imported where used: building the parser stays light
    import numpy as np

ROT_THRESHOLDS_DEG = (2.0, 5.0)
TRANS_THRESHOLDS_VOXELS = (2.0, 4.0)  # translation thresholds in voxels of the scene (0.05 m: 10 and 20 cm)


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "demo", help="register a generated room and report the accuracy (no data needed)",
        description="Generate a synthetic room scanned from 8 viewpoints, register the scans with the same "
                    "pipeline as 'mdgd register' and compare with the generated ground truth.",
    )
    add_common_options(p)
    p.set_defaults(run=run, out=Path("result/demo"), max_keypoints=2500)  # 2500: fast, still 100 % of pairs
    p.add_argument("--scene-seed", type=int, default=0, help="seed of the generated room (default 0)")
    return p


def accuracy(pred: np.ndarray, gt: np.ndarray, placed: np.ndarray, voxel: float) -> dict[str, float]:
    """Relative errors over all pairs of scans (pairs touching an unplaced scan count as failures)."""
    import numpy as np

    from mdgd_pyg.metrics import relative_errors

    P = np.asarray(pred, dtype=np.float64).copy()
    P[~placed] = np.nan
    re, te = relative_errors(P, gt)
    ok = np.isfinite(re)
    out = {"pairs": float(len(re)), "re_mean": float(np.mean(re[ok])) if ok.any() else np.nan,
           "re_median": float(np.median(re[ok])) if ok.any() else np.nan,
           "te_mean": float(np.mean(te[ok])) if ok.any() else np.nan,
           "te_median": float(np.median(te[ok])) if ok.any() else np.nan}
    with np.errstate(invalid="ignore"):
        for r, t in zip(ROT_THRESHOLDS_DEG, TRANS_THRESHOLDS_VOXELS, strict=True):
            out[f"within {r:g} deg and {t * voxel:g} m"] = float(np.mean((re <= r) & (te <= t * voxel)))
    return out


def run(args) -> int:
    from mdgd_pyg.commands import check_out_dir

    check_out_dir(args.out)  # before generating anything
    from mdgd_pyg.synth import demo_scene

    t0 = time.perf_counter()
    scene = demo_scene(args.scene_seed)
    t_gen = time.perf_counter() - t0
    print(f"generated {scene.name}: {scene.n_scans} scans, {sum(len(s) for s in scene.scans)} points, "
          f"voxel {scene.voxel_size:g} m ({t_gen:.1f} s)")
    args.orient_normals = True  # the sensor sits at each scan's origin (docs/method.md §14.6)
    if args.voxel_size is None:
        args.voxel_size = scene.voxel_size
    names = [f"scan_{i:02d}" for i in range(scene.n_scans)]
    result, files = run_pipeline(scene.scans, args, "demo", names=names, ground_truth=scene.gt_poses)
    acc = accuracy(result.poses, scene.gt_poses, result.placed, scene.voxel_size)
    print_summary(result, files, args.out)
    print(f"accuracy over all {int(acc.pop('pairs'))} scan pairs against the generated ground truth:")
    print(f"  rotation error    mean {acc.pop('re_mean'):.2f} deg, median {acc.pop('re_median'):.2f} deg")
    print(f"  translation error mean {acc.pop('te_mean'):.3f} m,   median {acc.pop('te_median'):.3f} m")
    for k, v in acc.items():
        print(f"  pairs {k}: {v:.0%}")
    sys.stdout.flush()
    return EXIT_OK if result.placed.all() else EXIT_PARTIAL
