"""Fine registration against the geometric optimum: the GT-ICP floor, mdgd with ``fine`` off / pairwise / joint and
Open3D's multiway recipe, on the kitchen, the bunny and two generated sequences, in one process (issue 11).

Data sets: 3DMatch ``7-scenes-redkitchen`` fragments 0-5 and the 10 Stanford bunny scans (../shared/data), a
generated turntable object (``synth.generate_scene("turntable", s)``: 36 views 10 deg apart, structured-light
noise) and a generated handheld room sequence (``synth.generate_scene("handheld", s)``: 40 Kinect-like fragments,
each fused from 5 frames with odometry drift). The generated scans are written as ``.npy`` to a temporary folder, so
both methods read the same files with the same reader.

Scored pairs (the same for every row): the pairs ``i < j`` whose GT overlap is at least 0.3 (3DMatch's bar), the
overlap being SGHR's (:func:`mdgd_pyg.synth.overlap_matrix`: the fraction of points with a neighbour of the other
scan within ``3 v``, both scans voxel-averaged at ``v``) at ``v`` = 2.5 cm for rooms (3DMatch's voxel) and 1.5 mm
for objects. Errors are those of ``T_ij = P_i^-1 P_j`` against the GT; "ok" counts pairs within 2 deg and 1 cm
(rooms) or 2 deg and 2 mm (objects: 1-2 % of their size, the bunny threshold of ``bench_real.py``).

Rows: **GT-ICP floor** (:func:`gt_floor.gt_icp_floor`: point-to-plane ICP of each scored pair started at the GT,
at twice the data's own point spacing, coarse-to-fine at 2 and 1 of that voxel, correspondence distance 2
voxels; what it moves the GT by is the best agreement with the GT a geometric method can reach), mdgd
``register_scans(paths, fine=...)`` with the library defaults otherwise (auto voxel, learned sync; ``joint`` is
skipped with a note where it raises), and ``open3d_multiway`` of ``bench_real.py`` (voxel 5 cm rooms, 3 mm objects).
Times: total seconds per method; the fine stage's seconds are ``result.times["fine"]`` (joint; since 2026-12-18
without the merged cloud's crispness, timed as ``times["quality"]`` and still in the total) or
``result.times["refine"]`` (pairwise) and its share of mdgd's total.

Run:  OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_fine.py [--only kitchen bunny turntable handheld]
      [--seeds 0] [--scene-seed 0] [--fine off pairwise joint] [--n-scans N] [--skip-open3d] [--skip-floor]
      [--out benchmarks/results/fine.md]
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import os
import platform
import shlex
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_real import DATA, open3d_multiway  # noqa: E402
from gt_floor import gt_icp_floor, gt_overlap, overlapping_pairs, pair_errors  # noqa: E402

DATASETS = ("kitchen", "bunny", "turntable", "handheld")
FINE = ("off", "pairwise", "joint", "posegraph")  # posegraph: fine="off", then posegraph_fine.py (opt-in: slow)
MIN_OVERLAP = 0.3
ROOM = dict(overlap_voxel=0.025, ok_m=0.01, o3d_voxel=0.05, unit=1000.0)
OBJECT = dict(overlap_voxel=0.0015, ok_m=0.002, o3d_voxel=0.003, unit=1000.0)


def load_dataset(name: str, scene_seed: int, tmp: Path, n_scans: int | None = None) -> dict:
    """Paths, points and GT of one data set, with its scoring settings."""
    from mdgd_pyg.io.scans import read_scan

    t0 = time.perf_counter()
    if name in ("kitchen", "bunny"):
        from mdgd_pyg.datasets import load_bunny, load_kitchen_fragments

        ds = load_kitchen_fragments(DATA / "3dmatch_redkitchen_frag0-5") if name == "kitchen" else \
            load_bunny(DATA / "stanford_bunny")
        paths, gt, label = list(ds.paths), ds.gt_poses, name
        gen_s = None
    else:
        from mdgd_pyg.synth import generate_scene

        scene = generate_scene(name, scene_seed, n_scans)
        gen_s = time.perf_counter() - t0
        folder = tmp / name
        folder.mkdir(parents=True, exist_ok=True)
        paths = []
        for k, X in enumerate(scene.scans):
            paths.append(folder / f"scan_{k:03d}.npy")
            np.save(paths[-1], X)
        gt, label = scene.gt_poses, scene.name
    scans = [read_scan(p) for p in paths]
    cfg = dict(ROOM if name in ("kitchen", "handheld") else OBJECT)
    from gt_floor import data_spacing

    spacing = float(np.median([data_spacing(scans[k], 5000) for k in range(0, len(scans), max(1, len(scans) // 3))]))
    O = gt_overlap(scans, gt, cfg["overlap_voxel"])
    pairs = overlapping_pairs(O, MIN_OVERLAP)
    return dict(name=name, label=label, paths=paths, scans=scans, gt=gt, pairs=pairs,
                n_pairs_all=len(O) * (len(O) - 1) // 2, spacing=spacing, generate_s=gen_s, **cfg)


def summarise(re: np.ndarray, te: np.ndarray, ok_m: float, unit: float) -> dict:
    ok = (re <= 2.0) & (te <= ok_m)  # NaN (unplaced) counts as a failure
    bad = ~np.isfinite(re)
    r, t = np.where(bad, np.inf, re), np.where(bad, np.inf, te)
    return dict(re_med=float(np.median(r)), re_max=float(np.max(r)), te_med=float(np.median(t)) * unit,
                te_max=float(np.max(t)) * unit, ok=float(np.mean(ok)), n=len(re))


def run_dataset(d: dict, seeds: list[int], skip_open3d: bool, log, modes=FINE, skip_floor=False) -> list[dict]:
    from bench_real import run_mdgd

    rows = []
    pairs = d["pairs"]
    floor_voxel = 2.0 * d["spacing"]
    if not skip_floor:
        f = gt_icp_floor(d["scans"], d["gt"], pairs, floor_voxel, scales=(2.0, 1.0))
        rows.append(dict(method=f"GT-ICP floor (v={floor_voxel * 1000:.3g} mm)", mode="floor", seed="-",
                         total=float(f["seconds"]), fine=None, **summarise(f["re_deg"], f["te"], d["ok_m"], d["unit"])))
        log(rows[-1])
    for seed in seeds:
        for mode in modes:
            if mode == "joint" and importlib.util.find_spec("mdgd_pyg.fine") is None:  # saves a run that is off's
                msg = "no mdgd_pyg.fine module: the joint stage is not merged yet"
                print(f"{d['name']} seed {seed}: fine='joint' skipped: {msg}", flush=True)
                rows.append(dict(method="mdgd fine=joint", seed=seed, skipped=msg))
                continue
            try:
                if mode == "posegraph":  # the alternative the issue asks to measure, from the synchronised poses
                    from posegraph_fine import posegraph_fine

                    P0, t, res = run_mdgd(d["paths"], None, seed, fine="off")
                    root = int(np.argmin(np.abs(np.nan_to_num(P0, nan=9.0) - np.eye(4)).sum((1, 2))))
                    P, pg_s = posegraph_fine(d["scans"], np.where(np.isfinite(P0), P0, np.eye(4)), res.voxel_size,
                                             root)
                    P[~res.placed] = np.nan
                    t = {**t, "fine": pg_s, "total": t["total"] + pg_s}
                else:
                    P, t, res = run_mdgd(d["paths"], None, seed, fine=mode)
            except Exception as err:  # joint is not merged yet; anything else is a bug worth seeing too
                msg = f"{d['name']} seed {seed}: fine={mode!r} skipped: {type(err).__name__}: {err}"
                print(msg, flush=True)
                if mode != "joint":
                    traceback.print_exc()
                rows.append(dict(method=f"mdgd fine={mode}", seed=seed, skipped=f"{type(err).__name__}: {err}"))
                continue
            if mode == "joint" and "fine" not in t:  # the config accepts "joint" before the stage exists
                msg = "no times['fine']: the joint stage did not run (not merged yet?), the result is fine=off's"
                print(f"{d['name']} seed {seed}: fine='joint' skipped: {msg}", flush=True)
                rows.append(dict(method="mdgd fine=joint", seed=seed, skipped=msg))
                continue
            re, te = pair_errors(P, d["gt"], pairs)
            fine_s = t.get("fine", t.get("refine", 0.0)) if mode != "off" else 0.0
            if mode == "posegraph":
                mode_label = "posegraph (Open3D pose graph of ICP edges, re-associated)"
            else:
                mode_label = f"fine={mode}"
            rows.append(dict(method=f"mdgd {mode_label} (v={res.voxel_size * 1000:.3g} mm)", mode=mode, seed=seed,
                             total=t["total"], fine=fine_s, **summarise(re, te, d["ok_m"], d["unit"])))
            log(rows[-1])
        if not skip_open3d:
            P, t = open3d_multiway(d["paths"], d["o3d_voxel"], seed)
            re, te = pair_errors(P, d["gt"], pairs)
            rows.append(dict(method=f"Open3D multiway (v={d['o3d_voxel'] * 1000:.3g} mm)", mode="open3d", seed=seed,
                             total=t["total"], fine=None, **summarise(re, te, d["ok_m"], d["unit"])))
            log(rows[-1])
    return rows


def table(d: dict, rows: list[dict]) -> list[str]:
    ok = "2°, 1 cm" if d["ok_m"] == 0.01 else "2°, 2 mm"
    gen = f", generated in {d['generate_s']:.1f} s" if d["generate_s"] is not None else ""
    out = [f"### {d['label']}: {len(d['paths'])} scans, {len(d['pairs'])} of {d['n_pairs_all']} pairs scored "
           f"(GT overlap ≥ {MIN_OVERLAP} at {d['overlap_voxel'] * 1000:g} mm), point spacing "
           f"{d['spacing'] * 1000:.2g} mm{gen}", "",
           f"| method | seed | re median ° | re max ° | te median mm | te max mm | ok ({ok}) | total s | fine s "
           "| fine share |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "skipped" in r:
            out.append(f"| {r['method']} | {r['seed']} | skipped: {r['skipped'][:80]} | | | | | | | |")
            continue
        fine = "—" if r["fine"] is None else f"{r['fine']:.1f}"
        share = "—" if r["fine"] is None else f"{r['fine'] / r['total']:.0%}"
        out.append(f"| {r['method']} | {r['seed']} | {r['re_med']:.3f} | {r['re_max']:.2f} | {r['te_med']:.2f} | "
                   f"{r['te_max']:.1f} | {r['ok']:.2f} | {r['total']:.1f} | {fine} | {share} |")
    floor = next((q for q in rows if q.get("mode") == "floor"), None)
    lines = ["", "| mdgd fine | seed | re med / floor | te med / floor | re med / Open3D | te med / Open3D | "
             "ok − Open3D | Open3D s / ours s |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r.get("mode") not in FINE:
            continue
        o3 = next((q for q in rows if q.get("mode") == "open3d" and q["seed"] == r["seed"]), None)

        def ratio(a, b):
            return f"{a / b:.2f}" if b > 0 and np.isfinite(a) and np.isfinite(b) else "—"

        lines.append(f"| {r['mode']} | {r['seed']} | "
                     + (f"{ratio(r['re_med'], floor['re_med'])} | {ratio(r['te_med'], floor['te_med'])} | "
                        if floor else "— | — | ")
                     + (f"{ratio(r['re_med'], o3['re_med'])} | {ratio(r['te_med'], o3['te_med'])} | "
                        f"{r['ok'] - o3['ok']:+.2f} | {ratio(o3['total'], r['total'])} |" if o3 else "— | — | — | — |"))
    return out + lines + [""]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", nargs="+", choices=DATASETS, default=list(DATASETS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="pipeline / RANSAC seeds")
    ap.add_argument("--scene-seed", type=int, default=0, help="seed of the generated scenes")
    ap.add_argument("--n-scans", type=int, default=None, help="scans of the generated scenes (default 36 / 40)")
    ap.add_argument("--fine", nargs="+", choices=FINE, default=list(FINE[:3]),
                    help="mdgd fine modes to run (posegraph: the Open3D alternative from fine=off's poses; slow)")
    ap.add_argument("--skip-open3d", action="store_true")
    ap.add_argument("--skip-floor", action="store_true", help="leave out the GT-ICP floor row")
    ap.add_argument("--out", type=Path, default=None, help="write the tables here (e.g. benchmarks/results/fine.md)")
    args = ap.parse_args(argv)
    if {"kitchen", "bunny"} & set(args.only) and not DATA.is_dir():
        print(f"real data not found at {DATA}: running the generated scenes only", file=sys.stderr)
        args.only = [n for n in args.only if n not in ("kitchen", "bunny")]
    command = "OMP_NUM_THREADS=" + os.environ.get("OMP_NUM_THREADS", "") + " python " + \
        " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv if argv is not None else sys.argv[1:])])
    started = datetime.datetime.now(datetime.timezone.utc)
    loads = [os.getloadavg()]
    sections: list[str] = []

    def log(row: dict) -> None:
        print("  " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()),
              flush=True)

    def write(partial: bool) -> None:
        loads.append(os.getloadavg())
        head = [
            "# Fine registration against the GT-ICP floor (`benchmarks/bench_fine.py`)", "",
            f"Command: `{command}`", "",
            f"Date: {started:%Y-%m-%d %H:%M} UTC to {datetime.datetime.now(datetime.timezone.utc):%H:%M} UTC"
            + (" (partial: the run is still going or was cut)" if partial else "")
            + f". Machine: {platform.node()}, {os.cpu_count()} CPUs, Python {platform.python_version()}; "
            "load average (1, 5, 15 min) at start and after each data set: "
            + "; ".join("/".join(f"{x:.1f}" for x in load) for load in loads) + ".", "",
            "Scored pairs: GT overlap ≥ 0.3 (SGHR overlap at 2.5 cm for rooms, 1.5 mm for objects, radius 3 voxels). "
            "re / te: rotation (°) / translation (mm) error of T_ij = P_i^-1 P_j against the GT; unplaced scans count "
            "as inf. Floor: point-to-plane ICP from the GT at 2x the data's point spacing (levels 2v, v; distance "
            "2 voxels). Fine s: `times['fine']` (joint; the crispness is `times['quality']`, in the total) or "
            "`times['refine']` (pairwise). Targets (issue 11): re and te "
            "median / floor ≤ 1.10, at least as good as Open3D, Open3D s / ours s ≥ 2, fine share ≤ 30 %.", "",
        ]
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text("\n".join(head + sections) + "\n")

    with tempfile.TemporaryDirectory(prefix="bench_fine_") as tmp:
        for name in args.only:
            print(f"== {name}", flush=True)
            d = load_dataset(name, args.scene_seed, Path(tmp), args.n_scans)
            print(f"  {len(d['paths'])} scans, {len(d['pairs'])} scored pairs, spacing {d['spacing']:.4g}"
                  + (f", generated in {d['generate_s']:.1f} s" if d["generate_s"] is not None else ""), flush=True)
            rows = run_dataset(d, args.seeds, args.skip_open3d, log, args.fine, args.skip_floor)
            sections += table(d, rows)
            print("\n".join(table(d, rows)), flush=True)
            write(partial=name != args.only[-1])
            del d
    return 0


if __name__ == "__main__":
    sys.exit(main())
