r"""Shipped weights: ``overlap.pt`` (OverlapNet), ``sync.pt`` (MotionSyncNet), ``provenance.json`` (how they were
made, with validation numbers), ``measurement_model.json`` (front-end outcome tables for the semi-real benchmark).

They were trained on synthetic scenes only (``mdgd train all``, docs/training.md), with the library's FPFH front
end, so they match :func:`mdgd_pyg.pipeline.register_scans` and not the authors' YOHO-based checkpoints.
Nothing here touches the network.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from mdgd_pyg.errors import FormatError

__all__ = ["WEIGHTS_DIR", "load_pretrained", "load_overlap_net", "load_sync_net", "load_rot_net", "predict_overlap",
           "provenance", "default_overlap_net", "set_default_overlap_net", "measurement_model"]

WEIGHTS_DIR = Path(__file__).resolve().parent


def _load(path: Path, cls):
    from mdgd_pyg.nn.checkpoint import load_checkpoint

    if not path.exists():
        raise FormatError(f"{path}: no weights there; train them with 'mdgd train all' (docs/training.md)")
    ck = load_checkpoint(path)
    if ck["class"] != cls.__name__:
        raise FormatError(f"{path}: holds a {ck['class']}, expected {cls.__name__}")
    model = cls(**ck["kwargs"])
    model.load_state_dict(ck["state_dict"])
    model.eval()
    return model


def load_overlap_net(path: str | Path | None = None):
    """The shipped (or the given) :class:`~mdgd_pyg.nn.OverlapNet`, in eval mode."""
    from mdgd_pyg.nn.overlap_net import OverlapNet

    return _load(Path(path) if path is not None else WEIGHTS_DIR / "overlap.pt", OverlapNet)


def load_sync_net(path: str | Path | None = None):
    """The shipped (or the given) :class:`~mdgd_pyg.nn.MotionSyncNet`, in eval mode."""
    from mdgd_pyg.nn.sync_net import MotionSyncNet

    return _load(Path(path) if path is not None else WEIGHTS_DIR / "sync.pt", MotionSyncNet)


def load_rot_net(path: str | Path | None = None):
    """The shipped (or the given) :class:`~mdgd_pyg.nn.RotationSyncNet` (``rot.pt``, provenance in
    ``rot_provenance.json``), in eval mode."""
    from mdgd_pyg.nn.rot_net import RotationSyncNet

    return _load(Path(path) if path is not None else WEIGHTS_DIR / "rot.pt", RotationSyncNet)


def load_pretrained(directory: str | Path | None = None):
    """``(OverlapNet, MotionSyncNet)`` from ``directory`` (default: the shipped weights), both in eval mode.

    The OverlapNet takes the 11 features of :func:`mdgd_pyg.nn.overlap_features.overlap_features`; use
    :func:`predict_overlap` to score a scene.
    """
    d = Path(directory) if directory is not None else WEIGHTS_DIR
    return load_overlap_net(d / "overlap.pt"), load_sync_net(d / "sync.pt")


_DEFAULT_OVERLAP: dict = {}


def default_overlap_net():
    """The OverlapNet that :func:`predict_overlap` uses without ``model=``: the shipped one, loaded once."""
    if "overlap" not in _DEFAULT_OVERLAP:
        _DEFAULT_OVERLAP["overlap"] = load_overlap_net()
    return _DEFAULT_OVERLAP["overlap"]


def set_default_overlap_net(model) -> None:
    """Use ``model`` wherever no OverlapNet is given (e.g. ``register_scans(overlap="learned")``); ``None`` goes
    back to the shipped weights."""
    _DEFAULT_OVERLAP.pop("overlap", None)
    if model is not None:
        _DEFAULT_OVERLAP["overlap"] = model


def predict_overlap(stats: dict, model=None) -> np.ndarray:
    """Learned overlap score ``(N, N)`` (symmetric, zero diagonal) from the ``stats`` dict of
    :func:`mdgd_pyg.pipeline.register_scans` (``n_matches``, ``consistency``, ``match_stats``, ``n_keypoints``).

    ``model``: an OverlapNet (default: the shipped one).
    """
    from mdgd_pyg.nn.overlap_features import overlap_features

    net = default_overlap_net() if model is None else model
    x = torch.from_numpy(overlap_features(stats))
    was_training = net.training
    net.eval()
    with torch.no_grad():
        o = net(x).double().numpy()
    net.train(was_training)
    o = 0.5 * (o + o.T)
    np.fill_diagonal(o, 0.0)
    return o


def provenance(directory: str | Path | None = None) -> dict:
    """The ``provenance.json`` next to the weights."""
    p = (Path(directory) if directory is not None else WEIGHTS_DIR) / "provenance.json"
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError) as err:
        raise FormatError(f"{p}: cannot read provenance ({err})") from err


def measurement_model(directory: str | Path | None = None) -> dict:
    """The ``measurement_model.json`` next to the weights, parsed (its format: :mod:`mdgd_pyg.train.measurement_model`;
    the learned synchroniser's confidence fallback reads its rows, :mod:`mdgd_pyg.sync.confidence`)."""
    p = (Path(directory) if directory is not None else WEIGHTS_DIR) / "measurement_model.json"
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError) as err:
        raise FormatError(f"{p}: cannot read the measurement model ({err}); make it with 'mdgd train overlap'") \
            from err
