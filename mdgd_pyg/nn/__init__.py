"""Learned modules of MDGD as reusable PyG layers (docs/method.md §3, §6, §7)."""

from mdgd_pyg.nn.conv import ConfidenceAttentionConv
from mdgd_pyg.nn.losses import MotionLoss, loss_pairs, motion_loss, overlap_loss
from mdgd_pyg.nn.mlp import MLP, GRUCell, InvertedResidual
from mdgd_pyg.nn.overlap_net import OverlapNet
from mdgd_pyg.nn.refine import refine_rotations, refine_translations
from mdgd_pyg.nn.rot_net import RotationSyncNet
from mdgd_pyg.nn.sync_net import MotionSyncNet, SyncOutput, SyncRound
from mdgd_pyg.nn.updates import AbsoluteUpdate, RelativeUpdate

__all__ = [
    "ConfidenceAttentionConv",
    "MLP",
    "GRUCell",
    "InvertedResidual",
    "OverlapNet",
    "refine_rotations",
    "refine_translations",
    "MotionSyncNet",
    "RotationSyncNet",
    "SyncOutput",
    "SyncRound",
    "AbsoluteUpdate",
    "RelativeUpdate",
    "MotionLoss",
    "motion_loss",
    "overlap_loss",
    "loss_pairs",
]
