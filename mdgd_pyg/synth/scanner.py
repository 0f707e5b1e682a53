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

Trajectories (the turntable and handheld-sequence scenes, with the RGB-D noise model of :class:`RGBDSensor`, are at
the end of the module: :func:`scan_turntable`, :func:`scan_handheld`):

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
    "pinhole_intrinsics",
    "ROOM_SENSOR",
    "OBJECT_SENSOR",
    "ScanSet",
    "look_at",
    "raycaster",
    "capture",
    "scan_room",
    "scan_object",
    "RGBDSensor",
    "KINECT_SENSOR",
    "STRUCTURED_LIGHT_SENSOR",
    "capture_rgbd",
    "scan_handheld",
    "scan_turntable",
]


def pinhole_intrinsics(width: int, height: int, fov_deg: float) -> np.ndarray:
    """The (3, 3) pinhole matrix of an image ``width x height`` with horizontal field of view ``fov_deg``,
    principal point at the image centre."""
    f = (width / 2) / math.tan(math.radians(fov_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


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
        return pinhole_intrinsics(self.width, self.height, self.fov_deg)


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


def _walk(scene, mesh, s: np.ndarray, rng, sweep_deg, clearance: float, max_tries: int) -> list[np.ndarray]:
    """Camera -> world poses of a handheld walk around a room at the walk times ``s`` in [0, 1] (see
    :func:`scan_room`: a smooth loop at 1.2-1.7 m looking across the room, redrawn until it keeps ``clearance``)."""
    import open3d as o3d

    bb = mesh.get_axis_aligned_bounding_box()
    lo, hi = np.asarray(bb.min_bound), np.asarray(bb.max_bound)
    centre = (lo + hi) / 2
    half = np.maximum((hi - lo)[:2] / 2 - 0.1, 0.5)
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
    return cams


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
    scene = raycaster(mesh)
    F = max(1, int(frames_per_scan))
    # Frame times in [0, 1]: the frames of fragment i span 60 % of its share of the walk.
    offsets = 0.6 * np.linspace(0, 1, F) if F > 1 else np.zeros(1)
    s = ((np.arange(n_scans)[:, None] + offsets[None, :]) / n_scans).reshape(-1)
    cams = _walk(scene, mesh, s, rng, sweep_deg, clearance, max_tries)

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


# ------------------------------------------------------------------------------------------------------------
# A depth camera with a measured noise model: the turntable and handheld-sequence scenes
# ------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RGBDSensor:
    r"""A pinhole depth camera with the error model of real consumer depth sensors. Lengths in metres.

    The depth image is ray cast like :class:`DepthSensor`, then, per pixel (incidence angle ``theta`` between the
    ray and the surface normal):

    * **grazing and random dropout**: as :class:`DepthSensor` (``grazing_cos``, ``dropout_frac``);
    * **flying pixels**: a pixel whose 4-neighbourhood holds a depth jump larger than
      ``edge_jump + edge_rel * z`` becomes, with probability ``flying_prob``, a mixture
      ``(1 - a) z + a z_nb`` of its depth and the neighbour's across the jump (``a ~ U(0.1, 0.9)``): the
      mixed returns real sensors give at depth discontinuities;
    * **axial noise** (Nguyen, Izadi & Lovell 2012, Kinect v1):
      ``sigma_z = axial[0] + axial[1] (z - axial[2])^2 + axial[3] / sqrt(z) * theta^2 / (pi/2 - theta)^2``;
    * **lateral noise**: the pixel's back-projection moves by ``sigma_px = lateral[0] + lateral[1] * theta /
      (pi/2 - theta)`` pixels in each image direction (Nguyen et al.: 0.8 + 0.035 theta / (pi/2 - theta));
    * **quantisation**: of the disparity when ``disparity_step > 0`` (Kinect v1: ``d = fb / z`` rounded to
      1/8 pixel, ``fb = focal_baseline`` px m, so the depth step grows as ``z^2 / (8 fb)``: 2.9 mm at 1 m), then
      of the stored depth to ``depth_unit`` (the 1 mm of a 16-bit depth image);
    * **outliers**: ``outlier_frac`` of the points get a depth off by a factor in ``[0.8, 1.2]``.

    ``theta`` is clipped to 80 deg in the noise terms (the model's own range ends near 70-80 deg).
    """

    width: int = 320
    height: int = 240
    fov_deg: float = 57.0
    min_range: float = 0.4
    max_range: float = 4.0
    axial: tuple[float, float, float, float] = (0.0012, 0.0019, 0.4, 0.0001)
    lateral: tuple[float, float] = (0.8, 0.035)
    disparity_step: float = 0.125
    focal_baseline: float = 43.5
    depth_unit: float = 0.001
    flying_prob: float = 0.5
    edge_jump: float = 0.02
    edge_rel: float = 0.02
    outlier_frac: float = 0.0005
    dropout_frac: float = 0.01
    grazing_cos: tuple[float, float] = (0.05, 0.2)

    def intrinsics(self) -> np.ndarray:
        """The (3, 3) pinhole matrix, principal point at the image centre."""
        return pinhole_intrinsics(self.width, self.height, self.fov_deg)

    def sigma_axial(self, z, theta=0.0) -> np.ndarray:
        """Axial noise standard deviation (m) at depth ``z`` and incidence ``theta`` (radians)."""
        a0, a2, z0, ath = self.axial
        th = np.minimum(np.abs(np.asarray(theta, dtype=np.float64)), math.radians(80.0))
        z = np.asarray(z, dtype=np.float64)
        return a0 + a2 * (z - z0) ** 2 + ath / np.sqrt(z) * th**2 / (np.pi / 2 - th) ** 2


#: A Kinect v1-like camera at QVGA (320 x 240, 57 deg): Nguyen et al.'s axial and lateral noise, 1/8-pixel
#: disparity and 1 mm depth quantisation, flying pixels at depth edges.
KINECT_SENSOR = RGBDSensor()
#: A close-range structured-light scanner (0.15-1.2 m, 35 deg): axial ``0.1 mm + 0.8 mm (z - 0.2)^2``, 0.4 px
#: lateral noise, 0.1 mm depth steps, fewer flying pixels.
STRUCTURED_LIGHT_SENSOR = RGBDSensor(
    width=320,
    height=240,
    fov_deg=35.0,
    min_range=0.15,
    max_range=1.2,
    axial=(0.0001, 0.0008, 0.2, 0.00002),
    lateral=(0.4, 0.02),
    disparity_step=0.0,
    depth_unit=0.0001,
    flying_prob=0.2,
    edge_jump=0.003,
    edge_rel=0.01,
    outlier_frac=0.0002,
    dropout_frac=0.01,
)


def capture_rgbd(
    scene: o3d.t.geometry.RaycastingScene,
    sensor: RGBDSensor,
    cam_to_world: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """One depth frame of :class:`RGBDSensor` (its docstring lists the error model): ``(K, 3)`` float64 points
    in the camera frame (OpenCV axes)."""
    import open3d as o3d

    H, W = sensor.height, sensor.width
    K = sensor.intrinsics()
    f = K[0, 0]
    E = np.linalg.inv(cam_to_world)
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(E), W, H)
    hit = scene.cast_rays(rays)
    z = hit["t_hit"].numpy().reshape(H, W).astype(np.float64)
    d = rays.numpy().reshape(H, W, 6)[..., 3:].astype(np.float64)
    nrm = hit["primitive_normals"].numpy().reshape(H, W, 3).astype(np.float64)
    ok = np.isfinite(z) & (z >= sensor.min_range) & (z <= sensor.max_range)
    z = np.where(ok, z, np.nan)
    cos = np.abs(np.einsum("hwk,hwk->hw", nrm, d)) / np.linalg.norm(d, axis=-1)
    theta = np.arccos(np.clip(cos, 0.0, 1.0))

    # Flying pixels: mix a depth with its neighbour's across a jump (only between two valid depths).
    zf = z.copy()
    if sensor.flying_prob > 0:
        jump_best = np.zeros((H, W))
        z_nb = np.full((H, W), np.nan)
        for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            nb = np.full((H, W), np.nan)
            ys, yd = (slice(dy, H), slice(0, H - dy)) if dy >= 0 else (slice(0, H + dy), slice(-dy, H))
            xs, xd = (slice(dx, W), slice(0, W - dx)) if dx >= 0 else (slice(0, W + dx), slice(-dx, W))
            nb[yd, xd] = z[ys, xs]
            with np.errstate(invalid="ignore"):
                jump = np.abs(nb - z)
                better = np.isfinite(jump) & (jump > jump_best)
            jump_best[better], z_nb[better] = jump[better], nb[better]
        edge = ok & (jump_best > sensor.edge_jump + sensor.edge_rel * np.nan_to_num(z))
        fly = edge & (rng.random((H, W)) < sensor.flying_prob)
        a = rng.uniform(0.1, 0.9, (H, W))
        zf[fly] = (1 - a[fly]) * z[fly] + a[fly] * z_nb[fly]

    c0, c1 = sensor.grazing_cos
    keep = ok & (rng.random((H, W)) < np.clip((cos - c0) / (c1 - c0), 0.0, 1.0) * (1.0 - sensor.dropout_frac))
    z, th, dc = zf[keep], theta[keep], (d @ E[:3, :3].T)[keep]  # camera-frame ray directions, unit z
    z = z + rng.normal(size=len(z)) * sensor.sigma_axial(z, th)
    if sensor.disparity_step > 0:
        disp = np.round(sensor.focal_baseline / z / sensor.disparity_step) * sensor.disparity_step
        z = sensor.focal_baseline / np.maximum(disp, sensor.disparity_step)
    if sensor.depth_unit > 0:
        z = np.round(z / sensor.depth_unit) * sensor.depth_unit
    out = rng.random(len(z)) < sensor.outlier_frac
    z[out] *= rng.uniform(0.8, 1.2, int(out.sum()))
    thc = np.minimum(th, math.radians(80.0))
    s_px = sensor.lateral[0] + sensor.lateral[1] * thc / (np.pi / 2 - thc)
    uv = dc[:, :2] + rng.normal(size=(len(z), 2)) * (s_px / f)[:, None]
    pts = np.concatenate([uv * z[:, None], z[:, None]], 1)
    good = (z >= sensor.min_range) & (z <= sensor.max_range)
    return pts[good]


def _se3_exp_small(rng: np.random.Generator, sigma_rad: float, sigma_m: float) -> np.ndarray:
    """A random rigid motion: rotation vector ~ N(0, sigma_rad^2 I), translation ~ N(0, sigma_m^2 I)."""
    w = rng.normal(0.0, sigma_rad, 3)
    a = float(np.linalg.norm(w))
    Kx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    R = np.eye(3) if a < 1e-12 else np.eye(3) + math.sin(a) / a * Kx + (1 - math.cos(a)) / a**2 * Kx @ Kx
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.normal(0.0, sigma_m, 3)
    return T


def _grid_mean(points: np.ndarray, voxel: float) -> np.ndarray:
    """The mean of the points in each occupied voxel (Open3D's ``voxel_down_sample`` rule, up to the order of
    the voxels): the averaging a TSDF fusion does, without its surface extraction."""
    if voxel <= 0 or len(points) == 0:
        return points
    idx = np.floor(points / voxel).astype(np.int64)
    idx -= idx.min(0)
    dims = idx.max(0) + 1
    key = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
    _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    return np.stack([np.bincount(inv, weights=points[:, k], minlength=len(cnt)) for k in range(3)], 1) / cnt[:, None]


def scan_handheld(
    mesh: o3d.geometry.TriangleMesh,
    n_fragments: int,
    rng: np.random.Generator,
    *,
    sensor: RGBDSensor = KINECT_SENSOR,
    frames_per_fragment: int = 5,
    span: float = 0.8,
    drift_deg: float = 0.1,
    drift_m: float = 0.002,
    fuse_voxel: float = 0.006,
    sweep_deg: float | None = None,
    clearance: float = 0.3,
    max_tries: int = 30,
) -> ScanSet:
    """A handheld RGB-D sequence of a room, cut into fragments the way 3DMatch's are.

    The camera walks the loop of :func:`scan_room` (1.2-1.7 m high, looking across the room, turning 300-420
    deg over the sequence by default). Fragment ``i`` fuses ``frames_per_fragment`` frames of
    :func:`capture_rgbd` taken over ``span`` of its share of the walk (so consecutive fragments overlap
    strongly and fragments far apart in the sequence see other walls), in the frame of its **first** frame,
    which is also its ground-truth pose. The frames are placed by a simulated odometry that drifts: frame
    ``k`` is put at ``C_0^{-1} C_k D_k`` with ``D_k = D_{k-1} exp(xi_k)``, ``xi_k`` a random motion of
    ``drift_deg`` / ``drift_m`` standard deviation per axis and frame (``D_0 = I``), so a fragment is slightly
    warped against the truth, as real fragments are. The points are then averaged per ``fuse_voxel`` voxel (6 mm,
    the point spacing of the 3DMatch fragments; 0 keeps every point).

    Returns:
        a :class:`ScanSet` of ``n_fragments`` fragments (float32, fragment frame) and their GT poses.
    """
    scene = raycaster(mesh)
    F = max(1, int(frames_per_fragment))
    offsets = span * np.linspace(0, 1, F) if F > 1 else np.zeros(1)
    s = ((np.arange(n_fragments)[:, None] + offsets[None, :]) / n_fragments).reshape(-1)
    cams = _walk(scene, mesh, s, rng, sweep_deg, clearance, max_tries)
    scans, poses = [], []
    for i in range(n_fragments):
        frames = cams[i * F : (i + 1) * F]
        ref_inv = np.linalg.inv(frames[0])
        D = np.eye(4)
        parts = []
        for k, C in enumerate(frames):
            if k:
                D = D @ _se3_exp_small(rng, math.radians(drift_deg), drift_m)
            T = ref_inv @ C @ D
            p = capture_rgbd(scene, sensor, C, rng)
            parts.append(p @ T[:3, :3].T + T[:3, 3])
        scans.append(_grid_mean(np.concatenate(parts), fuse_voxel).astype(np.float32))
        poses.append(frames[0])
    return ScanSet(scans, np.stack(poses))


def scan_turntable(
    mesh: o3d.geometry.TriangleMesh,
    n_scans: int = 36,
    rng: np.random.Generator | None = None,
    *,
    sensor: RGBDSensor = STRUCTURED_LIGHT_SENSOR,
    elevation_deg: float = 20.0,
    second_ring_deg: float | None = None,
    distance: float = 2.5,
) -> ScanSet:
    """An object on a turntable, seen by a fixed close-range camera: views on a circle at equal azimuth steps.

    With one ring the ``n_scans`` views are ``360 / n_scans`` deg apart (10 deg for 36) at ``elevation_deg``;
    with ``second_ring_deg`` the first half of the views is that ring and the second half another ring at that
    elevation, its azimuths shifted by half a step. The camera sits ``distance`` object sizes from the centre of
    the object's bounding box and looks at it (a rig: no jitter). Views are in turntable order; each scan is in
    its sensor frame, its GT pose the camera pose in the object's frame.
    """
    rng = np.random.default_rng() if rng is None else rng
    scene = raycaster(mesh)
    bb = mesh.get_axis_aligned_bounding_box()
    lo, hi = np.asarray(bb.min_bound), np.asarray(bb.max_bound)
    centre, size = (lo + hi) / 2, float((hi - lo).max())
    rings = [(elevation_deg, 0.0)] if second_ring_deg is None else [(elevation_deg, 0.0), (second_ring_deg, 0.5)]
    counts = [n_scans] if len(rings) == 1 else [n_scans - n_scans // 2, n_scans // 2]
    az0 = rng.uniform(0, 2 * np.pi)
    scans, poses = [], []
    for (el, shift), m in zip(rings, counts, strict=True):
        e = math.radians(el)
        for k in range(m):
            a = az0 + 2 * np.pi * (k + shift) / m
            eye = centre + distance * size * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a),
                                                       math.sin(e)])
            P = look_at(eye, centre)
            scans.append(capture_rgbd(scene, sensor, P, rng).astype(np.float32))
            poses.append(P)
    return ScanSet(scans, np.stack(poses))
