"""Front end: per-scan FPFH features, mutual-NN matching and its statistics, pairwise registration.

Typical use (one voxel size for the whole scan set)::

    feats = [compute_features(p, v, viewpoint=...) for p in scans]
    m = mutual_nn(feats[a].descriptors, feats[b].descriptors)
    stats = match_statistics(m, len(feats[a]), len(feats[b]), thresholds)   # thresholds: ecdf_thresholds(...)
    cons = geometric_consistency(feats[a].keypoints, feats[b].keypoints, m, v)
    res = register_pair(feats[a].keypoints, feats[b].keypoints, m, v, clique=cons.clique)   # res.T maps b into a

Open3D is imported inside the functions that need it.

The names below are imported on first use: the features (``descriptors``) need NumPy and Open3D only, matching and
RANSAC need torch (``mdgd register`` computes features while torch imports, docs/architecture.md).
"""

import importlib

_LAZY = {  # name -> the module that defines it, imported on first use (see the docstring)
    "ScanFeatures": "mdgd_pyg.frontend.descriptors",
    "compute_features": "mdgd_pyg.frontend.descriptors",
    "default_voxel_size": "mdgd_pyg.frontend.descriptors",
    "load_features_npz": "mdgd_pyg.frontend.descriptors",
    "DEFAULT_QUANTILES": "mdgd_pyg.frontend.matching",
    "MATCH_STAT_NAMES": "mdgd_pyg.frontend.matching",
    "Consistency": "mdgd_pyg.frontend.matching",
    "Matches": "mdgd_pyg.frontend.matching",
    "ecdf_thresholds": "mdgd_pyg.frontend.matching",
    "geometric_consistency": "mdgd_pyg.frontend.matching",
    "match_statistics": "mdgd_pyg.frontend.matching",
    "mutual_nn": "mdgd_pyg.frontend.matching",
    "PairResult": "mdgd_pyg.frontend.pairwise",
    "kabsch_batched": "mdgd_pyg.frontend.pairwise",
    "register_pair": "mdgd_pyg.frontend.pairwise",
}

__all__ = [
    "ScanFeatures",
    "default_voxel_size",
    "compute_features",
    "load_features_npz",
    "Matches",
    "mutual_nn",
    "DEFAULT_QUANTILES",
    "MATCH_STAT_NAMES",
    "ecdf_thresholds",
    "match_statistics",
    "Consistency",
    "geometric_consistency",
    "PairResult",
    "register_pair",
    "kabsch_batched",
]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
