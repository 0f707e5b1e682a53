"""Classical synchronisers on the SE-Sync pose-graph benchmark: SE-Sync cost F vs the published optimum f*.

For each graph (sphere2500, torus3D, parking-garage, cubicle from ``../shared/data/pose_graphs_se_sync``) every
method of :mod:`mdgd_pyg.sync` runs on the same PoseGraph, weighted by the edges' information: the rotation weight
(and the prior of the robust methods) is SE-Sync's ``kappa = 3 / (2 tr(I_RR^-1))``, the translation weight
``tau = 3 / tr(I_tt^-1)``, so ``spectral`` minimises the chordal relaxation of F's rotation term and the LS
translation step minimises F's translation term given the rotations. ``eig-se3`` uses ``kappa`` for the whole 4x4
block (``weighted=True``). GTSAM runs plain (Gaussian) Levenberg-Marquardt on Pose3 between-factors, with
SE-Sync's isotropic weights (its cost then matches F to first order) and with the full information matrices,
each from the ``spectral`` solution and from the file's vertices. sphere2500 is also compared
with its noise-free ground truth (``../shared/data/pose_graphs_gtsam/sphere2500_groundtruth.txt``): absolute
trajectory error after a rigid alignment of the positions, and mean rotation error after that alignment.

BLAS/OpenMP run single-threaded (set below, before NumPy loads): on a shared 2-core machine thread oversubscription
makes small dense eigensolves 30x slower and the timings meaningless.

    python benchmarks/bench_pgo.py [--graphs sphere2500,torus3D] [--methods spectral,hr-irls] [--out FILE.md]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from mdgd_pyg.geometry import geodesic_angle, weighted_procrustes  # noqa: E402
from mdgd_pyg.io.g2o import read_g2o, read_toro, se_sync_cost  # noqa: E402
from mdgd_pyg.sync import se_sync_weights, synchronize_components  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
GRAPHS = ("sphere2500", "torus3D", "parking-garage", "cubicle")
# Published optimal costs (SE-Sync, Rosen et al., IJRR 2019), as listed in ../shared/data/README.md.
F_STAR = {"sphere2500": 1.687e3, "torus3D": 2.423e4, "parking-garage": 1.263e0, "cubicle": 7.171e2}
# (row label, method, options, GTSAM noise: "iso" = SE-Sync's isotropic kappa/tau, "full" = the file's matrices)
METHOD_ROWS = (
    ("spectral", "spectral", {}, None),
    ("eig-se3 (weighted)", "eig-se3", {"weighted": True}, None),
    ("rotavg (L1RA + IRLS L1/2)", "rotavg", {}, None),
    ("l1-irls", "l1-irls", {}, None),
    ("hara", "hara", {}, None),
    ("hr-irls (K=50)", "hr-irls", {}, None),
    ("gtsam LM, iso noise, from spectral", "gtsam", {"loss": "none", "init": "spectral"}, "iso"),
    ("gtsam LM, iso noise, from file vertices", "gtsam", {"loss": "none", "init": "graph"}, "iso"),
    ("gtsam LM, full info, from spectral", "gtsam", {"loss": "none", "init": "spectral"}, "full"),
    ("gtsam LM, full info, from file vertices", "gtsam", {"loss": "none", "init": "graph"}, "full"),
    # The learned synchroniser: the files have no [overlap, ICR, IPR] (docs/method.md §12.5).
    ("mdgd, confidence=info", "mdgd", {"confidence": "info"}, "full"),
    ("mdgd, confidence=constant", "mdgd", {"confidence": "constant"}, None),
)


NOTES = """\
Weighting: rotation weight (and robust prior) = SE-Sync kappa, translation weight = tau, from each edge's
information; `eig-se3` uses kappa for the whole 4x4 block. The rotation-only methods solve rotations first and
translations by weighted LS given them, so they cannot reach f* (which couples both); the gap is the price of
decoupling. The robust methods' defaults (HR-IRLS reweighting in degrees, IRLS L1/2, HARA, translation weight
`min(1, (5 deg / e)^4)`) are tuned for registration graphs with gross outliers, not for these outlier-free graphs
with several degrees of rotation noise, which is why they land above plain `spectral`. GTSAM: plain
Levenberg-Marquardt (at most 100 iterations) on Pose3 between-factors, either with the isotropic noise that makes
its cost match F to first order (information diag(2 tau, 4 kappa): geodesic instead of chordal rotation term) or
with the file's full information matrices (permuted to GTSAM's rotation-first order, not rescaled), which is a
different objective than F (anisotropic: on cubicle its optimum has a much larger F). `mdgd`: the shipped learned
synchroniser (trained on small indoor registration graphs, not on SLAM trajectories) with its per-edge
confidences derived from the information matrices (`info`) or the same for every edge (`constant`); most of these
files give every edge the same information, so the two differ only by the spanning-tree initialisation's
tie-break. sphere2500 ground truth:
exact synchronisation of the noise-free TORO graph; ATE = RMS position error after a rigid alignment of the
positions, rotation error = mean angle after that alignment.
"""


def load(name: str):
    gf = read_g2o(DATA / "pose_graphs_se_sync" / f"{name}.g2o")
    G = gf.to_pose_graph()
    _, _, _, info = gf.edge_arrays()
    kappa, tau = se_sync_weights(info)
    G.edge_weight = torch.from_numpy(kappa)
    G.edge_trans_weight = torch.from_numpy(tau)
    # GTSAM's error 0.5 e^T I e with e = (t, theta) matches F's terms tau |dt|^2 and kappa |dR|_F^2 ~ 2 kappa theta^2
    # for I = diag(2 tau I_3, 4 kappa I_3) (g2o order: translation first).
    iso = np.zeros_like(info)
    iso[:, [0, 1, 2], [0, 1, 2]] = 2.0 * tau[:, None]
    iso[:, [3, 4, 5], [3, 4, 5]] = 4.0 * kappa[:, None]
    return gf, G, {"full": torch.from_numpy(info), "iso": torch.from_numpy(iso)}


def ground_truth_sphere() -> np.ndarray | None:
    path = DATA / "pose_graphs_gtsam" / "sphere2500_groundtruth.txt"
    if not path.exists():
        return None
    # The ground-truth file holds noise-free edges only: their exact synchronisation is the trajectory.
    res = synchronize_components(read_toro(path).to_pose_graph(), "spectral")
    return res.poses.numpy()


def gt_errors(P: np.ndarray, P_gt: np.ndarray) -> tuple[float, float]:
    """ATE (m, RMS after a rigid alignment of the positions) and mean rotation error (deg) after it."""
    A = weighted_procrustes(P[:, :3, 3], P_gt[:, :3, 3])
    Pa = A[None] @ P
    ate = float(np.sqrt(((Pa[:, :3, 3] - P_gt[:, :3, 3]) ** 2).sum(1).mean()))
    rot = float(np.degrees(geodesic_angle(Pa[:, :3, :3], P_gt[:, :3, :3])).mean())
    return ate, rot


def run(graphs, methods_filter) -> list[dict]:
    rows = []
    for name in graphs:
        path = DATA / "pose_graphs_se_sync" / f"{name}.g2o"
        if not path.exists():
            print(f"skip {name}: {path} not found", file=sys.stderr)
            continue
        gf, G, infos = load(name)
        ids = gf.node_ids
        P_gt = ground_truth_sphere() if name == "sphere2500" else None
        f_file = se_sync_cost(gf) if gf.poses else float("nan")
        print(f"# {name}: {G.num_nodes} poses, {G.num_edges} edges, f* = {F_STAR[name]:.4g}, "
              f"F(file vertices) = {f_file:.4g}", flush=True)
        for label, method, opts, noise in METHOD_ROWS:
            if methods_filter and method not in methods_filter:
                continue
            if opts.get("init") == "graph" and not gf.poses:
                continue
            if noise is not None:
                G.edge_info = infos[noise]
            t0 = time.perf_counter()
            try:
                res = synchronize_components(G, method, **opts)
            except Exception as err:  # a failing baseline is a result, not a crash of the benchmark
                print(f"  {label}: failed: {err}", flush=True)
                rows.append({"graph": name, "method": label, "error": str(err)})
                continue
            sec = time.perf_counter() - t0
            P = res.poses.numpy()
            F = se_sync_cost(gf, {v: P[k] for k, v in enumerate(ids)})
            row = {"graph": name, "method": label, "F": F, "ratio": F / F_STAR[name], "seconds": sec}
            if P_gt is not None:
                row["ate"], row["rot"] = gt_errors(P, P_gt)
            rows.append(row)
            gt = f"  ATE {row['ate']:.3f} m  rot {row['rot']:.3f} deg" if "ate" in row else ""
            print(f"  {label:40s} F = {F:11.5g}  F/f* = {F / F_STAR[name]:9.4g}  {sec:7.2f} s{gt}", flush=True)
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| graph | method | F | F / f* | time (s) | ATE vs GT (m) | rot. err vs GT (deg) |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['graph']} | {r['method']} | failed: {r['error'][:60]} | | | | |")
            continue
        ate = f"{r['ate']:.3f}" if "ate" in r else ""
        rot = f"{r['rot']:.3f}" if "rot" in r else ""
        ratio = f"{r['ratio']:.4f}" if r["ratio"] < 100 else f"{r['ratio']:.3g}"
        lines.append(f"| {r['graph']} | {r['method']} | {r['F']:.5g} | {ratio} | {r['seconds']:.2f} | {ate} | {rot} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--graphs", default=",".join(GRAPHS))
    ap.add_argument("--methods", default="", help="comma-separated method names (default: all)")
    ap.add_argument("--out", default="", help="write the markdown table here")
    args = ap.parse_args(argv)
    if not (DATA / "pose_graphs_se_sync").exists():
        print(f"no data at {DATA / 'pose_graphs_se_sync'}", file=sys.stderr)
        return 1
    t0 = time.perf_counter()
    rows = run([g for g in args.graphs.split(",") if g], {m for m in args.methods.split(",") if m})
    md = table(rows)
    print()
    print(md)
    total = time.perf_counter() - t0
    print(f"\ntotal {total:.1f} s")
    if args.out:
        cmd = "python benchmarks/bench_pgo.py " + " ".join(argv if argv is not None else sys.argv[1:])
        Path(args.out).write_text(
            "# SE-Sync pose-graph benchmark: classical synchronisers\n\n"
            f"Made by `{cmd.strip()}` (total {total:.0f} s, single-threaded BLAS, "
            f"{os.cpu_count()} CPU cores, shared). f* from ../shared/data/README.md (SE-Sync, IJRR 2019).\n\n"
            f"{md}\n\n{NOTES}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
