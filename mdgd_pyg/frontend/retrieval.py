r"""Candidate pairs without matching every pair: a global descriptor per scan and a nearest-neighbour search.

The global descriptor is a tf-idf bag of words (Sivic & Zisserman, ICCV 2003) of the scan's keypoint descriptors
over a small codebook learned from the scene itself: ``K`` k-means centres of a seeded sample of all scans' FPFH.
Scan ``u``'s vector holds, per word ``w``, the fraction of its keypoints whose nearest centre is ``w`` times
``idf_w = log(N / #scans using w)``, L2-normalised. FPFH is invariant to rigid motions, so the vector is too: two
scans of the same surfaces get similar vectors in any frames, and words every scan has (floors, walls) weigh
nothing. Each scan's ``m`` most similar scans (cosine) are its candidates; the candidate pairs are the union over
scans, so the matching stage costs ``O(N m)`` pair jobs instead of ``N (N - 1) / 2``.

Tried on two unrelated 3-scan box worlds (``tests/test_retrieval.py``): the tf-idf histogram separated the worlds
at K = 16-256 words; VLAD (residual sums, power- and L2-normalised, also intra-normalised) and plain square-root
histograms did not (cross-world cosines as high as within-world ones).

**The screen** (``screen > 0``, :func:`screen_scores`): the bag of words alone confuses scans of similar places
(rooms with the same furniture kinds, an object seen from all sides), so it only picks a wide shortlist, each scan's
``shortlist`` most similar scans, and a cheap version of the full matching ranks that: for a shortlisted pair
``(i, j)``, the mutual nearest neighbours between all of scan i's keypoint descriptors and a seeded random
``screen`` of scan j's (500 of 2500: 1/5 of the matching's distance work), and their consistency clique, scored like
the full matches (:func:`~mdgd_pyg.frontend.matching.count_overlap_score`). Sampling one side only keeps every full
mutual match whose sampled end was drawn (a fifth of them), where sampling both sides keeps a twenty-fifth: on a
generated 4-room folder the one-sided screen kept 0.93 of the overlapping top-10 pairs at ``m = 30``, the two-sided
one 0.89 (``benchmarks/results/retrieval.md``). Each scan's ``m`` best-screened pairs are its candidates. The
shortlist and the screen are ``O(N shortlist)`` work, one job per scan.

**Query expansion** (:func:`expansion_pairs`, docs/method.md §16): the best partners of a scan's best partners are
screened too (at most ``EXPAND**2`` more per scan and round), which finds scans of the same place that the bag of
words ranked low.

**Grown candidates** (:func:`seed_pairs`, :func:`grow_pairs`; ``candidates="auto"`` above 60 scans, docs/method.md
§16.1): no screen and no fixed ``m``. Each scan is matched in full with its ``GROW_SEEDS`` most similar scans by the
bag of words and with the next scan in the input order; then, round after round, with the strong partners of its
strong partners by the full matches' count score (a partner is strong when it is among the scan's ``GROW_EXPAND``
best and scores at least ``GROW_RATIO`` of the scan's best). The matched pairs grow along real overlaps and stop at
the edge of each place, so a folder of unrelated sets matches about what the sets alone would.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from mdgd_pyg.frontend.descriptors import ScanFeatures

__all__ = ["bow_descriptors", "shortlist_pairs", "screen_job", "screen_scores", "sequence_pairs", "expansion_pairs",
           "candidate_pairs", "seed_pairs", "grow_pairs", "grow_matches", "retrieval_recall"]


def _kmeans(x: torch.Tensor, k: int, iterations: int, generator: torch.Generator) -> torch.Tensor:
    """``k`` centres of ``x (M, D)`` by Lloyd's iterations from a seeded random init (empty clusters keep theirs)."""
    centres = x[torch.randperm(len(x), generator=generator)[:k]].clone()
    for _ in range(iterations):
        assign = torch.cdist(x, centres).argmin(1)
        sums = torch.zeros_like(centres).index_add_(0, assign, x)
        counts = torch.bincount(assign, minlength=len(centres)).unsqueeze(1)
        centres = torch.where(counts > 0, sums / counts.clamp_min(1), centres)
    return centres


def bow_descriptors(features: Sequence[ScanFeatures], words: int = 64, sample: int = 20000,
                    iterations: int = 20, seed: int = 0) -> np.ndarray:
    """tf-idf bag-of-words vectors ``(N, words)`` float32 of the scans' keypoint descriptors (see the module
    docstring), over a codebook of ``words`` centres learned from ``sample`` descriptors drawn (seeded) from all
    scans."""
    g = torch.Generator().manual_seed(seed)
    desc = [torch.as_tensor(np.asarray(f.descriptors, dtype=np.float32)) for f in features]
    pool = torch.cat(desc)
    pool = pool[torch.randperm(len(pool), generator=g)[: min(sample, len(pool))]]
    centres = _kmeans(pool, min(words, len(pool)), iterations, g)
    k = centres.shape[0]
    tf = torch.stack([torch.bincount(torch.cdist(d, centres).argmin(1), minlength=k).float() / max(len(d), 1)
                      for d in desc])
    idf = torch.log(len(desc) / (tf > 0).float().sum(0).clamp_min(1))
    return torch.nn.functional.normalize(tf * idf, dim=1).numpy()


def _all_pairs(n: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def _top_m(score: np.ndarray, m: int) -> list[tuple[int, int]]:
    """Each row's ``m`` largest entries of ``score (N, N)`` (diagonal excluded) as sorted unordered pairs."""
    sim = torch.as_tensor(np.asarray(score, dtype=np.float64)).clone()
    sim.fill_diagonal_(-float("inf"))
    nbr = torch.argsort(-sim, dim=1, stable=True)[:, :m]
    return sorted({(min(u, int(w)), max(u, int(w))) for u in range(len(sim)) for w in nbr[u]})


def shortlist_pairs(features: Sequence[ScanFeatures], m: int, words: int = 64,
                    seed: int = 0) -> list[tuple[int, int]]:
    """Sorted unordered pairs ``(i, j)``, ``i < j``: each scan with its ``m`` most similar scans by
    :func:`bow_descriptors` (all pairs when ``m >= N - 1``)."""
    n = len(features)
    if m >= n - 1:
        return _all_pairs(n)
    v = bow_descriptors(features, words=words, seed=seed)
    return _top_m(v @ v.T, m)


@dataclass(frozen=True)
class ScreenSample:
    """A scan's share of the screen: ``descriptors (S, D)`` and ``keypoints (S, 3)`` of a seeded random ``S``
    of its keypoints."""

    descriptors: np.ndarray
    keypoints: np.ndarray

    def __len__(self) -> int:
        return len(self.descriptors)


def screen_sample(feat: ScanFeatures, size: int, seed: int) -> ScreenSample:
    """:class:`ScreenSample` of at most ``size`` of ``feat``'s keypoints (all of them when it has fewer)."""
    k = len(feat.descriptors)
    idx = np.arange(k) if k <= size else np.sort(np.random.default_rng(seed).choice(k, size, replace=False))
    return ScreenSample(np.ascontiguousarray(np.asarray(feat.descriptors, dtype=np.float32)[idx]),
                        np.ascontiguousarray(np.asarray(feat.keypoints, dtype=np.float64)[idx]))


def screen_job(a: ScreenSample, partners: Sequence[ScreenSample], voxel_size: float) -> np.ndarray:
    """``(len(partners), 2)``: mutual matches and consistency-clique size of ``a`` (a scan's keypoints) with each
    partner's sample (one job per scan, so an executor ships each scan's keypoints once rather than once per
    pair)."""
    from mdgd_pyg.frontend.jobs import limit_threads
    from mdgd_pyg.frontend.matching import geometric_consistency, mutual_nn

    out = np.zeros((len(partners), 2))
    with limit_threads(1):
        for k, b in enumerate(partners):
            mt = mutual_nn(a.descriptors, b.descriptors)
            out[k] = len(mt), geometric_consistency(a.keypoints, b.keypoints, mt, voxel_size).clique_size
    return out


def screen_scores(features: Sequence[ScanFeatures], pairs: Sequence[tuple[int, int]], voxel_size: float,
                  size: int = 500, seed: int = 0, executor: Any = None, threads: int = 1) -> np.ndarray:
    """``(N, N)`` symmetric screen score of ``pairs`` ``(i, j)``: all of scan i's keypoints against ``size`` of scan
    j's (:func:`~mdgd_pyg.frontend.matching.count_overlap_score` of those matches; 0 for pairs not screened), one
    job per scan i on ``executor`` when given, else on ``threads`` threads here."""
    from mdgd_pyg.frontend.jobmap import map_jobs
    from mdgd_pyg.frontend.matching import count_overlap_score

    n = len(features)
    # seeded by the scan's own keypoints, not its index: a scan gets the same sample in any folder (--resume)
    samples = [screen_sample(f, size, seed + zlib.crc32(np.ascontiguousarray(f.keypoints).tobytes()))
               for f in features]
    by_scan: dict[int, list[int]] = {}
    for i, j in pairs:
        by_scan.setdefault(i, []).append(j)
    rows = sorted(by_scan)
    whole = {i: screen_sample(features[i], len(features[i].descriptors), 0) for i in rows}
    found = map_jobs(screen_job, [(whole[i], [samples[j] for j in by_scan[i]], voxel_size) for i in rows], executor,
                     threads=threads)
    n_matches, clique = np.zeros((n, n)), np.zeros((n, n))
    for i, got in zip(rows, found, strict=True):
        for j, (c, q) in zip(by_scan[i], got, strict=True):
            n_matches[i, j] = n_matches[j, i] = c
            clique[i, j] = clique[j, i] = q
    score = count_overlap_score(n_matches, clique, np.array([len(s) for s in samples]))
    return 0.5 * (score + score.T)


#: query expansion of the screened candidates (:func:`candidate_pairs`): on a generated 200-scan floor of 8 rooms
#: (m = 30) it raised the share of pairs with GT overlap >= 0.3 among the candidates from 0.855 to 0.921 for 6 %
#: more screened pairs; wider expansions (10 or 15 partners) let more look-alike pairs into each scan's m and kept
#: fewer (0.879, 0.850)
EXPAND, EXPAND_ROUNDS = 5, 3


def sequence_pairs(n: int, sequential: int) -> list[tuple[int, int]]:
    """``(i, i + d)`` for ``d = 1 .. sequential``: each scan with the next ones in the input order."""
    return [(i, i + d) for d in range(1, max(sequential, 0) + 1) for i in range(n - d)]


def _second_hop(top: np.ndarray, real: np.ndarray, matched: np.ndarray) -> list[tuple[int, int]]:
    """The pairs ``(u, x)``, ``u < x``, not yet ``matched``, where ``x = top[w, k]`` for ``w = top[u, j]`` and both
    entries are ``real`` (``top``, ``real``: ``(N, e)`` partner indices and which of them count)."""
    n, e = top.shape
    u = np.repeat(np.arange(n), e * e)
    x = top[top].reshape(-1)  # x[u, j, k] = top[top[u, j], k]
    ok = (real[:, :, None] & real[top]).reshape(-1) & (x != u)
    ok[ok] = ~matched[u[ok], x[ok]]
    return sorted({(int(min(a, b)), int(max(a, b))) for a, b in zip(u[ok], x[ok], strict=True)})


def expansion_pairs(score: np.ndarray, screened: np.ndarray, e: int) -> list[tuple[int, int]]:
    """Query expansion: the unscreened pairs ``(u, x)``, ``u < x``, where ``x`` is among the ``e`` best-screened
    partners of one of ``u``'s ``e`` best-screened partners (``score``, ``screened``: ``(N, N)``, symmetric)."""
    s = np.where(screened, score, -np.inf)
    np.fill_diagonal(s, -np.inf)
    top = np.argsort(-s, axis=1, kind="stable")[:, :e]  # (N, e)
    real = np.take_along_axis(screened, top, 1)  # a scan with fewer than e screened partners
    return _second_hop(top, real, screened)


def candidate_pairs(features: Sequence[ScanFeatures], m: int, words: int = 64, seed: int = 0,
                    screen: int = 0, shortlist: int | None = None, voxel_size: float | None = None,
                    executor: Any = None, sequential: int = 0, expand: int = EXPAND,
                    expand_rounds: int = EXPAND_ROUNDS, threads: int = 1) -> list[tuple[int, int]]:
    """Sorted unordered pairs ``(i, j)``, ``i < j``: each scan with its ``m`` best partners (all pairs when
    ``m >= N - 1``), and with the next ``sequential`` scans in the input order.

    ``screen = 0``: the ``m`` most similar scans by :func:`bow_descriptors`. ``screen > 0``: the ``m`` best by
    :func:`screen_scores` on ``screen`` keypoints per scan, among each scan's ``shortlist`` (default ``3 m``) most
    similar by the bag of words (needs ``voxel_size``, the consistency tolerance's unit). ``sequential``: scans
    taken along a trajectory (RGB-D fragments, SLAM submaps, a scanning campaign) are numbered in order, and
    neighbours in that order overlap whatever their global descriptors say (:func:`sequence_pairs`). ``expand``,
    ``expand_rounds``: with the screen, up to ``expand_rounds`` rounds of query expansion
    (:func:`expansion_pairs`: the best ``expand`` partners of a scan's best ``expand`` partners are screened too,
    and compete for its ``m``; 0: none). ``threads``: screen jobs at once in this process when there is no
    ``executor``."""
    n = len(features)
    if m >= n - 1:
        return _all_pairs(n)
    if screen <= 0:
        return sorted(set(shortlist_pairs(features, m, words, seed)) | set(sequence_pairs(n, sequential)))
    if voxel_size is None:
        raise ValueError("candidate_pairs: the screen needs the voxel size")
    wide = shortlist_pairs(features, max(m, shortlist if shortlist is not None else 3 * m), words, seed)
    score = screen_scores(features, wide, voxel_size, screen, seed, executor, threads)
    allowed = np.zeros((n, n), dtype=bool)
    for i, j in wide:
        allowed[i, j] = allowed[j, i] = True
    for _ in range(expand_rounds if expand > 0 else 0):
        extra = expansion_pairs(score, allowed, expand)
        if not extra:
            break
        more = screen_scores(features, extra, voxel_size, screen, seed, executor, threads)
        for i, j in extra:
            allowed[i, j] = allowed[j, i] = True
            score[i, j] = score[j, i] = more[i, j]
    return sorted(set(_top_m(np.where(allowed, score, -1.0), m)) | set(sequence_pairs(n, sequential)))


#: grown candidates (:func:`seed_pairs`, :func:`grow_pairs`): chosen on the generated 200-scan floor of 8 look-alike
#: rooms and on three generated objects in one interleaved folder (61 scans), against the top-k graph of all pairs
#: (docs/method.md §16.1): 5 seeds, 7 partners and 0.4 of the best kept 0.94 of the floor's same-room top-10 pairs
#: (the screen at m = 30: 0.92) with 2117 matched pairs (the screen: 3614 and 10827 screened), and all of the
#: folder's with 629 (its three sets alone match 590 pairs)
GROW_SEEDS, GROW_EXPAND, GROW_RATIO, GROW_ROUNDS = 5, 7, 0.4, 10


def seed_pairs(features: Sequence[ScanFeatures], seeds: int = GROW_SEEDS, sequential: int = 1,
               words: int = 64, seed: int = 0) -> list[tuple[int, int]]:
    """The first pairs :func:`grow_pairs` matches, sorted ``(i, j)``, ``i < j``: each scan with its ``seeds`` most
    similar scans by :func:`bow_descriptors` and with the next ``min(sequential, 1)`` scan in the input order (one is
    enough: the expansion reaches the further neighbours of a trajectory through the strong pairs between them)."""
    n = len(features)
    return sorted(set(shortlist_pairs(features, seeds, words, seed)) | set(sequence_pairs(n, min(sequential, 1))))


def grow_pairs(score: np.ndarray, matched: np.ndarray, expand: int = GROW_EXPAND,
               ratio: float = GROW_RATIO) -> list[tuple[int, int]]:
    """One round of growth: the unmatched pairs ``(u, x)``, ``u < x``, where ``x`` is a strong partner of a strong
    partner of ``u``. ``w`` is a strong partner of ``u`` when the pair is matched, among ``u``'s ``expand`` best by
    ``score`` and at least ``ratio`` times ``u``'s best score (a scan with few matches does not pass its weak ones
    on: a chance pair into another scan set would otherwise open that set to it).

    Args:
        score: ``(N, N)`` symmetric ranking of the matched pairs (the count score; any value where not matched).
        matched: ``(N, N)`` bool, symmetric: the pairs matched so far.
    """
    s = np.where(matched, np.asarray(score, dtype=np.float64), -np.inf)
    np.fill_diagonal(s, -np.inf)
    top = np.argsort(-s, axis=1, kind="stable")[:, :expand]  # (N, e)
    ts = np.take_along_axis(s, top, 1)
    return _second_hop(top, np.isfinite(ts) & (ts >= ratio * ts[:, :1]) & (ts > 0), matched)


def grow_matches(seeds: Sequence[tuple[int, int]], n: int, match: Callable[[list[tuple[int, int]]], np.ndarray],
                 rounds: int = GROW_ROUNDS) -> tuple[np.ndarray, int]:
    """Grown candidates: ``match`` the ``seeds``, then the pairs of :func:`grow_pairs`, round after round, until a
    round adds none or ``rounds`` rounds have run. ``match(pairs)`` matches those pairs and returns the ``(N, N)``
    ranking score of every pair matched so far (the count score). Returns ``(matched (N, N) bool, rounds run)``."""
    matched = np.zeros((n, n), dtype=bool)
    todo, done = list(seeds), 0
    while todo and done < rounds:
        score = match(todo)
        for i, j in todo:
            matched[i, j] = matched[j, i] = True
        done += 1
        todo = grow_pairs(score, matched) if done < rounds else []
    return matched, done


def retrieval_recall(candidates: Sequence[tuple[int, int]], reference: Sequence[tuple[int, int]]) -> float:
    """Fraction of the ``reference`` pairs (e.g. the all-pairs top-k graph's) among the ``candidates``."""
    ref = {(min(a, b), max(a, b)) for a, b in reference}
    return len(ref & set(candidates)) / len(ref) if ref else 1.0
