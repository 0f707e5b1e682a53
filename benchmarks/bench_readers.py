"""Scan readers: ``read_scan`` of this checkout against ``read_scan`` of an older revision, in one process.

Sets: (a) the 30 BALM LiDAR scans (binary PCD), (b) 36 generated XYZ text files of ~14 k points (seeded; half
space-separated with 4 columns, half comma-separated under a header line, 6 decimals), (c) the 20 kitchen fragments
(binary PLY), (d) the 10 Stanford bunny scans (ASCII PLY with a range_grid element after the vertices). Each set is
read whole, 3 times after one warm-up read (the warm-up pays one-off imports such as Open3D's); the table gives the
median, and whether the two revisions read the same arrays (points, colours, normals bit for bit).

The older revision's ``mdgd_pyg/io/scans.py`` (``git show REV:...``) is saved in a temporary folder and imported
as a module of its own; it imports the rest of the package from this checkout.

Run:  PYTHONPATH=. .venv/bin/python benchmarks/bench_readers.py [--base REV] [--out benchmarks/results/readers.md]
(about 1 min)
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mdgd_pyg.io import scans as new_scans

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"


def text_files(folder: Path, n: int = 36, points: int = 14_000, seed: int = 0) -> list[Path]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        pts = rng.normal(scale=5.0, size=(points + int(rng.integers(-500, 500)), 3))
        path = folder / f"scan{k:02d}.{'xyz' if k % 2 == 0 else 'csv'}"
        if k % 2 == 0:  # x y z intensity
            inten = rng.uniform(size=len(pts))
            body = "\n".join(f"{x:.6f} {y:.6f} {z:.6f} {i:.3f}" for (x, y, z), i in zip(pts, inten, strict=True))
        else:
            body = "x,y,z\n" + "\n".join(f"{x:.6f},{y:.6f},{z:.6f}" for x, y, z in pts)
        path.write_text(body + "\n")
        out.append(path)
    return out


def load_revision(rev: str, folder: Path):
    src = subprocess.run(["git", "show", f"{rev}:mdgd_pyg/io/scans.py"], cwd=REPO, check=True, capture_output=True,
                         text=True).stdout
    path = folder / "scans_base.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("scans_base", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["scans_base"] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def time_set(read_scan_data, files: list[Path], repeats: int) -> tuple[float, int, list]:
    scans = [read_scan_data(f) for f in files]  # warm-up (imports), and the arrays to compare
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for f in files:
            read_scan_data(f)
        times.append(time.perf_counter() - t)
    return float(np.median(times)), sum(len(s) for s in scans), scans


def same(a, b) -> bool:
    def eq(x, y):
        return (x is None and y is None) or (x is not None and y is not None and x.dtype == y.dtype
                                              and np.array_equal(x, y, equal_nan=True))
    return all(eq(s.points, t.points) and eq(s.colors, t.colors) and eq(s.normals, t.normals)
               for s, t in zip(a, b, strict=True))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default=None, help="git revision to compare with (default: none, this checkout only)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None, help="append the table to this Markdown file")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "txt").mkdir()
        sets = {
            "(a) BALM LiDAR, binary PCD": sorted((DATA / "balm_lidar_scans0-88").glob("*.pcd")),
            "(b) generated XYZ/CSV text": text_files(tmp / "txt"),
            "(c) kitchen, binary PLY": sorted((DATA / "3dmatch_redkitchen_frag0-5" / "PointCloud").glob("*.ply"))
            + sorted((DATA / "3dmatch_redkitchen_frag6-19_fused").glob("*.ply")),
            "(d) Stanford bunny, ASCII PLY": sorted((DATA / "stanford_bunny" / "data").glob("*.ply")),
        }
        base = load_revision(args.base, tmp) if args.base else None
        rows = []
        for name, files in sets.items():
            if not files:
                print(f"{name}: no files (is {DATA} there?)", file=sys.stderr)
                continue
            t_new, n, s_new = time_set(new_scans.read_scan_data, files, args.repeats)
            row = [name, str(len(files)), str(n)]
            if base is not None:
                t_old, _, s_old = time_set(base.read_scan_data, files, args.repeats)
                row += [f"{t_old:.3f}", f"{t_new:.3f}", f"{t_old / t_new:.1f}x", "yes" if same(s_old, s_new) else "NO"]
            else:
                row.append(f"{t_new:.3f}")
            rows.append(row)
            print(" | ".join(row), flush=True)
    head = ["set", "files", "points"] + (
        [f"{args.base} s", "this checkout s", "speed-up", "same arrays"] if base is not None else ["seconds"])
    table = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows]
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    cmd = "PYTHONPATH=. python benchmarks/bench_readers.py" + (f" --base {args.base}" if args.base else "")
    text = (f"\n## `{cmd}` ({when})\n\nMedian of {args.repeats} reads of each whole set after a warm-up read, seconds;"
            f" {platform.processor() or platform.machine()}, Python {platform.python_version()}, "
            f"NumPy {np.__version__}.\n\n" + "\n".join(table) + "\n")
    print(text)
    if args.out:
        with open(args.out, "a") as fh:
            fh.write(text)


if __name__ == "__main__":
    main()
