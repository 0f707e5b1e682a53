"""The registration pipeline: :func:`register_scans` composes the stages of :mod:`mdgd_pyg.pipeline.register`
(read, features, matching, overlap, graph, pairwise, init, sync, refine) and returns a
:class:`RegistrationResult`. Settings: :class:`~mdgd_pyg.config.PipelineConfig`.

The names below are imported on first use, so that importing the package imports no torch (``mdgd register``
reads the scans while torch imports, docs/architecture.md).
"""

import importlib

_LAZY = {  # name -> the module that defines it, imported on first use (see the docstring)
    "GRAPH_MODES": "mdgd_pyg.config",
    "MIN_INLIERS": "mdgd_pyg.config",
    "PipelineConfig": "mdgd_pyg.config",
    "PairStatistics": "mdgd_pyg.frontend.stages",
    "count_overlap_score": "mdgd_pyg.graph.scores",
    "register_scans": "mdgd_pyg.pipeline.register",
    "PairRecord": "mdgd_pyg.pipeline.result",
    "RegistrationResult": "mdgd_pyg.pipeline.result",
}

__all__ = ["register_scans", "RegistrationResult", "PairRecord", "PipelineConfig", "PairStatistics",
           "count_overlap_score", "GRAPH_MODES", "MIN_INLIERS"]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
