"""Reading and writing scans, trajectory logs, pose graphs and pose files."""

from mdgd_pyg.io.logs import (
    PairLog,
    read_gt_info,
    read_gt_log,
    read_gt_overlap,
    write_gt_info,
    write_gt_log,
)

__all__ = ["PairLog", "read_gt_log", "write_gt_log", "read_gt_info", "write_gt_info", "read_gt_overlap"]
