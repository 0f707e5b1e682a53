r"""From a seed to a scanned synthetic scene with ground truth: :func:`generate_scene`, :func:`demo_scene`.

A seed fixes everything: the mesh, the number of scans (when not given), the trajectory and the sensor noise
are drawn from independent streams of ``numpy.random.SeedSequence([seed, kind_id])``, so the mesh of a seed
does not depend on ``n_scans``, and rooms and objects of the same seed are unrelated.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np

from mdgd_pyg.synth.overlap import overlap_matrix, voxel_downsample
from mdgd_pyg.synth.scanner import scan_handheld, scan_object, scan_room, scan_turntable
from mdgd_pyg.synth.scenes import make_object, make_room

if TYPE_CHECKING:
    import open3d as o3d

__all__ = ["SynthScene", "generate_scene", "demo_scene", "suggest_voxel_size"]

_KINDS = {"room": 0, "object": 1, "turntable": 2, "handheld": 3}
# The voxel sizes a scene may suggest (m): round values, so that FPFH radii (multiples of v) are round too.
_VOXELS = {
    "room": (0.02, 0.025, 0.03, 0.04, 0.05),
    "object": (0.001, 0.0015, 0.002, 0.0025, 0.003, 0.004),
}
_VOXELS["handheld"], _VOXELS["turntable"] = _VOXELS["room"], _VOXELS["object"]
_DEFAULT_SCANS = {"room": (10, 16), "object": (8, 12), "turntable": (36, 36), "handheld": (40, 40)}
_MESH = {"room": "room", "object": "object", "turntable": "object", "handheld": "room"}


@dataclass
class SynthScene:
    """A synthetic multiview scene with ground truth.

    Attributes:
        name: ``"synth_<kind>_<seed>"``.
        kind: ``"room"``, ``"object"``, ``"turntable"`` or ``"handheld"``.
        scans: ``N`` arrays ``(K_i, 3)`` float32, each in its own sensor frame: the sensor sits at the origin
            ``(0, 0, 0)`` of its scan (the viewpoint to orient normals towards).
        gt_poses: ``(N, 4, 4)`` float64 scan -> world poses ``P_i``.
        gt_overlap: ``(N, N)`` float64 SGHR overlap (:func:`~mdgd_pyg.synth.overlap.overlap_matrix`) at
            ``voxel_size`` and ``overlap_radius``; symmetric, zero diagonal.
        voxel_size: suggested voxel size (m): about 5-20k points per scan after downsampling.
        overlap_radius: the neighbour radius of ``gt_overlap`` (``3 * voxel_size``).
        seed: the seed the scene was generated from.
        mesh: the scanned legacy ``TriangleMesh`` (world frame).
    """

    name: str
    kind: str
    scans: list[np.ndarray]
    gt_poses: np.ndarray
    gt_overlap: np.ndarray
    voxel_size: float
    overlap_radius: float
    seed: int
    mesh: o3d.geometry.TriangleMesh | None = field(default=None, repr=False, compare=False)

    @property
    def n_scans(self) -> int:
        return len(self.scans)

    @property
    def viewpoints_world(self) -> np.ndarray:
        """``(N, 3)`` sensor positions in the world (the translations of ``gt_poses``)."""
        return self.gt_poses[:, :3, 3].copy()


def suggest_voxel_size(scans: list[np.ndarray], kind: str, target: int = 10_000) -> float:
    """The voxel size of ``kind``'s list whose downsampled scans have closest to ``target`` points (median).

    Counts are measured at one voxel size on up to three scans and extrapolated with ``count ~ v^-2``
    (surfaces); the choice is the candidate nearest in log scale.
    """
    cands = np.asarray(_VOXELS[kind])
    v0 = float(cands[len(cands) // 2])
    idx = np.linspace(0, len(scans) - 1, min(3, len(scans))).round().astype(int)
    c0 = float(np.median([len(voxel_downsample(scans[i], v0)) for i in idx]))
    v_star = v0 * np.sqrt(max(c0, 1.0) / target)
    return float(cands[np.argmin(np.abs(np.log(cands / v_star)))])


def generate_scene(
    kind: Literal["room", "object", "turntable", "handheld"], seed: int, n_scans: int | None = None, **scan_kwargs
) -> SynthScene:
    """Build, scan and annotate one synthetic scene.

    Args:
        kind: ``"room"`` (:func:`make_room` + :func:`scan_room`), ``"object"`` (:func:`make_object` +
            :func:`scan_object`), ``"turntable"`` (:func:`make_object` + :func:`scan_turntable`: 36 views 10 deg
            apart, a structured-light camera) or ``"handheld"`` (:func:`make_room` + :func:`scan_handheld`: 40
            fragments of a Kinect-like RGB-D sequence with odometry drift inside each fragment).
        seed: non-negative integer; the same seed gives the same scene.
        n_scans: number of scans; by default drawn from 10-16 (rooms) or 8-12 (objects), 36 (turntable),
            40 (handheld).
        **scan_kwargs: passed to the scanning function (e.g. ``sensor``, ``frames_per_scan``, ``sweep_deg``).

    Returns:
        a :class:`SynthScene`.
    """
    if kind not in _KINDS:
        raise ValueError(f"kind must be one of {', '.join(map(repr, _KINDS))}, not {kind!r}")
    mesh_ss, count_ss, scan_ss = np.random.SeedSequence([int(seed), _KINDS[kind]]).spawn(3)
    if n_scans is None:
        lo, hi = _DEFAULT_SCANS[kind]
        n_scans = int(np.random.default_rng(count_ss).integers(lo, hi + 1))
    if n_scans < 2:
        raise ValueError(f"a scene needs at least 2 scans, got n_scans={n_scans}")
    mesh = (make_room if _MESH[kind] == "room" else make_object)(np.random.default_rng(mesh_ss))
    scan = {"room": scan_room, "object": scan_object, "turntable": scan_turntable, "handheld": scan_handheld}[kind]
    ss = scan(mesh, n_scans, np.random.default_rng(scan_ss), **scan_kwargs)
    v = suggest_voxel_size(ss.scans, kind)
    O = overlap_matrix(ss.scans, ss.poses, v, 3.0 * v)
    return SynthScene(
        name=f"synth_{kind}_{int(seed)}",
        kind=kind,
        scans=ss.scans,
        gt_poses=ss.poses,
        gt_overlap=O,
        voxel_size=v,
        overlap_radius=3.0 * v,
        seed=int(seed),
        mesh=mesh,
    )


def demo_scene(seed: int = 0) -> SynthScene:
    """The small room of ``mdgd demo``: 8 fragments over a 240 deg sweep, so that neighbours overlap well."""
    return generate_scene("room", seed, n_scans=8, sweep_deg=240.0)
