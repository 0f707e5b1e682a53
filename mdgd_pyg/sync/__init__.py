r"""Classical synchronisation: absolute poses from a pose graph of relative measurements.

``synchronize(graph, method)`` with ``method`` one of :data:`METHODS`: ``eig-se3`` (Arrigoni et al. spectral
SE(3)), ``spectral`` (weighted spectral rotations + LS translations), ``rotavg`` (Chatterjee-Govindu L1RA + IRLS
L1/2), ``l1-irls``, ``hr-irls`` (SGHR history reweighting), ``hara`` (Lee-Civera), ``gtsam`` (robust LM; optional
dependency), ``mdgd``, the learned MotionSyncNet with the shipped weights, ``mdgd-rot``, the learned camera-rotation
synchroniser (docs/method.md §22), and ``lits`` / ``lits-rot``, the learned peer
(Yew & Lee 2021) with its authors' weights. New methods are added with
:func:`register_method`.
"""

from mdgd_pyg.sync import learned as _learned  # noqa: F401  (registers "mdgd", the learned synchroniser)
from mdgd_pyg.sync import learned_rot as _learned_rot  # noqa: F401  (registers "mdgd-rot", camera rotations)
from mdgd_pyg.sync import lits as _lits  # noqa: F401  (registers "lits" and "lits-rot", LITS with its weights)
from mdgd_pyg.sync import methods as _methods  # noqa: F401  (registers the built-in methods)
from mdgd_pyg.sync import shonan as _shonan  # noqa: F401  (registers "shonan", GTSAM Shonan averaging)
from mdgd_pyg.sync.api import METHODS, SyncResult, build_problems, register_method, synchronize, synchronize_components
from mdgd_pyg.sync.problem import SyncOutput, SyncProblem, se_sync_weights

__all__ = [
    "synchronize",
    "synchronize_components",
    "SyncResult",
    "METHODS",
    "register_method",
    "SyncProblem",
    "SyncOutput",
    "build_problems",
    "se_sync_weights",
]
