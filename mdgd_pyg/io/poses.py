"""``poses.json``: absolute scan -> world poses keyed by scan file name.

Layout::

    {"convention": "scan_to_world", "poses": {"<scan file name>": [[r00, r01, r02, t0], ..., [0, 0, 0, 1]]}}

``p_world = P @ [p_scan, 1]``. Files stating another convention are rejected rather than silently inverted.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from mdgd_pyg.errors import FormatError

__all__ = ["POSES_CONVENTION", "write_poses_json", "read_poses_json"]

POSES_CONVENTION = "scan_to_world"


def write_poses_json(
    path: str | Path, names: Sequence[str], poses: Iterable[np.ndarray] | np.ndarray
) -> None:
    """Write ``poses (N, 4, 4)`` (scan -> world) under the scan file ``names (N,)``; names must be unique."""
    mats = [np.asarray(P, dtype=np.float64) for P in poses]
    names = [str(n) for n in names]
    if len(mats) != len(names):
        raise ValueError(f"write_poses_json: {len(names)} names for {len(mats)} poses")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"write_poses_json: duplicate scan names {dup}")
    for n, P in zip(names, mats, strict=True):
        if P.shape != (4, 4) or not np.isfinite(P).all():
            raise ValueError(f"write_poses_json: pose of {n!r} is not a finite 4x4 matrix (shape {P.shape})")
    table = {n: P.tolist() for n, P in zip(names, mats, strict=True)}
    doc = {"convention": POSES_CONVENTION, "poses": table}
    Path(path).write_text(json.dumps(doc, indent=1) + "\n")


def read_poses_json(path: str | Path) -> dict[str, np.ndarray]:
    """Read ``{scan file name: (4, 4) float64 scan -> world}``; raises ``FormatError`` naming the file."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except OSError as err:
        raise FormatError(f"{path}: cannot read poses file ({err.strerror})") from err
    except json.JSONDecodeError as err:
        raise FormatError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(doc, dict) or "poses" not in doc:
        raise FormatError(f"{path}: expected {{'convention': 'scan_to_world', 'poses': {{...}}}}")
    conv = doc.get("convention")
    if conv != POSES_CONVENTION:
        raise FormatError(
            f"{path}: poses convention is {conv!r}; only {POSES_CONVENTION!r} (p_world = P p_scan) is read. "
            "Invert the matrices and set the convention to 'scan_to_world' if they map world -> scan."
        )
    if not isinstance(doc["poses"], dict):
        raise FormatError(f"{path}: 'poses' must map scan names to 4x4 matrices")
    out: dict[str, np.ndarray] = {}
    for name, M in doc["poses"].items():
        try:
            P = np.array(M, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise FormatError(f"{path}: pose of {name!r} is not numeric: {err}") from err
        if P.shape != (4, 4) or not np.isfinite(P).all():
            raise FormatError(f"{path}: pose of {name!r} is not a finite 4x4 matrix (shape {P.shape})")
        if not np.allclose(P[3], (0, 0, 0, 1), atol=1e-9):
            raise FormatError(f"{path}: pose of {name!r} has last row {P[3].tolist()}, expected [0, 0, 0, 1]")
        out[name] = P
    return out
