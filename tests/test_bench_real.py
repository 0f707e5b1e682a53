"""The real-data suite's subsets and metrics (``benchmarks/bench_real.py``), on made-up poses: no data, no
registration."""

import sys
from pathlib import Path

import numpy as np
import pytest

from mdgd_pyg.geometry import make_se3, so3_exp
from mdgd_pyg.io.logs import PairLog

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
bench_real = pytest.importorskip("bench_real")


def street(n: int = 10) -> np.ndarray:
    """Scans 1 m apart along x, turning by 3 deg each."""
    return np.stack([make_se3(so3_exp(np.radians([0.0, 0.0, 3.0 * k])), np.array([k, 0.0, 0.0])) for k in range(n)])


def scan_set(n: int = 10, kind: str = "lidar", logs: dict | None = None) -> "bench_real.ScanSet":
    O = np.zeros((n, n))
    i = np.arange(n - 1)
    O[i, i + 1] = O[i + 1, i] = 0.5  # a chain: connected
    return bench_real.ScanSet("s", "s", kind, [Path(f"s{k}.pcd") for k in range(n)], [f"s{k}" for k in range(n)],
                              street(n), O, logs or {}, list(range(n)))  # fmt: skip


def run(poses, placed=None, component=None) -> "bench_real.Run":
    n = len(poses)
    placed = np.ones(n, bool) if placed is None else np.asarray(placed)
    component = np.zeros(n, int) if component is None else np.asarray(component)
    return bench_real.Run(poses, placed, component, {"total": 1.0}, [], "test")


def test_block_slid_along_the_street_is_wrong_but_placed():
    s = scan_set()
    P = s.gt.copy()
    P[6:] = make_se3(np.eye(3), np.array([8.0, 0.0, 0.0])) @ P[6:]  # rotations right, 8 m off
    m = bench_real.score(run(P), s)
    assert len(m["wrong"]) == 6 * 4 and {(w["i"], w["j"]) for w in m["wrong"]} >= {("s0", "s6"), ("s5", "s9")}
    assert all(w["te"] == pytest.approx(8.0) and w["re_deg"] < 1e-6 for w in m["wrong"])
    assert m["within"] == pytest.approx((15 + 6) / 45) and m["groups"] == 1 and m["placed"] == 10
    # the same block reported as a group of its own is not wrong, and its pairs with the rest are not within
    m = bench_real.score(run(P, component=[0] * 6 + [1] * 4), s)
    assert m["wrong"] == [] and m["groups"] == 2 and m["within"] == pytest.approx((15 + 6) / 45)
    # a lone unplaced scan is no group
    m = bench_real.score(run(s.gt, placed=[True] * 9 + [False], component=[0] * 9 + [1]), s)
    assert m["groups"] == 1 and m["placed"] == 9 and m["within"] == pytest.approx(36 / 45) and m["connected"]


def test_recall_fails_pairs_across_groups_and_keeps_scene_gaps():
    gt = street(6)
    pairs = [(0, 2), (0, 4), (2, 4), (1, 5), (3, 4)]  # (3, 4) is consecutive: not counted
    log = PairLog({(i, j): np.linalg.inv(gt[i]) @ gt[j] for i, j in pairs}, 6)
    info = PairLog({k: np.eye(6) for k in pairs}, 6)
    s = scan_set(6, "kitchen", {"3DMatch": (log, info)})
    sub = bench_real.subset(s, "every2", [0, 2, 4])
    sub_log, _ = sub.logs["3DMatch"]
    assert sorted(sub_log.pairs()) == [(0, 1), (0, 2), (1, 2)]  # scene gap 2, re-indexed to gap 1: kept
    assert bench_real.score(run(sub.gt), sub)["RR_3DMatch"] == {"recall": 1.0, "success": 3, "pairs": 3}
    r = bench_real.score(run(sub.gt, component=[0, 0, 1], placed=[True, True, False]), sub)["RR_3DMatch"]
    assert r == {"recall": pytest.approx(1 / 3), "success": 1, "pairs": 3}


def test_subsets():
    s = scan_set(30)
    subs = bench_real.subsets(s, "all", seed=0)
    names = [x.name for x in subs]
    assert names == ["s"] + [f"s/every{k}" for k in range(2, 7)] + ["s/rand1", "s/rand2", "s/rand3"]
    assert subs[3].index == list(range(0, 30, 4)) and subs[3].names[1] == "s4"
    np.testing.assert_array_equal(subs[3].gt, s.gt[::4])
    for x in subs[-3:]:
        assert 5 <= len(x.index) <= 8 and x.index == sorted(set(x.index))
    assert [x.index for x in bench_real.subsets(s, "rand", seed=0)[1:]] == [x.index for x in subs[-3:]]
    assert [x.name for x in bench_real.subsets(scan_set(6), "every", 0)] == ["s", "s/every2"]  # every3: 2 scans
    assert all(5 <= len(x.index) <= 6 for x in bench_real.subsets(scan_set(6), "rand", 0)[1:])  # capped at 6
    assert not bench_real.gt_connected(subs[5].overlap)  # every 6th scan: the chain's pairs are gone
