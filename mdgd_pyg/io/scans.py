"""Reading and writing scans (point clouds), and Stanford ``.conf`` poses.

Formats, chosen by suffix (case-insensitive):

* ``.ply``: ASCII or binary (little / big endian), read here with NumPy: only the ``vertex`` element is
  used, so files with further elements (faces, the Stanford range scans' ``range_grid``) read fine.
  Properties ``x y z``, optional ``red green blue`` (colours) and ``nx ny nz`` (normals).
* ``.pcd``: ASCII and binary read here with NumPy as Open3D reads them (``x y z``, ``normal_x normal_y normal_z``,
  packed ``rgb``/``rgba``); binary_compressed and unusual files through Open3D.
* ``.xyz``, ``.txt``, ``.csv``, ``.pts``: text columns separated by whitespace or commas, the first 3 are
  ``x y z``; lines starting with ``#`` and lines that are not numbers (headers) are skipped. Read with NumPy;
  files it cannot read exactly as the line-by-line reader does (and every error) go through that reader.
* ``.npy``: an array ``(N, 3+)``; the first 3 columns are ``x y z``.

Rows holding NaN or inf coordinates are dropped with a warning naming the file and the count. Every failure
raises :class:`~mdgd_pyg.errors.ScanReadError` naming the file.
"""

from __future__ import annotations

import operator
import os
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mdgd_pyg.arrays import finite_rows
from mdgd_pyg.errors import FormatError, ScanReadError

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
        need = skip + vertex.count
        nl = _newlines(raw, body, need)
        if len(nl) == need:  # the vertex lines lie between two newlines: no need to split the file into lines
            tokens = raw[body if skip == 0 else int(nl[skip - 1]) + 1 : int(nl[-1])].split()
        else:  # the last vertex line ends the file without a newline, or lines are missing
            lines = raw[body:].split(b"\n", need)[skip:need]
            if len(lines) < vertex.count:
                raise ScanReadError(f"{path}: PLY declares {vertex.count} vertices, has {len(lines)} lines")
            tokens = b" ".join(lines).split()
        values = np.array(tokens, dtype=np.float64)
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


def _newlines(raw: bytes, start: int, need: int) -> np.ndarray:
    """Positions of the first ``need`` newlines of ``raw`` from ``start`` (fewer where the file has fewer),
    looking at no more of the file than it takes (the Stanford scans' range_grid lines follow the vertices)."""
    found, total, pos, step = [], 0, start, max(64 * need, 1 << 16)
    while total < need and pos < len(raw):
        chunk = np.frombuffer(raw, np.uint8, count=min(step, len(raw) - pos), offset=pos)
        found.append(np.flatnonzero(chunk == 10) + pos)
        total, pos, step = total + len(found[-1]), pos + len(chunk), 2 * step
    return np.concatenate(found)[:need] if found else np.zeros(0, dtype=np.int64)


# --------------------------------------------------------------------------------------------------- others
# The fast readers below take the common, well-formed files with NumPy (no Python work per line or point) and give
# up (return None) on anything they cannot read exactly as the plain reader does; the plain reader (line by line
# for text, Open3D for PCD) then reads the file, so odd files and every error message stay as they were.

_PCD_TYPES = {("F", 4): "<f4", ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4",
              ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4"}  # fmt: skip
# Open3D (0.20) reads F of size 8 and I/U of size 8 as zeros; such files go to Open3D, which does what it did.


def _byte_set(chars: bytes) -> np.ndarray:
    lut = np.zeros(256, dtype=bool)
    lut[list(chars)] = True
    return lut


_BLANK = _byte_set(b" \t")  # what may precede the first character of a line (\s in ASCII, less the refused bytes)
_TEXT_SEP = _byte_set(b" \t\n,")  # the text reader's token separators once "\r\n" is "\n"
_PCD_SEP = _byte_set(b" \t\r\n")  # Open3D splits PCD lines on these
# Bytes where Python's str.splitlines()/str.split() or a text decoding differ from the byte-level view here:
# \v \f \x1c-\x1f (line breaks or whitespace to str), a lone \r, and anything outside ASCII.
_ODD = _byte_set(bytes([11, 12, 28, 29, 30, 31, *range(128, 256)]))
_NUMBER_START = _byte_set(b"+-.0123456789")


def _token_starts(a: np.ndarray, sep: np.ndarray) -> np.ndarray:
    """Where each token of ``a`` (bytes as uint8) starts."""
    inside = ~sep[a]
    first = inside.copy()
    first[1:] &= sep[a[:-1]]
    return np.flatnonzero(first)


def _pick_tokens(tokens: list[bytes], keep: np.ndarray) -> list[bytes] | tuple[bytes, ...]:
    """The tokens flagged in ``keep``, in order."""
    if keep.all():
        return tokens
    idx = np.flatnonzero(keep).tolist()
    return operator.itemgetter(*idx)(tokens) if len(idx) > 1 else [tokens[i] for i in idx]


def _lines_of(a: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Newline positions, the line of each token and the number of tokens on each line."""
    nl = np.flatnonzero(a == 10)
    line = np.searchsorted(nl, starts)  # a token's line = the newlines before it
    return nl, line, np.bincount(line, minlength=len(nl) + 1)


def _to_float64(tokens: list[bytes]) -> np.ndarray | None:
    """``float()`` of each token, as the plain readers convert them; None where one is no number."""
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError:
        return None


def _read_pcd(path: Path) -> Scan:
    raw = path.read_bytes()
    header = raw[:4096].decode("ascii", "replace")
    m = re.search(r"^POINTS\s+(\d+)", header, re.MULTILINE)
    if m is None:
        raise ScanReadError(f"{path}: not a PCD file (no POINTS line in the header)")
    if int(m.group(1)) == 0:
        raise ScanReadError(f"{path}: the scan holds no points")
    scan = _pcd_numpy(raw)
    return scan if scan is not None else _read_pcd_open3d(path, m.group(1))


def _read_pcd_open3d(path: Path, declared: str) -> Scan:
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(str(path), format="pcd")
    if len(pcd.points) == 0:
        raise ScanReadError(f"{path}: Open3D could not read this PCD file (it declares {declared} points)")
    return Scan(
        np.asarray(pcd.points),
        np.asarray(pcd.colors) if pcd.has_colors() else None,
        np.asarray(pcd.normals) if pcd.has_normals() else None,
    )


def _pcd_header(raw: bytes) -> tuple[dict, int] | None:
    """The header of a plainly written PCD (keys in the usual order) and where its data start; None otherwise."""
    h: dict = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0 or end - pos > 1000:  # Open3D reads header lines in pieces of 1023 bytes
            return None
        line, pos = raw[pos:end], end + 1
        if _ODD[np.frombuffer(line, np.uint8)].any():
            return None
        tok = line.decode("ascii").split()
        if not tok or tok[0].startswith("#"):
            continue
        key, args = tok[0], tok[1:]
        if key in h or key not in ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT",
                                   "POINTS", "DATA"):
            return None
        if key in ("SIZE", "TYPE", "COUNT") and ("FIELDS" not in h or len(args) != len(h["FIELDS"])):
            return None
        if key == "COUNT" and "SIZE" not in h:  # Open3D's offsets would then leave the counts out
            return None
        if key == "HEIGHT" and "WIDTH" not in h:
            return None
        try:
            h[key] = [int(v) for v in args] if key in ("SIZE", "COUNT", "WIDTH", "HEIGHT", "POINTS") else args
        except ValueError:
            return None
        if key == "DATA":
            break
    if not {"FIELDS", "POINTS", "DATA"} <= h.keys() or len(h["POINTS"]) != 1 or h["DATA"] not in (["ascii"],
                                                                                                 ["binary"]):
        return None
    if "HEIGHT" in h and list(h.keys()).index("HEIGHT") > list(h.keys()).index("POINTS"):
        return None  # Open3D would take WIDTH x HEIGHT, read after POINTS, as the count
    return h, pos


def _pcd_numpy(raw: bytes) -> Scan | None:
    """Points, colours and normals of an ASCII or binary PCD as Open3D reads them, or None to leave the file to
    Open3D (binary_compressed, unusual headers or types, truncated or ragged data)."""
    parsed = _pcd_header(raw)
    if parsed is None:
        return None
    h, pos = parsed
    names = h["FIELDS"]
    n_fields = len(names)
    size = h.get("SIZE", [4] * n_fields)
    types = h.get("TYPE", ["F"] * n_fields)
    count = h.get("COUNT", [1] * n_fields)
    n = h["POINTS"][0]
    if len(set(names)) != n_fields or n <= 0 or min(count, default=0) < 1 or min(size, default=0) < 1:
        return None
    want = ["x", "y", "z"]
    if not set(want) <= set(names):
        return None
    normals = {"normal_x", "normal_y", "normal_z"} <= set(names)
    if normals:
        want += ["normal_x", "normal_y", "normal_z"]
    color = [c for c in ("rgb", "rgba") if c in names]
    if len(color) > 1:
        return None
    at = {f: k for k, f in enumerate(names)}
    if h["DATA"] == ["binary"]:
        offset = np.r_[0, np.cumsum(np.multiply(size, count))]
        formats = [_PCD_TYPES.get((types[at[f]], size[at[f]])) for f in want]
        if None in formats or (color and size[at[color[0]]] != 4):
            return None
        fields = want + color
        dtype = np.dtype({"names": fields, "formats": formats + [("u1", 4)] * len(color),
                          "offsets": [int(offset[at[f]]) for f in fields], "itemsize": int(offset[-1])})
        if len(raw) - pos < n * dtype.itemsize:
            return None  # truncated: Open3D says it cannot read the file
        rec = np.frombuffer(raw, dtype=dtype, count=n, offset=pos)
        cols = np.empty((n, len(want)))
        for k, f in enumerate(want):
            cols[:, k] = rec[f]
        rgb = rec[color[0]][:, 2::-1] / 255.0 if color else None  # packed as b, g, r, a
    else:
        if color or any(types[at[f]] != "F" for f in want):
            return None  # colours are floats read as float32 there, I/U as C integers (hex, octal): Open3D
        cols = _pcd_ascii_columns(raw[pos:], n, sum(count), [sum(count[: at[f]]) for f in want])
        if cols is None:
            return None
        rgb = None
    return Scan(cols[:, :3], rgb, cols[:, 3:6] if normals else None)


def _pcd_ascii_columns(body: bytes, n: int, per_line: int, column: list[int]) -> np.ndarray | None:
    """The given token columns of the first ``n`` lines with at least ``per_line`` tokens (Open3D skips shorter
    lines), as float64 (Open3D's strtod), or None where that cannot be read exactly so."""
    a = np.frombuffer(body, np.uint8)
    if _ODD[a].any() or b"_" in body:  # float() reads "1_0" as 10, strtod as 1
        return None
    starts = _token_starts(a, _PCD_SEP)
    nl, line, per = _lines_of(a, starts)
    if np.diff(np.r_[-1, nl]).max(initial=0) > 1000:  # Open3D reads lines in pieces of 1023 bytes
        return None
    rows = np.flatnonzero(per >= per_line)[:n]
    if len(rows) < n:
        return None
    first = np.cumsum(per) - per  # index of each line's first token
    idx = first[rows][:, None] + np.asarray(column)[None, :]  # (n, k) token indices
    keep = np.zeros(len(starts), dtype=bool)
    keep[idx.ravel()] = True
    tokens = body.split()
    if len(tokens) != len(starts):
        return None
    values = _to_float64(_pick_tokens(tokens, keep))
    if values is None:
        return None
    return values[np.searchsorted(np.flatnonzero(keep), idx)]


_NUMBER_LINE = re.compile(r"^\s*([-+.\d]|nan|inf)", re.IGNORECASE)


def _read_text(path: Path) -> Scan:
    points = _text_numpy(path.read_bytes())
    return Scan(points) if points is not None else _read_text_lines(path)


def _read_text_lines(path: Path) -> Scan:
    """The plain text reader, line by line: odd files and every error go through it."""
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


def _text_numpy(raw: bytes) -> np.ndarray | None:
    """What :func:`_read_text_lines` reads from ``raw``, with NumPy; None where it might differ or fail.

    Number lines (first non-blank character a digit, sign or point, or ``nan``/``inf``) give their first 3
    tokens (separated by blanks or commas); other lines are skipped."""
    if b"\r" in raw:
        raw = raw.replace(b"\r\n", b"\n")  # text mode reads "\r\n" as "\n" (a lone "\r" goes the plain way)
    a = np.frombuffer(raw, np.uint8)
    if len(a) == 0 or b"\r" in raw or _ODD[a].any():
        return None
    nl = np.flatnonzero(a == 10)
    line_start = np.r_[0, nl + 1]
    text = np.r_[np.flatnonzero(~_BLANK[a]), len(a)]  # "\n" counts: a blank line's first non-blank is its end
    p = text[np.searchsorted(text, line_start)]
    c = np.r_[a, 0, 0, 0]
    low = [c[p + k] | 32 for k in range(3)]  # lower case (bytes other than letters never match n, a, i, f)
    number = _NUMBER_START[c[p]] | ((low[0] == 110) & (low[1] == 97) & (low[2] == 110)) | (
        (low[0] == 105) & (low[1] == 110) & (low[2] == 102))
    starts = _token_starts(a, _TEXT_SEP)
    _, line, per = _lines_of(a, starts)
    if not number.any() or (per[number] < 3).any():
        return None
    tokens = raw.replace(b",", b" ").split()
    if len(tokens) != len(starts):
        return None
    if per.max() == 3 and number[line].all():  # x y z on every line that has tokens: keep them all
        keep = np.ones(len(starts), dtype=bool)
    else:
        keep = number[line] & (np.arange(len(starts)) - (np.cumsum(per) - per)[line] < 3)
    values = _to_float64(_pick_tokens(tokens, keep))
    return None if values is None else values.reshape(-1, 3)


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
    from mdgd_pyg.geometry import make_se3, quaternion_to_matrix  # torch: not needed to read scans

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
