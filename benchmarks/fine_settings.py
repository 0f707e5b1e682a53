"""The joint fine stage's settings on one data set, from the same global poses: median pair errors against the GT.

The pipeline (``register_scans(..., fine="joint")``) runs once, and what it hands its fine stage is kept: the
global poses, the voxel, the groups, the placed scans and the point spacing (or the per-group resolutions), in
``--cache`` when given (read back when the file exists). Then :func:`mdgd_pyg.fine.stage.refine_jointly` runs once
per ``--try`` from exactly those, with those :class:`~mdgd_pyg.fine.joint.JointSettings` overrides (so the levels
are the pipeline's; a cache without a spacing, as written before 2026-12-22, has the spacing estimated again).
Pairs are scored as in ``bench_fine.py`` (GT overlap ≥ 0.3);
``--floor RE TE_MM`` divides the medians by a GT-ICP floor measured there.

Run:  OMP_NUM_THREADS=1 .venv/bin/python benchmarks/fine_settings.py handheld --floor 0.267 6.90 \\
          --try "" "iterations_fine=6" "iterations_fine=12,inner_steps=3" --cache /tmp/handheld_global.npz
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def parse_try(text: str) -> dict:
    """``"iterations_fine=12,inner_steps=3"`` to JointSettings overrides, typed like the field defaults."""
    from mdgd_pyg.fine.joint import JointSettings

    types = {f.name: type(f.default) for f in dataclasses.fields(JointSettings)}
    out = {}
    for item in filter(None, text.split(",")):
        key, value = item.split("=")
        if key not in types:
            raise SystemExit(f"unknown JointSettings field {key!r}; choose from {', '.join(types)}")
        out[key] = types[key](value)
    return out


def pipeline_fine_inputs(paths) -> dict:
    """Run ``register_scans(paths, fine="joint")`` and keep what its fine stage was given: ``P`` (global poses),
    ``voxel``, ``group``, ``placed``, ``spacing`` (NaN: none given) and ``res`` (rows ``group, voxel, spacing``:
    the per-group resolutions, empty for one solve)."""
    import mdgd_pyg.fine.stage as stage
    from mdgd_pyg.pipeline import register_scans

    seen: dict = {}
    original = stage.refine_jointly

    def capture(points, poses, voxel_size, group, placed, *args, **kw):
        res = kw.get("resolutions") or {}
        seen.update(P=np.array(poses), voxel=float(voxel_size), group=np.asarray(group), placed=np.asarray(placed),
                    spacing=np.nan if kw.get("spacing") is None else float(kw["spacing"]),
                    res=np.array([(g, v, s) for g, (v, s) in sorted(res.items())], dtype=np.float64).reshape(-1, 3))
        raise _Captured

    stage.refine_jointly = capture
    t0 = time.perf_counter()
    try:
        register_scans(paths, seed=0, progress=False, fine="joint")
    except _Captured:
        pass
    finally:
        stage.refine_jointly = original
    if not seen:
        raise SystemExit("the pipeline did not reach its fine stage")
    print(f"global stage {time.perf_counter() - t0:.1f} s", flush=True)
    return seen


class _Captured(Exception):
    """Raised by the capturing stand-in for refine_jointly: the pipeline stops there."""


def main(argv: list[str] | None = None) -> int:
    from bench_fine import load_dataset
    from gt_floor import pair_errors

    from mdgd_pyg.fine.joint import JointSettings
    from mdgd_pyg.fine.stage import refine_jointly

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset", choices=("kitchen", "bunny", "turntable", "handheld"))
    ap.add_argument("--try", dest="tries", nargs="+", default=[""], help="JointSettings overrides, one run each")
    ap.add_argument("--floor", type=float, nargs=2, metavar=("RE_DEG", "TE_MM"), default=None)
    ap.add_argument("--cache", type=Path, default=None, help="npz of the global poses (written when missing)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        d = load_dataset(args.dataset, 0, Path(tmp))
        if args.cache is not None and args.cache.exists():
            g = dict(np.load(args.cache))
        else:
            g = pipeline_fine_inputs(d["paths"])
            if args.cache is not None:
                np.savez(args.cache, **g)
        resolutions = ({int(k): (float(v), float(s)) for k, v, s in g["res"]} if g.get("res") is not None
                       and len(g["res"]) else None)
        spacing = float(g["spacing"]) if "spacing" in g and np.isfinite(g["spacing"]) else None
        rows = [("global (fine=off)", g["P"], None)]
        for text in args.tries:
            t0 = time.perf_counter()
            fine, _ = refine_jointly(d["scans"], g["P"], float(g["voxel"]), g["group"], g["placed"], threads=2,
                                     settings=JointSettings(**parse_try(text)), spacing=spacing,
                                     resolutions=resolutions)
            rows.append((text or "defaults", fine.poses, time.perf_counter() - t0))
        print(f"| {args.dataset} settings | re median ° | te median mm | re / floor | te / floor | seconds |")
        print("|---|---|---|---|---|---|")
        for label, P, sec in rows:
            re, te = pair_errors(P, d["gt"], d["pairs"])
            re_m, te_m = float(np.median(re)), float(np.median(te)) * d["unit"]
            ratio = ("— | —" if args.floor is None
                     else f"{re_m / args.floor[0]:.2f} | {te_m / args.floor[1]:.2f}")
            print(f"| {label} | {re_m:.4f} | {te_m:.2f} | {ratio} | {'—' if sec is None else f'{sec:.1f}'} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
