"""The learned pipeline (OverlapNet + MotionSyncNet, method ``mdgd``) against every baseline, same inputs, one run.

Sections (``--sections``, comma separated; default all):

* ``synth``: held-out synthetic rooms and objects (seeds from :data:`HELD_OUT_SEED`, disjoint from the training
  and validation seeds of :mod:`mdgd_pyg.train.recipe`, checked), every pair registered once by the library's
  front end (:mod:`mdgd_pyg.train.cache`, the recipe's settings). Full (all registered pairs), Pruned (pairs whose
  registered clouds agree: median NN residual < 2 voxels, the pipeline's rule) and Sparse (directed top-k of the
  overlap score, k = 10) graphs; RR = share of pairs with GT overlap >= 0.3 within 15 deg and 8 voxels (the
  recipe's validation metric), re / te over all pairs (te in voxels), per-scene means averaged over scenes.
  Scans outside the graph's largest component count as failures.
* ``semireal``: :mod:`benchmarks.bench_sync`'s harness (8 real 3DMatch scenes, simulated measurements whose
  ``edge_conf`` = [overlap estimate, ICR, IPR] comes from the same measurement model), laid out like the MDGD
  paper's Table I.
* ``real``: kitchen fragments 0-5 and the Stanford bunny through :func:`mdgd_pyg.pipeline.register_scans`:
  learned overlap + ``mdgd`` vs learned overlap + ``hr-irls`` vs the training-free ``count`` overlap + ``hr-irls``
  (and Open3D's multiway recipe unless ``--quick``/``--skip-open3d``), metrics of ``bench_real``.
* ``overlap``: top-k recall against GT overlap (kitchen ``gt_overlap.log``, bunny from the GT poses, synthetic
  held-out) of the OverlapNet and of the training-free rankings ``|C|/min|F|`` and ``count``.
* ``ablation``: without IPR / without ICR (those ``edge_conf`` columns zeroed), without the translation
  refinement, and ``hr-irls`` in place of the network, on the semi-real and synthetic graphs.
* ``time``: seconds per pipeline stage for ours and for the ``hr-irls`` pipeline on the same scans.

Run:  .venv/bin/python benchmarks/bench_learned.py [--sections synth,semireal,real,overlap,ablation,time]
          [--quick] [--weights DIR] [--out benchmarks/results/learned.md]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_real  # noqa: E402
import bench_sync  # noqa: E402

from mdgd_pyg.data.pose_graph import PoseGraph  # noqa: E402
from mdgd_pyg.sync.api import register_method  # noqa: E402
from mdgd_pyg.sync.learned import learned_synchronize, set_default_sync_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
SECTIONS = ("synth", "semireal", "real", "overlap", "ablation", "time", "inputs")
CLASSICAL = ("hr-irls", "rotavg", "eig-se3", "l1-irls", "hara", "gtsam")
PEERS = ("lits", "lits-rot")  # the learned peer with its authors' weights (docs/method.md §11.9)
ABLATIONS = {"mdgd w/o IPR": {"drop_conf": ("ipr",)}, "mdgd w/o ICR": {"drop_conf": ("icr",)},
             "mdgd w/o refinement": {"refine": False},
             "mdgd w/o rotation refinement": {"rot_refine_iters": 0},
             # Not in the paper: the network's poses and edge weights polished by 20 rounds of classical IRLS.
             "mdgd + IRLS polish": {"polish": 20}}
VARIANTS: dict[str, dict] = {}  # extra rows of the main tables (none today)
HELD_OUT_SEED = 200_000
GRAPHS = ("full", "pruned", "sparse")
K = 10
MARK = "<!-- analysis: everything below this line is kept when the file is regenerated -->"


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------------------------
# Models
# ---------------------------------------------------------------------------------------------------------------
class Models:
    """The OverlapNet and MotionSyncNet under test (``--weights``; default the shipped ones)."""

    def __init__(self, directory: Path | None):
        from mdgd_pyg.weights import WEIGHTS_DIR, load_pretrained, set_default_overlap_net

        self.dir = Path(directory) if directory is not None else WEIGHTS_DIR
        self.overlap, self.sync = load_pretrained(self.dir)
        set_default_sync_model(self.sync)  # what register_scans(sync="mdgd") uses
        set_default_overlap_net(self.overlap)  # and its edge_conf overlap estimate
        self.sha = {p: hashlib.sha256((self.dir / p).read_bytes()).hexdigest()[:12] for p in ("overlap.pt", "sync.pt")}
        prov = self.dir / "provenance.json"
        self.provenance = json.loads(prov.read_text()) if prov.exists() else {}

    def describe(self) -> str:
        p = self.provenance
        rec = p.get("recipe", {})
        return (f"weights `{self.dir.relative_to(ROOT) if self.dir.is_relative_to(ROOT) else self.dir}` "
                f"(overlap.pt {self.sha['overlap.pt']}, sync.pt {self.sha['sync.pt']}; recipe "
                f"{rec.get('name', '?')}, trained {p.get('date', '?')})")

    def overlap_score(self, stats: dict) -> np.ndarray:
        from mdgd_pyg.weights import predict_overlap

        return predict_overlap(stats, self.overlap)

    def sync_fn(self, **opts):
        return lambda g: learned_synchronize(g, self.sync, **opts)


# ---------------------------------------------------------------------------------------------------------------
# Synthetic held-out scenes
# ---------------------------------------------------------------------------------------------------------------
def held_out_specs(rooms: int, objects: int, models: Models):
    """Held-out scene specs; raises when a seed could be a training or validation seed."""
    from mdgd_pyg.train.cache import SceneSpec
    from mdgd_pyg.train.recipe import Recipe

    specs = ([SceneSpec("room", HELD_OUT_SEED + s) for s in range(rooms)]
             + [SceneSpec("object", HELD_OUT_SEED + s) for s in range(objects)])
    r = models.provenance.get("recipe") or Recipe.full().as_dict()
    train_max = max(r["train_rooms"], r["train_objects"])
    val = range(r["val_seed"], r["val_seed"] + max(r["val_rooms"], r["val_objects"]))
    used = set(models.provenance.get("train_scenes", [])) | set(models.provenance.get("val_scenes", []))
    for s in specs:
        if s.seed < train_max or s.seed in val or any(u.startswith(f"synth_{s.kind}_{s.seed}") for u in used):
            raise SystemExit(f"bench_learned: held-out scene {s.name} overlaps the training/validation seeds")
    return specs


def load_held_out(specs, cache_dir: Path, models: Models):
    """Caches of the held-out scenes (built when missing) with the front-end settings the weights were trained with
    (their provenance; default the full recipe's)."""
    from mdgd_pyg.config import PipelineConfig
    from mdgd_pyg.train.cache import cache_scenes, load_caches
    from mdgd_pyg.train.recipe import Recipe

    fe = models.provenance.get("recipe", {}).get("frontend")
    # Weights trained before the cache ran the pipeline's stages name no "icp": their caches had none.
    config = PipelineConfig(**{"icp": False, **fe, "progress": False}) if fe else Recipe.full().frontend
    t0 = time.perf_counter()
    caches = load_caches(cache_scenes(specs, cache_dir, config, workers=1, progress=False))
    log(f"synth: {len(caches)} held-out caches ready in {time.perf_counter() - t0:.0f} s")
    return caches


def pair_residuals(cache, out_dir: Path) -> np.ndarray:
    """``(N, N)`` median NN residual (scan units) of every registered pair under its estimated ``T_ij`` (the
    pipeline's Pruned rule); regenerates the scene's scans, cached as ``.npy`` next to the scene cache."""
    from mdgd_pyg.config import PipelineConfig
    from mdgd_pyg.graph.construction import median_nn_distance
    from mdgd_pyg.synth import generate_scene, voxel_downsample

    path = out_dir / f"{cache.name}_residual.npy"
    if path.exists():
        return np.load(path)
    kind, seed = cache.kind, int(cache.name.split("_")[2])
    scene = generate_scene(kind, seed)
    pts = [voxel_downsample(s, cache.voxel_size) for s in scene.scans]
    n = cache.n
    max_dist = PipelineConfig().prune_range_voxels * cache.voxel_size
    res = np.full((n, n), np.inf)
    for i in range(n):
        for j in range(i + 1, n):
            if cache.ok[i, j]:
                res[i, j] = res[j, i] = median_nn_distance(pts[j], pts[i], cache.rel_pose[i, j], max_dist=max_dist)
    out_dir.mkdir(parents=True, exist_ok=True)
    np.save(path, res)
    return res


def synth_graph(cache, score: np.ndarray, mode: str, residual: np.ndarray | None = None) -> PoseGraph:
    """A pose graph of a scene cache by the pipeline's graph builder (every scan kept; the benchmark scores scans
    outside the largest component as failures). The SGHR prior travels as ``prior_weight``, which only hr-irls
    reads (:func:`bench_sync._method`): the other methods get unit weights."""
    from mdgd_pyg.train.augment import graph_from_cache

    edges = {"sparse": "topk", "full": "all", "pruned": "pruned"}[mode]
    g = graph_from_cache(cache, score, K, edges=edges, residual=residual, min_nodes=0, largest_component=False)
    g.prior_weight = g.edge_weight
    del g.edge_weight
    return g


def _largest_component_mask(g: PoseGraph) -> np.ndarray:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = g.num_nodes
    ei = g.edge_index.numpy()
    _, lab = connected_components(coo_matrix((np.ones(ei.shape[1]), (ei[0], ei[1])), shape=(n, n)), directed=False)
    return lab == np.bincount(lab).argmax()


def synth_metrics(P: np.ndarray, cache, g: PoseGraph) -> dict[str, float]:
    from mdgd_pyg.metrics import relative_errors
    from mdgd_pyg.train.recipe import RR_MIN_OVERLAP, RR_ROT_DEG, RR_TRANS_VOXELS

    P = np.array(P, dtype=np.float64)
    P[~_largest_component_mask(g)] = np.nan
    re, te = relative_errors(P, cache.gt_pose)
    te = te / cache.voxel_size
    iu = np.triu_indices(cache.n, 1)
    sel = cache.gt_overlap[iu] >= RR_MIN_OVERLAP
    ok = np.nan_to_num(re, nan=1e9) <= RR_ROT_DEG
    ok &= np.nan_to_num(te, nan=1e9) <= RR_TRANS_VOXELS
    return {"rr": float(ok[sel].mean()) if sel.any() else np.nan, "re_mean": float(np.nanmean(re)),
            "re_median": float(np.nanmedian(re)), "te_mean": float(np.nanmean(te)),
            "te_median": float(np.nanmedian(te))}


def method_fns(models: Models, methods: Sequence[str]) -> dict:
    fns = {}
    for m in methods:
        if m == "mdgd":
            fns[m] = models.sync_fn()
        elif m in ABLATIONS or m in VARIANTS:
            fns[m] = models.sync_fn(**{**ABLATIONS, **VARIANTS}[m])
        else:
            fns[m] = bench_sync._method(m)  # hr-irls gets SGHR's prior weight, the others unit weights
    return fns


def run_synth(models: Models, caches, methods: Sequence[str], out_dir: Path, per_scene: bool = False) -> dict:
    """``{(method, graph): {metric: mean over scenes, "seconds": mean}}``; ``per_scene``: also log each scene's
    Full-graph RR / RE / TE per method."""
    fns = method_fns(models, methods)
    acc: dict[tuple[str, str], list[dict]] = {}
    for c in caches:
        score = models.overlap_score(c.stats())
        residual = pair_residuals(c, out_dir)
        for mode in GRAPHS:
            g = synth_graph(c, score, mode, residual)
            for m, fn in fns.items():
                t0 = time.perf_counter()
                P = np.asarray(fn(g), dtype=np.float64)
                dt = time.perf_counter() - t0
                row = synth_metrics(P, c, g)
                row["seconds"] = dt
                row["edges"] = float(g.num_edges)
                acc.setdefault((m, mode), []).append(row)
                if per_scene and mode == "full":
                    log(f"synth: {c.name} ({c.n} scans) full {m}: RR {row['rr'] * 100:.1f} %, RE {row['re_mean']:.2f}"
                        f" / {row['re_median']:.2f} deg, TE median {row['te_median']:.2f} vox")
        log(f"synth: {c.name} done")
    return {key: {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]} for key, rows in acc.items()}


# ---------------------------------------------------------------------------------------------------------------
# Semi-real 3DMatch
# ---------------------------------------------------------------------------------------------------------------
def run_semireal(models: Models, methods: Sequence[str], scenes: int | None, seed: int = 0) -> dict:
    for m in methods:
        if m == "mdgd" or m in ABLATIONS or m in VARIANTS:
            bench_sync.add_method(m, method_fns(models, [m])[m])
    names = bench_sync.list_benchmark_scenes(bench_sync.DATA)
    if scenes:
        names = names[:scenes]
    rows = bench_sync.run_benchmark(list(methods), GRAPHS, seed, scenes=names)
    return {(r.method, r.graph): {"rr": r.rr, "rr_lo": r.rr_lo, "re_mean": r.re_mean, "re_median": r.re_median,
                                  "te_mean": r.te_mean, "te_median": r.te_median, "seconds": r.seconds,
                                  "edges": r.edges} for r in rows}, names


# ---------------------------------------------------------------------------------------------------------------
# Real scans through the pipeline
# ---------------------------------------------------------------------------------------------------------------
@register_method("tree+polish")  # control: the polish from the spanning-tree init, SGHR's prior weights
def _tree_polish(prob, **opts):
    from mdgd_pyg.sync.learned import _polish, component_graph
    from mdgd_pyg.sync.problem import SyncOutput

    init = component_graph(prob).init_pose.double().numpy()
    prior = np.asarray(prob.graph.prior_weight, dtype=np.float64)[prob.edge_ids]
    return SyncOutput(_polish(prob, init, prior, ABLATIONS["mdgd + IRLS polish"]["polish"]))


CONTROLS = ("tree+polish",)

REAL_CONFIGS = {"ours (default): count overlap + mdgd": ("count", "mdgd"),
                "learned overlap + mdgd": ("learned", "mdgd"),
                "learned overlap + hr-irls": ("learned", "hr-irls"),
                "count overlap + hr-irls": ("count", "hr-irls")}


class RealRuns:
    """Memoised pipeline runs: ``(dataset, config) -> (poses, times, result, stats)``."""

    def __init__(self, models: Models, datasets: Sequence[str]):
        self.models, self.datasets, self.runs = models, list(datasets), {}

    def data(self, name: str):
        from mdgd_pyg.datasets import load_bunny, load_kitchen_fragments

        if name == "kitchen":
            return load_kitchen_fragments(DATA / "3dmatch_redkitchen_frag0-5")
        return load_bunny(DATA / "stanford_bunny")

    def get(self, dataset: str, config: str):
        key = (dataset, config)
        if key not in self.runs:
            overlap, sync = REAL_CONFIGS[config]
            captured = {}

            def score(stats, feats):
                captured.update(stats)
                if overlap == "learned":
                    return self.models.overlap_score(stats)
                from mdgd_pyg.graph.scores import count_overlap_score

                return count_overlap_score(stats["n_matches"], stats["consistency"], stats["n_keypoints"])

            d = self.data(dataset)
            t0 = time.perf_counter()
            P, times, res = bench_real.run_mdgd(d.paths, None, 0,
                                                overlap=score, sync=sync)
            log(f"real: {dataset} / {config}: {time.perf_counter() - t0:.0f} s")
            self.runs[key] = (P, times, res, captured)
        return self.runs[key]

    def metrics(self, dataset: str, P: np.ndarray) -> dict:
        d = self.data(dataset)
        if dataset == "kitchen":
            return bench_real.kitchen_metrics(P, d.gt_poses, bench_real.kitchen_logs())
        return bench_real.bunny_metrics(P, d.gt_poses)


def run_real(runs: RealRuns, open3d: bool) -> dict:
    out = {}
    for ds in runs.datasets:
        for cfg in REAL_CONFIGS:
            P, times, res, _ = runs.get(ds, cfg)
            out[(ds, cfg)] = (runs.metrics(ds, P), times)
        if open3d:
            d = runs.data(ds)
            P, times = bench_real.open3d_multiway(d.paths, 0.05 if ds == "kitchen" else 0.003, 0)
            out[(ds, "open3d multiway")] = (runs.metrics(ds, P), times)
            log(f"real: {ds} / open3d: {times['total']:.0f} s")
    return out


# ---------------------------------------------------------------------------------------------------------------
# Overlap estimation
# ---------------------------------------------------------------------------------------------------------------
def overlap_scores(models: Models, stats: dict) -> dict[str, np.ndarray]:
    from mdgd_pyg.graph.scores import count_overlap_score

    nk = np.asarray(stats["n_keypoints"], dtype=np.float64)
    ratio = np.asarray(stats["n_matches"], np.float64) / np.maximum(np.minimum.outer(nk, nk), 1.0)
    return {"OverlapNet (learned)": models.overlap_score(stats),
            "matches / min keypoints (#C/min #F)": ratio,
            "count (pipeline default)": count_overlap_score(stats["n_matches"], stats["consistency"], nk)}


def run_overlap(models: Models, runs: RealRuns | None, caches) -> dict:
    from mdgd_pyg.synth.overlap import overlap_matrix
    from mdgd_pyg.train.recipe import topk_recall

    sets = []
    if runs is not None:
        for ds in runs.datasets:
            _, _, res, stats = runs.get(ds, "learned overlap + mdgd")
            if ds == "kitchen":
                gt = runs.data(ds).gt_overlap
            else:  # GT poses on the pipeline's down-sampled scans, neighbours within 3 voxels
                gt = overlap_matrix(res.points, runs.data(ds).gt_poses, 0.0, radius=3 * res.voxel_size)
            sets.append((ds, [(stats, gt)]))
    if caches:
        sets.append(("synthetic held-out", [(c.stats(), c.gt_overlap) for c in caches]))
    out = {}
    for name, items in sets:
        for stats, gt in items:
            n = gt.shape[0]
            for sname, s in overlap_scores(models, stats).items():
                d = out.setdefault((name, sname), {"top3": [], "top10": [], "n": []})
                d["n"].append(n)
                d["top3"].append(topk_recall(s, gt, 3))
                d["top10"].append(topk_recall(s, gt, 10))
    return {k: {"top3": float(np.mean(v["top3"])), "top10": float(np.mean(v["top10"])),
                "n": f"{min(v['n'])}" if min(v["n"]) == max(v["n"]) else f"{min(v['n'])}-{max(v['n'])}"}
            for k, v in out.items()}


# ---------------------------------------------------------------------------------------------------------------
# Network input distributions (why the network does or does not transfer)
# ---------------------------------------------------------------------------------------------------------------
def input_stats(g: PoseGraph) -> dict[str, float]:
    """What MotionSyncNet sees on ``g`` (through the ``mdgd`` adapter): size, in-degree, ``edge_conf`` quantiles,
    ``|t| / scale``, hop counts, and the share of outlier edges (GT: > 15 deg or > 0.25 scale off)."""
    from mdgd_pyg.geometry import geodesic_angle
    from mdgd_pyg.sync.api import build_problems
    from mdgd_pyg.sync.learned import component_graph

    prob = max(build_problems(g)[0], key=lambda p: p.n)
    cg = component_graph(prob)
    sc = float(cg.scale)
    tn = cg.rel_pose[:, :3, 3].norm(dim=1).numpy() / sc
    ec = cg.edge_conf.numpy()
    out = {"N": float(cg.num_nodes), "in-degree": cg.num_edges / cg.num_nodes, "scale": sc,
           "hops max": float(cg.node_conf[:, 1].max())}
    for k, name in enumerate(("overlap", "icr", "ipr")):
        q = np.quantile(ec[:, k], [0.1, 0.5, 0.9])
        out[name] = q
    out["t/scale"] = np.quantile(tn, [0.1, 0.5, 0.9])
    if getattr(g, "gt_pose", None) is not None:
        gt = g.gt_rel_pose()[torch.from_numpy(np.asarray(prob.edge_ids))].double()
        re = torch.rad2deg(geodesic_angle(cg.rel_pose[:, :3, :3], gt[:, :3, :3])).numpy()
        te = (cg.rel_pose[:, :3, 3] - gt[:, :3, 3]).norm(dim=1).numpy() / sc
        out["outlier %"] = 100.0 * float(np.mean((re > 15) | (te > 0.25)))
    return out


def _auc(score: np.ndarray, outlier: np.ndarray) -> float:
    """ROC AUC of ``score`` for inlier (high) vs outlier (low) edges: P(score_inlier > score_outlier)."""
    from scipy.stats import rankdata

    n_in, n_out = int((~outlier).sum()), int(outlier.sum())
    if not n_in or not n_out:
        return float("nan")
    r = rankdata(score)
    return float((r[~outlier].sum() - n_in * (n_in + 1) / 2) / (n_in * n_out))


def network_diagnostics(models: Models, g: PoseGraph) -> dict[str, float]:
    """How far the network moves from its spanning-tree input, both against GT (median relative rotation error over
    all pairs), and how well edge weights separate outlier edges (``g.is_outlier``) for the network, hr-irls and
    the best single input."""
    from mdgd_pyg.metrics import relative_errors
    from mdgd_pyg.sync.api import synchronize_components

    res = synchronize_components(g, "mdgd", model=models.sync)
    P, init, gt = res.poses.numpy(), g.init_pose.double().numpy(), g.gt_pose.double().numpy()
    moved, _ = relative_errors(P, init)
    out = {"net vs init": float(np.nanmedian(moved)), "RE net": float(np.nanmedian(relative_errors(P, gt)[0])),
           "RE init": float(np.nanmedian(relative_errors(init, gt)[0]))}
    y = g.is_outlier.numpy().astype(bool)
    hr = g.clone()
    hr.edge_weight = g.prior_weight
    out["AUC net"] = _auc(res.edge_weight.numpy(), y)
    out["AUC hr-irls"] = _auc(synchronize_components(hr, "hr-irls").edge_weight.numpy(), y)
    out["AUC -IPR"] = _auc(-g.edge_conf[:, 2].numpy(), y)
    return out


def table_diagnostics(rows: dict[str, list[dict]]) -> str:
    cols = ("net vs init", "RE net", "RE init", "AUC net", "AUC hr-irls", "AUC -IPR")
    lines = ["| graphs | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for name, stats in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{np.mean([st[c] for st in stats]):.3g}" for c in cols) + " |")
    return "\n".join(lines)


def table_inputs(rows: dict[str, list[dict]]) -> str:
    cols = ("N", "in-degree", "hops max", "overlap", "icr", "ipr", "t/scale", "outlier %")
    lines = ["| graphs | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for name, stats in rows.items():
        cells = []
        for c in cols:
            vals = [st[c] for st in stats if c in st]
            if not vals:
                cells.append("–")
            elif np.ndim(vals[0]):
                q = np.mean(vals, axis=0)
                cells.append(f"{q[1]:.2f} [{q[0]:.2f}, {q[2]:.2f}]")
            else:
                cells.append(f"{np.mean(vals):.1f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def run_inputs(models: Models, caches, runs: RealRuns | None,
               semireal_scenes: int) -> tuple[dict[str, list[dict]], dict[str, list[dict]]]:
    """Input statistics per kind of graph, and :func:`network_diagnostics` of the semi-real graphs."""
    rows: dict[str, list[dict]] = {}
    diag: dict[str, list[dict]] = {}
    if caches:
        from mdgd_pyg.train.augment import graph_from_cache

        # What the network was trained on: the recipe's graphs, here of the held-out scenes.
        rows["training-style top-k (held-out synth)"] = [
            input_stats(graph_from_cache(c, models.overlap_score(c.stats()), K)) for c in caches]
        for mode in GRAPHS:
            rows[f"synth {mode}"] = [input_stats(synth_graph(c, models.overlap_score(c.stats()), mode,
                                                             pair_residuals(c, ROOT / "runs" / "bench_learned")))
                                     for c in caches]
    if DATA.is_dir() and semireal_scenes:
        from mdgd_pyg.sim import MeasurementParams

        names = bench_sync.list_benchmark_scenes(bench_sync.DATA)[:semireal_scenes]
        sgs = [bench_sync.make_scene_graphs(s, 0, MeasurementParams()) for s in names]
        for mode in GRAPHS:
            rows[f"semi-real {mode}"] = [input_stats(sg.graphs[mode]) for sg in sgs]
            diag[f"semi-real {mode}"] = [network_diagnostics(models, sg.graphs[mode]) for sg in sgs]
    if runs is not None:
        for ds in runs.datasets:
            # The graph a result keeps is the one after the refinement round, whose pairs were re-aligned from
            # the synchronised poses: take the hr-irls run's, whose poses are good, as the closest to the input.
            res = runs.get(ds, "learned overlap + hr-irls")[2]
            g = res.graph.clone()
            g.gt_pose = torch.as_tensor(runs.data(ds).gt_poses, dtype=torch.float64)
            rows[f"real {ds} (pipeline sparse, refined pairs)"] = [input_stats(g)]
    return rows, diag


# ---------------------------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------------------------
def _f(x, fmt="{:.1f}", scale=1.0) -> str:
    return "–" if x is None or not np.isfinite(x) else fmt.format(scale * x)


def table_semireal(res: dict, methods: Sequence[str]) -> str:
    head = "| method | " + " | ".join(f"{g.capitalize()} 3DMatch | {g.capitalize()} 3DLoMatch" for g in GRAPHS) + " |"
    lines = ["RR (%):", "", head, "|---|" + "---|" * (2 * len(GRAPHS))]
    for m in methods:
        cells = [f"{_f(res[(m, g)]['rr'], scale=100)} | {_f(res[(m, g)]['rr_lo'], scale=100)}" for g in GRAPHS]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines += ["", "RE mean / median (deg), TE mean / median (m), synchronisation s / scene (3DMatch pairs):", "",
              "| method | " + " | ".join(f"{g.capitalize()} RE | {g.capitalize()} TE | {g.capitalize()} s"
                                         for g in GRAPHS) + " |", "|---|" + "---|" * (3 * len(GRAPHS))]
    for m in methods:
        cells = []
        for g in GRAPHS:
            r = res[(m, g)]
            cells.append(f"{r['re_mean']:.2f} / {r['re_median']:.2f} | {r['te_mean']:.3f} / {r['te_median']:.3f} | "
                         f"{r['seconds']:.3f}")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


SEED_METHODS = ("mdgd", "hr-irls", "gtsam")


def table_seeds(seed_rows: list, seeds: Sequence[int]) -> str:
    by = {(seed, r.method): r for seed, r in seed_rows}
    lines = ["| method | " + " | ".join(f"seed {s}" for s in seeds) + " | mean |",
             "|---|" + "---|" * (len(seeds) + 1)]
    for m in SEED_METHODS:
        rs = [by[(s, m)] for s in seeds]
        cells = [f"{100 * r.rr:.1f} / {100 * r.rr_lo:.1f}" for r in rs]
        mean = f"{100 * np.mean([r.rr for r in rs]):.1f} / {100 * np.mean([r.rr_lo for r in rs]):.1f}"
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {mean} |")
    return "\n".join(lines)


def table_synth(res: dict, methods: Sequence[str]) -> str:
    head = "| method | " + " | ".join(f"{g.capitalize()} RR % | {g.capitalize()} RE mean / med (deg) | "
                                     f"{g.capitalize()} TE mean / med (vox) | {g.capitalize()} s" for g in GRAPHS)
    lines = [head + " |", "|---|" + "---|" * (4 * len(GRAPHS))]
    for m in methods:
        cells = []
        for g in GRAPHS:
            r = res[(m, g)]
            cells.append(f"{_f(r['rr'], scale=100)} | {r['re_mean']:.2f} / {r['re_median']:.2f} | "
                         f"{r['te_mean']:.2f} / {r['te_median']:.2f} | {r['seconds']:.3f}")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    edges = " / ".join(f"{g} {res[(methods[0], g)]['edges']:.0f}" for g in GRAPHS)
    lines.append(f"\nDirected edges per scene (mean): {edges}.")
    return "\n".join(lines)


def table_real(res: dict) -> str:
    lines = []
    for ds in ("kitchen", "bunny"):
        rows = [(cfg, m, t) for (d, cfg), (m, t) in res.items() if d == ds]
        if not rows:
            continue
        keys = [k for k in rows[0][1] if k != "RR_pairs"]
        lines += [f"**{ds}**", "", "| pipeline | " + " | ".join(keys) + " | total s |",
                  "|---|" + "---|" * (len(keys) + 1)]
        for cfg, m, t in rows:
            lines.append(f"| {cfg} | " + " | ".join(f"{m[k]:.4g}" for k in keys) + f" | {t['total']:.1f} |")
        lines.append("")
    return "\n".join(lines)


def table_time(res: dict) -> str:
    stages = ("read", "features", "matching", "overlap", "pairwise", "init", "sync", "refine", "total")
    lines = ["| scans | pipeline | " + " | ".join(stages) + " |", "|---|---|" + "---|" * len(stages)]
    for (ds, cfg), (_, t) in res.items():
        if cfg == "open3d multiway":
            continue
        lines.append(f"| {ds} | {cfg} | " + " | ".join(f"{t.get(s, float('nan')):.3f}" for s in stages) + " |")
    return "\n".join(lines)


def table_overlap(res: dict) -> str:
    lines = ["| scans | ranking | N scans | top-3 recall | top-10 recall |", "|---|---|---|---|---|"]
    for (ds, s), v in res.items():
        lines.append(f"| {ds} | {s} | {v['n']} | {v['top3']:.3f} | {v['top10']:.3f} |")
    return "\n".join(lines)


def table_ablation(semi: dict | None, synth: dict | None) -> str:
    rows = ["mdgd", *ABLATIONS, *CONTROLS, "hr-irls"]
    lines = []
    if semi:
        lines += ["Semi-real 3DMatch, RR % (3DMatch / 3DLoMatch):", "",
                  "| variant | " + " | ".join(g.capitalize() for g in GRAPHS) + " |", "|---|" + "---|" * len(GRAPHS)]
        for m in rows:
            lines.append(f"| {m} | " + " | ".join(f"{_f(semi[(m, g)]['rr'], scale=100)} / "
                                                  f"{_f(semi[(m, g)]['rr_lo'], scale=100)}" for g in GRAPHS) + " |")
        lines.append("")
    if synth:
        lines += ["Synthetic held-out, RR % / RE median (deg):", "",
                  "| variant | " + " | ".join(g.capitalize() for g in GRAPHS) + " |", "|---|" + "---|" * len(GRAPHS)]
        for m in rows:
            lines.append(f"| {m} | " + " | ".join(f"{_f(synth[(m, g)]['rr'], scale=100)} / "
                                                  f"{synth[(m, g)]['re_median']:.2f}" for g in GRAPHS) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------------
def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", default=",".join(SECTIONS), help=f"comma separated subset of {SECTIONS}")
    ap.add_argument("--quick", action="store_true", help="2 semi-real scenes, 1 room + 1 object, kitchen only")
    ap.add_argument("--weights", type=Path, default=None, help="folder with overlap.pt / sync.pt (default: shipped)")
    ap.add_argument("--rooms", type=int, default=None)
    ap.add_argument("--objects", type=int, default=None)
    ap.add_argument("--skip-open3d", action="store_true")
    ap.add_argument("--per-scene", action="store_true", help="log each synthetic scene's Full-graph row per method")
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2],
                    help="measurement seeds of the semi-real Sparse seed table (default 0 1 2; none: skip it)")
    ap.add_argument("--cache-dir", type=Path, default=ROOT / "runs" / "cache")
    ap.add_argument("--out", type=Path, default=None, help="write the markdown report (benchmarks/results/learned.md)")
    args = ap.parse_args(argv)
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    bad = [s for s in sections if s not in SECTIONS]
    if bad:
        raise SystemExit(f"bench_learned: unknown section(s) {bad}; choose from {SECTIONS}")
    torch.set_num_threads(1)
    t_all = time.perf_counter()
    models = Models(args.weights)
    rooms = args.rooms if args.rooms is not None else (1 if args.quick else 3)
    objects = args.objects if args.objects is not None else (1 if args.quick else 3)
    have_data = DATA.is_dir()
    out_dir = ROOT / "runs" / "bench_learned"
    parts: list[str] = []

    need_synth = any(s in sections for s in ("synth", "overlap", "ablation", "inputs"))
    caches = load_held_out(held_out_specs(rooms, objects, models), args.cache_dir, models) if need_synth else []
    extra = [*ABLATIONS, *CONTROLS] if "ablation" in sections else []
    synth_methods = ["mdgd", *VARIANTS, *CLASSICAL, *PEERS, *extra]
    synth = (run_synth(models, caches, synth_methods, out_dir, args.per_scene)
             if ("synth" in sections or "ablation" in sections) else None)
    semi = None
    if ("semireal" in sections or "ablation" in sections) and have_data:
        semi_methods = ["mdgd", *VARIANTS, *CLASSICAL, *PEERS, *extra]
        t0 = time.perf_counter()
        semi, scene_names = run_semireal(models, semi_methods, 2 if args.quick else None)
        log(f"semireal: {time.perf_counter() - t0:.0f} s")
    seed_rows = []
    if "semireal" in sections and have_data and args.seeds and not args.quick:
        for seed in args.seeds:
            rows = bench_sync.run_benchmark(list(SEED_METHODS), ("sparse",), seed,
                                            scenes=bench_sync.list_benchmark_scenes(bench_sync.DATA))
            seed_rows += [(seed, r) for r in rows]
        log(f"semireal seeds {args.seeds}: done")
    runs = RealRuns(models, ["kitchen"] if args.quick else ["kitchen", "bunny"]) if have_data else None
    real = None
    if runs is not None and any(s in sections for s in ("real", "time")):
        real = run_real(runs, open3d="real" in sections and not (args.quick or args.skip_open3d))

    main_methods = ["mdgd", *VARIANTS, *CLASSICAL, *PEERS]
    if "synth" in sections and synth:
        parts.append(f"## Synthetic held-out scenes\n\n{len(caches)} scenes ({', '.join(c.name for c in caches)}), "
                     "the library's FPFH front end on every pair (recipe settings). RR: pairs with GT overlap >= 0.3 "
                     "within 15 deg and 8 voxels; RE/TE over all pairs, per-scene mean / median averaged over "
                     "scenes; TE in voxels.\n\n" + table_synth(synth, main_methods))
    if "semireal" in sections and semi:
        parts.append(f"## Semi-real 3DMatch (Table I layout)\n\n{len(scene_names)} scenes, seed 0, bench_sync's "
                     "measurement model (edge_conf = its overlap estimate, ICR, IPR).\n\n"
                     + table_semireal(semi, main_methods))
    if seed_rows:
        parts.append(f"## Semi-real Sparse graphs over measurement seeds {', '.join(map(str, args.seeds))}\n\n"
                     "RR % 3DMatch / 3DLoMatch per seed (seed 0 is the table above) and the mean.\n\n"
                     + table_seeds(seed_rows, args.seeds))
    if "real" in sections and real:
        parts.append("## Real scans through the pipeline\n\nKitchen: RR over the 3DMatch + 3DLoMatch gt.log pairs "
                     "among fragments 0-5, re/te over all 15 pairs (deg, m). Bunny: all 45 pairs, share within 2 deg "
                     "and 2 mm. Sparse graph, k = 10, one refinement round, seed 0.\n\n" + table_real(real))
    if "overlap" in sections:
        ov = run_overlap(models, runs, caches)
        parts.append("## Overlap estimation: top-k recall against GT overlap\n\ndocs/method.md §9.1 top-k recall "
                     "(k_eff = int(min(k, N/2))). Kitchen GT: gt_overlap.log; bunny GT: GT poses on the pipeline's "
                     "down-sampled scans, neighbours within 3 voxels; synthetic: the scenes' GT overlap.\n\n"
                     + table_overlap(ov))
    if "ablation" in sections:
        parts.append("## Ablations\n\nThe `w/o` rows zero that input at test time (the paper retrains). "
                     "`tree+polish` is a control for the polish: the same IRLS + LS from the spanning-tree "
                     "init with SGHR's prior weights instead of the network's poses and weights.\n\n"
                     + table_ablation(semi, synth))
    if "time" in sections and real:
        parts.append("## Efficiency: seconds per pipeline stage (same scans, same machine, one run)\n\n"
                     "`overlap` is the scoring alone (the all-pair matching it needs is `matching`); `sync` the "
                     "first synchronisation, `refine` the ICP refinement round including the second "
                     "synchronisation.\n\n" + table_time(real))
    if "inputs" in sections:
        rows, diag = run_inputs(models, caches, runs, 2 if args.quick else 4)
        parts.append("## What the network sees: input distributions per benchmark\n\nMeans over scenes of the "
                     "largest component's median [10 %, 90 %] quantiles as fed by the `mdgd` adapter; "
                     "`t/scale` is the measured translation over the graph's scale; outlier: measured edge > 15 deg "
                     "or > 0.25 scale from GT. The network was trained on the first row's kind of graph.\n\n"
                     + table_inputs(rows))
        if diag:
            parts.append("## What the network does: distance from its initialiser, outlier separation\n\n"
                         "Semi-real scenes of the table above. `net vs init`: median relative rotation (deg) between "
                         "the network's output and its spanning-tree input; `RE net` / `RE init`: median relative "
                         "rotation error against GT over all pairs; AUC: ROC AUC of the final edge weights (network; "
                         "hr-irls) and of -IPR for telling the simulated outlier edges from the inliers.\n\n"
                         + table_diagnostics(diag))
    total = time.perf_counter() - t_all
    body = "\n\n".join(parts)
    print(body)
    print(f"\ntotal {total:.0f} s")
    if args.out:
        cmd = "python benchmarks/bench_learned.py " + " ".join(sys.argv[1:] if argv is None else argv)
        head = (f"# Learned pipeline vs baselines\n\nMade by `{cmd}` (commit {bench_sync._git_commit()}, "
                f"{platform.machine()}, {os.cpu_count()} CPUs, torch threads 1, total {total:.0f} s) with "
                f"{models.describe()}.\n\n")
        keep = ""
        if args.out.exists() and MARK in args.out.read_text():
            keep = args.out.read_text().split(MARK, 1)[1]
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(head + body + "\n\n" + MARK + (keep if keep else "\n"))
        log(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
