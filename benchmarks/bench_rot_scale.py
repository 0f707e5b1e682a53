"""Camera rotation averaging at Trafalgar's size: 5 000 cameras, about 5 % edge density (1DSfM's Trafalgar has 5 058
cameras at 4.6 %), time and peak memory of each rotation method.

Graph: :func:`mdgd_pyg.sim.view_graph.sfm_view_graph` (seed 0; 35 % outliers, 3 deg inlier noise, cameras on a full
circle of headings), as a :class:`~mdgd_pyg.data.PoseGraph` with identity translations. Each (method, N) runs in its
own subprocess (``--timeout`` s): wall and CPU seconds of ``synchronize`` and the subprocess's peak resident memory
(``ru_maxrss``; the row ``none`` is the floor of the imported libraries and the graph). Accuracy: per-camera error
after the L1 alignment (:func:`mdgd_pyg.metrics.rotation_errors_aligned`), mean / median.

Run:  .venv/bin/python benchmarks/bench_rot_scale.py [--sizes 5000] [--density 0.05] [--methods ...] [--out FILE]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

METHODS = ("none", "l1-irls", "rotavg", "hara", "mdgd-rot")


def make_graph(n: int, density: float, seed: int = 0):
    from mdgd_pyg.sim.neurora import neurora_pose_graph
    from mdgd_pyg.sim.view_graph import sfm_view_graph

    g = sfm_view_graph(np.random.default_rng(seed), n, density, outlier=0.35, sigma_deg=3.0, arc_deg=360.0)
    return neurora_pose_graph(g)


def child(method: str, n: int, density: float) -> dict:
    import resource

    from mdgd_pyg.metrics import rotation_errors_aligned
    from mdgd_pyg.sync import synchronize

    g = make_graph(n, density)
    out = {"edges": int(g.edge_index.shape[1])}
    if method != "none":
        t0, c0 = time.perf_counter(), time.process_time()
        P = synchronize(g, method).numpy()
        out["s"], out["cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
        e = rotation_errors_aligned(P, g.gt_pose.numpy(), align="l1")
        out.update(mean=float(np.nanmean(e)), median=float(np.nanmedian(e)))
    out["peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[5000])
    ap.add_argument("--density", type=float, default=0.05)
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    ap.add_argument("--timeout", type=int, default=900)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--child", nargs=3, metavar=("METHOD", "N", "DENSITY"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child[0], int(args.child[1]), float(args.child[2]))))
        return 0
    lines = ["| method | cameras | measurements | s | CPU s | peak RSS MB | mean / median error (deg) |",
             "|---|---|---|---|---|---|---|"]
    for n in args.sizes:
        for m in args.methods:
            try:
                p = subprocess.run([sys.executable, __file__, "--child", m, str(n), str(args.density)],
                                   capture_output=True, text=True, timeout=args.timeout, env=os.environ.copy())
                r = json.loads(p.stdout.strip().splitlines()[-1]) if p.returncode == 0 else None
                err = None if r else (p.stderr.strip().splitlines() or ["?"])[-1][:80]
            except subprocess.TimeoutExpired:
                r, err = None, f"> {args.timeout} s"
            if r is None:
                lines.append(f"| {m} | {n} | | not finished: {err} | | | |")
            elif m == "none":
                lines.append(f"| none (graph only) | {n} | {r['edges']} | | | {r['peak_mb']:.0f} | |")
            else:
                lines.append(f"| {m} | {n} | {r['edges']} | {r['s']:.1f} | {r['cpu_s']:.1f} | {r['peak_mb']:.0f} | "
                             f"{r['mean']:.2f} / {r['median']:.2f} |")
            print(lines[-1], flush=True)
    table = "\n".join(lines)
    print("\n" + table)
    if args.out is not None:
        args.out.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
