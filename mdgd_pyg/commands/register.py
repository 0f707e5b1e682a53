"""``mdgd register``: register scan files into one frame and write the results (see :mod:`mdgd_pyg.report`).

Bad input policy (documented in ``--help`` too):

* A file that is missing, unreadable, empty, of an unknown format or without finite points is **skipped with a
  warning**; the others are registered and written. The same file given twice is used once (warning).
  Points with NaN/inf coordinates are dropped from their scan (warning).
* Scans that overlap no other registered scan are **not placed**: the rest is registered and written, each
  connected group in its own frame, and the unplaced scans are listed (warning and ``report.json``).
* Exit codes: ``0`` every input registered; ``3`` results written but some inputs were skipped or some scans not
  placed; ``2`` nothing could be done (fewer than two usable scans, no pair registered, bad arguments, an
  ``--out`` that cannot be written: refused before any scan is read, see
  :func:`mdgd_pyg.commands.check_out_dir`).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from mdgd_pyg.config import AUTO_ALL_PAIRS
from mdgd_pyg.errors import MdgdError
from mdgd_pyg.executors import AUTO_LOCAL_SCANS

EXIT_OK, EXIT_FATAL, EXIT_PARTIAL = 0, 2, 3

# The choices of --graph, spelled out so that building the parser imports no pipeline (torch, PyG, Open3D):
# ``mdgd --help`` stays fast. tests/test_cli.py checks they equal ``mdgd_pyg.pipeline.GRAPH_MODES``.
GRAPH_CHOICES = ("sparse", "full", "pruned")

EPILOG = """bad input: unreadable/empty/non-finite files are skipped with a warning; scans that overlap nothing are
reported as not placed. Exit code 0: all registered; 3: results written, but some inputs skipped or not placed;
2: nothing could be done."""


def candidates_arg(value: str) -> int | str:
    """``--candidates``: ``all``, ``auto``, ``grow`` or a positive number of candidates per scan."""
    if value in ("all", "auto", "grow"):
        return value
    try:
        m = int(value)
    except ValueError:
        m = 0
    if m < 1:
        raise argparse.ArgumentTypeError(f"expected all, auto, grow or a positive number per scan, got {value!r}")
    return m


def _free_space(value: str) -> float | str:
    """``--free-space``: ``auto`` or a fraction in [0, 1]."""
    if value == "auto":
        return value
    try:
        f = float(value)
    except ValueError:
        f = -1.0
    if not 0.0 <= f <= 1.0:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a fraction in [0, 1], got {value!r}")
    return f


def add_common_options(p: argparse.ArgumentParser) -> None:
    """Options shared by ``register`` and ``demo``. Imports nothing heavy (see :data:`GRAPH_CHOICES`)."""
    p.add_argument("--out", type=Path, help="output folder (created)")
    p.add_argument("--voxel-size", type=float, default=None, help="voxel size in scan units (default: from the data)")
    p.add_argument("--k", type=int, default=10, help="partners per scan in the sparse graph (default %(default)s)")
    p.add_argument("--graph", choices=GRAPH_CHOICES, default="sparse", help="which pairs to register (default sparse)")
    p.add_argument("--sync", default="mdgd",
                   help="synchronisation method: mdgd (the learned one, default), hr-irls, rotavg, l1-irls, hara, "
                        "eig-se3, spectral, gtsam")
    p.add_argument("--overlap", choices=("count", "learned"), default="count",
                   help="overlap score used to choose pairs (default count: training-free)")
    p.add_argument("--fine", choices=("off", "pairwise", "joint"), default="joint",
                   help="the last stage: joint (default: every overlapping pair, coarse to fine down to the data's "
                        "own spacing, all poses optimised together), pairwise (ICP of the graph's pairs, then "
                        "synchronise again) or off")
    p.add_argument("--max-keypoints", type=int, default=5000, help="keypoints per scan (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default %(default)s)")
    p.add_argument("--candidates", type=candidates_arg, default="auto", metavar="M",
                   help=f"which pairs get matched: auto (default: all pairs up to {AUTO_ALL_PAIRS} scans, grown "
                        "candidates above), grow (each scan with its 5 most similar scans by a global descriptor and "
                        "the next one in the input order, then the strong partners of its strong partners, round "
                        "after round), all, or M (each scan's M best partners by the global descriptor and a "
                        "matching screen: O(N M) work)")
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="keep features, matches and pairwise registrations here and reuse those of earlier runs with "
                        "the same scans and settings (a re-run, an interrupted run, --resume)")
    p.add_argument("--executor", default="auto", metavar="KIND",
                   help="where the per-scan and per-pair jobs run: auto (default: local from "
                        f"{AUTO_LOCAL_SCANS} scans on a machine with several cores, else serial), serial (in this "
                        "process), local[:N] (N worker processes), ray[:ADDRESS], dask[:ADDRESS] (a local cluster "
                        "without an address); every executor gives the same poses")
    p.add_argument("--orient-normals", action=argparse.BooleanOptionalAction, default=True,
                   help="orient normals toward each scan's origin, where the sensor sits for scans in sensor "
                        "coordinates (default on; --no-orient-normals leaves their signs arbitrary, e.g. for "
                        "clouds whose origin is not a viewpoint)")
    p.add_argument("--free-space", type=_free_space, default="auto", metavar="auto|F",
                   help="leave out a registered pair that puts more than the fraction F of one scan's points in "
                        "space the other scan's sensor saw as empty (look-alike places, a block slid along a "
                        "street); auto (default): on where the strong pairs show the scans' origins are their "
                        "viewpoints (laser scans, RGB-D fragments), with a threshold from them, off elsewhere; "
                        "0: off")
    p.add_argument("--sc2", choices=("off", "weak", "all"), default="weak",
                   help="second-order spatial compatibility (SC²-PCR) in the pairwise registration: weak (default) "
                        "re-checks the pairs RANSAC leaves under 30 inliers, all lets its pose compete in every pair")
    p.add_argument("--ground-search", choices=("on", "off"), default="on",
                   help="where the free-space test is on, search pairs between groups still apart (or joined by one "
                        "weak pair) whose scans stand on a ground plane over yaw and ground translation, without "
                        "descriptors (laser scans far apart with no right FPFH match); on (default) or off")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--no-figure", action="store_true", help="do not draw overview.png")
    p.add_argument("--no-html", action="store_true", help="do not write report.html (the interactive page)")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "register", help="register scan files (PLY, PCD, XYZ, NPY) into one frame",
        description="Register scans into one frame: FPFH features, all-pair matching, a sparse top-k graph, "
                    "pairwise RANSAC on the chosen pairs, spanning-tree initialisation and synchronisation.",
        epilog=EPILOG,
    )
    p.add_argument("scans", nargs="+", type=Path, help="scan files, or folders of scan files")
    add_common_options(p)
    p.add_argument("--resume", type=Path, default=None, metavar="RESULT",
                   help="a result folder of an earlier run: register its scans plus the given ones, at its voxel size "
                        "and with its cache (the old scans' features and pairs are not recomputed); --out defaults "
                        "to RESULT")
    p.set_defaults(run=run, out=None)
    return p


def natural_key(path: Path) -> list:
    """Sort key that orders numbers in a name by value: ``scan2`` before ``scan10`` (a recording's order)."""
    import re

    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def expand_inputs(items: list[Path]) -> list[Path]:
    """Folders become their scan files in natural order (``scan2`` before ``scan10``, so a recording keeps its
    sequence); files are kept as given (missing ones fail later, by name)."""
    from mdgd_pyg.io.scans import SCAN_SUFFIXES

    out: list[Path] = []
    for item in items:
        if item.is_dir():
            out.extend(sorted((f for f in item.iterdir() if f.is_file() and f.suffix.lower() in SCAN_SUFFIXES),
                              key=natural_key))
        else:
            out.append(item)
    return out


def emit_warnings(caught, command: str, seen: set[str]) -> None:
    """Print each distinct warning once, one line each."""
    for w in caught:
        msg = " ".join(str(w.message).split())
        if msg not in seen:
            seen.add(msg)
            print(f"mdgd {command}: warning: {msg}", file=sys.stderr)


def run_pipeline(inputs, args, command: str, **kwargs):
    """``register_scans`` + ``write_report`` with warnings printed as single lines; returns (result, files).
    Normals face each scan's origin unless ``args.orient_normals`` is false."""
    from mdgd_pyg.executors import make_executor
    from mdgd_pyg.pipeline import register_scans

    seen: set[str] = set()
    try:
        executor = make_executor(args.executor, n_scans=len(inputs))
    except (ValueError, ImportError) as err:
        raise MdgdError(f"--executor {args.executor}: {err}") from err
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            result = register_scans(
                inputs, voxel_size=args.voxel_size, max_keypoints=args.max_keypoints, k=args.k, graph=args.graph,
                sync=args.sync, overlap=args.overlap, seed=args.seed, progress=not args.quiet, fine=args.fine,
                candidates=getattr(args, "candidates", "auto"), free_space=getattr(args, "free_space", "auto"),
                sc2=getattr(args, "sc2", "weak"), ground_search=getattr(args, "ground_search", "on") == "on",
                viewpoints="origin" if args.orient_normals else None, executor=executor,
                cache=getattr(args, "cache_dir", None), **kwargs,
            )  # fmt: skip
            from mdgd_pyg.report import write_report  # torch (geometry): after the pipeline, which imported it

            files = write_report(result, args.out, figure=not args.no_figure, html=not args.no_html)
        finally:
            if executor is not None:
                executor.close()
            emit_warnings(caught, command, seen)
    return result, files


def print_summary(result, files, out: Path) -> None:
    import numpy as np

    placed = int(result.placed.sum())
    used = sum(1 for p in result.pairs if p.chosen and p.flag == "")
    tried = sum(1 for p in result.pairs if p.T_ij is not None)
    print(f"registered {placed}/{result.num_scans} scans: {tried} of {len(result.pairs)} pairs registered, "
          f"{used} in the pose graph, {result.times['total']:.1f} s")
    stages = ", ".join(f"{k} {v:.2f}" for k, v in result.times.items() if k != "total")
    print(f"stage times (s): {stages}")
    if result.fine is not None:
        f = result.fine
        refined = sum(st.startswith("refined") for st in f.status)
        print(f"fine (joint): {refined} scans refined over {len(f.pairs)} overlapping pairs at "
              f"{', '.join(f'{s:.3g}' for s in f.scales)}; moved by median {np.median(f.moved_deg):.2f} deg, "
              f"{np.median(f.moved):.3g} units")
    crisp = result.quality.get("crispness")
    if crisp:
        gt = result.quality.get("crispness_gt")
        print(f"crispness (point-to-plane between overlapping scans): median {crisp['median']:.3g}, "
              f"90% {crisp['p90']:.3g} units" + (f" (ground truth: {gt['median']:.3g}, {gt['p90']:.3g})" if gt else ""))
    if result.free_space.get("note"):
        print(result.free_space["note"])
    revoted = [f"{result.names[p.i]}-{result.names[p.j]}" for p in result.pairs if p.revoted]
    if revoted:  # docs/method.md §23
        shown = ", ".join(revoted[:6]) + (f" and {len(revoted) - 6} more" if len(revoted) > 6 else "")
        print(f"translation re-voted: {len(revoted)} pair(s) the free-space test rejected got a pose that passes "
              f"it ({shown})")
    searched = [f"{result.names[p.i]}-{result.names[p.j]}" for p in result.pairs if p.ground_searched and p.flag == ""]
    if searched:  # docs/method.md §24
        shown = ", ".join(searched[:6]) + (f" and {len(searched) - 6} more" if len(searched) > 6 else "")
        print(f"ground-plane search: {len(searched)} pair(s) without usable matches joined by a pose unique on the "
              f"ground, overlapping off it and passing the free-space test ({shown})")
    if result.unplaced():
        print(f"not placed: {', '.join(result.unplaced())}")
    print(f"outputs in {out}/: {', '.join(sorted(files))}")


def resume_inputs(args, new: list[Path]) -> list[Path]:
    """``--resume RESULT``: the earlier run's scan files first (in their order, so each keeps its keypoint seed),
    then the new ones; its voxel size and cache folder unless given. Raises MdgdError for a folder without a
    readable report.json."""
    import json

    rep_path = args.resume / "report.json"
    try:
        rep = json.loads(rep_path.read_text())
    except (OSError, ValueError) as err:
        raise MdgdError(f"{rep_path}: not a result folder of 'mdgd register' ({err}); check --resume") from err
    old = [Path(s["source"]) for s in rep.get("scans", []) if s.get("source")]
    if args.voxel_size is None:
        args.voxel_size = rep.get("voxel_size")
    if args.cache_dir is None and rep.get("cache_dir"):
        args.cache_dir = Path(rep["cache_dir"])
    if args.cache_dir is None:
        print(f"mdgd register: warning: {args.resume} was made without --cache-dir: the old scans' work is "
              "recomputed", file=sys.stderr)
    if args.out is None:
        args.out = args.resume
    seen = {p.resolve() for p in old}
    return old + [p for p in new if p.resolve() not in seen]


def run(args) -> int:
    from mdgd_pyg.commands import check_out_dir

    inputs = expand_inputs(list(args.scans))
    if args.resume is not None:
        inputs = resume_inputs(args, inputs)
    if args.out is None:
        print("mdgd register: error: --out DIR is required", file=sys.stderr)
        return EXIT_FATAL
    check_out_dir(args.out)  # MdgdError (one line, exit 2) before any scan is read
    if not inputs:
        print("mdgd register: error: no scan files found in " + ", ".join(map(str, args.scans)), file=sys.stderr)
        return EXIT_FATAL
    import mdgd_pyg.preload as preload

    preload.start()  # torch and PyG import while the scans are read and described (docs/architecture.md)
    try:
        result, files = run_pipeline(inputs, args, "register")
    finally:
        preload.wait()  # an early error: no exit while the daemon thread is inside an import
    print_summary(result, files, args.out)
    lost = any(reason != "duplicate" for _, reason in result.skipped)  # a repeated file loses nothing
    return EXIT_PARTIAL if lost or not result.placed.all() else EXIT_OK
