"""mdgd-pyg: learned multiview point cloud registration (MDGD, Li et al., RA-L 2024) in PyTorch Geometric.

``register_scans`` and ``RegistrationResult`` (the pipeline, Open3D front end) are imported on first use, so
``import mdgd_pyg`` stays fast.
"""

from mdgd_pyg.data.pose_graph import PoseGraph

__version__ = "0.1.0"
__all__ = ["PoseGraph", "register_scans", "RegistrationResult", "__version__"]

_LAZY = {"register_scans": "mdgd_pyg.pipeline", "RegistrationResult": "mdgd_pyg.pipeline"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'mdgd_pyg' has no attribute {name!r}")
