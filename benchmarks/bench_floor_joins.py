"""Look-alike rooms must stay apart: a generated floor of separate rooms built from the same furniture
(``bench_scale.floor_scene``, 25 scans a room) registered in one call, and which rooms the result joins.

Rooms share no surface, so every pair of scans from two rooms in one reported group is wrong. Printed per run:
groups, placed scans, cross-room pairs in a group, same-room pairs in a group that are wrong (> 5° or > 0.5 m) and
right, the pairs the free-space test still rejects, the re-voted pairs (docs/method.md §23), same-room and
cross-room, with the flag each ended with, and the pairs the ground-plane search put in the graph (§24).

Run:  OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_floor_joins.py [--scans 100] [--fine off]
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def run(n: int, fine: str, candidates: int) -> dict:
    from bench_scale import floor_scene

    from mdgd_pyg.pipeline import register_scans

    scans, gt, room, _ = floor_scene(n, 25)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = register_scans(scans, progress=False, fine=fine, candidates=candidates)
    seconds = time.perf_counter() - t0
    cross = wrong = right = 0
    for a in range(n):
        for b in range(a + 1, n):
            if not (res.placed[a] and res.placed[b] and res.component[a] == res.component[b]):
                continue
            if room[a] != room[b]:
                cross += 1
                continue
            D = np.linalg.inv(np.linalg.inv(gt[a]) @ gt[b]) @ (np.linalg.inv(res.poses[a]) @ res.poses[b])
            angle = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
            bad = angle > 5 or np.linalg.norm(D[:3, 3]) > 0.5
            wrong += bad
            right += not bad
    revoted = [(p.i, p.j, bool(room[p.i] == room[p.j]), p.n_inliers, p.flag or "used") for p in res.pairs
               if p.revoted]
    return {"n": n, "rooms": int(room.max()) + 1, "s": seconds, "groups": int(res.component[res.placed].max()) + 1,
            "placed": int(res.placed.sum()), "cross": cross, "wrong": wrong, "right": right,
            "rejected": sum(p.flag == "free-space conflict" for p in res.pairs), "revoted": revoted,
            "searched": [bool(room[p.i] == room[p.j]) for p in res.pairs if p.ground_searched and p.flag == ""]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scans", type=int, nargs="+", default=[100])
    ap.add_argument("--fine", default="off", choices=("off", "joint", "pairwise"))
    ap.add_argument("--candidates", type=int, default=30)
    args = ap.parse_args(argv)
    print("| scans | rooms | groups | placed | cross-room pairs in a group | wrong same-room | right same-room | "
          "still rejected | re-voted: same-room / cross-room (flags) | ground-searched used: same / cross | s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for n in args.scans:
        r = run(n, args.fine, args.candidates)
        same = [v for v in r["revoted"] if v[2]]
        other = [v for v in r["revoted"] if not v[2]]
        flags = ", ".join(f"{i}-{j}: {'same' if s else 'cross'}, {k} inl, {f}" for i, j, s, k, f in r["revoted"])
        print(f"| {r['n']} | {r['rooms']} | {r['groups']} | {r['placed']} | {r['cross']} | {r['wrong']} | "
              f"{r['right']} | {r['rejected']} | {len(same)} / {len(other)} ({flags or '-'}) | "
              f"{sum(r['searched'])} / {len(r['searched']) - sum(r['searched'])} | {r['s']:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
