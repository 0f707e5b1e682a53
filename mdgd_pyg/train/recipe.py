r"""The whole training recipe: synthetic scenes -> front-end cache -> stage 1 -> measurement model -> stage 2 ->
validation -> weights + provenance (``mdgd train all``).

Scenes: ``train_rooms`` rooms and ``train_objects`` objects with seeds ``0, 1, ...``; held-out validation scenes
use seeds from ``val_seed`` on (never trained on). Outputs in ``out_dir``: ``overlap.pt``, ``sync.pt``,
``measurement_model.json``, ``provenance.json``, ``history.json``, ``loss_curves.png``.

Validation (held-out scenes, in ``provenance.json``):

* **overlap**: top-k recall (docs/method.md §9.1, ``k_eff = int(min(k, N/2))``, also at k = 3) of the OverlapNet against
  the training-free rankings ``|C|/min|F|`` and the pipeline's ``count`` score, plus the MAE of the overlap value;
* **sync**: on the same randomly rotated top-k graphs (built from the learned overlap, as at inference), the learned
  MotionSyncNet vs ``hr-irls`` vs the spanning-tree initialiser: relative rotation / translation errors over all
  pairs of each graph (translation in voxels of the scene) and the registration recall RR: the share of pairs with
  GT overlap >= 0.3 whose error is within 15 degrees and 8 voxels (3DMatch's 0.2 m at a 2.5 cm voxel). Means over
  graphs.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import platform
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from mdgd_pyg.config import PipelineConfig
from mdgd_pyg.metrics import topk_recall  # re-exported: the recipe's overlap metric
from mdgd_pyg.train.cache import SceneCache, SceneSpec, cache_scenes, load_caches
from mdgd_pyg.train.loops import OverlapConfig, SyncConfig

__all__ = ["Recipe", "train_specs", "val_specs", "prepare_caches", "run_overlap_stage", "run_sync_stage",
           "run_recipe", "topk_recall", "evaluate_overlap", "evaluate_sync", "RR_ROT_DEG", "RR_TRANS_VOXELS"]

RR_ROT_DEG = 15.0
RR_TRANS_VOXELS = 8.0
RR_MIN_OVERLAP = 0.3
OVERLAP_KWARGS = {"dim": 64, "factor": 4, "num_blocks": 3, "dropout": 0.3}


@dataclass
class Recipe:
    """Everything that decides the shipped weights (recorded in ``provenance.json``)."""

    name: str = "full"
    train_rooms: int = 40
    train_objects: int = 40
    val_rooms: int = 4
    val_objects: int = 4
    val_seed: int = 100_000
    n_scans: int | None = None  # None: each scene draws its own (rooms 10-16, objects 8-12)
    # the networks' training pairs as before the free-space test and the SC² re-check existed
    frontend: PipelineConfig = field(default_factory=lambda: PipelineConfig(max_keypoints=3000, progress=False,
                                                                            free_space=0.0, sc2="off"))
    overlap: OverlapConfig = field(default_factory=OverlapConfig)
    sync: SyncConfig = field(default_factory=lambda: SyncConfig(steps=6000, batch_size=4))
    k: int = 10
    repeats: int = 1000  # dataset length per scene (items are re-drawn on access, so only an upper bound)
    trans_range: float = 0.5
    subsample: float = 0.5
    init_noise_deg: float = 0.0  # perturb the spanning-tree init in training so that copying it is not optimal
    hard_scans: float = 0.0  # share of training graphs with consistently failing scans (augment.inject_hard_scans)
    # Shares of training graphs built from the top-k / all registered / GT-inlier pairs (augment.graph_from_cache).
    edge_sets: tuple[float, float, float] = (1.0, 0.0, 0.0)
    # MotionSyncNet options (docs/training.md): the weighted rotation refinement on the measured relative poses,
    # the residual feedback between rounds and the edge-weight floor; {} is the paper's network.
    sync_net: dict = field(default_factory=lambda: {"rot_refine_iters": 3, "refine_inputs": "measured",
                                                    "residual_feedback": True, "weight_floor": 1e-6})
    val_graphs_per_scene: int = 3
    workers: int = 2
    seed: int = 0

    @classmethod
    def full(cls) -> Recipe:
        return cls()

    @classmethod
    def quick(cls) -> Recipe:
        """The whole chain in ~2-3 minutes on 2 cores: tiny scenes, few steps (weights are not useful)."""
        return cls(name="quick", train_rooms=3, train_objects=3, val_rooms=1, val_objects=1, n_scans=8,
                   frontend=PipelineConfig(max_keypoints=1500, ransac_iterations=10000, progress=False,
                                           free_space=0.0, sc2="off"),
                   overlap=OverlapConfig(steps=300, batch_size=256, val_every=50),
                   sync=SyncConfig(steps=300, batch_size=4, val_every=50), val_graphs_per_scene=2)

    @classmethod
    def tiny(cls) -> Recipe:
        """For tests: two 5-scan objects (one for training, one held out), a handful of steps. 2000 keypoints: at
        400 the held-out object's top-k graph held 2 connected scans on an AVX2 machine (enough on the first CI
        machine), too few to validate on; at 1500 and 2000 both scenes gave usable graphs there."""
        return cls(name="tiny", train_rooms=0, train_objects=1, val_rooms=0, val_objects=1, n_scans=5,
                   frontend=PipelineConfig(max_keypoints=2000, ransac_iterations=2000, progress=False,
                                            free_space=0.0, sc2="off"),
                   overlap=OverlapConfig(steps=20, batch_size=64, val_every=10),
                   sync=SyncConfig(steps=4, batch_size=2, val_every=2), val_graphs_per_scene=1, workers=1)

    def as_dict(self) -> dict:
        return asdict(self)


def _specs(rooms: int, objects: int, start: int, n_scans: int | None) -> list[SceneSpec]:
    return ([SceneSpec("room", start + s, n_scans) for s in range(rooms)]
            + [SceneSpec("object", start + s, n_scans) for s in range(objects)])


def train_specs(r: Recipe) -> list[SceneSpec]:
    return _specs(r.train_rooms, r.train_objects, 0, r.n_scans)


def val_specs(r: Recipe) -> list[SceneSpec]:
    return _specs(r.val_rooms, r.val_objects, r.val_seed, r.n_scans)


def prepare_caches(r: Recipe, cache_dir: str | Path = "runs/cache",
                   progress: bool = True) -> tuple[list[SceneCache], list[SceneCache], float]:
    """Build (or reuse) the caches of the training and validation scenes; returns them and the seconds spent."""
    t0 = time.perf_counter()
    tr, va = train_specs(r), val_specs(r)
    paths = cache_scenes(tr + va, cache_dir, r.frontend, workers=r.workers, progress=progress)
    caches = load_caches(paths)
    return caches[: len(tr)], caches[len(tr):], time.perf_counter() - t0


# ---------------------------------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------------------------------
def _scores(c: SceneCache, overlap_model) -> dict[str, np.ndarray]:
    from mdgd_pyg.graph.scores import count_overlap_score
    from mdgd_pyg.weights import predict_overlap

    out = {"match_ratio": c.match_stats[..., 0].astype(np.float64),
           "count": count_overlap_score(c.n_matches, c.consistency, c.n_keypoints)}
    if overlap_model is not None:
        out["learned"] = predict_overlap(c.stats(), overlap_model)
    return out


def evaluate_overlap(overlap_model, caches: Sequence[SceneCache], k: int = 10) -> dict:
    """Top-k recall (at ``k`` and 3) and MAE per score, mean over scenes (see the module docstring)."""
    res: dict[str, dict[str, list]] = {}
    for c in caches:
        for name, s in _scores(c, overlap_model).items():
            d = res.setdefault(name, {f"top{k}_recall": [], "top3_recall": [], "mae": []})
            d[f"top{k}_recall"].append(topk_recall(s, c.gt_overlap, k))
            d["top3_recall"].append(topk_recall(s, c.gt_overlap, 3))
            off = ~np.eye(c.n, dtype=bool)
            d["mae"].append(float(np.abs(s[off] - c.gt_overlap[off]).mean()))
    return {name: {m: float(np.mean(v)) for m, v in d.items()} for name, d in res.items()}


def _pair_metrics(pred, g, pair_overlap: np.ndarray) -> dict[str, float]:
    from mdgd_pyg.metrics import relative_errors

    gt = g.gt_pose.double().numpy()
    n = gt.shape[0]
    re, te = relative_errors(np.asarray(pred, dtype=np.float64), gt)
    te_vox = te / float(g.voxel_size.reshape(-1)[0])
    ov = pair_overlap[np.triu_indices(n, k=1)]
    sel = ov >= RR_MIN_OVERLAP
    ok = (re <= RR_ROT_DEG) & (te_vox <= RR_TRANS_VOXELS)
    rr = float(ok[sel].mean()) if sel.any() else float("nan")
    if not np.isfinite(re).any():  # no poses at all (the learned method failed on this graph)
        return {"rr": rr, "re_mean": np.nan, "re_median": np.nan, "te_mean_vox": np.nan, "te_median_vox": np.nan}
    return {"rr": rr, "re_mean": float(np.nanmean(re)),
            "re_median": float(np.nanmedian(re)), "te_mean_vox": float(np.nanmean(te_vox)),
            "te_median_vox": float(np.nanmedian(te_vox))}


def _val_graphs(caches: Sequence[SceneCache], scores: Sequence[np.ndarray], r: Recipe,
                per_scene: int) -> list[tuple]:
    """Fixed re-posed validation graphs with the ``(n, n)`` GT overlap of their nodes (the graph only stores it on
    its edges)."""
    from mdgd_pyg.errors import GraphError
    from mdgd_pyg.train.augment import graph_from_cache, random_frame_changes

    graphs = []
    g = torch.Generator().manual_seed(r.seed + 7919)
    for c, s in zip(caches, scores, strict=True):
        for _ in range(per_scene):
            # Rotations only: te is measured at the scans' origins (the sensors, next to the data, as in real
            # scans); moving the origins away would inflate it by the lever arm of the rotation error.
            A = random_frame_changes(c.n, c.extent, g, trans_range=0.0)
            try:
                gr = graph_from_cache(c, s, r.k, A=A)
            except GraphError:
                continue
            ids = gr.scan_ids.numpy()
            graphs.append((gr, c.gt_overlap[np.ix_(ids, ids)]))
    return graphs


def evaluate_sync(sync_model, graphs: Sequence[tuple]) -> dict:
    """Learned sync vs ``hr-irls`` vs the spanning-tree init on the same ``(graph, pair_overlap (n, n))``; means
    over graphs."""
    from mdgd_pyg.sync import synchronize

    rows: dict[str, list[dict]] = {"learned": [], "hr-irls": [], "init": []}
    secs = {"learned": 0.0, "hr-irls": 0.0}
    failures = 0
    sync_model.eval()
    for gr, ov in graphs:
        t0 = time.perf_counter()
        try:
            with torch.no_grad():
                pred = sync_model(gr).pose.double().numpy()
        except torch.linalg.LinAlgError:  # singular refinement: the network gives no poses for this graph
            failures += 1
            pred = np.full((gr.num_nodes, 4, 4), np.nan)
        secs["learned"] += time.perf_counter() - t0
        rows["learned"].append(_pair_metrics(pred, gr, ov))
        t0 = time.perf_counter()
        rows["hr-irls"].append(_pair_metrics(np.asarray(synchronize(gr, "hr-irls")), gr, ov))
        secs["hr-irls"] += time.perf_counter() - t0
        rows["init"].append(_pair_metrics(gr.init_pose.double().numpy(), gr, ov))
    out = {m: {key: float(np.nanmean([row[key] for row in v])) for key in v[0]} for m, v in rows.items() if v}
    for m, s in secs.items():
        if m in out:
            out[m]["seconds_per_graph"] = s / max(len(graphs), 1)
    out["n_graphs"] = len(graphs)
    out["learned_failures"] = failures  # graphs where the network raised; their pairs count as not registered
    out["n_nodes_mean"] = float(np.mean([gr.num_nodes for gr, _ in graphs])) if graphs else 0.0
    return out


# ---------------------------------------------------------------------------------------------------------------
# Stages
# ---------------------------------------------------------------------------------------------------------------
def _data_summary(caches: Sequence[SceneCache]) -> dict:
    from mdgd_pyg.train.measurement_model import pair_outcomes

    rows = np.concatenate([pair_outcomes(c, c.gt_overlap)[0] for c in caches])
    return {"scenes": len(caches), "rooms": sum(c.kind == "room" for c in caches),
            "objects": sum(c.kind == "object" for c in caches), "scans": int(sum(c.n for c in caches)),
            "pairs": int(len(rows)), "registered_ok": float(rows[:, -2].mean()),
            "outlier_rate": float(rows[:, -1].mean()),
            "front_end_seconds": float(sum(c.seconds for c in caches))}


def run_overlap_stage(r: Recipe, train: Sequence[SceneCache], val: Sequence[SceneCache], out_dir: str | Path,
                      progress: bool = True) -> tuple[torch.nn.Module, dict, dict]:
    """Stage 1 + measurement model. Writes ``overlap.pt`` and ``measurement_model.json``; returns
    ``(model, info, history)``."""
    from mdgd_pyg.nn.overlap_features import OVERLAP_FEATURE_NAMES
    from mdgd_pyg.nn.overlap_net import OverlapNet
    from mdgd_pyg.train.dataset import overlap_pairs
    from mdgd_pyg.train.loops import save_checkpoint, train_overlap
    from mdgd_pyg.train.measurement_model import fit_measurement_model, save_measurement_model
    from mdgd_pyg.weights import predict_overlap

    out_dir = Path(out_dir)
    torch.manual_seed(r.overlap.seed)
    kwargs = {"in_dim": len(OVERLAP_FEATURE_NAMES), **OVERLAP_KWARGS}
    model = OverlapNet(**kwargs)
    X, y, _ = overlap_pairs(train)
    vx = overlap_pairs(val)[:2] if val else None
    hist = train_overlap(model, X, y, r.overlap, val=vx, progress=progress)
    save_checkpoint(out_dir / "overlap.pt", model, {"features": list(OVERLAP_FEATURE_NAMES), "recipe": r.name},
                    kwargs=kwargs)
    scores = [predict_overlap(c.stats(), model) for c in [*train, *val]]
    mm = fit_measurement_model([*train, *val], scores, seed=r.seed,
                               source={"overlap_est": "OverlapNet (overlap.pt of this run)", "recipe": r.name})
    save_measurement_model(mm, out_dir / "measurement_model.json")
    info = {"seconds": hist["seconds"], "pairs": int(len(X)), "final_loss": float(np.mean(hist["loss"][-50:])),
            "val_loss": hist["val_loss"][-1] if hist["val_loss"] else None,
            "validation": evaluate_overlap(model, val, r.k) if val else {}}
    return model, info, hist


def run_sync_stage(r: Recipe, overlap_model, train: Sequence[SceneCache], val: Sequence[SceneCache],
                   out_dir: str | Path, progress: bool = True) -> tuple[torch.nn.Module, dict, dict]:
    """Stage 2 with the frozen OverlapNet (eval mode), then validation against ``hr-irls``. Writes ``sync.pt``."""
    from mdgd_pyg.nn.sync_net import MotionSyncNet
    from mdgd_pyg.train.dataset import PoseGraphDataset
    from mdgd_pyg.train.loops import save_checkpoint, train_sync
    from mdgd_pyg.weights import predict_overlap

    out_dir = Path(out_dir)
    overlap_model.eval()
    scores = [predict_overlap(c.stats(), overlap_model) for c in train]
    ds = PoseGraphDataset(train, scores, repeats=r.repeats, k=r.k, trans_range=r.trans_range,
                          subsample=r.subsample, init_noise_deg=r.init_noise_deg, hard_scans=r.hard_scans,
                          edge_sets=r.edge_sets, seed=r.seed)
    val_scores = [predict_overlap(c.stats(), overlap_model) for c in val]
    val_graphs = _val_graphs(val, val_scores, r, r.val_graphs_per_scene)
    torch.manual_seed(r.sync.seed)
    model = MotionSyncNet(**r.sync_net)
    model.init_kwargs = dict(r.sync_net)  # every checkpoint of it (periodic and final) rebuilds the same network
    meta = {"recipe": r.name, "edge_conf": ["overlap", "icr", "ipr"], "node_conf": ["cum_weight", "hops"]}
    hist = train_sync(model, ds, r.sync, val_graphs=[gr for gr, _ in val_graphs], progress=progress,
                      checkpoint=out_dir / "sync.last.pt", checkpoint_meta=meta)
    save_checkpoint(out_dir / "sync.pt", model, meta)  # kwargs: model.init_kwargs
    last = out_dir / "sync.last.pt"
    if last.exists():
        last.unlink()
    t0 = time.perf_counter()
    validation = evaluate_sync(model, val_graphs) if val_graphs else {}
    info = {"seconds": hist["seconds"], "final_loss": float(np.mean(hist["loss"][-50:])),
            "val_loss": hist["val_loss"][-1] if hist["val_loss"] else None, "skipped_steps": hist["skipped"],
            "validation": validation, "validation_seconds": time.perf_counter() - t0}
    return model, info, hist


def _file_info(path: Path) -> dict:
    data = path.read_bytes()
    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def _write_json(path: Path, obj: dict) -> None:
    path.write_text(json.dumps(obj, indent=2, default=float) + "\n")


def run_recipe(r: Recipe, cache_dir: str | Path = "runs/cache", out_dir: str | Path = "runs/train",
               stages: Sequence[str] = ("overlap", "sync"), command: str = "", progress: bool = True) -> dict:
    """Run the chosen stages (``"overlap"``, ``"sync"``; ``sync`` alone reuses ``out_dir/overlap.pt``), write the
    outputs (module docstring) and return the provenance dict (merged with an existing ``provenance.json``)."""
    from mdgd_pyg.train.loops import plot_curves
    from mdgd_pyg.weights import load_overlap_net

    t_all = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    prov_path = out_dir / "provenance.json"
    hist_path = out_dir / "history.json"
    prov = json.loads(prov_path.read_text()) if prov_path.exists() else {}
    hists = json.loads(hist_path.read_text()) if hist_path.exists() else {}
    if prov.get("recipe", {}).get("name", r.name) != r.name:
        prov, hists = {}, {}  # another recipe's results: start over rather than mix them
    train, val, t_cache = prepare_caches(r, cache_dir, progress)
    stage_info = dict(prov.get("stages", {}))
    stage_info["cache"] = {"seconds": t_cache, "cache_dir": str(cache_dir), "train": _data_summary(train),
                           "val": _data_summary(val) if val else {}}
    runs = list(prov.get("runs", []))

    def write(done: Sequence[str]) -> dict:
        # After every stage, so that a crash in stage 2 keeps stage 1's record.
        plot_curves(hists, out_dir / "loss_curves.png")
        _write_json(hist_path, hists)
        files = {p.name: _file_info(p) for p in sorted(out_dir.glob("*")) if p.suffix in (".pt", ".json")
                 and p.name not in ("provenance.json", "history.json")}
        run = {"command": command, "stages": list(done), "seconds": time.perf_counter() - t_all,
               "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
        out = {
            "format": "mdgd_pyg.provenance/1",
            "description": "MDGD networks trained on synthetic rooms and objects with the library's FPFH front end",
            "command": command, "date": run["date"], "seed": r.seed, "recipe": r.as_dict(),
            "train_scenes": [c.name for c in train], "val_scenes": [c.name for c in val],
            "stages": stage_info, "runs": [*runs, run], "files": files,
            "metrics": {"rr": f"share of pairs with GT overlap >= {RR_MIN_OVERLAP} within {RR_ROT_DEG} deg and "
                              f"{RR_TRANS_VOXELS} voxels", "re": "relative rotation error (deg) over all pairs",
                        "te_vox": "relative translation error over all pairs, in voxels of the scene",
                        "topk_recall": "docs/method.md §9.1 top-k recall, k_eff = int(min(k, N/2))"},
            "environment": {"python": platform.python_version(), "torch": torch.__version__,
                            "machine": platform.machine(), "threads": torch.get_num_threads()},
        }  # fmt: skip
        _write_json(prov_path, out)
        return out

    overlap_model = None
    done: list[str] = []
    if "overlap" in stages:
        overlap_model, info, hists["overlap"] = run_overlap_stage(r, train, val, out_dir, progress)
        stage_info["overlap"] = info
        done.append("overlap")
        if "sync" in stages:
            write(done)
    if "sync" in stages:
        if overlap_model is None:
            overlap_model = load_overlap_net(out_dir / "overlap.pt")
        _, info, hists["sync"] = run_sync_stage(r, overlap_model, train, val, out_dir, progress)
        stage_info["sync"] = info
        done.append("sync")
    return write(done)
