r"""3D pose-graph files: g2o (``VERTEX_SE3:QUAT`` / ``EDGE_SE3:QUAT``) and TORO (``VERTEX3`` / ``EDGE3``).

Lines:

* g2o  ``VERTEX_SE3:QUAT id x y z qx qy qz qw`` and ``EDGE_SE3:QUAT i j x y z qx qy qz qw I11 I12 .. I66``,
* TORO ``VERTEX3 id x y z roll pitch yaw`` and ``EDGE3 i j x y z roll pitch yaw I11 .. I66``, rotation
  ``Rz(yaw) Ry(pitch) Rx(roll)``,

with the 21 values of the upper triangle of the 6x6 information matrix row by row (order x y z, then
rotation). ``FIX`` lines are ignored; 2D types (``*_SE2``, ``VERTEX2``/``EDGE2``) raise
:class:`~mdgd_pyg.errors.FormatError`.

Conventions:

* A vertex is an absolute pose ``P_i`` (scan -> world).
* An edge ``i j`` with measurement ``Z`` means ``x_j = x_i Z``, i.e. ``Z = P_i^{-1} P_j = T_ij`` maps pose
  ``j`` into pose ``i`` (the ``gt.log`` reading). In a :class:`~mdgd_pyg.data.PoseGraph` it is the edge
  ``j -> i`` (source ``j``, target ``i``) with ``rel_pose = Z``.
* ``info`` is always over g2o's error ``(dt_xyz, dq_xyz)`` (translation, then the vector part of the error
  quaternion). TORO's information is over roll-pitch-yaw angles, about twice the quaternion vector, so it is
  converted on reading (rotation block x4, translation-rotation block x2) and back on writing.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from mdgd_pyg.data.pose_graph import PoseGraph
from mdgd_pyg.errors import FormatError, GraphError
from mdgd_pyg.geometry import make_se3, matrix_to_quaternion, project_to_so3, quaternion_to_matrix

__all__ = [
    "PoseGraphFile",
    "read_g2o",
    "write_g2o",
    "read_toro",
    "write_toro",
    "read_pose_graph_file",
    "se_sync_cost",
    "rpy_to_matrix",
    "matrix_to_rpy",
]

_TRIU = np.triu_indices(6)
# d(rpy) ~ 2 d(q_xyz): Jacobian from g2o's error to TORO's, to carry information matrices across.
_TORO_TO_G2O = np.diag([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])
_2D_TAGS = ("VERTEX_SE2", "EDGE_SE2", "VERTEX2", "EDGE2", "VERTEX_XY", "EDGE_SE2_XY")


@dataclass
class PoseGraphFile:
    """The content of a pose-graph file.

    Attributes:
        poses: ``{id: (4, 4)}`` vertex estimates ``P_id`` (scan -> world); empty for edge-only files.
        edges: ``[(i, j, T_ij (4, 4), info (6, 6))]`` with ``T_ij = P_i^{-1} P_j`` (maps j into i) and the
            information over ``(dt_xyz, dq_xyz)`` (see the module docstring).
    """

    poses: dict[int, np.ndarray] = field(default_factory=dict)
    edges: list[tuple[int, int, np.ndarray, np.ndarray]] = field(default_factory=list)

    @property
    def node_ids(self) -> list[int]:
        """Sorted ids of all vertices and of all nodes named by edges."""
        ids = set(self.poses)
        ids.update(i for i, _, _, _ in self.edges)
        ids.update(j for _, j, _, _ in self.edges)
        return sorted(ids)

    def edge_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``i (E,)``, ``j (E,)`` int64, ``T_ij (E, 4, 4)``, ``info (E, 6, 6)``."""
        if not self.edges:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4, 4)), np.zeros((0, 6, 6))
        i, j, T, info = zip(*self.edges, strict=True)
        return np.array(i, np.int64), np.array(j, np.int64), np.stack(T), np.stack(info)

    def to_pose_graph(self, dtype: torch.dtype = torch.float64) -> PoseGraph:
        """A :class:`~mdgd_pyg.data.PoseGraph`.

        Nodes are :attr:`node_ids` in order (``node_id`` holds the file's ids); edge ``i j`` becomes
        ``j -> i`` with ``rel_pose = T_ij``; ``init_pose`` are the vertices when every node has one.
        Information matrices are not carried.
        """
        ids = self.node_ids
        index = {v: k for k, v in enumerate(ids)}
        i, j, T, _ = self.edge_arrays()
        ei = np.stack([[index[int(a)] for a in j], [index[int(b)] for b in i]]).reshape(2, -1)
        init = np.stack([self.poses[v] for v in ids]) if ids and all(v in self.poses for v in ids) else None
        return PoseGraph.from_measurements(
            len(ids), ei, T, init_pose=init, dtype=dtype, node_id=torch.tensor(ids, dtype=torch.long)
        )


# ------------------------------------------------------------------------------------------------- rotations
def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """TORO angles ``(..., 3)`` = (roll, pitch, yaw) to ``Rz(yaw) Ry(pitch) Rx(roll)`` ``(..., 3, 3)``."""
    rpy = np.asarray(rpy, dtype=np.float64)
    cr, cp, cy = np.cos(rpy[..., 0]), np.cos(rpy[..., 1]), np.cos(rpy[..., 2])
    sr, sp, sy = np.sin(rpy[..., 0]), np.sin(rpy[..., 1]), np.sin(rpy[..., 2])
    rows = (
        cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
        sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
        -sp, cp * sr, cp * cr,
    )  # fmt: skip
    return np.stack(rows, -1).reshape(rpy.shape[:-1] + (3, 3))


def matrix_to_rpy(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rpy_to_matrix` ``(..., 3, 3) -> (..., 3)``, pitch in ``[-pi/2, pi/2]``."""
    R = np.asarray(R, dtype=np.float64)
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1, 1))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack((roll, pitch, yaw), -1)


# ------------------------------------------------------------------------------------------------- reading
def _info_from_triu(v: np.ndarray) -> np.ndarray:
    info = np.zeros((len(v), 6, 6))
    info[:, _TRIU[0], _TRIU[1]] = v
    info[:, _TRIU[1], _TRIU[0]] = v
    return info


def _parse(path: str | Path, vertex_tag: str, edge_tag: str) -> PoseGraphFile:
    """Rows of numbers per tag, then vectorised conversion (a Python loop per line only to split it)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise FormatError(f"{path}: cannot read pose-graph file ({err.strerror})") from err
    vrows, erows, vlines, elines, unknown = [], [], [], [], {}
    for k, ln in enumerate(text.splitlines(), 1):
        tok = ln.split()
        if not tok or tok[0].startswith("#") or tok[0] == "FIX":
            continue
        if tok[0] == vertex_tag:
            vrows.append(tok[1:])
            vlines.append(k)
        elif tok[0] == edge_tag:
            erows.append(tok[1:])
            elines.append(k)
        elif tok[0] in _2D_TAGS:
            raise FormatError(f"{path}:{k}: 2D pose graphs ({tok[0]}) are not supported, only 3D (SE(3))")
        else:
            unknown[tok[0]] = unknown.get(tok[0], 0) + 1
    if unknown:
        what = ", ".join(f"{n} x {t}" for t, n in unknown.items())
        warnings.warn(f"{path}: skipped lines of unknown type ({what})", stacklevel=3)
    n_rot = 3 if vertex_tag == "VERTEX3" else 4  # rpy or quaternion
    V = _table(path, vrows, vlines, 1 + 3 + n_rot, vertex_tag)
    E = _table(path, erows, elines, 2 + 3 + n_rot + 21, edge_tag)
    if not len(V) and not len(E):
        raise FormatError(f"{path}: no {vertex_tag} or {edge_tag} lines; is this a 3D pose-graph file?")
    if vertex_tag == "VERTEX3":
        vR, eR = rpy_to_matrix(V[:, 4:7]), rpy_to_matrix(E[:, 5:8])
        J = _TORO_TO_G2O
        info = J @ _info_from_triu(E[:, 8:]) @ J
    else:
        vR, eR = quaternion_to_matrix(V[:, 4:8]), quaternion_to_matrix(E[:, 5:9])
        info = _info_from_triu(E[:, 9:])
    vT, eT = make_se3(vR, V[:, 1:4]), make_se3(eR, E[:, 2:5])
    out = PoseGraphFile()
    out.poses = {int(i): T for i, T in zip(V[:, 0], vT, strict=True)}
    out.edges = [(int(a), int(b), T, I) for a, b, T, I in zip(E[:, 0], E[:, 1], eT, info, strict=True)]
    return out


def _table(path: Path, rows: list[list[str]], lines: list[int], n_cols: int, tag: str) -> np.ndarray:
    """``(n, n_cols)`` floats from the tokens after the tag, every row checked for its length."""
    for row, k in zip(rows, lines, strict=True):
        if len(row) != n_cols:
            raise FormatError(f"{path}:{k}: {tag} needs {n_cols} values after the tag, got {len(row)}")
    if not rows:
        return np.zeros((0, n_cols))
    try:
        return np.array(rows, dtype=np.float64)
    except ValueError as err:
        raise FormatError(f"{path}: a {tag} line holds a non-number: {err}") from err


def read_g2o(path: str | Path) -> PoseGraphFile:
    """Read a 3D g2o file (``VERTEX_SE3:QUAT`` / ``EDGE_SE3:QUAT``; vertices optional)."""
    return _parse(path, "VERTEX_SE3:QUAT", "EDGE_SE3:QUAT")


def read_toro(path: str | Path) -> PoseGraphFile:
    """Read a 3D TORO file (``VERTEX3`` / ``EDGE3``; vertices optional); information converted to g2o's."""
    return _parse(path, "VERTEX3", "EDGE3")


def read_pose_graph_file(path: str | Path) -> PoseGraphFile:
    """g2o or TORO, whichever tags the file uses."""
    path = Path(path)
    try:
        with open(path) as f:
            head = " ".join(f.readline() for _ in range(50))
    except OSError as err:
        raise FormatError(f"{path}: cannot read pose-graph file ({err.strerror})") from err
    if "EDGE3" in head.split() or "VERTEX3" in head.split():
        return read_toro(path)
    return read_g2o(path)


# ------------------------------------------------------------------------------------------------- writing
def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:.17g}" for v in values)


def _as_pose_dict(poses: Mapping[int, np.ndarray] | np.ndarray | None) -> dict[int, np.ndarray]:
    if poses is None:
        return {}
    if isinstance(poses, Mapping):
        return {int(k): np.asarray(v, dtype=np.float64) for k, v in poses.items()}
    arr = np.asarray(poses, dtype=np.float64)
    return dict(enumerate(arr))


def write_g2o(path: str | Path, graph: PoseGraphFile) -> None:
    """Write ``graph`` as a 3D g2o file (``%.17g``: reading it back gives the same numbers)."""
    with open(path, "w") as f:
        for i, P in sorted(graph.poses.items()):
            q = matrix_to_quaternion(project_to_so3(P[:3, :3]))
            f.write(f"VERTEX_SE3:QUAT {i} {_fmt(P[:3, 3])} {_fmt(q)}\n")
        for i, j, T, info in graph.edges:
            q = matrix_to_quaternion(project_to_so3(T[:3, :3]))
            f.write(f"EDGE_SE3:QUAT {i} {j} {_fmt(T[:3, 3])} {_fmt(q)} {_fmt(np.asarray(info)[_TRIU])}\n")


def write_toro(path: str | Path, graph: PoseGraphFile) -> None:
    """Write ``graph`` as a 3D TORO file (information converted back to roll-pitch-yaw)."""
    Jinv = np.linalg.inv(_TORO_TO_G2O)
    with open(path, "w") as f:
        for i, P in sorted(graph.poses.items()):
            f.write(f"VERTEX3 {i} {_fmt(P[:3, 3])} {_fmt(matrix_to_rpy(P[:3, :3]))}\n")
        for i, j, T, info in graph.edges:
            info_rpy = Jinv @ np.asarray(info) @ Jinv
            rpy = matrix_to_rpy(T[:3, :3])
            f.write(f"EDGE3 {i} {j} {_fmt(T[:3, 3])} {_fmt(rpy)} {_fmt(info_rpy[_TRIU])}\n")


# ------------------------------------------------------------------------------------------------- SE-Sync
def se_sync_cost(
    graph: PoseGraphFile, poses: Mapping[int, np.ndarray] | np.ndarray | None = None
) -> float:
    r"""The SE-Sync objective (Rosen et al., IJRR 2019) of ``poses`` (default: the file's own vertices).

    .. math::
        F = \sum_{(i,j)} \kappa_{ij} \|R_j - R_i \tilde R_{ij}\|_F^2
            + \tau_{ij} \|t_j - t_i - R_i \tilde t_{ij}\|^2,

    with ``tau = 3 / tr(inv(I_tt))`` and ``kappa = 3 / (2 tr(inv(I_RR)))`` from the diagonal 3x3 blocks of
    each edge's information ``I`` (SE-Sync's reading of g2o files). ``poses`` is ``{id: (4, 4)}`` or
    ``(N, 4, 4)`` indexed by id; the published optima f* are the minima of this F (sphere2500: 1.687e3).
    """
    P = _as_pose_dict(graph.poses if poses is None else poses)
    i, j, T, info = graph.edge_arrays()
    missing = sorted(set(i.tolist() + j.tolist()) - set(P))
    if missing:
        more = " ..." if len(missing) > 10 else ""
        raise GraphError(f"se_sync_cost: no pose for node(s) {missing[:10]}{more}; give every node a pose")
    Pi = np.stack([P[int(a)] for a in i]) if len(i) else np.zeros((0, 4, 4))
    Pj = np.stack([P[int(b)] for b in j]) if len(j) else np.zeros((0, 4, 4))
    tau = 3.0 / np.trace(np.linalg.inv(info[:, :3, :3]), axis1=1, axis2=2)
    kappa = 3.0 / (2.0 * np.trace(np.linalg.inv(info[:, 3:, 3:]), axis1=1, axis2=2))
    Ri, ti, Rj, tj = Pi[:, :3, :3], Pi[:, :3, 3], Pj[:, :3, :3], Pj[:, :3, 3]
    rot = ((Rj - Ri @ T[:, :3, :3]) ** 2).sum((1, 2))
    trans = ((tj - ti - np.einsum("eab,eb->ea", Ri, T[:, :3, 3])) ** 2).sum(1)
    return float(np.sum(kappa * rot + tau * trans))
