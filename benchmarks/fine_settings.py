"""The joint fine stage's settings on one data set, from the same global poses: median pair errors against the GT.

The global stage (``register_scans(..., fine="off")``) runs once (or its poses are read back from ``--cache``);
then :func:`mdgd_pyg.fine.stage.refine_jointly` runs once per ``--try`` with those
:class:`~mdgd_pyg.fine.joint.JointSettings` overrides. Pairs are scored as in ``bench_fine.py`` (GT overlap ≥ 0.3);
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


def main(argv: list[str] | None = None) -> int:
    from bench_fine import load_dataset
    from gt_floor import pair_errors

    from mdgd_pyg.fine.joint import JointSettings
    from mdgd_pyg.fine.stage import refine_jointly
    from mdgd_pyg.pipeline import register_scans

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
            t0 = time.perf_counter()
            res = register_scans(d["paths"], seed=0, progress=False, fine="off")
            g = dict(P=res.poses, voxel=res.voxel_size, placed=res.placed, group=res.component)
            print(f"global stage {time.perf_counter() - t0:.1f} s", flush=True)
            if args.cache is not None:
                np.savez(args.cache, **g)
        rows = [("global (fine=off)", g["P"], None)]
        for text in args.tries:
            t0 = time.perf_counter()
            fine, _ = refine_jointly(d["scans"], g["P"], float(g["voxel"]), g["group"], g["placed"], threads=2,
                                     settings=JointSettings(**parse_try(text)))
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
