"""3DMatch / Redwood trajectory files: ``gt.log``, ``gt.info``, ``gt_overlap.log``.

``gt.log``: blocks of 5 lines, header ``i j n`` then the 4x4 ``T_ij`` with ``p_i = T_ij p_j`` (maps fragment j
into fragment i), i.e. ``T_ij = P_i^{-1} P_j`` in the library's convention. Rotations are projected onto SO(3)
on reading (the files print too few digits to be orthonormal). ``gt.info``: blocks of 7 lines, header then a
6x6 information matrix. ``gt_overlap.log``: ``i,j,overlap`` per line. All split on any whitespace (or commas).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mdgd_pyg.errors import FormatError
from mdgd_pyg.geometry import project_to_so3

__all__ = ["PairLog", "read_gt_log", "write_gt_log", "read_gt_info", "write_gt_info", "read_gt_overlap"]


@dataclass
class PairLog:
    """Records of a ``gt.log``/``gt.info`` file: ``matrices[(i, j)]`` is ``T_ij`` (4x4) or a 6x6
    information matrix."""

    matrices: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)
    num_fragments: int = 0

    def pairs(self) -> list[tuple[int, int]]:
        return list(self.matrices)

    def __len__(self) -> int:
        return len(self.matrices)


def _read_blocks(path: str | Path, rows: int, kind: str) -> PairLog:
    path = Path(path)
    try:
        lines = [ln.replace(",", " ").split() for ln in path.read_text().splitlines()]
    except OSError as err:
        raise FormatError(f"{path}: cannot read {kind} file ({err.strerror})") from err
    lines = [ln for ln in lines if ln]
    if len(lines) % (rows + 1):
        raise FormatError(
            f"{path}: {len(lines)} non-empty lines is not a multiple of {rows + 1} ({kind} blocks)"
        )
    out = PairLog()
    for b in range(0, len(lines), rows + 1):
        head = lines[b]
        try:
            i, j, n = int(head[0]), int(head[1]), int(head[2])
            mat = np.array([[float(v) for v in ln] for ln in lines[b + 1 : b + 1 + rows]], dtype=np.float64)
        except (ValueError, IndexError) as err:
            raise FormatError(f"{path}: block at line {b + 1} is not a {kind} record: {err}") from err
        if mat.shape != (rows, rows):
            raise FormatError(
                f"{path}: block at line {b + 1} has a {mat.shape} matrix, expected {rows}x{rows}"
            )
        out.matrices[(i, j)] = mat
        out.num_fragments = max(out.num_fragments, n)
    return out


def read_gt_log(path: str | Path, project: bool = True) -> PairLog:
    """Read a ``gt.log``; ``matrices[(i, j)] = T_ij`` (maps j into i), rotations projected onto SO(3)."""
    log = _read_blocks(path, 4, "gt.log")
    if project:
        for key, T in log.matrices.items():
            T = T.copy()
            T[:3, :3] = project_to_so3(T[:3, :3])
            T[3] = (0, 0, 0, 1)
            log.matrices[key] = T
    return log


def read_gt_info(path: str | Path) -> PairLog:
    """Read a ``gt.info``; ``matrices[(i, j)]`` is the 6x6 information matrix (order t, then q_xyz)."""
    return _read_blocks(path, 6, "gt.info")


def _write_blocks(path: str | Path, log: PairLog | dict, fmt: str) -> None:
    mats = log.matrices if isinstance(log, PairLog) else log
    n = log.num_fragments if isinstance(log, PairLog) else 0
    n = n or (1 + max((max(k) for k in mats), default=-1))
    with open(path, "w") as f:
        for (i, j), M in mats.items():
            f.write(f"{i}\t {j}\t {n}\t\n")
            for row in np.asarray(M):
                f.write("\t".join(fmt % v for v in row) + "\t\n")


def write_gt_log(path: str | Path, log: PairLog | dict[tuple[int, int], np.ndarray]) -> None:
    """Write ``T_ij`` records in the 3DMatch layout (tab separated, ``%.8e``)."""
    _write_blocks(path, log, "%.8e")


def write_gt_info(path: str | Path, log: PairLog | dict[tuple[int, int], np.ndarray]) -> None:
    """Write 6x6 information records in the 3DMatch layout."""
    _write_blocks(path, log, "%.8e")


def read_gt_overlap(path: str | Path) -> dict[tuple[int, int], float]:
    """Read ``gt_overlap.log`` lines ``i,j,overlap`` into ``{(i, j): overlap}``."""
    path = Path(path)
    out: dict[tuple[int, int], float] = {}
    try:
        text = path.read_text()
    except OSError as err:
        raise FormatError(f"{path}: cannot read overlap file ({err.strerror})") from err
    for k, ln in enumerate(text.splitlines(), 1):
        parts = ln.replace(",", " ").split()
        if not parts:
            continue
        try:
            out[(int(parts[0]), int(parts[1]))] = float(parts[2])
        except (ValueError, IndexError) as err:
            raise FormatError(f"{path}:{k}: expected 'i,j,overlap', got {ln!r}") from err
    return out
