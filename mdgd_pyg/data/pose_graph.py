r"""One scene's pose graph as a PyG :class:`~torch_geometric.data.Data`.

Edge convention (used by every layer and solver in the library): a directed edge ``e = (s -> t)`` is stored as
``edge_index[:, e] = [s, t]`` (PyG's ``source_to_target`` flow, so node ``t`` aggregates messages from ``s``) and
carries the measured relative pose

    ``rel_pose[e] = T_ts = P_t^{-1} P_s``  (maps points of scan ``s`` into the frame of scan ``t``),

the Open3D ``PoseGraphEdge(source, target, transformation)`` reading. A 3DMatch ``gt.log`` record ``i j`` (matrix
``T_ij``) is the edge ``j -> i``. Absolute poses ``P_i`` map scan ``i`` into the world.

Attributes (``N`` nodes, ``E`` edges; all optional except ``edge_index``, ``rel_pose`` and ``num_nodes``):

=================  ==============  ======================================================================
``edge_index``     ``(2, E)``      long, ``[source, target]``
``rel_pose``       ``(E, 4, 4)``   measured ``T_ts``
``edge_conf``      ``(E, C_e)``    confidence inputs, columns named by ``EDGE_CONF_NAMES`` by default
``init_pose``      ``(N, 4, 4)``   initial scan->world poses (e.g. spanning-tree initialiser)
``node_conf``      ``(N, C_n)``    absolute confidence inputs (e.g. cumulative product of s, hop count)
``gt_pose``        ``(N, 4, 4)``   ground-truth scan->world poses
``scale``          ``(1,)``        per-scene translation scale (metres); networks see ``t / scale``
``tree_parent``    ``(N,)``        parent node of each node in the initialiser's tree (root: itself)
``root``           ``(1,)``        root node of the initialiser's tree
=================  ==============  ======================================================================

``tree_parent`` and ``root`` are node indices: :meth:`PoseGraph.__inc__` offsets them when a
:class:`torch_geometric.loader.DataLoader` batches many scenes.
"""

from __future__ import annotations

from typing import Any

import networkx as nx
import numpy as np
import torch
from torch import Tensor
from torch_geometric.data import Data

from mdgd_pyg.geometry import relative_pose, se3_inverse

__all__ = ["PoseGraph", "EDGE_CONF_NAMES", "NODE_CONF_NAMES"]

EDGE_CONF_NAMES = ("overlap", "icr", "ipr")
NODE_CONF_NAMES = ("cum_weight", "hops")

_NODE_INDEX_ATTRS = ("tree_parent", "root")


def _t(x: Any, dtype=torch.float32) -> Tensor | None:
    if x is None:
        return None
    return torch.as_tensor(np.asarray(x) if not isinstance(x, Tensor) else x, dtype=dtype)


class PoseGraph(Data):
    """A pose graph of one scene (see the module docstring for the edge convention and attributes)."""

    def __inc__(self, key: str, value: Any, *args, **kwargs) -> Any:
        if key in _NODE_INDEX_ATTRS:
            return self.num_nodes
        return super().__inc__(key, value, *args, **kwargs)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_measurements(
        cls,
        num_nodes: int,
        edge_index: Any,
        rel_pose: Any,
        edge_conf: Any = None,
        init_pose: Any = None,
        gt_pose: Any = None,
        node_conf: Any = None,
        scale: float | None = None,
        dtype: torch.dtype = torch.float32,
        **extra: Any,
    ) -> PoseGraph:
        """Build from arrays (NumPy or torch); ``edge_index`` is ``(2, E)`` ``[source, target]``."""
        ei = torch.as_tensor(np.asarray(edge_index) if not isinstance(edge_index, Tensor) else edge_index)
        ei = ei.long().reshape(2, -1)
        if ei.numel() and (ei.min() < 0 or ei.max() >= num_nodes):
            raise ValueError(f"edge_index refers to nodes outside 0..{num_nodes - 1}")
        rel = _t(rel_pose, dtype).reshape(-1, 4, 4)
        if rel.shape[0] != ei.shape[1]:
            raise ValueError(f"rel_pose has {rel.shape[0]} matrices for {ei.shape[1]} edges")
        g = cls(edge_index=ei, rel_pose=rel, num_nodes=int(num_nodes), **extra)
        if edge_conf is not None:
            ec = _t(edge_conf, dtype)
            g.edge_conf = ec.reshape(ei.shape[1], -1)
        if init_pose is not None:
            g.init_pose = _t(init_pose, dtype).reshape(num_nodes, 4, 4)
        if gt_pose is not None:
            g.gt_pose = _t(gt_pose, dtype).reshape(num_nodes, 4, 4)
        if node_conf is not None:
            g.node_conf = _t(node_conf, dtype).reshape(num_nodes, -1)
        if scale is not None:
            g.scale = torch.tensor([float(scale)], dtype=dtype)
        return g

    # ------------------------------------------------------------------ derived quantities
    def gt_rel_pose(self) -> Tensor:
        """Ground-truth ``T_ts = P_t^{-1} P_s`` per edge ``(E, 4, 4)``; needs ``gt_pose``."""
        if getattr(self, "gt_pose", None) is None:
            raise AttributeError("this PoseGraph has no gt_pose")
        s, t = self.edge_index
        return relative_pose(self.gt_pose[t], self.gt_pose[s])

    def with_reverse_edges(self) -> PoseGraph:
        """A copy where every edge ``s -> t`` also appears as ``t -> s`` (inverse pose, same confidence).

        Edges whose reverse is already present are not duplicated.
        """
        s, t = self.edge_index
        n = self.num_nodes
        have = set((s * n + t).tolist())
        keep = torch.tensor(
            [int(b) * n + int(a) not in have for a, b in zip(s.tolist(), t.tolist(), strict=True)], dtype=torch.bool
        )
        out = self.clone()
        out.edge_index = torch.cat((self.edge_index, self.edge_index[:, keep].flip(0)), 1)
        out.rel_pose = torch.cat((self.rel_pose, se3_inverse(self.rel_pose[keep])), 0)
        for key in self.edge_attrs():
            if key in ("edge_index", "rel_pose"):
                continue
            val = self[key]
            if isinstance(val, Tensor) and val.shape[:1] == (self.num_edges,):
                out[key] = torch.cat((val, val[keep]), 0)
        return out

    # ------------------------------------------------------------------ networkx bridge
    def to_networkx(self) -> nx.DiGraph:
        """A ``networkx.DiGraph``: edge ``(s, t)`` has ``rel_pose`` (4x4 ndarray, maps s into t) and ``edge_conf``;
        nodes have ``init_pose``/``gt_pose``/``node_conf`` where present. Parallel edges keep the last one."""
        G = nx.DiGraph()
        for i in range(self.num_nodes):
            attrs = {}
            for key in ("init_pose", "gt_pose", "node_conf"):
                val = getattr(self, key, None)
                if val is not None:
                    attrs[key] = val[i].detach().cpu().numpy()
            G.add_node(i, **attrs)
        ec = getattr(self, "edge_conf", None)
        for e, (s, t) in enumerate(self.edge_index.t().tolist()):
            attrs = {"rel_pose": self.rel_pose[e].detach().cpu().numpy()}
            if ec is not None:
                attrs["edge_conf"] = ec[e].detach().cpu().numpy()
            G.add_edge(s, t, **attrs)
        return G

    @classmethod
    def from_networkx(cls, G: nx.Graph, dtype: torch.dtype = torch.float32) -> PoseGraph:
        """Inverse of :meth:`to_networkx`. Nodes must be ``0..N-1``. An undirected graph's edge ``(u, v)`` is read
        as ``u -> v`` (its ``rel_pose`` must map u into v)."""
        n = G.number_of_nodes()
        if sorted(G.nodes) != list(range(n)):
            raise ValueError(
                "from_networkx needs nodes labelled 0..N-1; relabel with nx.convert_node_labels_to_integers"
            )
        edges = list(G.edges(data=True))
        ei = np.array([[u for u, _, _ in edges], [v for _, v, _ in edges]], dtype=np.int64).reshape(2, -1)
        rel = np.stack([d["rel_pose"] for _, _, d in edges]) if edges else np.zeros((0, 4, 4))
        ec = np.stack([d["edge_conf"] for _, _, d in edges]) if edges and "edge_conf" in edges[0][2] else None

        def node_stack(key):
            if n and all(key in G.nodes[i] for i in range(n)):
                return np.stack([G.nodes[i][key] for i in range(n)])
            return None

        return cls.from_measurements(
            n,
            ei,
            rel,
            edge_conf=ec,
            init_pose=node_stack("init_pose"),
            gt_pose=node_stack("gt_pose"),
            node_conf=node_stack("node_conf"),
            dtype=dtype,
        )
