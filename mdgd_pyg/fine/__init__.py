"""Fine registration: the poses to the geometric optimum of all overlaps jointly (docs/method.md §15)."""

from mdgd_pyg.fine.result import FinePair, FineResult

__all__ = ["FinePair", "FineResult"]
