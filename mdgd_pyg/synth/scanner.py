r"""A simulated depth sensor and the trajectories that scan synthetic rooms and objects.

The sensor is a pinhole camera ray cast with Open3D's ``o3d.t.geometry.RaycastingScene``
(``create_rays_pinhole`` + ``cast_rays``). Camera frame (OpenCV): x right, y down, z forward. ``t_hit`` of a
pinhole ray is the depth ``z``, because the ray's direction has unit z in the camera frame. Per pixel the
sensor

* drops misses and hits outside ``[min_range, max_range]``,
* drops grazing hits: the keep probability ramps linearly from 0 at ``|cos(incidence)| = grazing_cos[0]`` to 1
  at ``grazing_cos[1]`` (real sensors lose those returns),
* drops a random ``dropout_frac`` of the rest,
* adds depth noise along the ray, ``sigma(z) = sigma_1m * z^2`` (the error of a depth from disparity grows
  with the square of the depth),
* turns ``outlier_frac`` of the points into outliers whose depth is off by a factor in ``[0.8, 1.2]``
  (flying pixels, multipath).

Trajectories:

* :func:`scan_room`: a handheld walk. The camera moves on a smooth loop around the room centre at 1.2-1.7 m,
  looking roughly horizontally (pitch -6 to -23 deg) across the room, and turns about once over the
  sequence. Like a 3DMatch fragment, each scan fuses ``frames_per_scan`` consecutive frames into the frame of
  the middle one. Consecutive scans overlap strongly, scans far apart in the sequence little or not at all.
* :func:`scan_object`: a turntable. The camera circles the object at 2-2.8 object sizes, at elevations from
  -15 to 55 deg, plus (by default) one near-top view.

Each scan is returned in its own sensor frame (sensor at the origin) with its ground-truth pose ``P_i``
(scan -> world, ``x_world = P_i x_scan``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import open3d as o3d

__all__ = [
    "DepthSensor",
    "ROOM_SENSOR",
    "OBJECT_SENSOR",
    "ScanSet",
    "look_at",
    "raycaster",
    "capture",
    "scan_room",
    "scan_object",
]


@dataclass(frozen=True)
class DepthSensor:
    """A pinhole depth camera and its error model (see the module docstring). Lengths in metres.

    Args:
        width, height: image size in pixels.
        fov_deg: horizontal field of view.
        min_range, max_range: valid depth interval.
        sigma_1m: depth noise standard deviation at 1 m; ``sigma(z) = sigma_1m * z^2``.
        outlier_frac: fraction of points turned into outliers.
        dropout_frac: fraction of points dropped at random.
        grazing_cos: ``(c0, c1)`` of the grazing-angle dropout ramp.
    """

    width: int = 200
    height: int = 150
    fov_deg: float = 65.0
    min_range: float = 0.3
    max_range: float = 4.5
    sigma_1m: float = 1.5e-3
    outlier_frac: float = 0.002
    dropout_frac: float = 0.02
    grazing_cos: tuple[float, float] = (0.05, 0.2)

    def intrinsics(self) -> np.ndarray:
        """The (3, 3) pinhole matrix, principal point at the image centre."""
        f = (self.width / 2) / math.tan(math.radians(self.fov_deg) / 2)
        return np.array([[f, 0.0, self.width / 2], [0.0, f, self.height / 2], [0.0, 0.0, 1.0]])


#: A Kinect-like room scanner: 3 fused 200x150 frames make a fragment of up to 90k points.
ROOM_SENSOR = DepthSensor()
#: A close-range structured-light scanner for 10-30 cm objects (20-40k points per scan).
OBJECT_SENSOR = DepthSensor(
    width=400,
    height=300,
    fov_deg=40.0,
    min_range=0.1,
    max_range=2.0,
    sigma_1m=1.0e-3,
    outlier_frac=0.001,
    dropout_frac=0.01,
)


@dataclass
class ScanSet:
    """Scans of one mesh.

    Attributes:
        scans: ``N`` arrays ``(K_i, 3)`` float32, each in its sensor frame (sensor at the origin).
        poses: ``(N, 4, 4)`` float64 ground-truth scan -> world poses.
    """

    scans: list[np.ndarray]
    poses: np.ndarray


def look_at(eye, target, up=(0.0, 0.0, 1.0), roll: float = 0.0) -> np.ndarray:
    """The (4, 4) camera -> world pose of a camera at ``eye`` looking at ``target`` (OpenCV axes).

    ``up`` is the world direction that appears up in the image; when the view is (nearly) parallel to it,
    world +y is used instead. ``roll`` (radians) turns the camera about its optical axis.
    """
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    if roll:
        c, s = math.cos(roll), math.sin(roll)
        x, y = c * x + s * y, -s * x + c * y
    P = np.eye(4)
    P[:3, 0], P[:3, 1], P[:3, 2], P[:3, 3] = x, y, z, eye
    return P


def raycaster(mesh: o3d.geometry.TriangleMesh) -> o3d.t.geometry.RaycastingScene:
    """A ``RaycastingScene`` holding ``mesh`` (legacy or tensor ``TriangleMesh``)."""
    import open3d as o3d

    if isinstance(mesh, o3d.geometry.TriangleMesh):
        mesh = o3d.t.geometry.TriangleMesh.from_legacy(mesh)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    return scene


def capture(
    scene: o3d.t.geometry.RaycastingScene,
    sensor: DepthSensor,
    cam_to_world: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """One simulated depth frame: points ``(K, 3)`` float32 in the camera frame."""
    import open3d as o3d

    E = np.linalg.inv(cam_to_world)  # world -> camera
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(sensor.intrinsics()), o3d.core.Tensor(E), sensor.width, sensor.height
    )
    hit = scene.cast_rays(rays)
    z = hit["t_hit"].numpy().reshape(-1).astype(np.float64)
    d = rays.numpy().reshape(-1, 6)[:, 3:].astype(np.float64)
    ok = np.isfinite(z) & (z >= sensor.min_range) & (z <= sensor.max_range)
    z, d = z[ok], d[ok]
    n = hit["primitive_normals"].numpy().reshape(-1, 3)[ok]
    cos = np.abs(np.einsum("ij,ij->i", n, d)) / np.linalg.norm(d, axis=1)
    c0, c1 = sensor.grazing_cos
    keep_p = np.clip((cos - c0) / (c1 - c0), 0.0, 1.0) * (1.0 - sensor.dropout_frac)
    keep = rng.random(len(z)) < keep_p
    z, d = z[keep], d[keep]
    z = z + rng.normal(size=len(z)) * (sensor.sigma_1m * z**2)
    out = rng.random(len(z)) < sensor.outlier_frac
    z[out] *= rng.uniform(0.8, 1.2, int(out.sum()))
    d_cam = d @ E[:3, :3].T  # unit z by construction of the pinhole rays
    return (d_cam * z[:, None]).astype(np.float32)


def _smooth_noise(rng: np.random.Generator, s: np.ndarray, amp: float, n_waves: int = 3) -> np.ndarray:
    """A smooth random function of s in [0, 1] (a few low-frequency sines), amplitude about ``amp``."""
    f = rng.uniform(0.5, 3.0, n_waves)
    ph = rng.uniform(0, 2 * np.pi, n_waves)
    a = rng.uniform(0.5, 1.0, n_waves) / math.sqrt(n_waves)
    return amp * (np.sin(2 * np.pi * np.outer(s, f) + ph) @ a)


def _fuse(scene, sensor: DepthSensor, cams: list[np.ndarray], rng) -> tuple[np.ndarray, np.ndarray]:
    """Frames taken from ``cams`` fused in the frame of the middle camera: (points float32, its pose)."""
    ref = cams[len(cams) // 2]
    ref_inv = np.linalg.inv(ref)
    parts = []
    for C in cams:
        T = ref_inv @ C
        p = capture(scene, sensor, C, rng).astype(np.float64)
        parts.append(p @ T[:3, :3].T + T[:3, 3])
    return np.concatenate(parts).astype(np.float32), ref


def scan_room(
    mesh: o3d.geometry.TriangleMesh,
    n_scans: int,
    rng: np.random.Generator,
    *,
    sensor: DepthSensor = ROOM_SENSOR,
    frames_per_scan: int = 3,
    sweep_deg: float | None = None,
    clearance: float = 0.3,
    max_tries: int = 30,
) -> ScanSet:
    """Scan a room from :func:`~mdgd_pyg.synth.scenes.make_room` along a handheld walk (module docstring).

    Args:
        mesh: the room, z up, floor near its lowest point, walls 0.1 m thick on its bounding box.
        n_scans: number of fragments.
        rng: the source of all randomness.
        sensor: the depth camera.
        frames_per_scan: consecutive frames fused into one fragment.
        sweep_deg: how far the walk turns over the whole sequence; uniform in 300-420 deg by default
            (above 360 the sequence closes a loop).
        clearance: the camera keeps at least this distance (m) from every surface; trajectories that do not
            are redrawn (up to ``max_tries``, then the one with the largest clearance is used).

    Returns:
        a :class:`ScanSet` of ``n_scans`` fragments.
    """
    import open3d as o3d

    scene = raycaster(mesh)
    bb = mesh.get_axis_aligned_bounding_box()
    lo, hi = np.asarray(bb.min_bound), np.asarray(bb.max_bound)
    centre = (lo + hi) / 2
    half = np.maximum((hi - lo)[:2] / 2 - 0.1, 0.5)
    F = max(1, int(frames_per_scan))
    # Frame times in [0, 1]: the frames of fragment i span 60 % of its share of the walk.
    offsets = 0.6 * np.linspace(0, 1, F) if F > 1 else np.zeros(1)
    s = ((np.arange(n_scans)[:, None] + offsets[None, :]) / n_scans).reshape(-1)

    best, best_clear = None, -np.inf
    for _ in range(max_tries):
        radii = np.maximum(half - 1.0, 0.2) * rng.uniform(0.4, 1.0, 2)
        sweep = math.radians(sweep_deg if sweep_deg is not None else rng.uniform(300, 420))
        th = rng.uniform(0, 2 * np.pi) + sweep * s
        xy = centre[:2] + np.stack([radii[0] * np.cos(th), radii[1] * np.sin(th)], 1)
        xy += np.stack([_smooth_noise(rng, s, 0.15), _smooth_noise(rng, s, 0.15)], 1)
        z = lo[2] + np.clip(rng.uniform(1.3, 1.6) + _smooth_noise(rng, s, 0.12), 1.2, 1.7)
        # Look across the room, with a per-walk bias and a slow wobble.
        yaw = th + np.pi + rng.uniform(-1.0, 1.0) + _smooth_noise(rng, s, 0.3)
        pitch = -rng.uniform(0.1, 0.3) + _smooth_noise(rng, s, 0.1)
        roll = _smooth_noise(rng, s, 0.04)
        eye = np.concatenate([xy, z[:, None]], 1)
        clear = float(scene.compute_distance(o3d.core.Tensor(eye.astype(np.float32))).numpy().min())
        if clear > best_clear:
            best, best_clear = (eye, yaw, pitch, roll), clear
        if clear >= clearance:
            break
    eye, yaw, pitch, roll = best
    fwd = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], 1)
    cams = [look_at(e, e + f, roll=r) for e, f, r in zip(eye, fwd, roll, strict=True)]

    scans, poses = [], []
    for i in range(n_scans):
        pts, P = _fuse(scene, sensor, cams[i * F : (i + 1) * F], rng)
        scans.append(pts)
        poses.append(P)
    return ScanSet(scans, np.stack(poses))


def scan_object(
    mesh: o3d.geometry.TriangleMesh,
    n_scans: int,
    rng: np.random.Generator,
    *,
    sensor: DepthSensor = OBJECT_SENSOR,
    top_view: bool = True,
) -> ScanSet:
    """Scan an object from :func:`~mdgd_pyg.synth.scenes.make_object` on a turntable (module docstring).

    Scans are in turntable order (increasing azimuth, evenly spaced with jitter); with ``top_view`` one of
    them, at a random index, is taken from 75-88 deg elevation.
    """
    scene = raycaster(mesh)
    bb = mesh.get_axis_aligned_bounding_box()
    lo, hi = np.asarray(bb.min_bound), np.asarray(bb.max_bound)
    centre, size = (lo + hi) / 2, float((hi - lo).max())
    steps = np.arange(n_scans) + rng.uniform(-0.3, 0.3, n_scans)
    az = rng.uniform(0, 2 * np.pi) + 2 * np.pi * steps / n_scans
    el = np.radians(rng.uniform(-15, 55, n_scans))
    if top_view and n_scans > 0:
        el[rng.integers(n_scans)] = np.radians(rng.uniform(75, 88))
    dist = size * rng.uniform(2.0, 2.8, n_scans)
    scans, poses = [], []
    for a, e, r in zip(az, el, dist, strict=True):
        eye = centre + r * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        target = centre + rng.normal(0, 0.05 * size, 3)
        P = look_at(eye, target, roll=rng.uniform(-0.2, 0.2))
        scans.append(capture(scene, sensor, P, rng))
        poses.append(P)
    return ScanSet(scans, np.stack(poses))
