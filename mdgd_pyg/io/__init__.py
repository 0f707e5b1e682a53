"""Reading and writing scans, trajectory logs, pose graphs and pose files (see docs/conventions.md).

The names below are imported on first use: reading a scan (``mdgd_pyg.io.scans``) imports neither torch nor
PyTorch Geometric, which ``mdgd_pyg.io.g2o`` needs (``mdgd register`` reads while they import, docs/architecture.md).
"""

import importlib

_LAZY = {  # name -> the module that defines it, imported on first use (see the docstring)
    "PoseGraphFile": "mdgd_pyg.io.g2o",
    "read_g2o": "mdgd_pyg.io.g2o",
    "read_pose_graph_file": "mdgd_pyg.io.g2o",
    "read_toro": "mdgd_pyg.io.g2o",
    "se_sync_cost": "mdgd_pyg.io.g2o",
    "write_g2o": "mdgd_pyg.io.g2o",
    "write_toro": "mdgd_pyg.io.g2o",
    "PairLog": "mdgd_pyg.io.logs",
    "read_gt_info": "mdgd_pyg.io.logs",
    "read_gt_log": "mdgd_pyg.io.logs",
    "read_gt_overlap": "mdgd_pyg.io.logs",
    "write_gt_info": "mdgd_pyg.io.logs",
    "write_gt_log": "mdgd_pyg.io.logs",
    "read_poses_json": "mdgd_pyg.io.poses",
    "write_poses_json": "mdgd_pyg.io.poses",
    "RotationAveragingData": "mdgd_pyg.io.rotavg",
    "read_1dsfm": "mdgd_pyg.io.rotavg",
    "read_cg_mat": "mdgd_pyg.io.rotavg",
    "write_1dsfm": "mdgd_pyg.io.rotavg",
    "SCAN_SUFFIXES": "mdgd_pyg.io.scans",
    "Scan": "mdgd_pyg.io.scans",
    "read_scan": "mdgd_pyg.io.scans",
    "read_scan_data": "mdgd_pyg.io.scans",
    "read_stanford_conf": "mdgd_pyg.io.scans",
    "write_ply": "mdgd_pyg.io.scans",
}

__all__ = [
    "PairLog", "read_gt_log", "write_gt_log", "read_gt_info", "write_gt_info", "read_gt_overlap",
    "Scan", "SCAN_SUFFIXES", "read_scan", "read_scan_data", "write_ply", "read_stanford_conf",
    "PoseGraphFile", "read_g2o", "write_g2o", "read_toro", "write_toro", "read_pose_graph_file",
    "se_sync_cost",
    "read_poses_json", "write_poses_json",
    "RotationAveragingData", "read_cg_mat", "read_1dsfm", "write_1dsfm",
]  # fmt: skip


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
