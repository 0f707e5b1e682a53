"""Data containers: the pose graph of one scene as a PyG ``Data``."""

from mdgd_pyg.data.pose_graph import EDGE_CONF_NAMES, NODE_CONF_NAMES, PoseGraph

__all__ = ["PoseGraph", "EDGE_CONF_NAMES", "NODE_CONF_NAMES"]
