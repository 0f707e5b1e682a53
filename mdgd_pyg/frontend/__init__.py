"""Front end: per-scan FPFH features, mutual-NN matching and its statistics, pairwise registration.

Typical use (one voxel size for the whole scan set)::

    feats = [compute_features(p, v, viewpoint=...) for p in scans]
    m = mutual_nn(feats[a].descriptors, feats[b].descriptors)
    stats = match_statistics(m, len(feats[a]), len(feats[b]), thresholds)   # thresholds: ecdf_thresholds(...)
    cons = geometric_consistency(feats[a].keypoints, feats[b].keypoints, m, v)
    res = register_pair(feats[a].keypoints, feats[b].keypoints, m, v, clique=cons.clique)   # res.T maps b into a

Open3D is imported inside the functions that need it.
"""

from mdgd_pyg.frontend.descriptors import ScanFeatures, compute_features, default_voxel_size, load_features_npz
from mdgd_pyg.frontend.matching import (
    DEFAULT_QUANTILES,
    MATCH_STAT_NAMES,
    Consistency,
    Matches,
    ecdf_thresholds,
    geometric_consistency,
    match_statistics,
    mutual_nn,
)
from mdgd_pyg.frontend.pairwise import PairResult, kabsch_batched, register_pair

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
