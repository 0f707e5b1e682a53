r"""Procedural training geometry: indoor rooms and small objects as Open3D triangle meshes.

Both generators assemble Open3D primitives (``create_box``, ``create_cylinder``, ``create_sphere``,
``create_cone``, ``create_torus``) under random similarity transforms and return one legacy
``o3d.geometry.TriangleMesh``. The primitives may interpenetrate: the meshes are only ever ray cast, so hidden
inner faces do not matter. Everything random comes from the ``numpy.random.Generator`` passed in, so a seed
gives the same mesh on every run.

* :func:`make_room`: a rectangular room, z up, floor at ``z = 0``, interior ``[0, W] x [0, D]``
  (W, D in 3-6.5 m, walls 0.1 m thick outside it), furnished along the walls (shelves full of books and jars,
  cabinets with drawers, desks with chairs, monitors and clutter, sofas, bins, lamps, plants) and in the middle
  (tables with chairs, rugs, pillars), plus wall details (skirting, pictures, door frames, radiators). The
  asymmetric clutter is what lets FPFH + RANSAC register its scans.
* :func:`make_object`: a blobby object centred at the origin whose largest extent is ``size`` (10-30 cm): a
  bumpy deformed ellipsoid body with ellipsoid / cylinder / cone / torus appendages, small bumps and studs,
  i.e. the scale and amount of detail of the Stanford bunny.
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # open3d is imported lazily: it is slow to import and optional for most of the library
    import open3d as o3d

__all__ = ["make_room", "make_object"]


# ------------------------------------------------------------------------------------------------------------
# Mesh assembly
# ------------------------------------------------------------------------------------------------------------


@functools.cache
def _unit(kind: str, res: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and triangles (F, 3) int64 of a unit primitive centred at the origin.

    box: [-0.5, 0.5]^3; cylinder: radius 1, z in [-0.5, 0.5]; cone: radius 1, base z = 0, apex z = 1;
    sphere: radius 1.
    """
    import open3d as o3d

    M = o3d.geometry.TriangleMesh
    if kind == "box":
        m = M.create_box(1.0, 1.0, 1.0)
        m.translate((-0.5, -0.5, -0.5))
    elif kind == "cylinder":
        m = M.create_cylinder(radius=1.0, height=1.0, resolution=res or 16, split=1)
    elif kind == "cone":
        m = M.create_cone(radius=1.0, height=1.0, resolution=res or 16, split=1)
    elif kind == "sphere":
        m = M.create_sphere(radius=1.0, resolution=res or 8)
    else:
        raise ValueError(kind)
    V = np.asarray(m.vertices, dtype=np.float64)
    F = np.asarray(m.triangles, dtype=np.int64)
    V.setflags(write=False)
    F.setflags(write=False)
    return V, F


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: rotation by ``angle`` about the unit ``axis``."""
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def _align_z(d: np.ndarray) -> np.ndarray:
    """A rotation taking +z onto the unit vector ``d``."""
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, d)
    s = np.linalg.norm(axis)
    if s < 1e-9:
        return np.eye(3) if d[2] > 0 else np.diag([1.0, -1.0, -1.0])
    return _rot_axis(axis, math.atan2(s, float(d @ z)))


class _Builder:
    """Accumulates transformed primitives and builds one mesh at the end (cheaper than repeated ``+=``)."""

    def __init__(self) -> None:
        self.V: list[np.ndarray] = []
        self.F: list[np.ndarray] = []
        self.n = 0
        # The frame that add() places parts in; furniture is built in a local frame.
        self.R = np.eye(3)
        self.t = np.zeros(3)

    def raw(self, V: np.ndarray, F: np.ndarray) -> None:
        """Add vertices given in the current frame."""
        self.V.append(V @ self.R.T + self.t)
        self.F.append(F + self.n)
        self.n += len(V)

    def add(self, kind: str, scale, center, R: np.ndarray | None = None, res: int = 0) -> None:
        """A unit primitive scaled per axis by ``scale``, rotated by ``R`` and moved to ``center``."""
        V, F = _unit(kind, res)
        V = V * np.asarray(scale, dtype=np.float64)
        if R is not None:
            V = V @ R.T
        self.raw(V + np.asarray(center, dtype=np.float64), F)

    def box(self, lo, hi, yaw: float = 0.0) -> None:
        """An axis-aligned (in the current frame, then yawed about its centre) box from corner lo to hi."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        self.add("box", hi - lo, (lo + hi) / 2, _rot_z(yaw) if yaw else None)

    def cyl(self, x: float, y: float, z0: float, r: float, h: float, res: int = 16) -> None:
        """A vertical cylinder of radius r standing on z0."""
        self.add("cylinder", (r, r, h), (x, y, z0 + h / 2), res=res)

    def mesh(self) -> o3d.geometry.TriangleMesh:
        import open3d as o3d

        m = o3d.geometry.TriangleMesh()
        m.vertices = o3d.utility.Vector3dVector(np.concatenate(self.V))
        m.triangles = o3d.utility.Vector3iVector(np.concatenate(self.F).astype(np.int32))
        m.compute_vertex_normals()
        return m


# ------------------------------------------------------------------------------------------------------------
# Rooms
# ------------------------------------------------------------------------------------------------------------


def _clutter(b: _Builder, rng, x0: float, x1: float, y0: float, y1: float, z: float, n: int) -> None:
    """``n`` small items (boxes, jars, balls, mugs) standing on the rectangle [x0, x1] x [y0, y1] at z."""
    for _ in range(n):
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        k = rng.random()
        if k < 0.4:
            sx, sy, sz = rng.uniform(0.05, 0.3), rng.uniform(0.05, 0.25), rng.uniform(0.03, 0.25)
            b.add("box", (sx, sy, sz), (x, y, z + sz / 2), _rot_z(rng.uniform(0, np.pi)))
        elif k < 0.75:
            r, h = rng.uniform(0.03, 0.08), rng.uniform(0.06, 0.3)
            b.cyl(x, y, z, r, h, res=12)
            if rng.random() < 0.3:  # a bottle neck or a lid knob
                b.cyl(x, y, z + h, r * 0.35, h * 0.3, res=8)
        else:
            r = rng.uniform(0.04, 0.1)
            b.add("sphere", (r, r, r * rng.uniform(0.7, 1.0)), (x, y, z + r * 0.8), res=6)


def _shelf(b: _Builder, rng, w: float) -> float:
    d, h = rng.uniform(0.28, 0.45), rng.uniform(1.2, 2.1)
    t = 0.02
    b.box((0, 0, 0), (t, d, h))
    b.box((w - t, 0, 0), (w, d, h))
    b.box((0, 0, h - t), (w, d, h))
    b.box((0, 0, 0), (w, t, h))
    n_boards = int(rng.integers(3, 6))
    zs = np.linspace(0.05, h - t, n_boards + 1)[:-1]
    for z in zs:
        b.box((t, 0, z), (w - t, d, z + t))
    for z0, z1 in zip(zs, list(zs[1:]) + [h - t], strict=True):
        x = t + rng.uniform(0.0, 0.1)
        gap = z1 - z0 - t
        while x < w - t - 0.05:
            if rng.random() < 0.6:  # a run of books of random width and height
                for _ in range(int(rng.integers(3, 12))):
                    bw = rng.uniform(0.015, 0.05)
                    if x + bw > w - t:
                        break
                    bh = min(gap - 0.01, rng.uniform(0.15, 0.32))
                    bd = rng.uniform(0.6, 0.95) * d
                    b.box((x, d - bd - 0.01, z0 + t), (x + bw, d - 0.01, z0 + t + bh))
                    x += bw + rng.uniform(0.0, 0.004)
            elif rng.random() < 0.5:
                r = rng.uniform(0.03, min(0.08, d / 2 - 0.02))
                b.cyl(x + r, d / 2, z0 + t, r, min(gap - 0.02, rng.uniform(0.08, 0.25)), res=12)
                x += 2 * r
            else:
                bw = rng.uniform(0.1, 0.3)
                top = z0 + t + min(gap - 0.02, rng.uniform(0.05, 0.25))
                b.box((x, 0.03, z0 + t), (min(x + bw, w - t), d * rng.uniform(0.5, 0.95), top))
                x += bw
            x += rng.uniform(0.02, 0.25)
    return d


def _cabinet(b: _Builder, rng, w: float) -> float:
    d, h = rng.uniform(0.4, 0.6), rng.uniform(0.5, 1.1)
    b.box((0, 0, 0.05), (w, d, h))
    b.box((0.03, 0.03, 0), (w - 0.03, d - 0.05, 0.05))  # recessed plinth
    n = int(rng.integers(2, 5))
    edges = np.linspace(0.07, h - 0.02, n + 1)
    cols = 1 if w < 0.7 else 2
    for c in range(cols):
        xa, xb = c * w / cols + 0.015, (c + 1) * w / cols - 0.015
        for z0, z1 in zip(edges[:-1], edges[1:], strict=True):
            b.box((xa, d, z0 + 0.008), (xb, d + 0.015, z1 - 0.008))
            hx, hz = (xa + xb) / 2, (z0 + z1) / 2
            b.box((hx - 0.06, d + 0.015, hz - 0.01), (hx + 0.06, d + 0.035, hz + 0.01))
    _clutter(b, rng, 0.05, w - 0.05, 0.05, d - 0.05, h, int(rng.integers(1, 5)))
    return d


def _chair(b: _Builder, rng, x: float, y: float, yaw: float) -> None:
    """A chair centred at (x, y) in the current frame, its back towards -y rotated by yaw."""
    s, hs = rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.48)
    R = _rot_z(yaw)
    c = np.array([x, y, 0.0])

    def part(lo, hi):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        b.add("box", hi - lo, R @ ((lo + hi) / 2) + c, R)

    part((-s / 2, -s / 2, hs - 0.04), (s / 2, s / 2, hs))
    part((-s / 2, -s / 2, hs), (s / 2, -s / 2 + 0.04, hs + rng.uniform(0.35, 0.5)))
    if rng.random() < 0.5:
        for sx in (-1, 1):
            for sy in (-1, 1):
                lo = (sx * s / 2 - 0.02 * (sx + 1), sy * s / 2 - 0.02 * (sy + 1), 0)
                hi = (sx * s / 2 - 0.02 * (sx - 1), sy * s / 2 - 0.02 * (sy - 1), hs - 0.04)
                part(lo, hi)
    else:  # office chair: pedestal and a five-spoke base
        b.cyl(x, y, 0.06, 0.03, hs - 0.1, res=10)
        for k in range(5):
            Rk = _rot_z(yaw + 2 * np.pi * k / 5)
            b.add("box", (0.3, 0.05, 0.04), Rk @ np.array([0.15, 0, 0.04]) + c, Rk)


def _desk(b: _Builder, rng, w: float) -> float:
    d, h = rng.uniform(0.6, 0.8), rng.uniform(0.72, 0.78)
    b.box((0, 0, h - 0.03), (w, d, h))
    lw = rng.uniform(0.04, 0.06)
    for lx in (0.02, w - 0.02 - lw):
        for ly in (0.02, d - 0.02 - lw):
            b.box((lx, ly, 0), (lx + lw, ly + lw, h - 0.03))
    if rng.random() < 0.5:  # drawer unit under one side
        b.box((w - 0.45, 0.05, 0.05), (w - 0.05, d - 0.05, h - 0.1))
    if rng.random() < 0.8:  # monitor on a stand, keyboard
        mx, mw = rng.uniform(0.3, w - 0.3), rng.uniform(0.45, 0.65)
        b.box((mx - 0.1, 0.1, h), (mx + 0.1, 0.3, h + 0.015))
        b.box((mx - 0.02, 0.12, h), (mx + 0.02, 0.15, h + 0.15))
        b.box((mx - mw / 2, 0.15, h + 0.1), (mx + mw / 2, 0.18, h + 0.1 + mw * 0.6))
        b.box((mx - 0.22, 0.4, h), (mx + 0.22, 0.55, h + 0.02))
    _clutter(b, rng, 0.05, w - 0.05, 0.05, d - 0.05, h, int(rng.integers(1, 6)))
    if rng.random() < 0.8:
        cx, cy = rng.uniform(0.3, w - 0.3), d + rng.uniform(0.1, 0.35)
        _chair(b, rng, cx, cy, np.pi + rng.uniform(-0.6, 0.6))
    return d


def _sofa(b: _Builder, rng, w: float) -> float:
    d = rng.uniform(0.8, 0.95)
    b.box((0, 0, 0.08), (w, d, 0.42))
    b.box((0, 0, 0.42), (w, 0.2, 0.85))
    b.box((0, 0, 0.42), (0.18, d, 0.62))
    b.box((w - 0.18, 0, 0.42), (w, d, 0.62))
    for x in (0.1, w - 0.1):  # feet
        for y in (0.1, d - 0.1):
            b.cyl(x, y, 0, 0.03, 0.08, res=8)
    n = int(rng.integers(2, 4))
    cw = (w - 0.36) / n
    for i in range(n):
        b.box((0.18 + i * cw + 0.01, 0.2, 0.42), (0.18 + (i + 1) * cw - 0.01, d - 0.02, 0.52))
    if rng.random() < 0.6:  # a pillow
        x = rng.uniform(0.3, w - 0.3)
        b.add("box", (0.35, 0.12, 0.35), (x, 0.28, 0.68), _rot_axis(np.array([1.0, 0, 0]), -0.3))
    return d


def _bin(b: _Builder, rng, w: float) -> float:
    r = w / 2
    b.cyl(r, r + 0.02, 0, r, rng.uniform(0.3, 0.65), res=20)
    return 2 * r + 0.02


def _lamp(b: _Builder, rng, w: float) -> float:
    x = y = w / 2
    ph = rng.uniform(1.3, 1.7)
    b.cyl(x, y, 0, 0.13, 0.03, res=16)
    b.cyl(x, y, 0.03, 0.012, ph, res=8)
    r = rng.uniform(0.15, 0.25)
    if rng.random() < 0.5:
        b.add("cone", (r, r, -0.3), (x, y, ph + 0.3), res=16)  # cone opening downwards
    else:
        b.cyl(x, y, ph, r, 0.25, res=16)
    return w


def _plant(b: _Builder, rng, w: float) -> float:
    x = y = w / 2
    r, h = w / 2 * rng.uniform(0.5, 0.8), rng.uniform(0.2, 0.45)
    b.cyl(x, y, 0, r, h, res=16)
    for _ in range(int(rng.integers(3, 8))):
        q = rng.uniform(0.08, 0.2)
        c = (x + rng.normal(0, r * 0.6), y + rng.normal(0, r * 0.6), h + rng.uniform(0.1, 0.7))
        b.add("sphere", (q, q, q * rng.uniform(0.6, 1.3)), c, res=6)
        b.cyl(x, y, h, 0.01, c[2] - h, res=6)
    return w


# (builder, width range, probability) of wall-side furniture
_WALL_ITEMS = (
    (_shelf, (0.6, 1.4), 0.26),
    (_cabinet, (0.5, 1.3), 0.2),
    (_desk, (1.0, 1.6), 0.2),
    (_sofa, (1.5, 2.2), 0.07),
    (_bin, (0.25, 0.4), 0.09),
    (_lamp, (0.35, 0.45), 0.06),
    (_plant, (0.35, 0.6), 0.12),
)


def _wall_details(b: _Builder, rng, L: float, H: float, door: bool) -> None:
    """Skirting, pictures, a door frame and a radiator on one wall (local frame: x along, y inwards)."""
    if rng.random() < 0.7:
        b.box((0, 0, 0), (L, 0.015, rng.uniform(0.06, 0.1)))
    if door and L > 1.5:
        x = rng.uniform(0.2, L - 1.2)
        dw, dh = rng.uniform(0.8, 0.95), rng.uniform(2.0, 2.1)
        b.box((x, 0, 0), (x + 0.07, 0.03, dh + 0.07))
        b.box((x + dw + 0.07, 0, 0), (x + dw + 0.14, 0.03, dh + 0.07))
        b.box((x, 0, dh), (x + dw + 0.14, 0.03, dh + 0.07))
        b.box((x + 0.07, 0.0, 0), (x + dw + 0.07, 0.015, dh))  # the door leaf
        b.cyl(x + dw - 0.02, 0.05, 1.0, 0.02, 0.04, res=8)
    for _ in range(int(rng.integers(0, 4))):
        pw, ph = rng.uniform(0.25, 1.0), rng.uniform(0.25, 0.8)
        x, z = rng.uniform(0, max(L - pw, 0.01)), rng.uniform(1.1, min(2.0, H - ph - 0.1))
        b.box((x, 0, z), (x + pw, rng.uniform(0.015, 0.04), z + ph))
    if rng.random() < 0.3:
        rw = rng.uniform(0.6, 1.2)
        x = rng.uniform(0, max(L - rw, 0.01))
        for k in range(int(rw / 0.06)):
            b.box((x + k * 0.06, 0.04, 0.15), (x + k * 0.06 + 0.04, 0.12, 0.7))


def _centre_table(b: _Builder, rng, cx: float, cy: float) -> None:
    """A rectangular or round table at (cx, cy) with clutter on it and chairs around it."""
    tw, td, th = rng.uniform(0.8, 1.6), rng.uniform(0.6, 1.0), rng.uniform(0.7, 0.76)
    b.R, b.t = _rot_z(rng.uniform(0, np.pi)), np.array([cx, cy, 0.0])
    if rng.random() < 0.5:
        b.box((-tw / 2, -td / 2, th - 0.04), (tw / 2, td / 2, th))
        for sx in (-1, 1):
            for sy in (-1, 1):
                b.cyl(sx * (tw / 2 - 0.06), sy * (td / 2 - 0.06), 0, 0.025, th - 0.04, res=10)
    else:  # round table on a pedestal
        b.cyl(0, 0, th - 0.04, td * 0.6, 0.04, res=32)
        b.cyl(0, 0, 0.03, 0.04, th - 0.07, res=12)
        b.cyl(0, 0, 0, 0.25, 0.03, res=20)
    n = int(rng.integers(1, 6))
    _clutter(b, rng, -tw / 2 + 0.1, tw / 2 - 0.1, -td / 2 + 0.1, td / 2 - 0.1, th, n)
    for k in range(int(rng.integers(1, 5))):
        a = k * np.pi / 2 + rng.uniform(-0.3, 0.3)
        dist = (tw if k % 2 == 0 else td) / 2 + rng.uniform(0.2, 0.4)
        _chair(b, rng, dist * math.cos(a), dist * math.sin(a), a - np.pi / 2 + rng.uniform(-0.4, 0.4))
    b.R, b.t = np.eye(3), np.zeros(3)


def make_room(
    rng: np.random.Generator,
    *,
    size: tuple[float, float, float] | None = None,
    ceiling: bool | None = None,
) -> o3d.geometry.TriangleMesh:
    """A furnished rectangular room (see the module docstring).

    Args:
        rng: the source of all randomness.
        size: interior ``(W, D, H)`` in metres; random (W 3.5-6.5, D 3-5.5, H 2.4-3) by default.
        ceiling: close the room with a ceiling; random (p = 0.5) by default.

    Returns:
        A legacy ``TriangleMesh`` in metres, z up, floor at ``z = 0``, interior ``[0, W] x [0, D]``.
    """
    if size is None:
        size = (rng.uniform(3.5, 6.5), rng.uniform(3.0, 5.5), rng.uniform(2.4, 3.0))
    W, D, H = size
    if ceiling is None:
        ceiling = bool(rng.random() < 0.5)
    b = _Builder()
    T = 0.1
    b.box((-T, -T, -0.05), (W + T, D + T, 0))
    b.box((-T, -T, 0), (0, D + T, H))
    b.box((W, -T, 0), (W + T, D + T, H))
    b.box((-T, -T, 0), (W + T, 0, H))
    b.box((-T, D, 0), (W + T, D + T, H))
    if ceiling:
        b.box((-T, -T, H), (W + T, D + T, H + 0.05))

    # Each wall gets a local frame: origin at one corner, x along the wall, y into the room, z up.
    walls = [
        (np.array([0.0, 0.0]), 0.0, W),
        (np.array([W, 0.0]), np.pi / 2, D),
        (np.array([W, D]), np.pi, W),
        (np.array([0.0, D]), -np.pi / 2, D),
    ]
    door_wall = int(rng.integers(0, 4))
    builders, widths, probs = zip(*_WALL_ITEMS, strict=True)
    probs = np.asarray(probs) / sum(probs)
    for k, (o, yaw, L) in enumerate(walls):
        R = _rot_z(yaw)
        origin = np.array([o[0], o[1], 0.0])
        b.R, b.t = R, origin
        _wall_details(b, rng, L, H, door=k == door_wall)
        s = rng.uniform(0.05, 0.7)
        while True:
            if rng.random() < 0.15:  # leave some wall free
                s += rng.uniform(0.3, 1.0)
                continue
            i = int(rng.choice(len(builders), p=probs))
            w = rng.uniform(*widths[i])
            if s + w > L - 0.05:
                break
            # Furniture stands a little off the wall and is not perfectly aligned with it.
            b.R = R @ _rot_z(rng.uniform(-0.05, 0.05))
            b.t = origin + R @ np.array([s, rng.uniform(0.0, 0.04), 0.0])
            builders[i](b, rng, w)
            s += w + rng.uniform(0.05, 0.6)

    b.R, b.t = np.eye(3), np.zeros(3)
    cx, cy = W / 2 + rng.uniform(-0.3, 0.3) * W / 2, D / 2 + rng.uniform(-0.3, 0.3) * D / 2
    if rng.random() < 0.5:  # rug
        lo = (cx - rng.uniform(0.6, 1.2), cy - rng.uniform(0.5, 1.0), 0)
        hi = (cx + rng.uniform(0.6, 1.2), cy + rng.uniform(0.5, 1.0), 0.01)
        b.box(lo, hi, yaw=rng.uniform(0, np.pi))
    if rng.random() < 0.65:
        _centre_table(b, rng, cx, cy)
    if rng.random() < 0.2:  # a pillar
        px, py = rng.uniform(0.8, W - 0.8), rng.uniform(0.8, D - 0.8)
        if rng.random() < 0.5:
            b.cyl(px, py, 0, rng.uniform(0.12, 0.25), H, res=24)
        else:
            q = rng.uniform(0.12, 0.25)
            b.box((px - q, py - q, 0), (px + q, py + q, H), yaw=rng.uniform(0, np.pi))
    return b.mesh()


# ------------------------------------------------------------------------------------------------------------
# Objects
# ------------------------------------------------------------------------------------------------------------


def _smooth_field(rng: np.random.Generator, n_waves: int, freq: tuple[float, float]):
    """A random smooth scalar field on R^3 (sum of plane waves), amplitude about 1."""
    k = rng.normal(size=(n_waves, 3))
    k *= (rng.uniform(*freq, size=n_waves) / np.linalg.norm(k, axis=1))[:, None]
    phase = rng.uniform(0, 2 * np.pi, n_waves)
    amp = rng.uniform(0.5, 1.0, n_waves) / math.sqrt(n_waves)

    def f(X: np.ndarray) -> np.ndarray:
        return np.sin(X @ k.T + phase) @ amp

    return f


def _blob(rng, radii: np.ndarray, bump: float, res: int) -> tuple[np.ndarray, np.ndarray]:
    """An ellipsoid with semi-axes ``radii`` displaced radially by coarse lobes and fine ripples."""
    V, F = _unit("sphere", res)
    f, g = _smooth_field(rng, 8, (1.5, 6.0)), _smooth_field(rng, 8, (8.0, 16.0))
    V = V * (1.0 + bump * f(V) + 0.3 * bump * g(V))[:, None]
    return V * radii, F


def make_object(rng: np.random.Generator, *, size: float | None = None) -> o3d.geometry.TriangleMesh:
    """A blobby object with detail (see the module docstring).

    Args:
        rng: the source of all randomness.
        size: largest extent of the bounding box in metres; uniform in 0.1-0.3 m by default.

    Returns:
        A legacy ``TriangleMesh`` in metres centred (bounding box) at the origin.
    """
    import open3d as o3d

    size = float(size) if size is not None else float(rng.uniform(0.1, 0.3))
    b = _Builder()
    body_r = rng.uniform(0.55, 1.0, 3)
    body_r[2] = rng.uniform(0.6, 1.0)
    V, F = _blob(rng, body_r, rng.uniform(0.08, 0.15), 40)
    b.raw(V, F)

    def surface_point():
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        n = d / body_r
        return d * body_r, n / np.linalg.norm(n)  # on the undeformed ellipsoid, with its normal

    for _ in range(int(rng.integers(3, 8))):
        p, n = surface_point()
        k = rng.random()
        if k < 0.4:  # a head or a bulge
            r = body_r.mean() * rng.uniform(0.3, 0.6)
            V, F = _blob(rng, r * rng.uniform(0.6, 1.0, 3), 0.1, 16)
            b.raw(V @ _rot_axis(rng.normal(size=3), rng.uniform(0, np.pi)).T + p + n * r * 0.5, F)
        elif k < 0.7:  # an ear, a limb or a spout
            R = _align_z(n + rng.normal(0, 0.4, 3))
            L, r = rng.uniform(0.3, 0.8), rng.uniform(0.06, 0.15)
            c = p + R @ np.array([0, 0, L / 2 - 0.1])
            if rng.random() < 0.5:
                b.add("cylinder", (r, r * rng.uniform(0.5, 1.0), L), c, R, res=16)
            else:
                b.add("sphere", (r * 1.5, r, L / 2), c, R, res=10)
        elif k < 0.85:  # a cone (horn, beak)
            R = _align_z(n + rng.normal(0, 0.3, 3))
            r, L = rng.uniform(0.08, 0.2), rng.uniform(0.2, 0.5)
            b.add("cone", (r, r, L), p - 0.05 * n, R, res=16)
        else:  # a handle
            tr, tt = rng.uniform(0.2, 0.35), rng.uniform(0.04, 0.08)
            m = o3d.geometry.TriangleMesh.create_torus(tr, tt, 24, 10)
            R = _align_z(np.cross(n, rng.normal(size=3)))  # the ring's plane contains the normal
            b.raw(np.asarray(m.vertices) @ R.T + p + n * tr * 0.6, np.asarray(m.triangles))
    for _ in range(int(rng.integers(8, 25))):  # small bumps and studs: local structure for FPFH
        p, n = surface_point()
        r = rng.uniform(0.04, 0.14)
        if rng.random() < 0.6:
            b.add("sphere", (r, r, r * rng.uniform(0.5, 1.0)), p + n * r * 0.1, _align_z(n), res=6)
        else:
            R = _align_z(n) @ _rot_z(rng.uniform(0, np.pi))
            b.add("box", (r * 1.5, r * rng.uniform(0.5, 1.5), r), p + n * r * 0.2, R)

    V = np.concatenate(b.V)
    lo, hi = V.min(0), V.max(0)
    s = size / float((hi - lo).max())
    b.V = [(v - (lo + hi) / 2) * s for v in b.V]
    return b.mesh()
