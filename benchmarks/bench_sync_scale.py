"""Synchronisation at scale: N = 1000 / 2000 / 5000 nodes, k = 10 nearest partners, 20 % outlier measurements.

Scene: N scan poses in a box of side ``2 N^(1/3)`` m (about 8 scans per m^3 ... the density of a scanned building),
yaw uniform, pitch / roll within 10 deg (indoor scanning); each scan is paired with its k = 10 nearest scans (the
Sparse top-k rule with the GT distance as the overlap proxy), each unordered pair measured once. Inliers: rotation
noise 2 deg (random axis), translation noise 3 cm; 20 % of the measurements are outliers (uniform random rotation,
translation off by up to 1 m per axis). ``edge_conf`` (for ``mdgd``) is ``[0.5, 0.5, 0.5]`` for every edge.

Each (method, N) runs in its own subprocess (``--timeout`` s, default 600; a method that times out is not run at
the larger N): wall and CPU time of ``synchronize`` (CPU time, of all the process's threads, stays right on a loaded
machine) and the subprocess's peak resident memory (``ru_maxrss``, which includes the ~0.4 GB of the imported
libraries and the graph; the baseline row ``none`` is that floor). Accuracy: rotation / translation errors after
the least-squares gauge (:func:`mdgd_pyg.metrics.absolute_errors`), median over nodes, and the share of nodes
within 5 deg and 0.2 m.

Dense paths: ``spectral`` / ``hr-irls`` / ``eig-se3`` use a dense eigensolver up to ``DENSE_MAX`` = 300 nodes and
scipy's sparse shift-invert Lanczos (``eigsh`` / ``eigs``) above, so every N here runs the sparse path.

Run:  .venv/bin/python benchmarks/bench_sync_scale.py [--sizes 1000 2000 5000] [--methods ...] [--out FILE]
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

METHODS = ("none", "spectral", "l1-irls", "rotavg", "hr-irls", "hara", "gtsam", "lits", "lits-rot", "mdgd")


def make_graph(n: int, k: int = 10, outliers: float = 0.2, seed: int = 0):
    import torch
    from scipy.spatial import cKDTree

    from mdgd_pyg.data import PoseGraph
    from mdgd_pyg.geometry import so3_exp

    rng = np.random.default_rng(seed)
    side = 2.0 * n ** (1 / 3)
    P = np.tile(np.eye(4), (n, 1, 1))
    yaw = rng.uniform(-np.pi, np.pi, n)
    tilt = rng.uniform(-1, 1, (n, 2)) * np.radians(10)
    P[:, :3, :3] = np.asarray(so3_exp(np.stack((np.zeros(n), np.zeros(n), yaw), 1))) @ np.asarray(
        so3_exp(np.concatenate((tilt, np.zeros((n, 1))), 1)))
    P[:, :3, 3] = rng.uniform(0, side, (n, 3))
    _, nb = cKDTree(P[:, :3, 3]).query(P[:, :3, 3], k + 1)
    pairs = {(min(a, b), max(a, b)) for a in range(n) for b in nb[a, 1:]}
    s, t = np.array(sorted(pairs)).T
    rel = np.linalg.inv(P[t]) @ P[s]
    E = s.size
    noise = np.asarray(so3_exp(rng.normal(size=(E, 3)) * np.radians(2.0) / np.sqrt(3)))
    rel[:, :3, :3] = noise @ rel[:, :3, :3]
    rel[:, :3, 3] += rng.normal(size=(E, 3)) * 0.03 / np.sqrt(3)
    bad = rng.uniform(size=E) < outliers
    q = rng.normal(size=(int(bad.sum()), 4))
    from mdgd_pyg.geometry import quaternion_to_matrix

    rel[bad, :3, :3] = np.asarray(quaternion_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True)))
    rel[bad, :3, 3] += rng.uniform(-1, 1, (int(bad.sum()), 3))
    g = PoseGraph.from_measurements(n, np.stack((s, t)), rel, edge_conf=np.full((E, 3), 0.5), dtype=torch.float64)
    return g, P


def child(method: str, n: int) -> dict:
    import resource

    from mdgd_pyg.metrics import absolute_errors
    from mdgd_pyg.sync import synchronize

    g, P = make_graph(n)
    out = {"edges": int(g.edge_index.shape[1])}
    if method != "none":
        t0, c0 = time.perf_counter(), time.process_time()
        Pe = synchronize(g, method).numpy()
        out["s"], out["cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
        r, tr = absolute_errors(Pe, P, align="lsq")
        out.update(rot_med=float(np.nanmedian(r)), trans_med=float(np.nanmedian(tr)),
                   ok=float(np.mean((r < 5) & (tr < 0.2))))
    out["peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 2000, 5000])
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    ap.add_argument("--timeout", type=int, default=600)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--child", nargs=2, metavar=("METHOD", "N"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child[0], int(args.child[1]))))
        return 0
    lines = ["| method | N | edges | s | CPU s | peak RSS MB | rot err median (deg) | trans err median (m) | "
             "nodes within 5 deg / 0.2 m |", "|---|---|---|---|---|---|---|---|---|"]
    timed_out: dict[str, int] = {}
    for n in sorted(args.sizes):
        for m in args.methods:
            if m in timed_out:  # a larger graph cannot finish where a smaller one did not
                lines.append(f"| {m} | {n} | | not run: > {args.timeout} s at N = {timed_out[m]} | | | | | |")
                print(lines[-1], flush=True)
                continue
            try:
                p = subprocess.run([sys.executable, __file__, "--child", m, str(n)], capture_output=True, text=True,
                                   timeout=args.timeout, env=os.environ.copy())
                r = json.loads(p.stdout.strip().splitlines()[-1]) if p.returncode == 0 else None
                err = None if r else (p.stderr.strip().splitlines() or ["?"])[-1][:80]
            except subprocess.TimeoutExpired:
                r, err = None, f"> {args.timeout} s"
                timed_out[m] = n
            if r is None:
                lines.append(f"| {m} | {n} | | not finished: {err} | | | | | |")
            elif m == "none":
                lines.append(f"| none (graph only) | {n} | {r['edges']} | | | {r['peak_mb']:.0f} | | | |")
            else:
                lines.append(f"| {m} | {n} | {r['edges']} | {r['s']:.1f} | {r['cpu_s']:.1f} | {r['peak_mb']:.0f} | "
                             f"{r['rot_med']:.2f} | "
                             f"{r['trans_med']:.3f} | {r['ok']:.3f} |")
            print(lines[-1], flush=True)
    table = "\n".join(lines)
    print("\n" + table)
    if args.out is not None:
        args.out.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
