"""Semi-real 3DMatch synchronisation benchmark: real GT poses and overlaps, simulated pairwise measurements.

The 8 test scenes of ``../shared/data/3dmatch_benchmark_gt`` (real absolute GT poses chained from the logs,
real GT overlap matrices, the official 3DMatch / 3DLoMatch pair lists and information matrices). Every pair
of every scene is "registered" once by the measurement model of :mod:`mdgd_pyg.sim.measurements` (seeded),
then three graphs are built from those same measurements (docs/semireal_benchmark.md):

* **Full**: all pairs, both directions.
* **Pruned**: pairs with simulated ``sigma_ij < 0.05 m`` (:func:`mdgd_pyg.sim.simulate_sigma`), both ways.
* **Sparse**: directed top-k (k = 10) per node on the *estimated* overlap (edge_conf column ``overlap``).

Each method runs on each graph; reported per (method, graph): registration recall (mean of per-scene
recalls) on 3DMatch and 3DLoMatch pairs (strict protocol: non-consecutive pairs, tau = 0.2 m), the mean /
median relative rotation (deg) and translation (m) error over the 3DMatch pairs (per-scene mean / median,
then averaged over scenes), and synchronisation time per scene. Add a method with :func:`add_method` (a
callable ``PoseGraph -> (N, 4, 4)`` scan->world poses); classical ones come from ``mdgd_pyg.sync.METHODS``.

**Graphs without confidences** (a g2o / TORO file, docs/method.md §12.5): the ``*-info*`` / ``*-constant`` /
``mdgd-cycle`` / ``mdgd-tree-residual`` / ``mdgd-given-g2o`` methods see each graph as ``mdgd sync`` sees a file: the
relative poses and one information matrix per edge, SE-Sync's ``kappa`` / ``tau`` as edge weights, no
``edge_conf``, no spanning tree, no scale (:func:`as_file_graph`). The information is made from the simulated
registration (:func:`information_matrices`): ``inliers``, ``n_inliers * I_6`` (what ``mdgd register`` writes into
its ``graph.g2o``), or ``sigma``, ``I_6 / sigma^2`` with the Pruned rule's residual ``sigma`` (an ICP-style
covariance). ``mdgd-info`` / ``mdgd-info-sigma``: the learned method with ``confidence="info"``;
``mdgd-constant``: ``confidence="constant"``; ``hr-irls-info`` / ``hr-irls-info-sigma``: HR-IRLS weighted by
``kappa`` as ``mdgd sync --method hr-irls`` does on a file; ``mdgd-given-g2o``: the file graph with the simulated
``edge_conf`` put back (separates the confidences from the initialisation). Two confidences that were considered
and not shipped, for the record: ``mdgd-cycle`` ranks edges by information plus 3-cycle rotation consistency (the
share of the edge's triangles that close within 10 deg), ``mdgd-tree-residual`` by information plus the rotation
residual to the information-ranked spanning-tree initialisation.

Run:  .venv/bin/python benchmarks/bench_sync.py [--methods eig-se3 rotavg hr-irls] [--graphs full sparse]
          [--seed 0] [--scenes 2] [--threads 1] [--out benchmarks/results/sync.md [--prepend TITLE]]

``--prepend TITLE`` keeps an existing ``--out`` file: the report becomes a dated section ``## DATE: TITLE`` under
its first (title) line, above the older sections.

Threads: one torch thread and one BLAS thread by default. ``--threads N`` sets the torch threads (the learned
``mdgd`` gets ``threads=N``); BLAS threads follow ``OMP_NUM_THREADS`` / ``OPENBLAS_NUM_THREADS`` /
``MKL_NUM_THREADS`` from the environment (1 when unset), which must be set before the script starts.
"""

from __future__ import annotations

import os

# BLAS thread pools oversubscribe a small shared CPU: a 180x180 eigh took 40x longer with the default pools.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from mdgd_pyg.data.pose_graph import EDGE_CONF_NAMES, PoseGraph  # noqa: E402
from mdgd_pyg.datasets.threedmatch import list_benchmark_scenes, load_benchmark_scene  # noqa: E402
from mdgd_pyg.graph import attach_tree_init, build_pose_graph, full_pairs, spanning_tree_init  # noqa: E402
from mdgd_pyg.metrics import registration_recall, scene_mean_recall  # noqa: E402
from mdgd_pyg.sim import MeasurementParams, simulate_measurements, simulate_sigma  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "3dmatch_benchmark_gt"
GRAPHS = ("full", "pruned", "sparse")
DEFAULT_METHODS = ("mst", "mst-graph", "eig-se3", "spectral", "l1-irls", "rotavg", "hara", "hr-irls")
# Published 3DMatch RR (%) of the MDGD / SGHR table (YOHO pairwise inputs): (method, graph) -> value.
PUBLISHED_3DMATCH = {
    ("eig-se3", "full"): 23.2, ("eig-se3", "sparse"): 60.4,
    ("rotavg", "full"): 61.8, ("rotavg", "sparse"): 81.7,
    ("hr-irls", "full"): 93.2, ("hr-irls", "sparse"): 96.2,
}

BenchFn = Callable[[PoseGraph], torch.Tensor]
BENCH_METHODS: dict[str, BenchFn] = {}
TORCH_THREADS = 1  # --threads: passed to the learned method as threads=


def add_method(name: str, fn: BenchFn) -> None:
    """Register a benchmark method: ``fn(graph) -> (N, 4, 4)`` scan->world poses (any gauge).

    The graph carries ``rel_pose``, ``edge_conf`` (overlap estimate, ICR, IPR), ``n_inliers``,
    ``prior_weight`` (``overlap_est * n_inliers / 100``), ``sigma``, ``is_outlier`` (for analysis only) and
    the spanning-tree ``init_pose`` / ``node_conf`` / ``tree_parent`` / ``root``.
    """
    BENCH_METHODS[name] = fn


def _sync_api():
    """``(METHODS, synchronize)`` of :mod:`mdgd_pyg.sync` (importing the methods registers them)."""
    try:
        from mdgd_pyg.sync import METHODS, synchronize
    except ImportError:  # package without a re-exporting __init__
        import mdgd_pyg.sync.methods  # noqa: F401
        from mdgd_pyg.sync.api import METHODS, synchronize
    return METHODS, synchronize


def _sync_method(name: str, weighted: bool) -> BenchFn:
    def run(graph: PoseGraph) -> torch.Tensor:
        _, synchronize = _sync_api()
        g = graph.clone()
        if weighted:
            g.edge_weight = graph.prior_weight  # SGHR: w0 = s * #inliers / 100
        return synchronize(g, name, **({"threads": TORCH_THREADS} if name == "mdgd" else {}))

    return run


def _mst(graph: PoseGraph) -> torch.Tensor:
    """The initialiser alone: tree over all registered pairs (the authors' code), already on the graph."""
    return graph.init_pose


def _mst_graph(graph: PoseGraph) -> torch.Tensor:
    """The initialiser with the tree restricted to the graph's own edges (the paper's reading)."""
    return spanning_tree_init(graph).poses


INFO_MODELS = ("inliers", "sigma")


def information_matrices(graph: PoseGraph, model: str = "inliers") -> np.ndarray:
    """``(E, 6, 6)`` information per edge from the simulated registration: ``inliers``: ``n_inliers * I_6``;
    ``sigma``: ``I_6 / sigma^2`` (the Pruned rule's residual, m)."""
    if model == "inliers":
        scale = graph.n_inliers.double().numpy()
    elif model == "sigma":
        scale = 1.0 / np.maximum(graph.sigma.double().numpy(), 1e-6) ** 2
    else:
        raise ValueError(f"information model must be one of {INFO_MODELS}, not {model!r}")
    return scale[:, None, None] * np.eye(6)


def as_file_graph(graph: PoseGraph, model: str = "inliers") -> PoseGraph:
    """``graph`` as ``mdgd sync`` reads a g2o file of it: relative poses, information, SE-Sync weights, nothing else."""
    from mdgd_pyg.sync import se_sync_weights

    info = information_matrices(graph, model)
    kappa, tau = se_sync_weights(info)
    g = PoseGraph.from_measurements(int(graph.num_nodes), graph.edge_index, graph.rel_pose, dtype=torch.float64)
    g.edge_info = torch.from_numpy(info)
    g.edge_weight = torch.from_numpy(kappa)
    g.edge_trans_weight = torch.from_numpy(tau)
    return g


def _file_method(method: str, model: str, **opts) -> BenchFn:
    def run(graph: PoseGraph) -> torch.Tensor:
        _, synchronize = _sync_api()
        kw = {"threads": TORCH_THREADS, **opts} if method == "mdgd" else opts
        return synchronize(as_file_graph(graph, model), method, **kw)

    return run


def _mid_rank(x: np.ndarray) -> np.ndarray:
    from scipy.stats import rankdata

    return (rankdata(x) - 0.5) / max(len(x), 1)


def _triangle_consistency(g: PoseGraph, thr_deg: float = 10.0) -> np.ndarray:
    """Per edge: (consistent 3-cycles + 1/2) / (3-cycles + 1), a cycle consistent if R_ij R_jk R_ki is within
    ``thr_deg`` of the identity (either stored direction of each pair)."""
    from mdgd_pyg.geometry import geodesic_angle

    n, ei, rel = int(g.num_nodes), g.edge_index.numpy(), g.rel_pose.double().numpy()
    M, A = np.zeros((n, n, 3, 3)), np.zeros((n, n), bool)
    for e in range(ei.shape[1]):  # edge s -> t carries T_ts: measurement (i, j) = (t, s)
        i, j = int(ei[1, e]), int(ei[0, e])
        if not A[i, j]:
            M[i, j], M[j, i] = rel[e, :3, :3], rel[e, :3, :3].T
            A[i, j] = A[j, i] = True
    good, total = np.zeros(ei.shape[1]), np.zeros(ei.shape[1])
    for e in range(ei.shape[1]):
        i, j = int(ei[1, e]), int(ei[0, e])
        ks = np.flatnonzero(A[i] & A[j])
        ks = ks[(ks != i) & (ks != j)]
        if len(ks):
            C = M[i, j][None] @ M[j, ks] @ M[ks, i]
            good[e] = (np.degrees(geodesic_angle(C, np.eye(3)[None])) < thr_deg).sum()
            total[e] = len(ks)
    return (good + 0.5) / (total + 1.0)


def _considered(kind: str) -> BenchFn:
    """A confidence that was considered and not shipped (module docstring), on the file graph (``inliers`` model)."""

    def run(graph: PoseGraph) -> torch.Tensor:
        from mdgd_pyg.geometry import geodesic_angle
        from mdgd_pyg.sync.confidence import conf_from_rank, information_score, soft_rank

        _, synchronize = _sync_api()
        g = as_file_graph(graph, "inliers")
        q_info = soft_rank(information_score(g.edge_info.numpy()))
        if kind == "cycle":
            other = _triangle_consistency(g)
        else:  # tree-residual: rotation residual to the tree built from the information-ranked confidences
            g.edge_conf = torch.from_numpy(conf_from_rank(q_info))
            P0 = spanning_tree_init(g).poses.double().numpy()
            ei, R = g.edge_index.numpy(), g.rel_pose.double().numpy()[:, :3, :3]
            R_tree = P0[ei[1], :3, :3].transpose(0, 2, 1) @ P0[ei[0], :3, :3]  # R_ts of the tree
            other = -np.degrees(geodesic_angle(R_tree, R))
        g.edge_conf = torch.from_numpy(conf_from_rank(_mid_rank(_mid_rank(q_info) + _mid_rank(other))))
        return synchronize(g, "mdgd", confidence="given", threads=TORCH_THREADS)

    return run


def _given_on_file_graph(graph: PoseGraph) -> torch.Tensor:
    _, synchronize = _sync_api()
    g = as_file_graph(graph, "inliers")
    g.edge_conf = graph.edge_conf.clone()
    return synchronize(g, "mdgd", confidence="given", threads=TORCH_THREADS)


_LOCAL = {
    "mst": _mst, "mst-graph": _mst_graph,
    "mdgd-info": _file_method("mdgd", "inliers", confidence="info"),
    "mdgd-info-sigma": _file_method("mdgd", "sigma", confidence="info"),
    "mdgd-constant": _file_method("mdgd", "inliers", confidence="constant"),
    "hr-irls-info": _file_method("hr-irls", "inliers"),
    "hr-irls-info-sigma": _file_method("hr-irls", "sigma"),
    "mdgd-given-g2o": _given_on_file_graph,
    "mdgd-cycle": _considered("cycle"),
    "mdgd-tree-residual": _considered("tree-residual"),
}  # fmt: skip


def _method(name: str) -> BenchFn:
    if name in BENCH_METHODS:
        return BENCH_METHODS[name]
    if name in _LOCAL:
        return _LOCAL[name]
    METHODS, _ = _sync_api()
    if name not in METHODS:
        known = sorted(set(METHODS) | set(BENCH_METHODS) | set(_LOCAL))
        raise SystemExit(f"bench_sync: unknown method {name!r}; known: {', '.join(known)}")
    return _sync_method(name, weighted=name == "hr-irls")


# ---------------------------------------------------------------------------------------------------------
@dataclass
class SceneGraphs:
    """The three graphs of one scene over its reached nodes, plus what evaluation needs."""

    name: str
    nodes: np.ndarray  # reached node ids (graph node k = scene node nodes[k])
    num_fragments: int
    graphs: dict[str, PoseGraph]
    scene: object
    stats: dict[str, dict[str, float]] = field(default_factory=dict)


def make_scene_graphs(
    scene_name: str, seed: int, params: MeasurementParams, graphs: Sequence[str] = GRAPHS, k: int = 10,
    root: Path = DATA,
) -> SceneGraphs:
    """Simulate every pair of a scene once and build the requested graphs from the same measurements."""
    sc = load_benchmark_scene(root, scene_name)
    nodes = np.flatnonzero(sc.reached)  # an unreached fragment has no GT pose and is in no evaluated pair
    n = len(nodes)
    gt = torch.from_numpy(sc.gt_poses[nodes])
    overlap = sc.gt_overlap[np.ix_(nodes, nodes)]
    pairs = full_pairs(n)
    # One stream per (seed, scene): adding a scene or a method never changes another scene's draws.
    rng = np.random.default_rng([seed, sum(map(ord, scene_name))])
    sim = simulate_measurements(gt, pairs, overlap, rng, params)
    sigma = simulate_sigma(sim.rel_pose, gt, pairs, overlap, rng, params)
    o_hat = sim.edge_conf[:, EDGE_CONF_NAMES.index("overlap")]
    score = torch.zeros(n, n, dtype=torch.float64)
    score[pairs[0], pairs[1]] = o_hat
    score[pairs[1], pairs[0]] = o_hat
    attrs = {
        "n_inliers": sim.n_inliers,
        "is_outlier": sim.is_outlier,
        "prior_weight": o_hat * sim.n_inliers.double() / 100.0,
        "sigma": sigma,
    }
    full = build_pose_graph(n, pairs, sim.rel_pose, sim.edge_conf, mode="full", pair_attrs=attrs, gt_pose=gt)
    out, stats = {}, {}
    for mode in graphs:
        g = build_pose_graph(
            n, pairs, sim.rel_pose, sim.edge_conf, mode=mode, score=score, k=k, sigma=sigma, pair_attrs=attrs,
            gt_pose=gt,
        )
        # Code-faithful initialiser (docs/method.md §5): tree over all registered pairs, priority o * ICR.
        attach_tree_init(g, spanning_tree_init(g, candidates=full))
        out[mode] = g
        stats[mode] = {
            "edges": float(g.num_edges),
            "outlier_ratio": float(g.is_outlier.double().mean()) if g.num_edges else math.nan,
        }
    return SceneGraphs(scene_name, nodes, sc.num_fragments, out, sc, stats)


@dataclass
class Row:
    """One (method, graph) result, averaged over scenes."""

    method: str
    graph: str
    rr: float
    rr_lo: float
    re_mean: float
    re_median: float
    te_mean: float
    te_median: float
    seconds: float
    edges: float
    outlier_ratio: float
    per_scene_rr: dict[str, float] = field(default_factory=dict)


def _evaluate(poses_sub: torch.Tensor, sg: SceneGraphs):
    P = np.full((sg.num_fragments, 4, 4), np.nan)
    P[sg.nodes] = np.asarray(poses_sub, dtype=np.float64)
    sc = sg.scene
    hi = registration_recall(P, sc.logs["3DMatch"], sc.infos["3DMatch"])
    lo = registration_recall(P, sc.logs["3DLoMatch"], sc.infos["3DLoMatch"])
    return hi, lo


def run_benchmark(
    methods: Sequence[str], graphs: Sequence[str] = GRAPHS, seed: int = 0,
    params: MeasurementParams | None = None, scenes: Sequence[str] | None = None, root: Path = DATA,
    verbose: bool = False,
) -> list[Row]:
    """Run ``methods`` on ``graphs`` of every scene (measurements drawn once per scene from ``seed``)."""
    params = params or MeasurementParams()
    scenes = list(scenes) if scenes is not None else list_benchmark_scenes(root)
    fns = {m: _method(m) for m in methods}
    acc: dict[tuple[str, str], dict[str, list]] = {}
    for s in scenes:
        sg = make_scene_graphs(s, seed, params, graphs, root=root)
        for gname, g in sg.graphs.items():
            for m, fn in fns.items():
                t0 = time.perf_counter()
                poses = fn(g)
                dt = time.perf_counter() - t0
                hi, lo = _evaluate(poses, sg)
                a = acc.setdefault((m, gname), {k: [] for k in ("hi", "lo", "sec", "edges", "out")})
                a["hi"].append((s, hi))
                a["lo"].append((s, lo))
                a["sec"].append(dt)
                a["edges"].append(sg.stats[gname]["edges"])
                a["out"].append(sg.stats[gname]["outlier_ratio"])
                if verbose:
                    print(f"  {s[:28]:28s} {gname:6s} {m:10s} RR {hi.recall:6.3f} RR_lo {lo.recall:6.3f} "
                          f"{dt:6.2f}s", file=sys.stderr, flush=True)
    rows = []
    for (m, gname), a in acc.items():
        his = dict(a["hi"])

        def stat(results, attr, fn):
            vals = [fn(getattr(r, attr)[np.isfinite(getattr(r, attr))]) for r in results]
            return float(np.mean(vals))

        rows.append(Row(
            method=m, graph=gname, rr=scene_mean_recall(his), rr_lo=scene_mean_recall(dict(a["lo"])),
            re_mean=stat(his.values(), "re_deg", np.mean), re_median=stat(his.values(), "re_deg", np.median),
            te_mean=stat(his.values(), "te", np.mean), te_median=stat(his.values(), "te", np.median),
            seconds=float(np.mean(a["sec"])), edges=float(np.mean(a["edges"])),
            outlier_ratio=float(np.mean(a["out"])), per_scene_rr={s: r.recall for s, r in his.items()},
        ))
    order = {m: i for i, m in enumerate(methods)}
    gorder = {g: i for i, g in enumerate(graphs)}
    return sorted(rows, key=lambda r: (order[r.method], gorder[r.graph]))


def format_table(rows: Sequence[Row]) -> str:
    head = ("| method | graph | RR 3DMatch % | published % | RR 3DLoMatch % | RE mean / med (deg) | "
            "TE mean / med (m) | s / scene | edges / scene | outlier % |")
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        pub = PUBLISHED_3DMATCH.get((r.method, r.graph))
        lines.append(
            f"| {r.method} | {r.graph} | {100 * r.rr:.1f} | {'' if pub is None else f'{pub:.1f}'} | "
            f"{100 * r.rr_lo:.1f} | {r.re_mean:.2f} / {r.re_median:.2f} | "
            f"{r.te_mean:.3f} / {r.te_median:.3f} | "
            f"{r.seconds:.3f} | {r.edges:.0f} | {100 * r.outlier_ratio:.1f} |"
        )
    return "\n".join(lines)


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _params(overrides: Sequence[str]) -> MeasurementParams:
    """``MeasurementParams`` with ``NAME=VALUE`` overrides (numbers, true/false)."""
    base = MeasurementParams()
    changes = {}
    for item in overrides:
        name, _, value = item.partition("=")
        if not hasattr(base, name) or not value:
            raise SystemExit(f"bench_sync: --param {item!r}: expected NAME=VALUE with NAME a MeasurementParams field")
        old = getattr(base, name)
        changes[name] = value.lower() in ("1", "true", "yes") if isinstance(old, bool) else type(old)(value)
    return base.replace(**changes)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS))
    ap.add_argument("--graphs", nargs="+", default=list(GRAPHS), choices=GRAPHS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenes", type=int, default=None, help="only the first S scenes (quick runs)")
    ap.add_argument("--out", type=Path, default=None,
                    help="write a markdown report (e.g. benchmarks/results/sync.md)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="override a MeasurementParams field, e.g. --param consistent_outliers=0.6")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads, also given to mdgd (default 1; BLAS threads: see the docstring)")
    ap.add_argument("--prepend", metavar="TITLE", default=None,
                    help="keep the --out file: add this run as a dated section '## DATE: TITLE' above the older ones")
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args(argv)
    global TORCH_THREADS
    TORCH_THREADS = max(1, args.threads)
    if not DATA.is_dir():
        print(f"bench_sync: {DATA} not found (needs ../shared/data/3dmatch_benchmark_gt)", file=sys.stderr)
        return 1
    torch.set_num_threads(TORCH_THREADS)
    scenes = list_benchmark_scenes(DATA)
    if args.scenes:
        scenes = scenes[: args.scenes]
    params = _params(args.param)
    t0 = time.perf_counter()
    rows = run_benchmark(args.methods, args.graphs, args.seed, params, scenes, verbose=args.verbose)
    total = time.perf_counter() - t0
    table = format_table(rows)
    print(table)
    print(f"\n{len(scenes)} scenes, seed {args.seed}, total {total:.0f} s")
    if args.out:
        import shlex

        cmd = "python benchmarks/bench_sync.py " + shlex.join(sys.argv[1:] if argv is None else argv)
        title = "# Semi-real 3DMatch synchronisation benchmark\n\n"
        body = (
            f"Made by `{cmd}` (commit {_git_commit()}, {platform.processor() or platform.machine()}, "
            f"torch threads {torch.get_num_threads()}, BLAS threads {os.environ.get('OMP_NUM_THREADS')}, "
            f"total {total:.0f} s). Real GT poses / overlaps / pair lists of the 3DMatch test scenes, "
            "simulated pairwise measurements (model and fit: docs/semireal_benchmark.md). RR: mean of "
            "per-scene recalls, strict protocol (non-consecutive pairs, tau = 0.2 m, first-record quirk off). "
            "RE/TE: relative errors over the 3DMatch pairs, per-scene mean / median averaged over scenes. "
            "Published: the MDGD/SGHR table (YOHO inputs), 3DMatch only. Edges and outlier % are per "
            "scene, directed.\n\n"
            f"Seed {args.seed}; scenes: {', '.join(scenes)}.\n\n"
            f"{table}\n\n"
            f"Measurement parameters: `{params.as_dict()}`\n"
        )
        text = title + body
        if args.prepend is not None:
            old = args.out.read_text() if args.out.exists() else title
            head, _, rest = old.partition("\n")
            section = f"## {time.strftime('%Y-%m-%d')}: {args.prepend}\n\n{body}"
            text = f"{head}\n\n{section}\n{rest.lstrip(chr(10))}"
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
