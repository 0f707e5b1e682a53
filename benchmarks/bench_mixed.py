"""A folder of several unrelated scan sets against the same sets registered one by one (issue 15's mixed-folder
target: the folder may cost at most 1.05x the sum of the separate runs).

Each set is a generated scene (``kind:seed:n_scans``, e.g. ``object:101:21``). The separate runs register each
set's scans alone; the mixed run registers all of them in one call, in an interleaved order (a folder sorted by
name mixes the sets too). Both use ``register_scans`` with the library defaults otherwise (auto voxel, auto
candidates, learned sync, joint fine stage) and the same executor.

Accuracy per set, on its pairs with GT overlap >= 0.3: median rotation / translation error (in the set's own GT;
translation also in voxels of the set's separate run), and in the mixed run how many groups the set's scans fall
into and how many pose-graph pairs join two sets (the sets share no surface, so each such pair is wrong).

Run:  OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_mixed.py [--sets object:101:21 object:102:20 ...]
          [--executor serial|local:2|ray|dask] [--repeat 1]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

DEFAULT_SETS = ("object:101:21", "object:102:20", "object:103:20")


def load_sets(specs):
    from mdgd_pyg.synth import generate_scene

    out = []
    for spec in specs:
        kind, seed, n = spec.split(":")
        out.append(generate_scene(kind, int(seed), n_scans=int(n)))
    return out


def run(scans, executor_spec):
    from mdgd_pyg.executors import make_executor
    from mdgd_pyg.pipeline import register_scans

    ex = make_executor(executor_spec, workers=2)  # None for "serial"
    try:
        t0 = time.perf_counter()
        res = register_scans(list(scans), progress=False, executor=ex)
        return res, time.perf_counter() - t0
    finally:
        if ex is not None:
            ex.close()


def set_errors(res, idx, scene):
    """Median re (deg) / te (m) of the set's GT >= 0.3 pairs, ``idx`` its scans' positions in ``res``."""
    from mdgd_pyg.metrics import relative_errors

    n = scene.n_scans
    i, j = np.triu_indices(n, 1)
    sel = scene.gt_overlap[i, j] >= 0.3
    P = np.where(res.placed[idx][:, None, None], res.poses[idx], np.nan)
    re, te = relative_errors(P, scene.gt_poses, np.stack((i[sel], j[sel]), 1))
    return float(np.nanmedian(re)), float(np.nanmedian(te))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", nargs="+", default=list(DEFAULT_SETS), help="kind:seed:n_scans per set")
    ap.add_argument("--executor", default="serial", help="serial (in this process), local[:W], ray, dask")
    ap.add_argument("--repeat", type=int, default=1, help="run both ways this many times, alternating")
    args = ap.parse_args(argv)
    scenes = load_sets(args.sets)
    # interleave: scan k of every set, then k + 1, ...
    order = [(s, k) for k in range(max(sc.n_scans for sc in scenes)) for s, sc in enumerate(scenes) if k < sc.n_scans]
    mixed_scans = [scenes[s].scans[k] for s, k in order]
    where = [np.array([m for m, (s2, _) in enumerate(order) if s2 == s]) for s in range(len(scenes))]
    sep_t, mix_t = [], []
    sep_res = mix_res = None
    for _ in range(args.repeat):
        runs = [run(sc.scans, args.executor) for sc in scenes]
        sep_res = [r for r, _ in runs]
        sep_t.append([t for _, t in runs])
        mix_res, t = run(mixed_scans, args.executor)
        mix_t.append(t)
    sep_total = [sum(t) for t in sep_t]
    print(f"sets: {' '.join(args.sets)} ({len(mixed_scans)} scans), executor {args.executor}")
    print()
    print("| set | scans | separate s | separate re° / te mm / te vox | mixed re° / te mm | mixed groups | unplaced |")
    print("|---|---|---|---|---|---|---|")
    set_of = np.empty(len(order), dtype=int)
    for s, idx in enumerate(where):
        set_of[idx] = s
    for s, (sc, spec) in enumerate(zip(scenes, args.sets, strict=True)):
        re0, te0 = set_errors(sep_res[s], np.arange(sc.n_scans), sc)
        re1, te1 = set_errors(mix_res, where[s], sc)
        groups = len(np.unique(mix_res.component[where[s]][mix_res.placed[where[s]]]))
        v = sep_res[s].voxel_size
        print(f"| {spec} | {sc.n_scans} | {np.median([t[s] for t in sep_t]):.1f} | {re0:.3f} / {te0 * 1e3:.2f} / "
              f"{te0 / v:.2f} | {re1:.3f} / {te1 * 1e3:.2f} | {groups} | {int((~mix_res.placed[where[s]]).sum())} |")
    cross = sum(set_of[p.i] != set_of[p.j] for p in mix_res.pairs if p.flag == "")
    print()
    print(f"separate total s: {', '.join(f'{t:.1f}' for t in sep_total)}; mixed s: "
          f"{', '.join(f'{t:.1f}' for t in mix_t)}; ratio mixed / separate (medians): "
          f"{np.median(mix_t) / np.median(sep_total):.3f} (target <= 1.05)")
    print(f"mixed run: voxel {mix_res.voxel_size * 1e3:.2f} mm (separate: "
          f"{', '.join(f'{r.voxel_size * 1e3:.2f}' for r in sep_res)}), {len(mix_res.pairs)} pairs matched "
          f"(separate: {sum(len(r.pairs) for r in sep_res)}), pose-graph pairs joining two sets: {cross}")
    stages = [k for k in mix_res.times if k != "total"]
    print()
    print("| stage | " + " | ".join(stages) + " |")
    print("|---|" + "---|" * len(stages))
    print("| separate (sum) | " + " | ".join(f"{sum(r.times.get(k, 0.0) for r in sep_res):.2f}" for k in stages) + " |")
    print("| mixed | " + " | ".join(f"{mix_res.times.get(k, 0.0):.2f}" for k in stages) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
