"""The pipeline's stages after the front end: overlap score, pair choice, registration (with bridging), the pose
graph and its initialiser, synchronisation and refinement.

Each stage is a function from the previous stages' outputs to a new value; none edits its inputs. The per-pair
work runs as the jobs of :mod:`mdgd_pyg.frontend.jobs` through :mod:`mdgd_pyg.frontend.stages`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from mdgd_pyg.config import PipelineConfig
from mdgd_pyg.errors import ScanReadError
from mdgd_pyg.frontend.descriptors import ScanFeatures
from mdgd_pyg.frontend.jobmap import map_jobs
from mdgd_pyg.frontend.jobs import PairRegistration, icp_job
from mdgd_pyg.frontend.matching import Matches
from mdgd_pyg.frontend.stages import Pair, PairStatistics, register_scene_pairs
from mdgd_pyg.geometry import geodesic_angle, se3_inverse
from mdgd_pyg.graph.construction import components, k_eff

__all__ = ["NEEDS_OVERLAP_ESTIMATE", "candidate_pairs", "overlap_scores", "choose_pairs", "pair_flag",
           "RegisteredPairs", "register_pairs", "REVOTED", "revote_conflicts", "GROUND_SEARCHED",
           "ground_search_bridges", "verify_links", "components",
           "pose_graph", "synchronise", "verify", "refine_pairs", "fine_joint", "fine_quality"]

# Synchronisers whose edge_conf overlap column must be an overlap estimate (the OverlapNet's), not a ranking.
NEEDS_OVERLAP_ESTIMATE = ("mdgd",)


def _score(overlap: str | Callable, stats: PairStatistics, features: Sequence[ScanFeatures]) -> np.ndarray:
    if callable(overlap):
        return np.asarray(overlap(stats, features), dtype=np.float64)
    if overlap == "count":
        from mdgd_pyg.graph.scores import count_overlap_score

        return count_overlap_score(stats.n_matches, stats.consistency, stats.n_keypoints)
    from mdgd_pyg.weights import predict_overlap  # the shipped OverlapNet; FormatError when absent

    return np.asarray(predict_overlap(stats), dtype=np.float64)


def candidate_pairs(features: Sequence[ScanFeatures], config: PipelineConfig, voxel_size: float,
                    executor: Any = None) -> tuple[list[Pair], bool]:
    """``(pairs, grow)``: the pairs to match, sorted, and whether matching grows them
    (:meth:`~mdgd_pyg.config.PipelineConfig.candidate_mode`): all pairs; the seeds of the grown candidates
    (:func:`~mdgd_pyg.frontend.retrieval.seed_pairs`, ``grow`` True); or each scan's ``m`` best partners by a global
    descriptor and the matching screen (``config.screen``, :mod:`mdgd_pyg.frontend.retrieval`) and its next
    ``config.sequential`` scans in the input order."""
    n = len(features)
    mode, m = config.candidate_mode(n)
    if mode == "all":
        return [(i, j) for i in range(n) for j in range(i + 1, n)], False
    from mdgd_pyg.frontend import retrieval

    if mode == "grow":
        return retrieval.seed_pairs(features, retrieval.GROW_SEEDS, config.sequential, seed=config.seed), True
    return retrieval.candidate_pairs(features, m, seed=config.seed, screen=config.screen, voxel_size=voxel_size,
                                     executor=executor, sequential=config.sequential,
                                     threads=config.job_threads(executor)), False


def overlap_scores(stats: PairStatistics, features: Sequence[ScanFeatures],
                   config: PipelineConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(score, conf_score)``, both ``(N, N)`` symmetric: ``score`` ranks the pairs (``config.overlap``);
    ``conf_score`` is the overlap that ``edge_conf`` carries: the OverlapNet's estimate for the learned synchroniser
    (it was trained on those), else ``score``."""
    from mdgd_pyg.graph.scores import symmetric_score

    def unmatched_zero(s: np.ndarray) -> np.ndarray:  # pairs left out by candidate retrieval score 0
        return s if stats.matched.sum() == stats.n * (stats.n - 1) else np.where(stats.matched, s, 0.0)

    score = unmatched_zero(symmetric_score(_score(config.overlap, stats, features)))
    if config.overlap == "learned" or config.sync not in NEEDS_OVERLAP_ESTIMATE:
        return score, score
    return score, unmatched_zero(symmetric_score(_score("learned", stats, features)))


def choose_pairs(score: np.ndarray, candidates: Sequence[Pair], config: PipelineConfig) -> list[Pair]:
    """The pairs to register, sorted: every candidate (``full``, ``pruned``) or each scan's top-k partners by
    ``score`` among the candidates (``sparse``: ``k_eff = min(k, N / 2)``, each unordered pair once)."""
    if config.graph in ("full", "pruned"):
        return sorted(candidates)
    from mdgd_pyg.graph.construction import topk_edges, unique_pairs

    pairs = unique_pairs(topk_edges(torch.as_tensor(score), config.k))  # (2, P), i < j
    matched = set(candidates)
    return sorted(p for p in ((int(a), int(b)) for a, b in pairs.t().tolist()) if p in matched)


def pair_flag(reg: PairRegistration, config: PipelineConfig, voxel_size: float) -> str:
    """``""`` when a registration may enter the pose graph, else why not: ``"registration failed"``, ``"too few
    inliers"`` (RANSAC reports success from 3; the pipeline asks ``config.min_inliers``), ``"free-space conflict"``
    (``config.free_space``) or ``"pruned"``."""
    if not reg.ok:
        return "registration failed"
    if reg.n_inliers < config.min_inliers and reg.reason != GROUND_SEARCHED:  # its evidence is not matches (§24)
        return "too few inliers"
    if _threshold(config) > 0 and reg.free_space is not None and reg.free_space > config.free_space:
        return "free-space conflict"
    if config.graph == "pruned" and reg.residual >= config.prune_voxels * voxel_size:
        return "pruned"
    return ""


def _threshold(config: PipelineConfig) -> float:
    """The free-space threshold in force: 0 (off) while ``"auto"`` is not calibrated (:func:`calibrate_free_space`)."""
    return 0.0 if config.free_space == "auto" else float(config.free_space)


@dataclass(frozen=True)
class FreeSpaceCalibration:
    """How ``free_space="auto"`` resolved: ``threshold`` (0: off), from ``n_strong`` strong pairs whose violations'
    median is ``median`` (NaN when none was measured)."""

    threshold: float
    n_strong: int
    median: float

    def note(self) -> str:
        if self.threshold > 0:
            return (f"free-space test on at {self.threshold:.3f}: the scans' origins agree with {self.n_strong} strong "
                    f"pairs as viewpoints (median violation {self.median:.3f})")
        if self.n_strong < FREE_SPACE_MIN_STRONG:
            return f"free-space test off: {self.n_strong} strong pair(s) measured, too few to calibrate it"
        return (f"free-space test off: the scans' origins are not their viewpoints (the strong pairs' median "
                f"violation is {self.median:.3f})")


#: :func:`calibrate_free_space` needs at least this many strong pairs with a measured violation
FREE_SPACE_MIN_STRONG = 3


def calibrate_free_space(regs: dict[Pair, PairRegistration], config: PipelineConfig) -> FreeSpaceCalibration:
    """Resolve ``free_space="auto"`` on the registered pairs (docs/method.md §17.1).

    The strong pairs (at least ``LINK_STRONG * config.min_inliers`` inliers) are mostly right, so their median
    violation says whether each scan's origin is its viewpoint: at most ``FREE_SPACE_TRUST`` for laser scans and
    RGB-D fragments, far more for scans in an object's frame. The median holds while at least half of them are
    right (a sparse LiDAR subset had one wrong strong pair in 9, which put the 90th percentile at 0.07). Trusted,
    the threshold is ``max(FREE_SPACE_FLOOR, FREE_SPACE_SPREAD * median)``; else (or with fewer than
    ``FREE_SPACE_MIN_STRONG`` measured strong pairs) 0, off. A numeric ``config.free_space`` is returned as it
    is."""
    from mdgd_pyg.config import FREE_SPACE_FLOOR, FREE_SPACE_SPREAD, FREE_SPACE_TRUST

    strong = [r.free_space for r in regs.values() if r.ok and r.free_space is not None and r.free_space > 0
              and r.n_inliers >= LINK_STRONG * config.min_inliers]
    median = float(np.median(strong)) if strong else float("nan")
    if config.free_space != "auto":
        return FreeSpaceCalibration(float(config.free_space), len(strong), median)
    if len(strong) < FREE_SPACE_MIN_STRONG or not median <= FREE_SPACE_TRUST:
        return FreeSpaceCalibration(0.0, len(strong), median)
    return FreeSpaceCalibration(max(FREE_SPACE_FLOOR, FREE_SPACE_SPREAD * median), len(strong), median)


@dataclass(frozen=True)
class RegisteredPairs:
    """The registration stage's output: ``registrations`` of every registered pair, their ``flags``
    (:func:`pair_flag`), the ``bridges`` registered to join groups, and how the free-space test was set
    (:func:`calibrate_free_space`; ``None`` when not measured)."""

    registrations: dict[Pair, PairRegistration]
    flags: dict[Pair, str]
    bridges: tuple[Pair, ...] = ()
    free_space: FreeSpaceCalibration | None = None

    def used(self, chosen: Sequence[Pair]) -> list[Pair]:
        """Pairs in the pose graph (``chosen`` or bridges, flag ``""``), sorted."""
        keep = set(chosen) | set(self.bridges)
        return sorted(p for p, f in self.flags.items() if f == "" and p in keep)


def register_pairs(features: Sequence[ScanFeatures], matches: dict[Pair, Matches], chosen: Sequence[Pair],
                   score: np.ndarray, voxel_size: float, config: PipelineConfig, executor: Any = None,
                   cache: Any = None, keys: Sequence[str] | None = None) -> RegisteredPairs:
    """Register the ``chosen`` pairs; on a sparse graph that leaves the scans in several groups, also the
    best-scoring pairs between groups (``config.bridge``, :func:`_bridge`). ``cache`` / ``keys``: see
    :func:`~mdgd_pyg.frontend.stages.register_scene_pairs`."""
    regs = register_scene_pairs(features, matches, list(chosen), voxel_size, config, executor, cache=cache, keys=keys)
    calibration = calibrate_free_space(regs, config) if config.measures_free_space() else None
    config = config.replace(free_space=calibration.threshold if calibration else 0.0)
    flags = {p: pair_flag(r, config, voxel_size) for p, r in regs.items()}
    regs, flags = revote_conflicts(features, matches, regs, flags, voxel_size, config, executor)
    out = RegisteredPairs(regs, flags, free_space=calibration)
    if config.graph == "sparse" and config.bridge:
        out = _bridge(out, features, matches, chosen, score, voxel_size, config, cache, keys)
    if config.ground_search:
        out = ground_search_bridges(out, features, matches, chosen, score, voxel_size, config, executor)
    return verify_links(len(features), out, chosen, config, voxel_size)


#: the reason of a registration that :func:`revote_conflicts` replaced
REVOTED = "translation re-voted"


def revote_conflicts(features: Sequence[ScanFeatures], matches: dict[Pair, Matches],
                     regs: dict[Pair, PairRegistration], flags: dict[Pair, str], voxel_size: float,
                     config: PipelineConfig, executor: Any = None, only: Sequence[Pair] | None = None,
                     ) -> tuple[dict[Pair, PairRegistration], dict[Pair, str]]:
    """Give each pair the free-space test rejected a second chance at its pose's rotation (docs/method.md §23).

    The translation is re-voted from the pair's matches (:func:`~mdgd_pyg.frontend.revote.revote_translation`);
    the candidate with the most inliers among those with at least ``config.min_inliers`` inliers and a measured
    violation within the threshold replaces the registration (reason :data:`REVOTED`), so the pair
    enters the graph as any other. ``only``: re-vote just these pairs (the bridges, one at a time). Returns new
    ``regs`` and ``flags`` (the inputs are not edited)."""
    todo = [p for p in (only if only is not None else sorted(flags)) if flags.get(p) == "free-space conflict"]
    if not todo:
        return regs, flags
    threshold = _threshold(config)
    items = [(features[i], features[j], matches[(i, j)], regs[(i, j)].T, voxel_size) for i, j in todo]
    pool = config.job_threads() if executor is None else 1
    found = map_jobs(_revote_job, items, executor, False, "re-vote", pool)
    regs, flags = dict(regs), dict(flags)
    for p, cands in zip(todo, found, strict=True):
        good = [c for c in cands if c.n_inliers >= config.min_inliers and c.free_space is not None
                and 0 < c.free_space <= threshold]
        if good:
            c = max(good, key=lambda c: c.n_inliers)
            residual = regs[p].residual
            if config.graph == "pruned":
                from mdgd_pyg.frontend.pairwise import median_nn_distance

                residual = median_nn_distance(features[p[1]].points, features[p[0]].points, c.T,
                                              max_dist=config.prune_range_voxels * voxel_size)
            regs[p] = replace(regs[p], T=c.T, icr=c.icr, ipr=c.ipr, n_inliers=c.n_inliers, ok=True,
                              reason=REVOTED, residual=residual, free_space=c.free_space)
            flags[p] = pair_flag(regs[p], config, voxel_size)
    return regs, flags


def _revote_job(feat_a, feat_b, m, T, voxel_size):
    from mdgd_pyg.frontend.jobs import limit_threads
    from mdgd_pyg.frontend.revote import revote_translation

    with limit_threads(1):
        return revote_translation(feat_a, feat_b, m, T, voxel_size)


#: the reason of a registration that :func:`ground_search_bridges` found
GROUND_SEARCHED = "ground-plane search"
#: :func:`ground_search_bridges` keeps a pose at least this unique (its bird's-eye correlation over the best rival
#: yaw's) whose scan b has at least this share of its off-ground points on scan a's
GROUND_MIN_UNIQUENESS, GROUND_MIN_OVERLAP = 1.3, 0.25


def ground_search_bridges(done: RegisteredPairs, features: Sequence[ScanFeatures], matches: dict[Pair, Matches],
                          chosen: Sequence[Pair], score: np.ndarray, voxel_size: float, config: PipelineConfig,
                          executor: Any = None) -> RegisteredPairs:
    """Join groups, and back up joins that rest on one weak pair, by the ground-plane search (docs/method.md §24).

    Runs only while the free-space test is in force (each scan's origin is its viewpoint, so a wrong pose shows).
    The cuts searched: every group of the graph but the first against the rest, and every weak pair (fewer than
    ``LINK_STRONG * min_inliers`` inliers) that alone holds two parts of a group together (a bridge of the graph),
    one part against the other. Across each cut, ``k_eff`` matched pairs that are not in the graph are searched per
    round, between scans that both stand on a ground plane (:func:`~mdgd_pyg.frontend.ground_search.fit_ground`):
    neighbours in the input order first (a recording's order is a cue, never a requirement), then by score. Every
    pose with uniqueness at least
    ``GROUND_MIN_UNIQUENESS``, off-ground overlap at least ``GROUND_MIN_OVERLAP`` and a measured violation within
    the threshold enters the graph (reason :data:`GROUND_SEARCHED`, as a bridge): a weak pair, which
    :func:`verify_links` and the solution check (§21) weigh like any other. Rounds repeat while one enters; each pair
    is searched once."""
    threshold = _threshold(config)
    n = len(features)
    if threshold <= 0 or n < 2 or any(f.points is None or f.viewpoint is None for f in features):
        return done
    regs, flags, added = dict(done.registrations), dict(done.flags), list(done.bridges)
    planes: dict[int, Any] = {}
    tried: set[Pair] = set()
    k = k_eff(config.k, n)
    while True:
        used = sorted(p for p in (set(chosen) | set(added)) if flags.get(p) == "")
        todo = []
        for a, b in _ground_cuts(n, used, regs, config):
            cand = sorted((p for p in matches if p not in tried and flags.get(p, "x") != ""
                           and ((a[p[0]] and b[p[1]]) or (b[p[0]] and a[p[1]]))),
                          key=lambda p: (p[1] - p[0] != 1, -score[p]))
            todo += [p for p in cand if p not in todo][:k]
        todo = [p for p in todo if _ground(planes, features, p[0], voxel_size, config.seed) is not None
                and _ground(planes, features, p[1], voxel_size, config.seed) is not None]
        if not todo:
            break
        tried.update(todo)
        items = [(features[i], features[j], planes[i], planes[j], matches[(i, j)], voxel_size, config.seed)
                 for i, j in todo]
        pool = config.job_threads() if executor is None else 1
        found = map_jobs(_ground_job, items, executor, False, "ground search", pool)
        entered = False
        for p, c in zip(todo, found, strict=True):
            if (c is None or c.uniqueness < GROUND_MIN_UNIQUENESS or c.overlap < GROUND_MIN_OVERLAP
                    or c.free_space is None or not 0 < c.free_space <= threshold):
                continue
            residual = None
            if config.graph == "pruned":
                from mdgd_pyg.frontend.pairwise import median_nn_distance

                residual = median_nn_distance(features[p[1]].points, features[p[0]].points, c.T,
                                              max_dist=config.prune_range_voxels * voxel_size)
            regs[p] = PairRegistration(c.T, c.icr, c.ipr, c.n_inliers, True, GROUND_SEARCHED, residual, c.free_space)
            flags[p] = pair_flag(regs[p], config, voxel_size)
            if flags[p] == "":
                added.append(p)
                entered = True
        if not entered:
            break
    return RegisteredPairs(regs, flags, tuple(added), done.free_space)


def _ground_cuts(n: int, used: Sequence[Pair], regs: dict, config: PipelineConfig) -> list[tuple[np.ndarray, ...]]:
    """``(a, b)`` masks ``(n,)`` of the two sides of each cut :func:`ground_search_bridges` searches: each group
    but the first against the other scans; each weak pair that is a bridge of the graph, its two parts."""
    import networkx as nx

    comp = components(n, used)
    cuts = [(comp == c, comp != c) for c in range(1, comp.max() + 1)]
    G = nx.Graph()
    G.add_nodes_from(range(n))
    G.add_edges_from(used)
    for u, v in nx.bridges(G):
        if regs[(min(u, v), max(u, v))].n_inliers >= LINK_STRONG * config.min_inliers:
            continue
        G.remove_edge(u, v)
        side = np.zeros(n, dtype=bool)
        side[list(nx.node_connected_component(G, v))] = True
        G.add_edge(u, v)
        cuts.append((side, (comp == comp[u]) & ~side))
    return cuts


def _ground(planes: dict, features: Sequence[ScanFeatures], i: int, voxel_size: float, seed: int):
    """Scan ``i``'s ground plane, fitted once (``None``: it has none)."""
    if i not in planes:
        from mdgd_pyg.frontend.ground_search import fit_ground

        planes[i] = fit_ground(features[i].points, features[i].viewpoint, voxel_size, seed)
    return planes[i]


def _ground_job(feat_a, feat_b, plane_a, plane_b, m, voxel_size, seed):
    from mdgd_pyg.frontend.ground_search import ground_search
    from mdgd_pyg.frontend.jobs import limit_threads

    with limit_threads(1):
        return ground_search(feat_a, feat_b, plane_a, plane_b, m, voxel_size, seed)


#: :func:`verify_links`: a pair is strong from this many times ``config.min_inliers`` RANSAC inliers; links between
#: groups of at least this many scans are checked; two weak links agree within this rotation (degrees) and this many
#: voxels at the linked group's centre
LINK_STRONG, LINK_MIN_GROUP, LINK_AGREE_DEG, LINK_AGREE_VOXELS = 3, 3, 10.0, 10.0


def verify_links(n: int, registered: RegisteredPairs, chosen: Sequence[Pair], config: PipelineConfig,
                 voxel_size: float) -> RegisteredPairs:
    """Flag the weak pairs that alone join two groups of scans: ``"unverified link"``.

    The strong used pairs (at least ``LINK_STRONG * config.min_inliers`` inliers) split the scans into groups; a
    weak pair (fewer inliers) between two groups of ``LINK_MIN_GROUP`` or more scans each is kept only if another
    weak pair between the same groups implies the same transform from one group's frame into the other's (each
    group's frame from the spanning tree of its strong pairs, most inliers first). Unrelated scan sets in one
    folder are joined by chance alignments of a few look-alike corners (10-20 inliers on generated objects,
    against 146 for the median pair of one object); two such chance alignments do not agree. A weak pair that
    attaches a smaller group is kept as before: on the 8-scan demo room, two scans hang on one right and two wrong
    weak pairs (no second right one), and the synchroniser sorts them out. On the kitchen, the bunny, the
    turntable and generated rooms every scan is in one strong group, so nothing changes there
    (docs/method.md §19)."""
    regs = registered.registrations
    used = registered.used(chosen)
    strong = [p for p in used if regs[p].n_inliers >= LINK_STRONG * config.min_inliers]
    comp = components(n, strong)
    size = np.bincount(comp, minlength=n)
    links: dict[tuple[int, int], list[Pair]] = {}
    for p in used:
        a, b = int(comp[p[0]]), int(comp[p[1]])
        if a != b and min(size[a], size[b]) >= LINK_MIN_GROUP:
            links.setdefault((min(a, b), max(a, b)), []).append(p)
    if not links:
        return registered
    P = _tree_poses(n, strong, regs)
    flags = dict(registered.flags)
    for (A, B), pairs in links.items():
        X = []  # each weak pair's map from B's frame into A's
        for i, j in pairs:
            T = np.asarray(regs[(i, j)].T, dtype=np.float64)  # scan j into scan i
            X.append(P[i] @ T @ se3_inverse(P[j]) if comp[i] == A else P[j] @ se3_inverse(T) @ se3_inverse(P[i]))
        X = np.stack(X)
        centre = np.append(P[comp == B][:, :3, 3].mean(0), 1.0)
        R = X[:, :3, :3]
        angle = np.degrees(geodesic_angle(R[:, None], R[None]))
        at = X @ centre
        dist = np.linalg.norm(at[:, None, :3] - at[None, :, :3], axis=2)
        agree = (angle <= LINK_AGREE_DEG) & (dist <= LINK_AGREE_VOXELS * voxel_size)
        # a re-voted pose was chosen by the free-space test, so that test cannot also confirm it (§23)
        # nor can it confirm a ground-searched one (§24)
        seen = np.array([_free_space_verified(regs[p], config) and regs[p].reason not in (REVOTED, GROUND_SEARCHED)
                         for p in pairs])
        support = agree.sum(1) + agree @ seen  # a link the free-space test passed counts as a second view
        weight = agree @ np.array([regs[p].n_inliers for p in pairs])
        best = int(np.lexsort((-weight, -support))[0])  # most support; a tie goes to the agreeing inliers
        keep = agree[best] if support[best] >= 2 else np.zeros(len(pairs), dtype=bool)
        for p, k in zip(pairs, keep, strict=True):
            if not k:
                flags[p] = "unverified link"
    return RegisteredPairs(regs, flags, registered.bridges, registered.free_space)


def _free_space_verified(reg: PairRegistration, config: PipelineConfig) -> bool:
    """The pair passed a free-space test in force (a measured violation, not the 0 of too little shared view)."""
    return _threshold(config) > 0 and reg.free_space is not None and 0 < reg.free_space <= config.free_space


def _tree_poses(n: int, pairs: Sequence[Pair], regs: dict) -> np.ndarray:
    """``(n, 4, 4)`` scan -> group frame poses along a maximum spanning tree (by inliers) of ``pairs`` (each group's
    first scan at the identity; scans in no pair too)."""
    import networkx as nx

    G = nx.Graph()
    G.add_nodes_from(range(n))
    G.add_weighted_edges_from((i, j, regs[(i, j)].n_inliers) for i, j in pairs)
    P = np.tile(np.eye(4), (n, 1, 1))
    mst = nx.maximum_spanning_tree(G)
    for tree in (mst.subgraph(c) for c in nx.connected_components(mst)):
        root = min(tree.nodes)
        for u, v in nx.bfs_edges(tree, root):
            T = np.asarray(regs[(min(u, v), max(u, v))].T, dtype=np.float64)
            P[v] = P[u] @ T if u < v else P[u] @ se3_inverse(T)  # T_uv maps v into u
    return P


def _bridge(done: RegisteredPairs, features, matches, chosen: Sequence[Pair], score: np.ndarray,
            voxel_size: float, config: PipelineConfig, cache: Any = None, keys=None) -> RegisteredPairs:
    """Join groups the sparse graph left apart.

    Each round, every group except the largest tries its ``k_eff`` best-scoring untried pairs into other groups, in
    order, until one registers (a failed top-k pair often has a partner just below the cut); rounds repeat while a
    round joins two groups. A scan that overlaps nothing thus costs ``k_eff`` extra registrations, so the total
    stays ``O(N k)``.
    """
    n, k = len(features), k_eff(config.k, len(features))
    regs, flags, added = dict(done.registrations), dict(done.flags), []
    quiet = config.replace(progress=False)
    while True:
        used = [p for p in (set(chosen) | set(added)) if flags.get(p) == ""]
        comp = components(n, sorted(used))
        if comp.max() == 0:
            break
        joined = False
        for c in range(1, comp.max() + 1):
            cand = sorted((p for p in matches if p not in regs and (comp[p[0]] == c) != (comp[p[1]] == c)),
                          key=lambda p: -score[p])[:k]
            for p in cand:
                regs.update(register_scene_pairs(features, matches, [p], voxel_size, quiet, cache=cache, keys=keys))
                flags[p] = pair_flag(regs[p], config, voxel_size)
                regs, flags = revote_conflicts(features, matches, regs, flags, voxel_size, config, only=[p])
                if flags[p] == "":
                    added.append(p)
                    joined = True
                    break
        if not joined:
            break
    return RegisteredPairs(regs, flags, tuple(added), done.free_space)


def pose_graph(n: int, used: Sequence[Pair], transforms: dict[Pair, np.ndarray], registered: RegisteredPairs,
               score: np.ndarray, conf_score: np.ndarray, voxel_size: float, config: PipelineConfig):
    """The :class:`~mdgd_pyg.data.PoseGraph` of the ``used`` pairs (``(i, j)`` carries ``transforms[(i, j)] =
    T_ij``), with its spanning-tree initialiser attached.

    ``sparse``: the directed top-k edges whose pair is used (``u`` choosing ``v`` is the edge ``v -> u``, both
    directions when both chose each other, as MDGD), plus both directions of each bridge; ``full`` / ``pruned``:
    both directions of every used pair. ``edge_conf = [conf_score, ICR, IPR]``; ``edge_weight`` =
    :func:`~mdgd_pyg.graph.construction.prior_weight` of ``score`` and the inliers; ``scale``: the
    :func:`~mdgd_pyg.graph.construction.translation_scale` of the edges.
    """
    from mdgd_pyg.graph.construction import build_pose_graph, prior_weight
    from mdgd_pyg.graph.spanning_tree import attach_tree_init, spanning_tree_init

    regs = registered.registrations
    i, j = np.array(used, dtype=np.int64).reshape(-1, 2).T
    conf = np.stack((conf_score[i, j], [regs[p].icr for p in used], [regs[p].ipr for p in used]), 1)
    weight = prior_weight(score[i, j], np.array([regs[p].n_inliers for p in used]))
    bridges = set(registered.bridges)
    g = build_pose_graph(
        n, torch.as_tensor(np.stack((i, j))), torch.as_tensor(np.stack([transforms[p] for p in used])),
        edge_conf=torch.as_tensor(conf), mode="sparse" if config.graph == "sparse" else "full",
        score=torch.as_tensor(score), k=config.k, pair_attrs={"edge_weight": torch.as_tensor(weight)},
        both_ways=torch.tensor([p in bridges for p in used]), missing="drop", voxel_size=voxel_size,
    )  # fmt: skip
    return attach_tree_init(g, spanning_tree_init(g))


def synchronise(graph, config: PipelineConfig) -> np.ndarray:
    """Absolute poses ``(N, 4, 4)`` float64 of ``graph`` by ``config.sync`` (:func:`mdgd_pyg.sync.synchronize`)."""
    from mdgd_pyg.sync import synchronize

    return np.asarray(synchronize(graph, config.sync), dtype=np.float64).reshape(graph.num_nodes, 4, 4)


def verify(features: Sequence[ScanFeatures], poses: np.ndarray, used: Sequence[Pair],
           transforms: dict[Pair, np.ndarray], registered: RegisteredPairs, voxel_size: float,
           config: PipelineConfig, matches: dict[Pair, Matches] | None = None):
    """Check the synchronised ``poses`` against the used pairs and, where the free-space test is on, against the
    scans' free space, on the matched pairs (``matches``, which also confirm or not each weak bridge;
    :func:`mdgd_pyg.graph.verify.verify_solution`, docs/method.md §21): a
    :class:`~mdgd_pyg.graph.verify.Verification` whose ``drop`` are the used pairs to leave out."""
    from mdgd_pyg.graph.verify import verify_solution

    regs = registered.registrations
    threshold = registered.free_space.threshold if registered.free_space is not None else 0.0
    points = [f.points for f in features]
    usable = all(p is not None for p in points)
    return verify_solution(poses, {p: transforms[p] for p in used}, {p: regs[p].n_inliers for p in used}, voxel_size,
                           points if usable else None, [f.viewpoint for f in features] if usable else None,
                           threshold, LINK_STRONG * config.min_inliers, {p: regs[p].free_space for p in used},
                           None if matches is None else sorted(matches), [f.keypoints for f in features], matches,
                           config.min_inliers)


def refine_pairs(features: Sequence[ScanFeatures], used: Sequence[Pair], poses: np.ndarray, voxel_size: float,
                 config: PipelineConfig, executor: Any = None) -> dict[Pair, np.ndarray]:
    """ICP of every used pair (with down-sampled points) started at the synchronised ``T_ij = P_i^-1 P_j``, with
    correspondences within ``config.refine_voxels`` voxels (finer than the pairwise stage's 2): the new ``T_ij``."""
    todo = [p for p in used if features[p[0]].points is not None and features[p[1]].points is not None]
    items = [(features[i], features[j], se3_inverse(poses[i]) @ poses[j], config.refine_voxels * voxel_size,
              config.threads) for i, j in todo]
    pool = config.job_threads() if executor is None and config.threads == 1 else 1  # one-thread jobs, on threads
    return dict(zip(todo, map_jobs(icp_job, items, executor, config.progress, "refine", pool), strict=True))


def group_resolutions(component: np.ndarray, placed: np.ndarray, voxels: Sequence[float],
                      spacings: Sequence[float],
                      fixed: tuple[float, float | None] | None = None) -> dict[int, tuple[float, float]] | None:
    """The fine stage's resolution per group of placed scans: the median auto voxel size and point spacing of its
    own scans (``voxels``, ``spacings``: ``(N,)``, NaN where not measured), or ``fixed = (voxel, spacing)`` for
    every group (a voxel size the caller gave). ``None`` (one joint solve of all groups at the features' voxel)
    with fewer than two groups, or where a group has no measured scan, or ``fixed`` has no spacing
    (docs/method.md §15.1)."""
    from mdgd_pyg.frontend.stages import median_voxel_and_spacing

    groups = np.unique(np.asarray(component)[placed])
    if len(groups) < 2:
        return None
    if fixed is not None:
        return None if fixed[1] is None else {int(g): (float(fixed[0]), float(fixed[1])) for g in groups}
    if len(voxels) != len(component):
        return None
    out = {}
    for g in groups:
        m = np.flatnonzero(placed & (component == g))
        try:
            out[int(g)] = median_voxel_and_spacing([voxels[i] for i in m], [spacings[i] for i in m])
        except ScanReadError:
            return None
    return out


def fine_joint(points: Sequence[np.ndarray], poses: np.ndarray, voxel_size: float, component: np.ndarray,
               placed: np.ndarray, names: Sequence[str], used: Sequence[Pair], config: PipelineConfig,
               executor: Any = None, spacing: float | None = None,
               resolutions: dict[int, tuple[float, float]] | None = None):
    """The joint fine stage (:func:`mdgd_pyg.fine.stage.refine_jointly`) on the scans' own ``points`` from the
    synchronised ``poses``, down to the data's point ``spacing`` (estimated when ``None``), or per group at its
    own ``resolutions`` (:func:`group_resolutions`): ``(FineResult, FineClouds)``."""
    from mdgd_pyg.fine.joint import JointSettings
    from mdgd_pyg.fine.stage import refine_jointly

    return refine_jointly(points, poses, voxel_size, component, placed, names, set(used), executor,
                          config.job_threads(executor), JointSettings(seed=config.seed),
                          progress=config.progress, spacing=spacing, solve_threads=config.job_threads(None),
                          resolutions=resolutions)


def fine_quality(fine, clouds, poses: np.ndarray, voxel_size: float, component: np.ndarray, placed: np.ndarray,
                 config: PipelineConfig, ground_truth: np.ndarray | None = None):
    """The merged cloud's crispness before and after the fine stage, and at ``ground_truth`` when given
    (:func:`mdgd_pyg.fine.stage.measure_crispness`): the :class:`~mdgd_pyg.fine.FineResult` with them."""
    from mdgd_pyg.fine.joint import JointSettings
    from mdgd_pyg.fine.stage import measure_crispness

    return measure_crispness(fine, clouds, poses, voxel_size, component, placed, JointSettings(seed=config.seed),
                             ground_truth)
