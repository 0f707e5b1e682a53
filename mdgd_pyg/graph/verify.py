r"""Check a synchronised solution against what the scans say about each other (docs/method.md §21).

A pose graph's solution can be wrong in two ways that the synchroniser cannot see:

* **a join placed against its own evidence**. Each used pair ``(i, j)`` has a **residual** at the solution, the
  rotation angle and the translation distance between its measured ``T_ij`` and ``P_i^{-1} P_j``; a pair *holds*
  when both are within ``EDGE_DEG`` degrees and ``EDGE_VOXELS`` voxels. The strong pairs that hold (at least
  ``strong_inliers``) bind scans into *cores*. Two cores (or a core and a lone scan) are joined by the other used
  pairs between them; the join is *contradicted* when the pairs that hold carry fewer than ``JOIN_MARGIN`` (2)
  times the inliers of the strongest pair that does not. Two weak pairs that disagree with about the same
  evidence do not say which is right (on sparse views of the bunny, a pair 5° off with 15 inliers against one 84°
  off with 19: the solution followed either, depending on the ranking of the pairs). Or nothing holds at all,
  the synchroniser having averaged contradicting pairs. A scan none of whose pairs holds is the simplest case.
* **a join that rests on one weak pair**: a *bridge* of the used graph (its only pair between two sides of two or more
  scans each) with fewer than ``strong_inliers`` inliers, which no other pair confirms. At the solution every matched
  pair across the bridge implies a pose, and its mutual matches that land within ``2 v`` of each other under it are
  its *implied inliers*. A right join has others: on the outdoor LiDAR half, the weak pair that joins scans 72-87 to
  the rest (29 inliers) has 27 other pairs across with 5-64 implied inliers. A chance alignment has none: a pair with
  12 inliers that turned two LiDAR scans by 180° had at most 4 across it. A bridge whose other pairs across reach
  fewer than ``min_inliers`` implied inliers is left out, unless the free-space test is on, the bridge's own pose
  passed it, and the solution lays another pair across on each other, away from each scan's dominant plane,
  without a free-space conflict (matches miss right joins where the other pairs overlap little).
* **a wrong join that agrees with itself**: a block of scans joined to the rest by pairs that are each plausible
  and consistent with each other (a repeated façade, look-alike rooms), so every residual is small. It shows where
  the solution puts two scans together that were never registered as a pair: one puts surfaces in space the other
  saw as empty (:func:`~mdgd_pyg.frontend.visibility.free_space_violation`, where the free-space test is on). Such
  a *conflict* between scans ``a`` and ``b`` of one group means that a wrong pair lies on every path between them;
  the weakest set of pairs that separates them (a minimum cut, the pairs' inliers as capacities) is the wrong join
  when each of its pairs is weak (fewer than ``strong_inliers``). Otherwise the conflict is only named, unless the
  evidence is overwhelming: conflicts of ``STRONG_CUT_FACTOR`` times the threshold or more between two sides of
  scans (two look-alike rooms joined by strong pairs), at least ``STRONG_CUT_CONFLICTS`` of them across the
  minimum cut between those sides, which then is cut whatever its pairs (docs/method.md §23.1).

:func:`verify_solution` returns the pairs to drop (the contradicted joins' pairs and the weak cuts), the evidence,
and one line per finding; the pipeline drops them, synchronises again and names the scans in its warnings.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mdgd_pyg.geometry import geodesic_angle, se3_inverse
from mdgd_pyg.graph.construction import components

__all__ = ["CONFIRM_OVERLAP", "EDGE_DEG", "EDGE_VOXELS", "JOIN_MARGIN", "EdgeResidual", "Conflict", "Verification",
           "edge_residuals", "geometric_overlap", "off_plane", "verify_solution"]

Pair = tuple[int, int]

#: a join with a pair that disagrees is kept only when the pairs that agree carry this many times its inliers
JOIN_MARGIN = 2.0
#: a used pair holds at the solution when its measured pose is within this rotation (degrees) ...
EDGE_DEG = 5.0
#: ... and this many voxels of translation
EDGE_VOXELS = 10.0
#: a weak bridge is confirmed by another pair across that the solution puts this much together (free space on)
CONFIRM_OVERLAP = 0.1
#: a minimum cut with a strong pair is made only when this many conflicts of at least this many times the
#: free-space threshold lie across it (right kitchen fragments reach 2.2 times, look-alike rooms 12; §23.1)
STRONG_CUT_CONFLICTS, STRONG_CUT_FACTOR = 3, 4.0
#: ... and each side of it keeps at least this many scans of the group
STRONG_CUT_MIN_SIDE = 3


@dataclass(frozen=True)
class EdgeResidual:
    """A used pair's disagreement with the solution: rotation ``deg`` and translation ``dist`` (scan units)."""

    pair: Pair
    deg: float
    dist: float
    holds: bool


@dataclass(frozen=True)
class Split:
    """A contradicted join between the scans ``side_a`` and ``side_b`` (each a core of strong pairs that hold, or
    one scan): the used pairs between them that hold (``agree``) and that do not (``against``)."""

    side_a: tuple[int, ...]
    side_b: tuple[int, ...]
    agree: tuple[Pair, ...]
    against: tuple[Pair, ...]


@dataclass(frozen=True)
class LoneBridge:
    """A weak ``bridge`` between ``side_a`` and ``side_b`` that no other matched pair across confirms: the most
    implied inliers of another pair across is ``best`` (0 when there is no other)."""

    bridge: Pair
    side_a: tuple[int, ...]
    side_b: tuple[int, ...]
    best: int


@dataclass(frozen=True)
class Conflict:
    """Scans ``a`` and ``b`` of one group, not registered as a pair, whose placed poses put ``violation`` of one's
    points in the other's observed free space; ``cut``: the weak pairs that separate them (empty when the
    weakest separation has a strong pair: then the conflict is only named)."""

    a: int
    b: int
    violation: float
    cut: tuple[Pair, ...]
    across: int = 0  # a cut with strong pairs: how many overwhelming conflicts it resolves (_overwhelming_cut)


@dataclass(frozen=True)
class Verification:
    """:func:`verify_solution`'s findings: the ``residuals`` of the used pairs, the contradicted joins
    (``splits``), the free-space ``conflicts``, ``drop``: the used pairs to leave out of the graph, and the weak
    ``bridges`` nothing confirms."""

    residuals: list[EdgeResidual]
    splits: list[Split] = field(default_factory=list)
    conflicts: list[Conflict] = field(default_factory=list)
    drop: frozenset[Pair] = frozenset()
    bridges: list[LoneBridge] = field(default_factory=list)

    @property
    def unsupported(self) -> list[int]:
        """Scans split off alone with no pair that holds."""
        return sorted(sp.side_b[0] if len(sp.side_b) == 1 else sp.side_a[0] for sp in self.splits
                      if not sp.agree and 1 in (len(sp.side_a), len(sp.side_b)))

    def notes(self, names: Sequence[str]) -> list[str]:
        """One warning line per contradicted join and per free-space conflict, with the evidence."""
        out = []
        res = {r.pair: r for r in self.residuals}

        def pair(p: Pair) -> str:
            return f"{names[p[0]]}-{names[p[1]]} ({res[p].deg:.1f} deg / {res[p].dist:.3g} off)"

        def side(members: tuple[int, ...]) -> str:
            shown = ", ".join(names[k] for k in members[:4])
            return shown + (f" and {len(members) - 4} more" if len(members) > 4 else "")

        for sp in self.splits:
            against = ", ".join(pair(p) for p in sp.against[:4])
            if not sp.agree and 1 in (len(sp.side_a), len(sp.side_b)):
                lone = sp.side_b[0] if len(sp.side_b) == 1 else sp.side_a[0]
                out.append(f"{names[lone]}: its registered pairs disagree with where the others put it ({against}); "
                           "split off")
                continue
            agree = ", ".join(pair(p) for p in sp.agree[:4])
            why = (f"the solution follows {agree} but disagrees with {against}, and neither side has twice the "
                   "other's inliers" if agree else
                   f"none of them agrees with the solution ({against})")
            out.append(f"the pairs that join {side(sp.side_a)} with {side(sp.side_b)} contradict each other: {why}; "
                       "left out, the two parts are registered separately")
        for b in self.bridges:
            i, j = b.bridge
            out.append(f"{names[i]}-{names[j]} alone joins {side(b.side_a)} with {side(b.side_b)}, and no other pair "
                       f"of them agrees with it (at most {b.best} matches of another pair fit its pose); left out, "
                       "the two parts are registered separately")
        for c in self.conflicts:
            head = (f"{names[c.a]} and {names[c.b]}: placed together, {c.violation:.0%} of one's points lie in space "
                    "the other's sensor saw as empty")
            if c.cut and c.across:
                cut = ", ".join(f"{names[i]}-{names[j]}" for i, j in c.cut)
                out.append(f"{head}, and {c.across} more pairs of scans across the same join conflict too; "
                           f"the pair(s) {cut} that joined them, strong ones included, are left out (the scans split "
                           "into separate groups)")
            elif c.cut:
                cut = ", ".join(f"{names[i]}-{names[j]}" for i, j in c.cut)
                out.append(f"{head}; the weak pair(s) {cut} that joined them are left out (the scans split into "
                           "separate groups)")
            else:
                out.append(f"{head}, though strong pairs join them: check that part of the result")
        return out


def edge_residuals(poses: np.ndarray, transforms: dict[Pair, np.ndarray], voxel_size: float) -> list[EdgeResidual]:
    """The residual of every pair ``(i, j)`` of ``transforms`` (``T_ij`` maps scan j into scan i) at the solution
    ``poses (N, 4, 4)`` scan->world."""
    pairs = sorted(transforms)
    if not pairs:
        return []
    i, j = np.array(pairs).T
    T = np.stack([np.asarray(transforms[p], dtype=np.float64) for p in pairs])
    S = se3_inverse(poses[i]) @ poses[j]
    deg = np.degrees(geodesic_angle(T[:, :3, :3], S[:, :3, :3]))
    dist = np.linalg.norm(T[:, :3, 3] - S[:, :3, 3], axis=1)
    holds = (deg <= EDGE_DEG) & (dist <= EDGE_VOXELS * voxel_size)
    return [EdgeResidual(p, float(d), float(t), bool(h)) for p, d, t, h in zip(pairs, deg, dist, holds, strict=True)]


def _boxes_touch(points: Sequence[np.ndarray], poses: np.ndarray, margin: float) -> np.ndarray:
    """``(N, N)`` bool: the world-frame bounding boxes of the scans' points overlap (within ``margin``)."""
    lo, hi = [], []
    for p, P in zip(points, poses, strict=True):
        w = np.asarray(p, dtype=np.float64) @ P[:3, :3].T + P[:3, 3]
        lo.append(w.min(0) - margin)
        hi.append(w.max(0) + margin)
    lo, hi = np.stack(lo), np.stack(hi)
    return np.all((lo[:, None] <= hi[None]) & (lo[None] <= hi[:, None]), axis=2)


def _weak_cut(n: int, pairs: Sequence[Pair], inliers: dict[Pair, int], a: int, b: int,
              strong_inliers: int) -> tuple[Pair, ...]:
    """The minimum cut between ``a`` and ``b`` in the graph of ``pairs`` (capacities: inliers) when each of its
    pairs is weak, else ``()``."""
    import networkx as nx

    G = nx.DiGraph()
    G.add_nodes_from(range(n))
    for p in pairs:
        G.add_edge(p[0], p[1], capacity=inliers[p])
        G.add_edge(p[1], p[0], capacity=inliers[p])
    _, (side_a, _) = nx.minimum_cut(G, a, b)
    cut = tuple(sorted(p for p in pairs if (p[0] in side_a) != (p[1] in side_a)))
    return cut if cut and all(inliers[p] < strong_inliers for p in cut) else ()


def _overwhelming_cut(n: int, pairs: Sequence[Pair], inliers: dict[Pair, int],
                      conflicts: Sequence[tuple[float, int, int]]) -> tuple[tuple[Pair, ...], int]:
    """The minimum cut (capacities: inliers, strong pairs too) that separates the two sides of the largest set of
    connected ``conflicts`` ``(violation, a, b)``, when they split into two sides (the conflict graph is bipartite:
    two look-alike places, each scan of one conflicting with scans of the other), at least
    ``STRONG_CUT_CONFLICTS`` of them lie across the cut and each side keeps ``STRONG_CUT_MIN_SIDE`` scans: ``(cut,
    conflicts across it)``; else ``((), 0)``."""
    import networkx as nx

    C = nx.Graph()
    C.add_edges_from((a, b) for _, a, b in conflicts)
    if C.number_of_edges() < STRONG_CUT_CONFLICTS:
        return (), 0
    part = C.subgraph(max(nx.connected_components(C), key=len))
    if part.number_of_edges() < STRONG_CUT_CONFLICTS or not nx.is_bipartite(part):
        return (), 0
    one, two = nx.bipartite.sets(part)
    G = nx.DiGraph()
    G.add_nodes_from(range(n))
    for p in pairs:
        G.add_edge(p[0], p[1], capacity=inliers[p])
        G.add_edge(p[1], p[0], capacity=inliers[p])
    G.add_edges_from(("s", k) for k in one)  # no capacity: infinite
    G.add_edges_from((k, "t") for k in two)
    _, (side, rest) = nx.minimum_cut(G, "s", "t")
    side, rest = side - {"s"}, rest - {"t"}
    held = components(n, list(pairs))
    group = set(np.flatnonzero(held == held[next(iter(one))]).tolist())
    if min(len(side & group), len(rest & group)) < STRONG_CUT_MIN_SIDE:
        return (), 0
    across = sum((a in side) != (b in side) for a, b in part.edges)
    cut = tuple(sorted(p for p in pairs if (p[0] in side) != (p[1] in side)))
    return (cut, across) if across >= STRONG_CUT_CONFLICTS else ((), 0)


def verify_solution(poses: np.ndarray, transforms: dict[Pair, np.ndarray], inliers: dict[Pair, int],
                    voxel_size: float, points: Sequence[np.ndarray] | None = None,
                    viewpoints: Sequence[np.ndarray | None] | None = None, free_space: float = 0.0,
                    strong_inliers: int = 30, measured: dict[Pair, float | None] | None = None,
                    candidates: Sequence[Pair] | None = None, keypoints: Sequence[np.ndarray] | None = None,
                    matches: dict[Pair, Any] | None = None, min_inliers: int = 10) -> Verification:
    """Check the solution ``poses (N, 4, 4)`` of the used pairs ``transforms`` (module docstring).

    Args:
        poses: scan->world poses of every scan (each group in its own frame).
        transforms: ``T_ij`` of each used pair ``(i, j)``, ``i < j`` (maps scan j into scan i).
        inliers: each used pair's RANSAC inliers (the cut capacities; ``strong_inliers`` or more: strong).
        voxel_size: the registration voxel (residual bound, free-space cells).
        points, viewpoints: each scan's down-sampled points and sensor position (its frame) for the free-space
            check; ``free_space`` its threshold (0: no free-space check).
        measured: each used pair's violation at its own registered pose, when known (those pairs are not
            measured again).
        candidates: the pairs ``(a, b)``, ``a < b``, the free-space check may test (the matched pairs: all of them
            up to 60 scans, ``O(N k)`` above); ``None``: every pair.
        keypoints, matches: each scan's keypoints ``(K_i, 3)`` and each matched pair's
            :class:`~mdgd_pyg.frontend.matching.Matches`, for the weak-bridge check (``None``: no such check);
            ``min_inliers``: the implied inliers another pair across a weak bridge needs to confirm it.

    Returns:
        :class:`Verification`.
    """
    n = len(poses)
    residuals = edge_residuals(poses, transforms, voxel_size)
    holds = {r.pair: r.holds for r in residuals}
    splits = _contradicted_joins(n, transforms, holds, inliers, strong_inliers)
    drop = {p for sp in splits for p in (*sp.agree, *sp.against)}
    bridges = []
    if keypoints is not None and matches is not None:
        seen = (points, viewpoints, free_space, measured or {}) if free_space > 0 and points is not None else None
        bridges = _lone_bridges(n, poses, [p for p in transforms if p not in drop], inliers, voxel_size, keypoints,
                                matches, strong_inliers, min_inliers, seen)
        drop.update(b.bridge for b in bridges)
    conflicts: list[Conflict] = []
    if free_space > 0 and points is not None and viewpoints is not None:
        if candidates is None:
            candidates = [(a, b) for a in range(n) for b in range(a + 1, n)]
        conflicts = _free_space_conflicts(n, poses, transforms, inliers, voxel_size, points, viewpoints, free_space,
                                          strong_inliers, drop, holds, measured or {}, candidates)
        for c in conflicts:
            drop.update(c.cut)
    return Verification(residuals, splits, conflicts, frozenset(drop), bridges)


def implied_inliers(poses: np.ndarray, keypoints: Sequence[np.ndarray], pair: Pair, matches, tau: float) -> int:
    """How many of a pair's mutual matches land within ``tau`` of each other under the solution's relative pose."""
    i, j = pair
    if len(matches) == 0:
        return 0
    T = se3_inverse(poses[i]) @ poses[j]
    a = np.asarray(keypoints[i], dtype=np.float64)[matches.idx_a]
    b = np.asarray(keypoints[j], dtype=np.float64)[matches.idx_b]
    return int((np.linalg.norm(b @ T[:3, :3].T + T[:3, 3] - a, axis=1) < tau).sum())


def _lone_bridges(n: int, poses: np.ndarray, kept: Sequence[Pair], inliers: dict[Pair, int], voxel_size: float,
                  keypoints: Sequence[np.ndarray], matches: dict[Pair, Any], strong_inliers: int,
                  min_inliers: int, seen: tuple | None = None) -> list[LoneBridge]:
    """The weak bridges of the graph of ``kept`` pairs that no other matched pair across confirms (module
    docstring), left out one at a time, the weakest first: a right pair that hangs on a wrong one (two scans
    turned together) stays, as its own group, once the wrong one is out. A bridge with no other matched pair
    across has nothing to contradict it and stays, and so does a bridge to a single scan: at 1500 keypoints a
    generated room's right leaf pair (21 inliers) had at most 6 implied inliers in its scan's other pairs, where
    a wrong 180° join of two LiDAR scans had 4, too close to tell.

    Where the free-space test is on (``seen``: points, viewpoints, threshold, each used pair's violation at its own
    pose), a bridge whose own pose passed it is also confirmed by geometry: another pair across that the solution
    puts together (:func:`geometric_overlap` of the points off each scan's dominant plane at least
    ``CONFIRM_OVERLAP``) with neither scan's points in the other's free space. On every 4th kitchen fragment,
    fragments 4-16 (14 inliers, right to 1.5°) are the only registered pair across; the best other pair had 6
    implied inliers, but 21 % of fragment 8's points off its dominant plane lie on fragment 4's at the solution,
    within the free space of both."""
    import networkx as nx

    G = nx.Graph()
    G.add_nodes_from(range(n))
    G.add_edges_from(kept)
    tau = 2.0 * voxel_size
    implied: dict[Pair, int] = {}
    out: list[LoneBridge] = []
    for _ in range(len(kept)):
        found = []
        for u, v in nx.bridges(G):
            p = (min(u, v), max(u, v))
            if inliers[p] >= strong_inliers:
                continue
            comp = nx.node_connected_component(G, p[0])
            G.remove_edge(*p)
            side = nx.node_connected_component(G, p[0])
            G.add_edge(*p)
            if min(len(side), len(comp) - len(side)) < 2:
                continue  # one scan on a weak pair: its other pairs are often too weak to confirm anything
            others = [q for q in matches
                      if q != p and q[0] in comp and q[1] in comp and (q[0] in side) != (q[1] in side)]
            if not others:
                continue
            for q in others:
                if q not in implied:
                    implied[q] = implied_inliers(poses, keypoints, q, matches[q], tau)
            best = max(implied[q] for q in others)
            if best < min_inliers and not (seen is not None and _seen_together(poses, p, others, voxel_size, *seen)):
                found.append(LoneBridge(p, tuple(sorted(side)), tuple(sorted(comp - side)), best))
        if not found:
            break
        weakest = min(found, key=lambda b: (inliers[b.bridge], b.bridge))
        G.remove_edge(*weakest.bridge)
        out.append(weakest)
    return out


def geometric_overlap(points_a: np.ndarray, points_b: np.ndarray, T_ab: np.ndarray, tau: float) -> float:
    """The larger fraction, over both directions, of one scan's points ``(K, 3)`` within ``tau`` of the other's
    under ``T_ab`` (maps scan b into scan a)."""
    from scipy.spatial import cKDTree

    a = np.asarray(points_a, dtype=np.float64)
    b = np.asarray(points_b, dtype=np.float64) @ T_ab[:3, :3].T + T_ab[:3, 3]
    if len(a) == 0 or len(b) == 0:
        return 0.0
    da, _ = cKDTree(b).query(a, distance_upper_bound=tau)
    db, _ = cKDTree(a).query(b, distance_upper_bound=tau)
    return float(max(np.isfinite(da).mean(), np.isfinite(db).mean()))


def off_plane(points: np.ndarray, tau: float) -> np.ndarray:
    """``(K,)`` bool: the points of ``points (K, 3)`` farther than ``tau`` from the scan's dominant plane (Open3D's
    RANSAC plane fit, 3 points, 1000 iterations, Open3D's random seed set to 0 so that the result repeats). All true
    for fewer than 3 points."""
    import open3d as o3d

    p = np.asarray(points, dtype=np.float64)
    keep = np.ones(len(p), dtype=bool)
    if len(p) < 3:
        return keep
    o3d.utility.random.seed(0)
    _, on_plane = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).segment_plane(float(tau), 3, 1000)
    keep[np.asarray(on_plane, dtype=np.int64)] = False
    return keep


def _seen_together(poses: np.ndarray, bridge: Pair, others: Sequence[Pair], voxel_size: float, points, viewpoints,
                   free_space: float, measured: dict[Pair, float | None]) -> bool:
    """Whether a weak bridge whose pose passed the free-space test has another pair across that the solution puts
    together without a free-space conflict (:func:`_lone_bridges`). The overlap counts only the points off each
    scan's dominant plane (:func:`off_plane`): a floor or the ground lies on itself under many wrong poses (two
    street scans turned 180 degrees about the vertical had 19-23 % of their points on each other, all of them on
    the ground, and none off it)."""
    from mdgd_pyg.frontend.visibility import free_space_violation

    own = measured.get(bridge)
    if own is None or own > free_space:
        return False
    tau = 2.0 * voxel_size
    off: dict[int, np.ndarray] = {}
    for a, b in others:
        if viewpoints[a] is None or viewpoints[b] is None:
            continue
        for k in (a, b):
            if k not in off:
                off[k] = off_plane(points[k], tau)
        T = se3_inverse(poses[a]) @ poses[b]
        if geometric_overlap(points[a][off[a]], points[b][off[b]], T, tau) < CONFIRM_OVERLAP:
            continue
        if free_space_violation(points[a], viewpoints[a], points[b], viewpoints[b], T, voxel_size) <= free_space:
            return True
    return False


def _contradicted_joins(n: int, transforms: dict[Pair, np.ndarray], holds: dict[Pair, bool],
                        inliers: dict[Pair, int], strong_inliers: int) -> list[Split]:
    """The joins between cores (components of the strong pairs that hold) whose agreeing pairs carry fewer than
    ``JOIN_MARGIN`` times the inliers of their strongest disagreeing one (module docstring)."""
    core = components(n, [p for p in transforms if holds[p] and inliers[p] >= strong_inliers])
    links: dict[tuple[int, int], list[Pair]] = {}
    for p in sorted(transforms):
        a, b = int(core[p[0]]), int(core[p[1]])
        if a != b:
            links.setdefault((min(a, b), max(a, b)), []).append(p)
    out = []
    for (a, b), pairs in links.items():
        agree = tuple(p for p in pairs if holds[p])
        against = tuple(sorted((p for p in pairs if not holds[p]), key=lambda p: -inliers[p]))
        if against and sum(inliers[p] for p in agree) < JOIN_MARGIN * inliers[against[0]]:
            members = (tuple(np.flatnonzero(core == a).tolist()), tuple(np.flatnonzero(core == b).tolist()))
            out.append(Split(*members, agree, against))
    return out


def _free_space_conflicts(n, poses, transforms, inliers, voxel_size, points, viewpoints, free_space,
                          strong_inliers, drop, holds, measured, candidates) -> list[Conflict]:
    """Pairs of scans of one group that the solution puts in each other's free space, worst first, each with the
    weak cut that separates them (computed on the pairs left after the earlier cuts)."""
    from mdgd_pyg.frontend.visibility import free_space_violation

    kept = [p for p in transforms if p not in drop]
    comp = components(n, kept)
    touch = _boxes_touch(points, poses, 2.0 * voxel_size)
    sensors = np.stack([P[:3, :3] @ np.asarray(vp, dtype=np.float64) + P[:3, 3] if vp is not None
                        else np.full(3, np.nan) for P, vp in zip(poses, viewpoints, strict=True)])
    baseline = np.linalg.norm(sensors[:, None] - sensors[None], axis=2)
    strong = [baseline[p] for p in kept if inliers[p] >= strong_inliers and holds.get(p)]
    if not strong:
        return []
    reach = float(np.quantile(strong, 0.9))  # the threshold was calibrated on pairs seen this far apart
    found = []
    for a, b in candidates:
        if comp[a] != comp[b] or not touch[a, b] or not baseline[a, b] <= reach:  # NaN: a scan without viewpoint
            continue
        if holds.get((a, b)) and measured.get((a, b)) is not None:
            continue  # a used pair at its own pose: the registration stage tested it
        T = se3_inverse(poses[a]) @ poses[b]
        v = free_space_violation(points[a], viewpoints[a], points[b], viewpoints[b], T, voxel_size)
        if v > free_space:
            found.append((v, a, b))
    cuts: set[Pair] = set()
    out = []
    for v, a, b in sorted(found, reverse=True):
        pairs = [p for p in kept if p not in cuts]
        comp = components(n, pairs)
        if comp[a] != comp[b]:
            continue  # an earlier cut already separated them
        cut = _weak_cut(n, pairs, inliers, a, b, strong_inliers)
        cuts.update(cut)
        out.append(Conflict(a, b, float(v), cut))
    pairs = [p for p in kept if p not in cuts]
    comp = components(n, pairs)
    heavy = [(v, a, b) for v, a, b in found if v >= STRONG_CUT_FACTOR * free_space and comp[a] == comp[b]]
    cut, across = _overwhelming_cut(n, pairs, inliers, heavy)
    if cut:  # named by its worst conflict, which it resolves
        v, a, b = max(heavy)
        cuts.update(cut)
        out = [c for c in out if (c.a, c.b) != (a, b)] + [Conflict(a, b, float(v), cut, across - 1)]
    comp = components(n, [p for p in kept if p not in cuts])
    return [c for c in out if c.cut or comp[c.a] == comp[c.b]]  # a conflict a later cut resolved is not named
