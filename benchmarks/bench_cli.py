"""Fixed costs a user feels on every ``mdgd`` run: ``--help``, the kitchen CLI run split into phases, Open3D's
multiway recipe on the same fragments in the same run, and the voxel-size estimate (old rule vs new).

Every timing is a fresh interpreter (``subprocess``), repeated ``--repeats`` times (min / median reported): the
machine is shared and noisy. Phases of ``mdgd register`` (measured inside the process by wrapping functions):

* ``imports``: interpreter start to the end of importing the CLI, the pipeline, the report writer and the
  modules the pipeline imports lazily (torch, PyG, Open3D, ...), so that no import is counted as pipeline work;
* ``pipeline``: ``register_scans`` (of which ``voxel``: ``default_voxel_size`` over the scans);
* ``outputs``: ``write_report`` (all six files; in the old code including its Matplotlib import);
* ``wall``: the whole process, timed from outside (``other`` = wall - the three phases: start-up, parsing,
  summary, exit).

``--baseline DIR`` repeats the ``--help`` and kitchen measurements with the code of another checkout (e.g. the
main branch) in the same run, so the numbers compare. The Open3D recipe is ``bench_real.open3d_multiway`` at
5 cm (its own wall time includes importing Open3D and NumPy, not torch).

Run:  PYTHONPATH=. .venv/bin/python benchmarks/bench_cli.py [--repeats 3] [--baseline ../main] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
KITCHEN = DATA / "3dmatch_redkitchen_frag0-5" / "PointCloud"
BUNNY = DATA / "stanford_bunny" / "data"

_REGISTER = r"""
import json, sys, time
t0 = time.perf_counter()
import mdgd_pyg.cli as cli
import mdgd_pyg.pipeline as P, mdgd_pyg.report as R, mdgd_pyg.frontend.descriptors as D
import open3d, networkx, tqdm.auto
import mdgd_pyg.graph.construction, mdgd_pyg.graph.spanning_tree, mdgd_pyg.frontend.matching
import mdgd_pyg.frontend.pairwise, mdgd_pyg.sync, mdgd_pyg.io.g2o, mdgd_pyg.io.logs, mdgd_pyg.io.poses
times = {"imports": time.perf_counter() - t0, "pipeline": 0.0, "outputs": 0.0, "voxel": 0.0}
def timed(mod, name, key):
    f = getattr(mod, name)
    def g(*a, **k):
        t = time.perf_counter()
        try:
            return f(*a, **k)
        finally:
            times[key] += time.perf_counter() - t
    setattr(mod, name, g)
timed(P, "register_scans", "pipeline"); timed(R, "write_report", "outputs"); timed(D, "default_voxel_size", "voxel")
code = cli.main(sys.argv[1:])
print("PHASES " + json.dumps(times), flush=True)
sys.exit(code)
"""

_OPEN3D = r"""
import sys, time
t0 = time.perf_counter()
sys.path.insert(0, sys.argv[1])
from pathlib import Path
import bench_real
paths = sorted(Path(sys.argv[2]).glob("cloud_bin_*.ply")) if len(sys.argv) < 4 else \
    [Path(ln) for ln in Path(sys.argv[2]).read_text().splitlines() if ln]
voxel = float(sys.argv[3]) if len(sys.argv) > 3 else 0.05
t1 = time.perf_counter()
P, t = bench_real.open3d_multiway(paths, voxel, 0)
print("O3D", time.perf_counter() - t0, t1 - t0, t["total"], flush=True)
"""


def _env(code_root: Path) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(code_root), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}


def _wall(cmd: list[str], env: dict[str, str], cwd: Path) -> tuple[float, str]:
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd)
    wall = time.perf_counter() - t
    if proc.returncode not in (0, 3):
        raise RuntimeError(f"{cmd[:4]}... exit {proc.returncode}: {proc.stderr[-2000:]}")
    return wall, proc.stdout


def _stats(xs: list[float]) -> str:
    return f"{min(xs):.2f} / {statistics.median(xs):.2f}"


def bench_help(code_root: Path, repeats: int) -> dict[str, list[float]]:
    out = {}
    for args in (["--help"], ["register", "--help"]):
        key = "mdgd " + " ".join(args)
        out[key] = [_wall([sys.executable, "-m", "mdgd_pyg.cli", *args], _env(code_root), code_root)[0]
                    for _ in range(repeats)]
    return out


def bench_kitchen_cli(code_root: Path, repeats: int) -> dict[str, list[float]]:
    rows: dict[str, list[float]] = {k: [] for k in ("wall", "imports", "pipeline", "voxel", "outputs", "other")}
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [sys.executable, "-c", _REGISTER, "register", str(KITCHEN), "--out", str(Path(tmp) / "out"),
                   "--quiet"]
            wall, stdout = _wall(cmd, _env(code_root), code_root)
        ph = json.loads(next(ln for ln in stdout.splitlines() if ln.startswith("PHASES "))[7:])
        rows["wall"].append(wall)
        for k in ("imports", "pipeline", "voxel", "outputs"):
            rows[k].append(ph[k])
        rows["other"].append(wall - ph["imports"] - ph["pipeline"] - ph["outputs"])
    return rows


def bench_open3d(repeats: int) -> dict[str, list[float]]:
    rows: dict[str, list[float]] = {"wall": [], "imports": [], "recipe": []}
    for _ in range(repeats):
        cmd = [sys.executable, "-c", _OPEN3D, str(ROOT / "benchmarks"), str(KITCHEN)]
        wall, stdout = _wall(cmd, _env(ROOT), ROOT)
        _, _, t_imp, t_recipe = next(ln for ln in stdout.splitlines() if ln.startswith("O3D ")).split()
        rows["wall"].append(wall)
        rows["imports"].append(float(t_imp))
        rows["recipe"].append(float(t_recipe))
    return rows


# ------------------------------------------------------------------------------ CLI vs the recipe, per set
SETS = ("kitchen6", "bunny", "kitchen20", "lidar")
RECIPE_VOXEL = {"kitchen6": 0.05, "kitchen20": 0.05, "bunny": 0.003, "lidar": 0.5}  # bench_real.KINDS


def set_paths(name: str) -> list[Path] | None:
    """The scan files of a set (``None`` when its data is absent)."""
    from mdgd_pyg.datasets import load_bunny, load_kitchen_scene, load_lidar_sequence
    from mdgd_pyg.errors import MdgdError

    try:
        if name == "kitchen6":
            return sorted(KITCHEN.glob("cloud_bin_*.ply"), key=lambda p: int(p.stem.split("_")[-1])) or None
        if name == "kitchen20":
            return list(load_kitchen_scene(DATA, n=20).paths)
        if name == "bunny":
            return list(load_bunny(DATA / "stanford_bunny").paths)
        if name == "lidar":
            return list(load_lidar_sequence(DATA / "balm_lidar_scans0-88").paths)
    except (MdgdError, OSError):
        return None
    raise ValueError(f"unknown set {name!r}")


def cli_wall(paths: list[Path], background: bool) -> tuple[float, str]:
    """Wall time of ``mdgd register FILES --out TMP --quiet`` in a fresh process (background import on or off)."""
    env = {**_env(ROOT), "MDGD_BACKGROUND_IMPORT": "1" if background else "0"}
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "mdgd_pyg.cli", "register", *map(str, paths), "--out", str(Path(tmp) / "out"),
               "--quiet"]
        wall, stdout = _wall(cmd, env, ROOT)
    placed = next((ln.split()[1] for ln in stdout.splitlines() if ln.startswith("registered ")), "?")
    return wall, placed


def recipe_wall(paths: list[Path], voxel: float, limit: float) -> float | None:
    """Wall time of Open3D's multiway recipe in a fresh process, ``None`` when it did not finish in ``limit`` s."""
    with tempfile.NamedTemporaryFile("w", suffix=".txt", delete=False) as f:
        f.write("\n".join(map(str, paths)))
    try:
        cmd = [sys.executable, "-c", _OPEN3D, str(ROOT / "benchmarks"), f.name, str(voxel)]
        t = time.perf_counter()
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, env=_env(ROOT), cwd=ROOT, timeout=limit)
        except subprocess.TimeoutExpired:
            return None
        if proc.returncode != 0:
            raise RuntimeError(f"Open3D recipe exit {proc.returncode}: {proc.stderr[-2000:]}")
        return time.perf_counter() - t
    finally:
        os.unlink(f.name)


def bench_sets(names: list[str], repeats: int, big_repeats: int, limit: float, no_background: list[str]) -> list[str]:
    """One table row per set: CLI wall (background import on; off too for the sets in ``no_background``) and the
    recipe's, interleaved repeat by repeat."""
    rows = ["| set | scans | repeats | mdgd register (placed) | same, MDGD_BACKGROUND_IMPORT=0 "
            "| Open3D multiway recipe "
            "| recipe / mdgd |", "|---|---|---|---|---|---|---|"]
    for name in names:
        paths = set_paths(name)
        if paths is None:
            rows.append(f"| {name} | - | - | data absent | - | - | - |")
            continue
        r = repeats if name in ("kitchen6", "bunny") else big_repeats
        on, off, rec, placed = [], [], [], "?"
        for _ in range(r):
            w, placed = cli_wall(paths, True)
            on.append(w)
            if name in no_background:
                off.append(cli_wall(paths, False)[0])
            rec.append(recipe_wall(paths, RECIPE_VOXEL[name], limit))
        done = [x for x in rec if x is not None]
        rec_s = (_stats(done) if len(done) == len(rec) else
                 f"did not finish in {limit:g} s" + (f" ({len(rec) - len(done)} of {len(rec)})" if done else ""))
        ratio = (f"{statistics.median(done) / statistics.median(on):.2f}" if len(done) == len(rec)
                 else f"> {limit / statistics.median(on):.2f}")
        rows.append(f"| {name} | {len(paths)} | {r} | {_stats(on)} ({placed}/{len(paths)}) | "
                    f"{_stats(off) if off else '-'} | {rec_s} | {ratio} |")
        print(rows[-1], flush=True)
    return rows


# -------------------------------------------------------------------------------------------- voxel size
def old_default_voxel_size(points: np.ndarray, seed: int = 0) -> float:
    """The rule before this change (commit bb958ac): 20 000 sampled points, a balanced KD-tree."""
    from scipy.spatial import cKDTree

    from mdgd_pyg.frontend.descriptors import _as_points

    pts = _as_points(points)
    lo, hi = np.percentile(pts, [1, 99], axis=0)
    diag = float(np.linalg.norm(hi - lo))
    rng = np.random.default_rng(seed)
    sample = pts[rng.choice(len(pts), min(len(pts), 20000), replace=False)]
    d, _ = cKDTree(pts).query(sample, k=2)
    d_nn = float(np.median(d[:, 1]))
    return float(max(np.sqrt(diag / 100.0 * 5.0 * d_nn), 2.0 * d_nn))


def bench_voxel(repeats: int, seeds: tuple[int, ...] = (0, 1, 2)) -> list[tuple]:
    from mdgd_pyg.frontend.descriptors import default_voxel_size
    from mdgd_pyg.io.scans import read_scan
    from mdgd_pyg.synth import generate_scene

    sets = {}
    if KITCHEN.is_dir():
        sets["kitchen (6 fragments)"] = [read_scan(p) for p in sorted(KITCHEN.glob("cloud_bin_*.ply"))]
    if BUNNY.is_dir():
        sets["bunny (10 scans)"] = [read_scan(p) for p in sorted(BUNNY.glob("*.ply"))]
    for kind in ("room", "object"):
        sets[f"synth {kind}s (seeds {','.join(map(str, seeds))})"] = [
            s for seed in seeds for s in generate_scene(kind, seed).scans]
    rows = []
    for name, scans in sets.items():
        t_old, t_new = [], []
        for _ in range(repeats):
            t = time.perf_counter()
            old = [old_default_voxel_size(p) for p in scans]
            t_old.append(time.perf_counter() - t)
            t = time.perf_counter()
            new = [default_voxel_size(p) for p in scans]
            t_new.append(time.perf_counter() - t)
        rel = np.asarray(new) / np.asarray(old) - 1
        npts = int(np.median([len(p) for p in scans]))
        rows.append((name, len(scans), npts, t_old, t_new, float(np.median(old)), float(np.median(new)),
                     float(np.abs(rel).max()), float(np.median(np.abs(rel))),
                     float(np.median(new) / np.median(old) - 1)))
    return rows


# ------------------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline", type=Path, default=None, help="another checkout to time the same way")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "cli.md")
    ap.add_argument("--skip-open3d", action="store_true")
    ap.add_argument("--sets", nargs="*", default=None, metavar="SET",
                    help=f"only the CLI-vs-recipe table on these sets ({', '.join(SETS)}), written as a new dated "
                         "section at the top of --out (the old content kept below)")
    ap.add_argument("--big-repeats", type=int, default=1, help="repeats on kitchen20 and lidar (default 1)")
    ap.add_argument("--recipe-limit", type=float, default=600.0,
                    help="seconds before the Open3D recipe is stopped and reported as not finished (default 600)")
    ap.add_argument("--no-background-on", nargs="*", default=["kitchen6", "bunny"], metavar="SET",
                    help="sets also timed with MDGD_BACKGROUND_IMPORT=0 (default kitchen6 bunny)")
    args = ap.parse_args(argv)
    if args.sets is not None:
        return main_sets(args)
    if not KITCHEN.is_dir():
        print(f"no kitchen fragments in {KITCHEN}", file=sys.stderr)
        return 2
    codes = [("this checkout", ROOT)] + ([("baseline " + str(args.baseline), args.baseline.resolve())]
                                         if args.baseline else [])
    lines = [f"# CLI fixed costs (`benchmarks/bench_cli.py --repeats {args.repeats}"
             + (f" --baseline {args.baseline}" if args.baseline else "") + "`)", "",
             f"Seconds, min / median of {args.repeats} fresh processes, one machine, one run "
             f"({os.cpu_count()} cores, shared, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '1')}).", "",
             "## `mdgd --help`", "", "| code | " + " | ".join(("mdgd --help", "mdgd register --help")) + " |",
             "|---|---|---|"]
    for label, root in codes:
        h = bench_help(root, args.repeats)
        lines.append(f"| {label} | " + " | ".join(_stats(v) for v in h.values()) + " |")
        print(lines[-1], flush=True)
    lines += ["", "## Kitchen fragments 0-5 (`mdgd register PointCloud/ --out DIR --quiet`) and Open3D's recipe", "",
              "| run | wall | imports | pipeline | (voxel size) | outputs | other |", "|---|---|---|---|---|---|---|"]
    for label, root in codes:
        k = bench_kitchen_cli(root, args.repeats)
        lines.append(f"| mdgd, {label} | " + " | ".join(_stats(k[c]) for c in
                                                         ("wall", "imports", "pipeline", "voxel", "outputs", "other"))
                     + " |")
        print(lines[-1], flush=True)
    if not args.skip_open3d:
        o = bench_open3d(args.repeats)
        lines.append(f"| Open3D multiway (v=0.05) | {_stats(o['wall'])} | {_stats(o['imports'])} | "
                     f"{_stats(o['recipe'])} | - | - | - |")
        print(lines[-1], flush=True)
    lines += ["", "## Voxel size estimate: old code (balanced tree, copied input) vs this checkout (same 20 000-point "
              "sample, unbalanced tree, no copy)",
              "", "| scans | n | points (median) | old s | new s | median voxel old | new | max abs rel change "
              "| median abs rel change | change of the median |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, n, npts, t_old, t_new, v_old, v_new, rmax, rmed, rmid in bench_voxel(args.repeats):
        lines.append(f"| {name} | {n} | {npts} | {_stats(t_old)} | {_stats(t_new)} | {v_old:.5g} | {v_new:.5g} | "
                     f"{100 * rmax:.2f} % | {100 * rmed:.2f} % | {100 * rmid:+.2f} % |")
        print(lines[-1], flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


def main_sets(args) -> int:
    """``--sets``: the CLI-vs-recipe table as a new dated section at the top of ``--out``."""
    names = args.sets or list(SETS)
    load0 = os.getloadavg()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout
    t0 = time.perf_counter()
    rows = bench_sets(names, args.repeats, args.big_repeats, args.recipe_limit, args.no_background_on)
    load1 = os.getloadavg()
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    cmd = ("OMP_NUM_THREADS=" + os.environ.get("OMP_NUM_THREADS", "1") + " PYTHONPATH=. python benchmarks/bench_cli.py "
           + " ".join(sys.argv[1:]))
    lines = [f"# CLI wall time against Open3D's multiway recipe ({stamp}, commit {commit.strip()})", "",
             f"`{cmd}`", "",
             f"Seconds of wall time, min / median of the repeats, each a fresh process, interleaved set by set "
             f"({os.cpu_count()} cores, shared; load average {load0[0]:.1f} at the start, {load1[0]:.1f} at the "
             f"end; {time.perf_counter() - t0:.0f} s in all). mdgd: `mdgd register FILES --out DIR --quiet` "
             "(defaults: learned sync, joint fine stage); the recipe: `bench_real.open3d_multiway` at its voxel "
             "per set (kitchen 5 cm, bunny 3 mm, LiDAR 0.5 m), stopped after --recipe-limit.", "", *rows, ""]
    old = args.out.read_text() if args.out.is_file() else ""
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n" + old)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
