"""Reading and writing scans (point clouds), and Stanford ``.conf`` poses.

Formats, chosen by suffix (case-insensitive):

* ``.ply``: ASCII or binary (little / big endian), read here with NumPy: only the ``vertex`` element is
  used, so files with further elements (faces, the Stanford range scans' ``range_grid``) read fine.
  Properties ``x y z``, optional ``red green blue`` (colours) and ``nx ny nz`` (normals).
* ``.pcd``: through Open3D.
* ``.xyz``, ``.txt``, ``.csv``, ``.pts``: text columns separated by whitespace or commas, the first 3 are
  ``x y z``; lines starting with ``#`` and lines that are not numbers (headers) are skipped.
* ``.npy``: an array ``(N, 3+)``; the first 3 columns are ``x y z``.

Rows holding NaN or inf coordinates are dropped with a warning naming the file and the count. Every failure
raises :class:`~mdgd_pyg.errors.ScanReadError` naming the file.
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mdgd_pyg.errors import FormatError, ScanReadError
from mdgd_pyg.geometry import finite_rows, make_se3, quaternion_to_matrix

__all__ = ["Scan", "SCAN_SUFFIXES", "read_scan", "read_scan_data", "write_ply", "read_stanford_conf",
           "scan_display_names"]

SCAN_SUFFIXES = (".ply", ".pcd", ".xyz", ".txt", ".csv", ".pts", ".npy")


@dataclass
class Scan:
    """A point cloud: ``points (K, 3)`` float64; ``colors (K, 3)`` float64 in ``[0, 1]`` and
    ``normals (K, 3)`` float64 where the file has them."""

    points: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)


def read_scan(path: str | Path, notes: list[str] | None = None) -> np.ndarray:
    """Read the points of a scan file: ``(K, 3)`` float64, finite. See the module docstring for formats;
    ``notes``: see :func:`read_scan_data`."""
    return read_scan_data(path, notes).points


def read_scan_data(path: str | Path, notes: list[str] | None = None) -> Scan:
    """Read a scan with its colours and normals where present (see :class:`Scan`). What would be a warning (rows
    dropped for NaN/inf) is appended to ``notes`` instead when a list is given: a job on a thread must not touch
    the process-wide warnings state (``warnings.catch_warnings`` is not thread-safe)."""
    path = Path(path)
    if not path.is_file():
        raise ScanReadError(f"{path}: no such scan file" + (" (it is a directory)" if path.is_dir() else ""))
    suffix = path.suffix.lower()
    readers = {".ply": _read_ply, ".pcd": _read_pcd, ".npy": _read_npy}
    if suffix in (".xyz", ".txt", ".csv", ".pts"):
        reader = _read_text
    elif suffix in readers:
        reader = readers[suffix]
    else:
        raise ScanReadError(f"{path}: unknown scan format {suffix!r}; use one of {', '.join(SCAN_SUFFIXES)}")
    try:
        scan = reader(path)
    except ScanReadError:
        raise
    except (OSError, ValueError, UnicodeDecodeError, IndexError) as err:
        raise ScanReadError(f"{path}: cannot read as {suffix[1:].upper()}: {err}") from err
    return _clean(path, scan, notes)


def _clean(path: Path, scan: Scan, notes: list[str] | None = None) -> Scan:
    pts = np.asarray(scan.points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ScanReadError(f"{path}: expected (K, 3) points, got shape {pts.shape}")
    if len(pts) == 0:
        raise ScanReadError(f"{path}: the scan holds no points")
    ok = finite_rows(pts)
    if not ok.all():
        n_bad = int((~ok).sum())
        if n_bad == len(pts):
            raise ScanReadError(f"{path}: none of its {len(pts)} points has finite coordinates")
        msg = f"{path}: dropped {n_bad} of {len(pts)} points with NaN/inf coordinates"
        if notes is None:
            warnings.warn(msg, stacklevel=3)
        else:
            notes.append(msg)
    colors = None if scan.colors is None else np.asarray(scan.colors, dtype=np.float64)[ok]
    normals = None if scan.normals is None else np.asarray(scan.normals, dtype=np.float64)[ok]
    return Scan(np.ascontiguousarray(pts[ok]), colors, normals)


def scan_display_names(items: Sequence[str | Path]) -> list[str]:
    """The name of each scan file in the outputs (``poses.json`` keys, ``report.json``, ``graph.g2o`` comments).

    The file name with its suffix (``bun000.ply``), as README and docs/conventions.md promise. Inputs that share
    a file name are told apart by their path relative to the deepest folder they have in common (``a/scan.ply``,
    ``b/scan.ply`` for ``data/a/scan.ply`` and ``data/b/scan.ply``), with ``/`` separators on every platform.
    The same file given twice (even spelled differently) gets the same name twice: the pipeline uses it once.
    Paths are made absolute (``os.path.abspath``, symbolic links not followed) to find the common folder; where
    there is none (different drives), the absolute path is the name. Reads nothing from disk.
    """
    paths = [Path(os.path.abspath(os.path.expanduser(str(p)))) for p in items]
    groups: dict[str, list[int]] = {}
    for k, p in enumerate(paths):
        groups.setdefault(p.name, []).append(k)
    names = [p.name for p in paths]
    for idx in groups.values():
        if len({paths[k] for k in idx}) < 2:  # one file (possibly given more than once)
            continue
        try:
            root = os.path.commonpath([str(paths[k].parent) for k in idx])
        except ValueError:  # no common folder (e.g. different Windows drives)
            root = None
        for k in idx:
            names[k] = paths[k].as_posix() if root is None else paths[k].relative_to(root).as_posix()
    return names


# ------------------------------------------------------------------------------------------------------ PLY
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list[tuple[str, str]]  # (name, numpy type); list properties have type "list"


def _parse_ply_header(path: Path, raw: bytes) -> tuple[str, list[_PlyElement], int]:
    end = re.search(rb"end_header[ \t]*\r?\n", raw)
    if not raw.startswith(b"ply") or end is None:
        raise ScanReadError(f"{path}: not a PLY file (no 'ply' magic or no 'end_header')")
    fmt, elements = "", []
    for line in raw[: end.start()].decode("ascii", "replace").splitlines()[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append(_PlyElement(tok[1], int(tok[2]), []))
        elif tok[0] == "property" and elements:
            if tok[1] == "list":
                elements[-1].props.append((tok[-1], "list"))
            elif tok[1] in _PLY_TYPES:
                elements[-1].props.append((tok[2], _PLY_TYPES[tok[1]]))
            else:
                raise ScanReadError(f"{path}: unknown PLY property type {tok[1]!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ScanReadError(f"{path}: unknown PLY format {fmt!r}")
    return fmt, elements, end.end()


def _read_ply(path: Path) -> Scan:
    raw = path.read_bytes()
    fmt, elements, body = _parse_ply_header(path, raw)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise ScanReadError(f"{path}: PLY file has no 'vertex' element")
    k = names.index("vertex")
    vertex = elements[k]
    if any(t == "list" for _, t in vertex.props):
        raise ScanReadError(f"{path}: PLY 'vertex' element has list properties; not supported")
    prop_names = [n for n, _ in vertex.props]
    if not {"x", "y", "z"} <= set(prop_names):
        raise ScanReadError(f"{path}: PLY vertices lack x, y, z (properties: {', '.join(prop_names)})")
    if vertex.count == 0:
        raise ScanReadError(f"{path}: the scan holds no points")
    if fmt == "ascii":
        # One element per line; skip the lines of the elements before the vertices.
        skip = sum(e.count for e in elements[:k])
        lines = raw[body:].split(b"\n", skip + vertex.count)[skip : skip + vertex.count]
        if len(lines) < vertex.count:
            raise ScanReadError(f"{path}: PLY declares {vertex.count} vertices, has {len(lines)} lines")
        values = np.array(b" ".join(lines).split(), dtype=np.float64)
        if values.size != vertex.count * len(prop_names):
            raise ScanReadError(f"{path}: PLY vertex lines do not hold {len(prop_names)} values each")
        table = values.reshape(vertex.count, len(prop_names))
        col = {n: table[:, i] for i, n in enumerate(prop_names)}
    else:
        if any(t == "list" for e in elements[:k] for _, t in e.props):
            raise ScanReadError(f"{path}: binary PLY with list elements before the vertices is not supported")
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(n, order + t) for n, t in vertex.props])
        before = elements[:k]
        offset = body + sum(e.count * np.dtype([(n, order + t) for n, t in e.props]).itemsize for e in before)
        if len(raw) < offset + vertex.count * dtype.itemsize:
            raise ScanReadError(f"{path}: binary PLY is truncated ({len(raw)} bytes)")
        rec = np.frombuffer(raw, dtype=dtype, count=vertex.count, offset=offset)
        col = {n: rec[n] for n in prop_names}
    points = np.stack([col["x"], col["y"], col["z"]], 1).astype(np.float64)
    colors = normals = None
    if {"red", "green", "blue"} <= col.keys():
        rgb = np.stack([col["red"], col["green"], col["blue"]], 1).astype(np.float64)
        colors = rgb / 255.0 if rgb.max(initial=0) > 1.0 or col["red"].dtype.kind in "iu" else rgb
    if {"nx", "ny", "nz"} <= col.keys():
        normals = np.stack([col["nx"], col["ny"], col["nz"]], 1).astype(np.float64)
    return Scan(points, colors, normals)


# --------------------------------------------------------------------------------------------------- others
def _read_pcd(path: Path) -> Scan:
    import open3d as o3d

    header = path.read_bytes()[:4096].decode("ascii", "replace")
    m = re.search(r"^POINTS\s+(\d+)", header, re.MULTILINE)
    if m is None:
        raise ScanReadError(f"{path}: not a PCD file (no POINTS line in the header)")
    if int(m.group(1)) == 0:
        raise ScanReadError(f"{path}: the scan holds no points")
    pcd = o3d.io.read_point_cloud(str(path), format="pcd")
    if len(pcd.points) == 0:
        raise ScanReadError(f"{path}: Open3D could not read this PCD file (it declares {m.group(1)} points)")
    return Scan(
        np.asarray(pcd.points),
        np.asarray(pcd.colors) if pcd.has_colors() else None,
        np.asarray(pcd.normals) if pcd.has_normals() else None,
    )


_NUMBER_LINE = re.compile(r"^\s*([-+.\d]|nan|inf)", re.IGNORECASE)


def _read_text(path: Path) -> Scan:
    rows = []
    for ln in path.read_text(errors="replace").splitlines():
        if not _NUMBER_LINE.match(ln):  # blank, comment or header line
            continue
        tok = ln.replace(",", " ").split()
        if len(tok) < 3:
            raise ScanReadError(f"{path}: line {ln!r} has fewer than 3 columns (x y z)")
        rows.append(tok[:3])
    if not rows:
        raise ScanReadError(f"{path}: the scan holds no points")
    return Scan(np.array(rows, dtype=np.float64))


def _read_npy(path: Path) -> Scan:
    arr = np.load(path, allow_pickle=False)
    if arr.ndim != 2 or arr.shape[1] < 3:
        if arr.size == 0:
            raise ScanReadError(f"{path}: the scan holds no points")
        raise ScanReadError(f"{path}: expected an (N, 3+) array, got shape {arr.shape}")
    return Scan(arr[:, :3])


# -------------------------------------------------------------------------------------------------- writing
def write_ply(
    path: str | Path, points: np.ndarray, colors: np.ndarray | None = None, ascii: bool = False
) -> None:
    """Write ``points (K, 3)`` (and ``colors (K, 3)``: floats in ``[0, 1]`` or uint8) as a PLY via Open3D.

    Binary by default (float64, exact); Open3D's ASCII keeps only 6 significant digits.
    """
    import open3d as o3d

    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"write_ply needs (K, 3) points, got {pts.shape}")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if colors is not None:
        c = np.asarray(colors)
        c = c / 255.0 if c.dtype.kind in "iu" else c.astype(np.float64)
        if c.shape != pts.shape:
            raise ValueError(f"write_ply: colors {c.shape} do not match points {pts.shape}")
        pcd.colors = o3d.utility.Vector3dVector(np.clip(c, 0, 1))
    if not o3d.io.write_point_cloud(str(path), pcd, write_ascii=ascii):
        raise ScanReadError(f"{path}: Open3D could not write the PLY (does its folder exist? writable?)")


# ------------------------------------------------------------------------------------------------------ .conf
def read_stanford_conf(path: str | Path) -> dict[str, np.ndarray]:
    """Read a Stanford ``.conf``: ``{scan file name: (4, 4) scan->world pose}``.

    Lines ``bmesh <file> tx ty tz qx qy qz qw``. The scans line up only as ``p_world = R(q)^T p + t``
    (``R(q)`` the usual matrix of the unit quaternion ``(x, y, z, w)``), checked numerically on the Stanford
    bunny: the obvious ``R(q) p + t`` aligns none of its overlapping pairs. The ``camera`` line (a viewpoint)
    is ignored.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise FormatError(f"{path}: cannot read .conf file ({err.strerror})") from err
    poses: dict[str, np.ndarray] = {}
    for k, ln in enumerate(text.splitlines(), 1):
        tok = ln.split()
        if not tok or tok[0] != "bmesh":
            continue
        bad = FormatError(f"{path}:{k}: expected 'bmesh <file> tx ty tz qx qy qz qw', got {ln!r}")
        try:
            name, vals = tok[1], np.array(tok[2:9], dtype=np.float64)
        except (IndexError, ValueError) as err:
            raise bad from err
        if vals.size != 7:
            raise bad
        poses[name] = make_se3(quaternion_to_matrix(vals[3:]).T, vals[:3])
    if not poses:
        raise FormatError(f"{path}: no 'bmesh' lines; is this a Stanford .conf file?")
    return poses
