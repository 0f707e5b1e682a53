"""Serial against a local process pool: wall seconds of ``register_scans`` per executor, stage times, peak RSS, and
whether the poses are identical (the basis of ``--executor auto``, benchmarks/results/scale.md).

Each (set, executor) runs in a fresh subprocess: the wall time includes starting and stopping the pool. Sets: the
kitchen fragments and the bunny (../shared/data, skipped when absent) and the generated handheld room
(``synth.generate_scene("handheld", 0, N)``, written as ``.npy`` to a temporary folder; ``--handheld N``, 0 = off).

Run:  .venv/bin/python benchmarks/bench_executors.py [--executors serial local:2] [--handheld 20]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def child(paths: list[str], spec: str) -> dict:
    from mdgd_pyg import register_scans
    from mdgd_pyg.executors import make_executor

    t0 = time.perf_counter()
    ex = make_executor(spec)
    try:
        r = register_scans(paths, progress=False, executor=ex)
    finally:
        if ex is not None:
            ex.close()
    return {"wall": time.perf_counter() - t0, "times": r.times, "poses": r.poses.tolist(),
            "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def scan_sets(handheld: int, tmp: Path) -> dict[str, list[str]]:
    sets = {}
    if (DATA / "3dmatch_redkitchen_frag0-5").is_dir():
        from mdgd_pyg.datasets import load_bunny, load_kitchen_fragments

        sets["kitchen"] = [str(p) for p in load_kitchen_fragments(DATA / "3dmatch_redkitchen_frag0-5").paths]
        sets["bunny"] = [str(p) for p in load_bunny(DATA / "stanford_bunny").paths]
    if handheld:
        from mdgd_pyg.synth import generate_scene

        scene = generate_scene("handheld", 0, handheld)
        sets[f"handheld ({handheld})"] = []
        for k, x in enumerate(scene.scans):
            sets[f"handheld ({handheld})"].append(str(tmp / f"scan_{k:03d}.npy"))
            np.save(sets[f"handheld ({handheld})"][-1], x)
    return sets


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--executors", nargs="+", default=["serial", "local:2"])
    ap.add_argument("--handheld", type=int, default=20)
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(json.loads(args.child[0]), args.child[1])))
        return 0
    print(f"`python benchmarks/bench_executors.py {' '.join(argv or sys.argv[1:])}`\n")
    print("| set | executor | wall s | read | features | matching | pairwise | fine | peak RSS MB | "
          "max pose difference to the first executor |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name, paths in scan_sets(args.handheld, Path(tmp)).items():
            first = None
            for spec in args.executors:
                out = subprocess.run([sys.executable, __file__, "--child", json.dumps(paths), spec],
                                     capture_output=True, text=True, check=True)
                r = json.loads(out.stdout.strip().splitlines()[-1])
                P = np.asarray(r["poses"])
                first = P if first is None else first
                t = r["times"]
                print(f"| {name} | {spec} | {r['wall']:.1f} | " + " | ".join(
                    f"{t.get(s, float('nan')):.1f}" for s in ("read", "features", "matching", "pairwise", "fine"))
                      + f" | {r['peak_mb']:.0f} | {np.abs(P - first).max():.1e} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
