"""Real rotation averaging: 1DSfM Ellis Island (Wilson & Snavely 2014) with every rotation method of the library.

Data: ``../shared/data/rotavg_1dsfm/liuyuzhenn_L1RotationAveraging/Ellis.mat`` (Chatterjee-Govindu layout, read by
:func:`mdgd_pyg.io.read_cg_mat`; 247 cameras, 20 297 relative rotations, 227 cameras with Bundler GT). Or any scene
in the original 1DSfM files with ``--1dsfm DIR`` (``EGs.txt``, ``cc.txt``, ``gt_bundle.out``).

Each method gets the same :class:`~mdgd_pyg.data.PoseGraph` (identity translations, unit prior weights; the learned
``mdgd`` also needs ``edge_conf`` and gets the constant ``--mdgd-conf`` for every edge, since no point clouds exist).
Errors over the cameras with GT after the robust alignment of Chatterjee & Govindu's evaluation
(``CompareRotationGraph``, componentwise median, ``cg-median``; docs/method.md §11.12) and, for comparison, after
the geodesic-L1 alignment (``l1``). Time: wall seconds of ``synchronize`` (translations included, they are trivial).
``mdgd-rot`` (docs/method.md §22) needs nothing but the rotations. The published Ellis Island rows (RAGO's Table 2,
HARA's supplement and poster) are printed below ours with their sources and the alignment each used.
``--synthetic K`` adds the mean over K held-out synthetic 1DSfM-like graphs (:mod:`mdgd_pyg.sim.view_graph`).

Run:  .venv/bin/python benchmarks/bench_rotavg.py [--methods ...] [--1dsfm DIR] [--synthetic K]
      [--out benchmarks/results/rotavg.md]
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

ROOT = Path(__file__).resolve().parents[1]
ELLIS = ROOT.parent / "shared" / "data" / "rotavg_1dsfm" / "liuyuzhenn_L1RotationAveraging" / "Ellis.mat"
METHODS = ("spectral", "rotavg", "l1-irls", "hara", "hr-irls", "gtsam", "shonan", "lits-rot", "mdgd", "mdgd-rot")
# (method, options, label): variants reported next to the defaults.
VARIANTS = (
    ("shonan", {"huber": False}, "shonan (no Huber, certified levels 3-10)"),
    ("lits-rot", {"iters": 20}, "lits-rot, 20 steps"),
    ("mdgd", {"polish": 20}, "mdgd + 20-round IRLS polish"),
    ("mdgd-rot", {"polish": 20}, "mdgd-rot + 20-round IRLS polish"),
    ("mdgd-rot", {"init": "hara"}, "mdgd-rot from hara"),
    ("mdgd-rot", {"model": "untrained"}, "mdgd-rot with its head at zero (L1/2 IRLS by Gauss-Newton steps)"),
)
# Published 1DSfM Ellis Island rows (mean / median deg), as ../shared/data/rotavg_1dsfm/README.md quotes them:
# (method, mean, median, seconds (None: not given), source, alignment the source used), as printed.
_RAGO = "RAGO (Li et al., CVPR 2022) Table 2"
_RAGO_ALIGN = ("Chatterjee-Govindu median alignment from 4 random anchors (`compare_rot_graph_iter`, the scorer of "
               "RAGO's released test.py) = our cg-median")
PUBLISHED = (
    ("Chatterjee-Govindu (ICCV 2013), in RAGO's table", "2.8", "0.5", None, _RAGO, _RAGO_ALIGN),
    ("Weiszfeld (Hartley et al. 2011), in RAGO's table", "4.4", "1.0", None, _RAGO, _RAGO_ALIGN),
    ("NeuRoRA (Purkait et al., ECCV 2020), in RAGO's table", "2.59", "0.64", None, _RAGO, _RAGO_ALIGN),
    ("MPLS (Shi & Lerman, ICML 2020), in RAGO's table", "2.61", "0.88", None, _RAGO, _RAGO_ALIGN),
    ("MSP (uses image correspondences too), in RAGO's table", "1.88", "0.83", None, _RAGO, _RAGO_ALIGN),
    ("RAGO (learned)", "1.74", "0.46", None, _RAGO, _RAGO_ALIGN),
    ("HARA (Lee & Civera, CVPR 2022)", "2.1", None, "6", "HARA supplement Table 1 (row ELS) and CVPR 2022 poster",
     "L1 alignment (the poster: 'mean error (deg) after L1 alignment')"),
    ("IRLS-L0.5 (Chatterjee & Govindu TPAMI 2018), in HARA's poster", "2.9", None, None, "HARA CVPR 2022 poster",
     "L1 alignment"),
    ("MPLS, in HARA's poster", "2.8", None, None, "HARA CVPR 2022 poster", "L1 alignment"),
)


def published_table() -> list[str]:
    """The published rows as markdown (median '-' where the source gives none)."""
    lines = ["| published method | mean / median (deg) | s | source | alignment |", "|---|---|---|---|---|"]
    for name, mean, med, sec, src, align in PUBLISHED:
        lines.append(f"| {name} | {mean} / {med or '-'} | {sec or ''} | {src} | {align} |")
    return lines


def load(args):
    from mdgd_pyg.io import read_1dsfm, read_cg_mat

    if args.onedsfm is not None:
        return read_1dsfm(args.onedsfm), str(args.onedsfm)
    return read_cg_mat(ELLIS), "1DSfM Ellis Island (Ellis.mat, Chatterjee-Govindu layout)"


def run(graph, method, opts, starved=None):
    from mdgd_pyg.metrics import rotation_errors_aligned
    from mdgd_pyg.sync import synchronize

    if opts.get("model") == "untrained":  # the network's head starts at zero: the gate is 1/2 on every edge
        from mdgd_pyg.nn import RotationSyncNet

        opts = {**opts, "model": RotationSyncNet().eval()}
    t0 = time.perf_counter()
    P = synchronize(graph, method, **opts).numpy()
    dt = time.perf_counter() - t0
    gt = graph.gt_pose.numpy()
    out = {"s": dt}
    for al in ("cg-median", "l1"):
        e = rotation_errors_aligned(P, gt, align=al)
        out[al] = (float(np.nanmean(e)), float(np.nanmedian(e)), int(np.isfinite(e).sum()))
        if al == "cg-median" and starved is not None:
            out["rest"] = float(np.nanmean(e[~starved]))
    return out


def starved_cameras(data, min_good: int = 3) -> np.ndarray:
    """``(n,)`` bool: cameras with GT of which fewer than ``min_good`` measurements are within 5 deg of the GT (their
    error is set by wrong measurements, or a wrong GT, whatever the method)."""
    err = data.measurement_errors_deg()
    ok = np.isfinite(err) & (err < 5)
    cnt = np.bincount(data.ij[ok, 0], minlength=data.n) + np.bincount(data.ij[ok, 1], minlength=data.n)
    return data.has_gt & (cnt < min_good)


def run_synthetic(count: int, methods, seed: int = 200_000) -> list[str]:
    """Mean over ``count`` held-out 1DSfM-like graphs (:mod:`mdgd_pyg.sim.view_graph`, a seed the training of
    ``mdgd-rot`` never drew) of each method's per-graph mean / median camera error (cg-median) and seconds."""
    from mdgd_pyg.sim.neurora import neurora_pose_graph
    from mdgd_pyg.sim.view_graph import sfm_settings, sfm_view_graph

    rng = np.random.default_rng(seed)
    res: dict[str, list] = {m: [] for m in methods}
    sizes = []
    for k in range(count):
        st = sfm_settings(rng, (100, 600), max_edges=60_000)
        g = neurora_pose_graph(sfm_view_graph(rng, **st))
        sizes.append((st["n"], int(g.edge_index.shape[1])))
        for m in methods:
            r = run(g, "mdgd-rot", {"model": "untrained"}) if m == "mdgd-rot-untrained" else run(g, m, {})
            res[m].append((*r["cg-median"][:2], r["s"]))
        print(f"synthetic {k}: n {st['n']} E {sizes[-1][1]} " + ", ".join(
            f"{m} {res[m][-1][0]:.2f}/{res[m][-1][1]:.2f}" for m in methods), flush=True)
    n = np.array(sizes)
    lines = [f"Held-out synthetic 1DSfM-like graphs (`sfm_view_graph`, seed {seed}, {count} graphs: "
             f"{n[:, 0].min()}-{n[:, 0].max()} cameras, {n[:, 1].min()}-{n[:, 1].max()} measurements, 30-40 % "
             "outliers, 2-5 deg noise); per-graph mean / median (cg-median), averaged over graphs:", "",
             "| method | mean / median (deg) | s / graph |", "|---|---|---|"]
    for m in methods:
        a = np.array(res[m]).mean(0)
        lines.append(f"| {m} | {a[0]:.2f} / {a[1]:.2f} | {a[2]:.1f} |")
    return lines


def _commit() -> str:
    try:
        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "?"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    ap.add_argument("--1dsfm", dest="onedsfm", type=Path, default=None)
    ap.add_argument("--mdgd-conf", type=float, nargs=3, default=[0.5, 0.5, 0.5], metavar=("OVERLAP", "ICR", "IPR"))
    ap.add_argument("--no-variants", action="store_true")
    ap.add_argument("--synthetic", type=int, default=0, metavar="K",
                    help="also score --synthetic-methods on K held-out synthetic 1DSfM-like graphs")
    ap.add_argument("--synthetic-methods", nargs="+",
                    default=["l1-irls", "rotavg", "hara", "mdgd-rot", "mdgd-rot-untrained"],
                    help="methods of the synthetic table; mdgd-rot-untrained is mdgd-rot with its head at zero")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.onedsfm is None and not ELLIS.exists():
        print(f"bench_rotavg: {ELLIS} not found (../shared/data absent)", file=sys.stderr)
        return 1
    data, source = load(args)
    E = data.RR.shape[0]
    err = data.measurement_errors_deg()
    graph = data.to_pose_graph(edge_conf=np.tile(np.asarray(args.mdgd_conf), (E, 1)))
    jobs = [(m, {}, m) for m in args.methods]
    if not args.no_variants:
        jobs += [v for v in VARIANTS if v[0] in args.methods]
    rows = []
    starved = starved_cameras(data)
    start = time.perf_counter()
    for m, opts, label in jobs:
        r = run(graph, m, opts, starved)
        rows.append((label, r))
        print(f"{label}: cg-median {r['cg-median'][0]:.2f} / {r['cg-median'][1]:.2f}, l1 {r['l1'][0]:.2f} / "
              f"{r['l1'][1]:.2f}, {r['s']:.1f} s", flush=True)
    head = (f"Made by `python benchmarks/bench_rotavg.py{' ' + ' '.join(argv) if argv else ''}` (commit {_commit()}, "
            f"{platform.machine()}, torch threads {torch.get_num_threads()}, BLAS threads "
            f"{os.environ.get('OMP_NUM_THREADS')}, total {time.perf_counter() - start:.0f} s). {source}: {data.n} "
            f"cameras ({int(data.has_gt.sum())} with GT), {E} relative rotations, measurement error vs GT median "
            f"{np.nanmedian(err):.2f} deg, {np.nanmean(err[np.isfinite(err)] > 5) * 100:.1f} % above 5 deg. "
            f"`mdgd` edge_conf = {args.mdgd_conf} on every edge.")
    ns = int(starved.sum())
    lines = [head, "", f"{ns} cameras with GT have fewer than 3 measurements within 5 deg of it (`starved_cameras`); "
             "their errors are set by wrong measurements (or a wrong GT) whatever the method, and the column 'mean "
             f"without them' leaves these {ns} out (same alignment).", "",
             "| method | mean / median (deg), cg-median alignment | mean without them | mean / median (deg), L1 "
             "alignment | cameras | s |", "|---|---|---|---|---|---|"]
    for label, r in rows:
        a, b = r["cg-median"], r["l1"]
        lines.append(f"| {label} | {a[0]:.2f} / {a[1]:.2f} | {r.get('rest', float('nan')):.2f} | {b[0]:.2f} / "
                     f"{b[1]:.2f} | {a[2]} | {r['s']:.1f} |")
    if args.synthetic:
        lines += [""] + run_synthetic(args.synthetic, args.synthetic_methods)
    if args.onedsfm is None:
        lines += ["", "Published on the same scene (227 cameras with GT); numbers as printed, sources as "
                  "../shared/data/rotavg_1dsfm/README.md gives them:", ""] + published_table()
    table = "\n".join(lines)
    print("\n" + table)
    if args.out is not None:
        args.out.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
