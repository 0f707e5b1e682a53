"""mdgd-pyg: learned multiview point cloud registration (MDGD, Li et al., RA-L 2024) in PyTorch Geometric.

Heavy submodules (Open3D front end, networks) are imported lazily so ``import mdgd_pyg`` stays fast.
"""

from mdgd_pyg.data.pose_graph import PoseGraph

__version__ = "0.1.0"
__all__ = ["PoseGraph", "__version__"]
