r"""Which registered pairs become pose-graph edges: Full, Pruned and Sparse (top-k) graphs.

Pair convention (the 3DMatch ``gt.log`` one): a registered pair ``(i, j)`` carries ``T_ij = P_i^{-1} P_j``,
which maps scan ``j`` into scan ``i``. As :class:`~mdgd_pyg.data.pose_graph.PoseGraph` edges that is
``j -> i`` with ``rel_pose = T_ij``, and its reverse ``i -> j`` with ``T_ij^{-1}``.

* **Full**: every registered pair, both directions.
* **Pruned** (LMPR / LITS heuristic, docs/method.md §12.2): pairs whose median nearest-neighbour distance
  ``sigma_ij`` after applying the *estimated* ``T_ij`` (distances over 0.2 m ignored) is below 0.05 m; both
  directions.
* **Sparse** (MDGD / SGHR, docs/method.md §4): each node ``u`` picks its ``k_eff = int(min(k, N/2))`` best
  partners by a score (predicted overlap); directed, not symmetrised: ``u`` picking ``v`` gives the edge
  ``v -> u``, so ``u`` aggregates messages from the partners it chose. If ``u`` and ``v`` pick each other,
  both directions exist.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from mdgd_pyg.config import MIN_INLIERS
from mdgd_pyg.data.pose_graph import PoseGraph
from mdgd_pyg.errors import GraphError
from mdgd_pyg.frontend.pairwise import median_nn_distance  # noqa: F401 (re-exported: the Pruned rule's sigma)
from mdgd_pyg.geometry import se3_inverse

__all__ = [
    "translation_scale",
    "full_pairs",
    "topk_edges",
    "unique_pairs",
    "median_nn_distance",
    "pruned_mask",
    "build_pose_graph",
    "select_edges",
    "pose_graph_from_edges",
    "k_eff",
    "prior_weight",
    "usable_pairs",
    "components",
    "GRAPH_MODES",
]

GRAPH_MODES = ("full", "pruned", "sparse")


def full_pairs(n: int) -> Tensor:
    """All unordered pairs ``i < j`` of ``n`` scans, row-major: ``(2, n(n-1)/2)`` long."""
    return torch.triu_indices(n, n, offset=1)


def topk_edges(score: Tensor, k: int) -> Tensor:
    """Directed top-k graph from an ``(N, N)`` pair score, in PoseGraph orientation: ``(2, N * k_eff)`` long.

    Row ``u`` selects the :func:`k_eff` ``= int(min(k, N / 2))`` (at least 1) highest-scoring partners ``v != u``
    (ties -> smaller ``v``); each selection is the edge ``edge_index[:, e] = [v, u]`` (source ``v``, target ``u``), so
    node ``u`` aggregates from its chosen partners. Edges are grouped by ``u`` in increasing order, best
    partner first.
    """
    score = torch.as_tensor(score)
    n = score.shape[0]
    if score.shape != (n, n):
        raise GraphError(f"topk_edges needs a square (N, N) score, got {tuple(score.shape)}")
    if n < 2:
        return torch.zeros(2, 0, dtype=torch.long)
    k_eff_ = k_eff(k, n)
    s = score.double().clone()
    s.fill_diagonal_(-float("inf"))  # never select a self pair, whatever the diagonal holds
    s = torch.nan_to_num(s, nan=-float("inf"))
    order = torch.argsort(-s, dim=1, stable=True)[:, :k_eff_]  # stable: ties -> smaller index
    u = torch.arange(n).repeat_interleave(k_eff_)
    return torch.stack((order.reshape(-1), u))


def unique_pairs(edge_index: Tensor) -> Tensor:
    """Unordered pairs ``[min, max]`` of a directed edge list, each once, sorted, no self-loops: ``(2, P)``.

    These are the pairs to register when the graph is built before registration (both directions of a pair
    need one registration).
    """
    ei = torch.as_tensor(edge_index).long().reshape(2, -1)
    lo, hi = torch.minimum(ei[0], ei[1]), torch.maximum(ei[0], ei[1])
    keep = lo != hi
    pairs = torch.stack((lo[keep], hi[keep]), 1)
    if pairs.numel() == 0:
        return torch.zeros(2, 0, dtype=torch.long)
    return torch.unique(pairs, dim=0).t().contiguous()


def pruned_mask(sigma: Tensor, max_sigma: float = 0.05, unit: float = 1.0) -> Tensor:
    """Pairs kept by the Pruned rule: ``sigma < max_sigma * unit`` (``(P,)`` bool).

    ``max_sigma`` is in metres for ``unit = 1`` (0.05 indoor, 0.15 for ETH in the MDGD paper); ``unit``
    rescales it for scans in another unit or scale (e.g. the voxel size ratio). ``sigma`` as from
    :func:`median_nn_distance`.
    """
    sigma = torch.as_tensor(sigma, dtype=torch.float64)
    return torch.nan_to_num(sigma, nan=float("inf")) < max_sigma * unit


def k_eff(k: int, n: int) -> int:
    """Partners per scan in the sparse graph: MDGD's ``int(min(k, N / 2))``, at least 1 (two scans still make a
    graph)."""
    return max(1, int(min(k, n / 2)))


def prior_weight(overlap, n_inliers):
    """SGHR's edge prior weight ``max(o, 1e-3) * max(#inliers, 1) / 100`` (docs/method.md §12.4), elementwise
    (arrays or tensors of the same shape)."""
    if isinstance(overlap, Tensor) or isinstance(n_inliers, Tensor):
        o = torch.as_tensor(overlap, dtype=torch.float64)
        return o.clamp_min(1e-3) * torch.as_tensor(n_inliers, dtype=torch.float64).clamp_min(1) / 100.0
    return np.maximum(np.asarray(overlap, dtype=np.float64), 1e-3) * np.maximum(n_inliers, 1) / 100.0


def usable_pairs(ok, n_inliers, min_inliers: int = MIN_INLIERS):
    """Which registrations may enter a pose graph: RANSAC succeeded *and* has ``min_inliers`` inliers (RANSAC
    reports success from 3; chance alignments of FPFH matches reach 5-8). Elementwise over arrays."""
    return np.asarray(ok, dtype=bool) & (np.asarray(n_inliers) >= min_inliers)


def select_edges(
    n: int,
    pairs: Tensor,
    mode: str = "full",
    score: Tensor | None = None,
    k: int = 10,
    sigma: Tensor | None = None,
    max_sigma: float = 0.05,
    unit: float = 1.0,
    both_ways: Tensor | None = None,
    missing: str = "raise",
) -> tuple[Tensor, Tensor, Tensor]:
    """Which directed edges a graph of the registered ``pairs (2, P)`` has: ``(edge_index (2, E), pair_id (E,),
    inverted (E,) bool)`` (edge ``e`` carries pair ``pair_id[e]``'s ``T_ij``, inverted where ``inverted[e]``).

    full/pruned: both directions of each kept pair (all ``j -> i`` first, then all ``i -> j``, in the pairs'
    order). sparse: the :func:`topk_edges` of ``score`` in their order, then both directions of the pairs marked in
    ``both_ways (P,)`` (pairs registered outside the top-k, e.g. to join groups). A top-k edge whose pair is not
    among ``pairs`` raises (``missing="raise"``) or is left out (``"drop"``: a failed registration).
    """
    if mode not in GRAPH_MODES:
        raise GraphError(f"unknown graph mode {mode!r}; use one of {GRAPH_MODES}")
    pairs = torch.as_tensor(pairs).long().reshape(2, -1)
    P = pairs.shape[1]
    if mode == "sparse":
        if score is None:
            raise GraphError("mode='sparse' needs score= (N, N), e.g. the predicted overlap")
        lookup = {}
        for p, (a, b) in enumerate(pairs.t().tolist()):
            lookup[(b, a)] = (p, False)  # edge b -> a carries T_ab
            lookup[(a, b)] = (p, True)  # edge a -> b carries T_ab^{-1}
        directed = [tuple(e) for e in topk_edges(score, k).t().tolist()]
        missed = [(s, t) for s, t in directed if (s, t) not in lookup]
        if missed and missing == "raise":
            s, t = missed[0]
            raise GraphError(
                f"top-k edge {s} -> {t} is not a registered pair ({len(missed)} missing): register "
                "unique_pairs(topk_edges(score, k)) first"
            )
        edges = [e for e in directed if e in lookup]
        if both_ways is not None:
            extra = [tuple(pairs[:, p].tolist()) for p in torch.nonzero(torch.as_tensor(both_ways)).flatten()]
            edges += [(b, a) for a, b in extra] + [(a, b) for a, b in extra]
        found = [lookup[e] for e in edges]
        edge_index = torch.tensor(edges, dtype=torch.long).reshape(-1, 2).t().contiguous()
        pid = torch.tensor([p for p, _ in found], dtype=torch.long)
        inv = torch.tensor([f for _, f in found], dtype=torch.bool)
        return edge_index, pid, inv
    keep = torch.ones(P, dtype=torch.bool)
    if mode == "pruned":
        if sigma is None:
            raise GraphError("mode='pruned' needs sigma= (P,), the median NN distance per pair")
        keep = pruned_mask(sigma, max_sigma, unit)
    kept = torch.nonzero(keep).flatten()
    a, b = pairs[0, kept], pairs[1, kept]
    edge_index = torch.cat((torch.stack((b, a)), torch.stack((a, b))), 1)
    inv = torch.cat((torch.zeros(len(kept), dtype=torch.bool), torch.ones(len(kept), dtype=torch.bool)))
    return edge_index, torch.cat((kept, kept)), inv


def pose_graph_from_edges(
    n: int,
    edge_index: Tensor,
    pair_id: Tensor,
    inverted: Tensor,
    rel_pose: Tensor,
    edge_conf: Tensor | None = None,
    pair_attrs: dict[str, Tensor] | None = None,
    gt_pose: Tensor | None = None,
    voxel_size: float | None = None,
    **node_attrs,
) -> PoseGraph:
    """The :class:`PoseGraph` of edges chosen by :func:`select_edges`: ``rel_pose (P, 4, 4)`` per pair (``T_ij``)
    becomes ``T_ts`` per edge; ``edge_conf (P, C)`` and ``pair_attrs`` (``(P, ...)`` each) are copied onto the edges
    of their pair. ``voxel_size`` given: ``scale`` = :func:`translation_scale` of the edges. ``node_attrs``: extra
    attributes stored as given (e.g. ``scan_ids (N,)``)."""
    rel_pose = torch.as_tensor(rel_pose)
    P = rel_pose.shape[0]
    rel = rel_pose[pair_id].clone()
    if inverted.any():
        rel[inverted] = se3_inverse(rel[inverted])
    extra = {}
    for name, val in (pair_attrs or {}).items():
        val = torch.as_tensor(val)
        if val.shape[0] != P:
            raise GraphError(f"pair_attrs[{name!r}] has {val.shape[0]} rows for {P} pairs")
        extra[name] = val[pair_id]
    dtype = rel_pose.dtype if rel_pose.is_floating_point() else torch.float32
    scale = None if voxel_size is None else translation_scale(rel, voxel_size)
    return PoseGraph.from_measurements(
        n, edge_index, rel, edge_conf=None if edge_conf is None else torch.as_tensor(edge_conf)[pair_id],
        gt_pose=gt_pose, dtype=dtype, scale=scale, **extra, **node_attrs,
    )


def build_pose_graph(
    n: int,
    pairs: Tensor,
    rel_pose: Tensor,
    edge_conf: Tensor | None = None,
    mode: str = "full",
    score: Tensor | None = None,
    k: int = 10,
    sigma: Tensor | None = None,
    max_sigma: float = 0.05,
    unit: float = 1.0,
    pair_attrs: dict[str, Tensor] | None = None,
    gt_pose: Tensor | None = None,
    both_ways: Tensor | None = None,
    missing: str = "raise",
    voxel_size: float | None = None,
) -> PoseGraph:
    """A :class:`PoseGraph` over ``n`` scans from registered pairs: the one graph builder of the library (the
    pipeline, the training items and the benchmarks all call it).

    Args:
        n: number of scans. pairs: ``(2, P)`` registered pairs ``(i, j)`` (any order, each pair once).
        rel_pose: ``(P, 4, 4)`` registered ``T_ij`` (maps ``j`` into ``i``).
        edge_conf: ``(P, C)`` per pair.
        mode: ``"full"`` | ``"pruned"`` (needs ``sigma (P,)``) | ``"sparse"`` (needs ``score (N, N)`` and ``k``).
        max_sigma, unit: Pruned threshold, see :func:`pruned_mask`.
        pair_attrs: extra per-pair tensors ``(P, ...)`` copied onto every edge of that pair under the same name
            (e.g. ``edge_weight``, ``is_outlier``).
        gt_pose: optional ``(n, 4, 4)`` scan->world ground truth.
        both_ways, missing: sparse only, see :func:`select_edges`.
        voxel_size: when given, ``scale`` = :func:`translation_scale` of the edges (at least 10 voxels).

    Returns:
        the edges of :func:`select_edges`; ``rel_pose`` is ``T_ij`` on ``j -> i`` and ``T_ij^{-1}`` on ``i -> j``.
    """
    pairs = torch.as_tensor(pairs).long().reshape(2, -1)
    rel_pose = torch.as_tensor(rel_pose)
    P = pairs.shape[1]
    if rel_pose.shape != (P, 4, 4):
        raise GraphError(f"rel_pose has shape {tuple(rel_pose.shape)} for {P} pairs, expected ({P}, 4, 4)")
    edge_index, pid, inv = select_edges(n, pairs, mode, score, k, sigma, max_sigma, unit, both_ways, missing)
    return pose_graph_from_edges(n, edge_index, pid, inv, rel_pose, edge_conf, pair_attrs, gt_pose, voxel_size)


def translation_scale(rel_pose, voxel_size: float | None = None) -> float:
    """A scene's translation scale: median ``|t|`` of its measured relative poses ``(E, 4, 4)`` (the lower middle
    value for even ``E``, torch's median), at least 10 voxels when ``voxel_size`` is given; 1 when every translation
    is zero. Networks see translations divided by it, so one model serves rooms and objects."""
    t = torch.as_tensor(rel_pose, dtype=torch.float64)[:, :3, 3].norm(dim=1)
    s = float(t.median()) if t.numel() else 0.0
    if voxel_size is not None:
        s = max(s, 10.0 * float(voxel_size))
    return s if s > 0 else 1.0


def components(n: int, pairs) -> np.ndarray:
    """Connected components of the ``pairs`` ``(i, j)`` of ``n`` scans: ``(n,)`` int, numbered by decreasing size (0 =
    largest), ties by smallest member."""
    import networkx as nx

    G = nx.Graph()
    G.add_nodes_from(range(n))
    G.add_edges_from(pairs)
    comps = sorted(nx.connected_components(G), key=lambda c: (-len(c), min(c)))
    out = np.zeros(n, dtype=np.int64)
    for c, members in enumerate(comps):
        out[list(members)] = c
    return out
