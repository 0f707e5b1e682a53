"""The read stage: the caller's scans (files, ``(K, 3)`` arrays, Open3D point clouds) as validated points.

Unreadable files, empty scans and scans without finite points are skipped with a note (``on_bad_input="skip"``)
or raise (``"raise"``); rows with NaN/inf are dropped (note); the same file given twice is used once.
"""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mdgd_pyg.config import MIN_POINTS
from mdgd_pyg.errors import ScanReadError

__all__ = ["ScanInputs", "read_inputs", "as_points", "input_label"]


@dataclass
class ScanInputs:
    """The usable inputs, in input order: ``points[k]`` (``(K, 3)`` float64) of input ``kept[k]``, named
    ``names[k]``, with the caller's or the cloud's normals ``normals[k]`` (``None``: estimated)."""

    points: list[np.ndarray]
    normals: list[np.ndarray | None]
    names: list[str]
    kept: list[int]
    skipped: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def check_enough(self) -> None:
        """Raise :class:`~mdgd_pyg.errors.ScanReadError` naming what was skipped when fewer than 2 scans are usable."""
        if len(self.points) < 2:
            why = "; ".join(r if r.startswith(f"{s}:") else f"{s}: {r}"  # readers' errors name the file already
                            for s, r in self.skipped if r != "duplicate")
            raise ScanReadError(f"need at least 2 usable scans to register, got {len(self.points)}"
                                + (f" ({why})" if why else ""))

    def select(self, keep: Sequence[int]) -> ScanInputs:
        """The inputs at positions ``keep`` (skips and notes kept)."""
        return ScanInputs([self.points[i] for i in keep], [self.normals[i] for i in keep],
                          [self.names[i] for i in keep], [self.kept[i] for i in keep], self.skipped, self.notes)


def as_points(arr: Any, name: str) -> np.ndarray:
    """Validate a caller's array: ``(K, 3)``, finite rows only, at least ``MIN_POINTS``."""
    pts = np.asarray(arr, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ScanReadError(f"{name}: expected an array of shape (K, 3), got {pts.shape}")
    finite = np.isfinite(pts).all(1)
    if not finite.any():
        raise ScanReadError(f"{name}: no finite points (empty, or all NaN/inf); drop this scan")
    if not finite.all():
        pts = pts[finite]
    if len(pts) < MIN_POINTS:
        raise ScanReadError(f"{name}: only {len(pts)} finite points; a scan needs at least {MIN_POINTS}")
    return pts


def _is_path(item: Any) -> bool:
    return isinstance(item, (str, Path))


def default_names(scans: Sequence[Any]) -> list[str]:
    """File names for paths (:func:`~mdgd_pyg.io.scans.scan_display_names`), ``scan_<k>`` for the others."""
    from mdgd_pyg.io.scans import scan_display_names

    paths = [k for k, s in enumerate(scans) if _is_path(s)]
    shown = dict(zip(paths, scan_display_names([scans[k] for k in paths]), strict=True))
    return [shown.get(k, f"scan_{k}") for k in range(len(scans))]


def input_label(item: Any, name: str) -> str:
    """How messages name an input: its path as given, else its name."""
    return str(item) if _is_path(item) else name


def _read_one(item: Any, label: str, notes: list[str]) -> tuple[np.ndarray, np.ndarray | None]:
    from mdgd_pyg.io.open3d_interop import cloud_arrays, is_open3d_cloud
    from mdgd_pyg.io.scans import read_scan

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if _is_path(item):
            raw, normals = read_scan(item), None
        elif is_open3d_cloud(item):
            raw, normals = cloud_arrays(item, label)
        else:
            raw, normals = item, None
    notes.extend(str(w.message) for w in caught)  # e.g. "dropped 12 points with NaN/inf": keep them in the report
    pts = as_points(raw, label)
    if normals is not None and len(normals) != len(pts):
        normals = None
    return pts, normals


def read_inputs(scans: Sequence[Any], names: Sequence[str] | None, on_bad_input: str) -> ScanInputs:
    """Read and validate the inputs (see the module docstring); :meth:`ScanInputs.check_enough` says whether
    enough of them are usable."""
    names = list(names) if names is not None else default_names(scans)
    out = ScanInputs([], [], [], [])
    seen_paths: set[str] = set()
    seen_content: dict[str, str] = {}
    for k, item in enumerate(scans):
        name, label = names[k], input_label(item, names[k])
        if _is_path(item):
            key = str(Path(item).expanduser().resolve())
            if key in seen_paths:
                out.skipped.append((label, "duplicate"))
                out.notes.append(f"{label}: given more than once; using it once")
                continue
            seen_paths.add(key)
        try:
            pts, normals = _read_one(item, label, out.notes)
        except ScanReadError as err:
            if on_bad_input == "raise":
                raise
            out.skipped.append((label, str(err)))
            out.notes.append(f"skipped {err}")
            continue
        digest = hashlib.sha1(np.ascontiguousarray(pts).tobytes()).hexdigest()
        if digest in seen_content:
            out.notes.append(f"{label}: same points as {seen_content[digest]}; both kept (they register to the "
                             "identity)")
        seen_content.setdefault(digest, label)
        if name in out.names:  # the caller gave two inputs one name
            name = f"{name}_{k}"
        out.points.append(pts)
        out.normals.append(normals)
        out.names.append(name)
        out.kept.append(k)
    return out
