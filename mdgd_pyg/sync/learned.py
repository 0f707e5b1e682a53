r"""The learned synchroniser (MDGD's MotionSyncNet) as method ``"mdgd"`` of :func:`mdgd_pyg.sync.synchronize`.

Per connected component (split and gauge-fixed by :func:`~mdgd_pyg.sync.api.synchronize_components`, like every
classical method) the network is fed the component's sub-graph:

* ``edge_conf (E, 3)`` ``[overlap, ICR, IPR]``: the front end / measurement model provides it; columns listed in
  ``drop_conf`` are zeroed (the paper's "w/o IPR" / "w/o ICR" ablations). ``confidence`` says where it comes from:
  ``"given"`` (default: ``graph.edge_conf``, an error without it), ``"info"`` (derived from the information matrices
  ``graph.edge_info``, e.g. of a g2o / TORO file), ``"constant"`` (the same for every edge), or ``"auto"`` (given if
  present, else info if present, else constant); the fallbacks are :mod:`mdgd_pyg.sync.confidence`;
* ``init_pose`` / ``node_conf``: the graph's own spanning-tree initialisation when it covers the component
  (one tree root inside it, every tree parent inside it), otherwise
  :func:`~mdgd_pyg.graph.spanning_tree.spanning_tree_init` on the component's edges;
* ``scale``: ``graph.scale`` when present (in a ``Batch`` of scenes, the entry of the component's scene;
  :func:`mdgd_pyg.pipeline.register_scans` and the training graphs store it), else the median measured ``|t|``
  of the component, floored at 10 voxels when ``graph.voxel_size`` is known.

The network runs in eval mode under ``torch.no_grad`` with ``torch.set_num_threads(threads)`` (default 1: the
network is many small ops, and on a small shared CPU more intra-op threads made it up to 10x slower), restored
afterwards. The default model is the shipped one (:func:`mdgd_pyg.weights.load_sync_net`), loaded once per process
(:func:`set_default_sync_model` swaps it).

``rot_refine_iters`` overrides the network's weighted rotation refinement for one call (``0``: the paper's rotation
head; the ``w/o rotation refinement`` ablation); ``weight_floor`` overrides its edge-weight floor
(:class:`~mdgd_pyg.nn.MotionSyncNet`).

``polish=K`` (not in the paper, off by default) runs ``K`` rounds of Geman-McClure IRLS rotation averaging started at
the network's rotations, with the network's edge weights as priors, then weighted LS translations: the network
decides which edges to trust, the classical solver supplies the last degree of precision.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from mdgd_pyg.data.pose_graph import EDGE_CONF_NAMES, PoseGraph
from mdgd_pyg.errors import GraphError
from mdgd_pyg.geometry import make_se3, project_to_so3
from mdgd_pyg.graph.construction import translation_scale as derive_scale  # the scale rule, re-exported
from mdgd_pyg.sync.api import graph_value, register_method, synchronize_components
from mdgd_pyg.sync.confidence import CONFIDENCE_MODES, constant_edge_conf, edge_conf_from_info
from mdgd_pyg.sync.problem import SyncOutput, SyncProblem

__all__ = ["learned_synchronize", "default_sync_model", "preload_default_sync_model", "set_default_sync_model",
           "derive_scale", "component_graph", "resolve_confidence"]

_DEFAULT_MODEL: dict[str, torch.nn.Module] = {}
_LOADING = threading.Lock()  # one load at a time: a caller waits for a load already under way


def default_sync_model() -> torch.nn.Module:
    """The shipped MotionSyncNet (eval mode), loaded on first use; raises FormatError when no weights ship."""
    with _LOADING:
        if "sync" not in _DEFAULT_MODEL:
            from mdgd_pyg.weights import load_sync_net

            _DEFAULT_MODEL["sync"] = load_sync_net()
        return _DEFAULT_MODEL["sync"]


def preload_default_sync_model() -> None:
    """Start loading :func:`default_sync_model` on a background thread, if it is not loaded yet. Building the
    network costs 0.3 s once per process (PyG renders and imports each MessagePassing class's ``propagate``;
    unpickling the weights): :func:`~mdgd_pyg.pipeline.register_scans` starts it before reading the scans, whose
    file reads and KD-trees leave the interpreter free. A failed load is left to the next call, which raises."""
    if "sync" in _DEFAULT_MODEL:
        return

    def load() -> None:
        try:
            default_sync_model()
        except Exception:  # noqa: BLE001 - reported by the synchronisation stage's own call
            pass

    threading.Thread(target=load, name="mdgd-preload-sync", daemon=True).start()


def set_default_sync_model(model: torch.nn.Module | None) -> None:
    """Use ``model`` wherever method ``"mdgd"`` gets no ``model=`` (e.g. inside
    :func:`mdgd_pyg.pipeline.register_scans`); ``None`` goes back to the shipped weights."""
    _DEFAULT_MODEL.pop("sync", None)
    if model is not None:
        _DEFAULT_MODEL["sync"] = model


def _graph_attr(graph, name: str):
    v = getattr(graph, name, None)
    return None if v is None else torch.as_tensor(v)


def _tree_slice(graph, nodes: np.ndarray) -> tuple[Tensor, Tensor, int] | None:
    """``(init_pose, node_conf, local root)`` of the graph's own tree restricted to ``nodes``, or ``None`` when
    the graph has no tree or its tree does not cover exactly this component."""
    init, conf, parent = (_graph_attr(graph, k) for k in ("init_pose", "node_conf", "tree_parent"))
    if init is None or conf is None or parent is None:
        return None
    n = int(graph.num_nodes)
    local = np.full(n, -1, dtype=np.int64)
    local[nodes] = np.arange(len(nodes))
    par = parent.long().numpy()[nodes]
    if (local[par] < 0).any():
        return None
    roots = np.flatnonzero(par == nodes)
    if len(roots) != 1:
        return None
    idx = torch.from_numpy(nodes)
    return init[idx].double(), conf[idx].double(), int(roots[0])


def resolve_confidence(prob: SyncProblem, confidence: str = "given") -> str:
    """The confidence source ``"given"``, ``"info"`` or ``"constant"`` that ``confidence`` means for ``prob``
    (``"auto"``: given if the graph has ``edge_conf``, else info if it has ``edge_info``, else constant)."""
    if confidence not in CONFIDENCE_MODES:
        raise ValueError(f"confidence must be one of {CONFIDENCE_MODES}, not {confidence!r}")
    if confidence != "auto":
        return confidence
    if _graph_attr(prob.graph, "edge_conf") is not None:
        return "given"
    return "info" if prob.info is not None else "constant"


def _component_conf(prob: SyncProblem, mode: str) -> Tensor:
    """``(E_c, 3)`` float64 confidences of the component's measurements from source ``mode``."""
    graph = prob.graph
    if mode == "given":
        ec = _graph_attr(graph, "edge_conf")
        if ec is None:
            raise GraphError("method 'mdgd' needs graph.edge_conf (E, 3) = [overlap, ICR, IPR] per edge; build the "
                             "graph with register_scans or PoseGraph.from_measurements(..., edge_conf=...), or pass "
                             "confidence='info' (from graph.edge_info, e.g. a g2o file's information) or 'constant'")
        eids = torch.from_numpy(np.asarray(prob.edge_ids, dtype=np.int64))
        return ec.reshape(int(graph.edge_index.shape[1]), -1)[eids].double().clone()
    if mode == "info":
        if prob.info is None:
            raise GraphError("confidence='info' needs graph.edge_info (E, 6, 6), the information matrix of each edge "
                             "(g2o order x y z rx ry rz); without it use confidence='constant'")
        return torch.from_numpy(edge_conf_from_info(prob.info))
    return torch.from_numpy(constant_edge_conf(prob.num_edges))


def component_graph(prob: SyncProblem, drop_conf: Sequence[str] = (), confidence: str = "given") -> PoseGraph:
    """The network input of one component: a float64 :class:`PoseGraph` with local node ids, ``edge_conf`` (from
    the source ``confidence``, :func:`resolve_confidence`), ``init_pose``, ``node_conf``, ``root`` and ``scale``
    (module docstring)."""
    graph = prob.graph
    conf = _component_conf(prob, resolve_confidence(prob, confidence))
    for name in drop_conf:
        if name not in EDGE_CONF_NAMES:
            raise ValueError(f"drop_conf: unknown edge_conf column {name!r}; choose from {EDGE_CONF_NAMES}")
        conf[:, EDGE_CONF_NAMES.index(name)] = 0.0
    rel = torch.as_tensor(prob.T, dtype=torch.float64)  # T_ij, i.e. T_ts of the edge s = j -> t = i
    edge_index = np.stack((prob.j, prob.i))
    scale = graph_value(graph, "scale", prob.node_ids)  # the component's own scene in a Batch
    if scale is not None:
        scale = float(scale[0])
    else:
        vox = graph_value(graph, "voxel_size", prob.node_ids)
        scale = derive_scale(rel, None if vox is None else float(vox[0]))
    g = PoseGraph.from_measurements(prob.n, edge_index, rel, edge_conf=conf, scale=scale, dtype=torch.float64)
    tree = _tree_slice(graph, np.asarray(prob.node_ids, dtype=np.int64))
    if tree is None:
        from mdgd_pyg.graph.spanning_tree import attach_tree_init, spanning_tree_init

        # The default priority o * ICR reads the ablated columns too, as the network's own tree would.
        return attach_tree_init(g, spanning_tree_init(g))
    g.init_pose, g.node_conf, root = tree
    g.root = torch.tensor([root], dtype=torch.long)
    return g


def _run(model: torch.nn.Module, g: PoseGraph, overrides: dict, threads: int) -> tuple[np.ndarray, np.ndarray]:
    """Poses ``(n, 4, 4)`` and edge weights ``(E,)`` of ``model`` on ``g`` in eval mode, with the model attributes in
    ``overrides`` (e.g. ``refine``, ``rot_refine_iters``; ``None`` values ignored) set for this call only."""
    was_training, old_threads = model.training, torch.get_num_threads()
    overrides = {k: v for k, v in overrides.items() if v is not None and hasattr(model, k)}
    saved = {k: getattr(model, k) for k in overrides}
    torch.set_num_threads(threads)
    try:
        model.eval()
        for k, v in overrides.items():
            setattr(model, k, type(saved[k])(v))
        with torch.no_grad():
            out = model(g)
    finally:
        torch.set_num_threads(old_threads)
        model.train(was_training)
        for k, v in saved.items():
            setattr(model, k, v)
    R = project_to_so3(out.rot.double())  # float32 6D rotations: re-orthonormalise in float64
    return np.asarray(make_se3(R, out.trans.double())), out.edge_weight.double().numpy()


def _polish(prob: SyncProblem, P: np.ndarray, w_net: np.ndarray, iters: int, sigma_deg: float = 5.0,
            inlier_deg: float = 5.0, floor: float = 1e-3) -> np.ndarray:
    """Classical polish of the network's answer: Geman-McClure IRLS rotation averaging started at the network's
    rotations with its edge weights (relative to their maximum, floored at ``floor``) as priors (``iters`` rounds),
    then weighted LS translations (the same priors times ``min(1, (inlier_deg / e)^4)`` of the final rotation
    residual ``e``, as ``rotavg``)."""
    from mdgd_pyg.geometry import geodesic_angle
    from mdgd_pyg.sync.irls import irls_rotations
    from mdgd_pyg.sync.translation import translation_ls

    # The network's weights are relative (its refinement is scale free; the shipped net's max is ~0.25) and put some
    # inliers at ~1e-6, which leaves parts of a graph untied: rescale to max 1 and floor. A low floor keeps the
    # network's outlier rejection (on semi-real Full graphs 0.01 / 0.03 cost 2.5 / 7 RR points vs 1e-3).
    w = np.clip(w_net / max(float(w_net.max()), 1e-12), floor, 1.0) * prob.w
    # Robust weights from the first round: the network's rotations are a few degrees off, not exact on a tree (the
    # case unweighted_start guards against), and an unweighted first solve lets gross outliers drag it.
    R, _, _ = irls_rotations(prob.n, prob.i, prob.j, prob.R, w, P[:, :3, :3], prob.root, "gm", sigma_deg, iters,
                             unweighted_start=False)
    e = np.degrees(np.asarray(geodesic_angle(R[prob.i].transpose(0, 2, 1) @ R[prob.j], prob.R)))
    wt = w * np.minimum(1.0, (inlier_deg / np.maximum(e, 1e-12)) ** 4)
    out = np.tile(np.eye(4), (prob.n, 1, 1))
    out[:, :3, :3] = R
    out[:, :3, 3] = translation_ls(prob.n, prob.i, prob.j, R, prob.t, wt, prob.root)
    return out


@register_method("mdgd")
def _mdgd(prob: SyncProblem, model: torch.nn.Module | None = None, refine: bool | None = None,
          drop_conf: Sequence[str] = (), threads: int = 1, polish: int = 0,
          rot_refine_iters: int | None = None, weight_floor: float | None = None,
          confidence: str = "given") -> SyncOutput:
    """MotionSyncNet on one component. ``model``: a MotionSyncNet (default: the shipped one). ``refine``: override
    the model's least-squares translation refinement (``False``: the coarse translation head).
    ``rot_refine_iters``: override the model's rotation-refinement steps (``0``: the rotation head).
    ``weight_floor``: override the model's edge-weight floor. ``drop_conf``:
    ``edge_conf`` columns to zero (``"icr"``, ``"ipr"``, ``"overlap"``). ``threads``: torch threads while it runs.
    ``polish``: IRLS rounds of a classical polish from the network's poses and edge weights (0 = off, the paper's
    method; see :func:`_polish`). ``confidence``: where ``edge_conf`` comes from, ``"given"`` (default), ``"info"``,
    ``"constant"`` or ``"auto"`` (module docstring). The returned ``weight`` is the network's edge weight ``(E,)``;
    ``info["confidence"]`` the confidence source used."""
    net = default_sync_model() if model is None else model
    mode = resolve_confidence(prob, confidence)
    g = component_graph(prob, drop_conf, mode)
    P, w = _run(net, g, {"refine": refine, "rot_refine_iters": rot_refine_iters, "weight_floor": weight_floor},
                threads)
    if polish > 0:
        P = _polish(prob, P, w, int(polish))
    return SyncOutput(P, weight=w, info={"scale": float(g.scale), "root": int(g.root), "confidence": mode})


def learned_synchronize(graph, model: torch.nn.Module | None = None, *, refine: bool | None = None,
                        drop_conf: Sequence[str] = (), threads: int = 1, polish: int = 0,
                        rot_refine_iters: int | None = None, weight_floor: float | None = None,
                        confidence: str = "given") -> Tensor:
    """Scan->world poses ``(N, 4, 4)`` float64 of ``graph`` by the learned synchroniser (method ``"mdgd"``).

    Each connected component is solved separately and gauged like the classical methods (``graph.root`` or the
    component's lowest node at the identity; isolated nodes: identity). See the module docstring for what is read
    from ``graph`` and for the options.

    Raises:
        GraphError: no ``edge_conf`` with ``confidence="given"`` (no ``edge_info`` with ``"info"``), or what
            :func:`mdgd_pyg.sync.synchronize` raises.
        FormatError: ``model`` is ``None`` and no shipped weights exist.
    """
    return synchronize_components(graph, "mdgd", model=model, refine=refine, drop_conf=tuple(drop_conf),
                                  threads=threads, polish=polish, rot_refine_iters=rot_refine_iters,
                                  weight_floor=weight_floor, confidence=confidence).poses
