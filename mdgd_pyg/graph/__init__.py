"""Pose-graph construction (full / pruned / top-k) and the maximum-spanning-tree initialiser."""

from mdgd_pyg.graph.construction import build_pose_graph, full_pairs, pruned_mask, topk_edges, unique_pairs
from mdgd_pyg.graph.spanning_tree import TreeInit, attach_tree_init, default_priority, spanning_tree_init

__all__ = [
    "full_pairs",
    "topk_edges",
    "unique_pairs",
    "pruned_mask",
    "build_pose_graph",
    "TreeInit",
    "spanning_tree_init",
    "attach_tree_init",
    "default_priority",
]
