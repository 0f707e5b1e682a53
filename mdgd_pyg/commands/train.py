"""``mdgd train overlap | sync | all``: train MDGD's networks on generated synthetic scenes (docs/training.md).

``overlap`` builds (or reuses) the front-end cache and trains the OverlapNet (stage 1, also writes the measurement
model); ``sync`` trains the MotionSyncNet with the frozen OverlapNet of the same ``--out`` folder (stage 2);
``all`` does both. ``--quick`` runs the whole chain on tiny scenes in a few minutes (to check the set-up, not to
get useful weights).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from dataclasses import replace
from pathlib import Path

STAGES = {"overlap": ("overlap",), "sync": ("sync",), "all": ("overlap", "sync")}


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "train", help="train the overlap and synchronisation networks on synthetic scenes",
        description="Generate synthetic rooms and objects, run the front end once per scene (cached), then train "
                    "the OverlapNet (stage 1) and the MotionSyncNet (stage 2). Outputs: overlap.pt, sync.pt, "
                    "measurement_model.json, provenance.json, loss_curves.png in --out.",
    )
    p.add_argument("stage", choices=tuple(STAGES), help="overlap (stage 1), sync (stage 2) or all")
    p.add_argument("--quick", action="store_true", help="tiny scenes and few steps (~2-3 min): checks the chain")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default runs/train, runs/train_quick with --quick; "
                        "use mdgd_pyg/weights to replace the shipped weights)")
    p.add_argument("--cache-dir", type=Path, default=Path("runs/cache"), help="front-end cache (default runs/cache)")
    p.add_argument("--workers", type=int, default=None, help="processes for the front-end cache (default 2)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads for training (default 1: on a busy machine more threads are far slower)")
    p.add_argument("--seed", type=int, default=None, help="seed of everything (default 0)")
    p.add_argument("--train-rooms", type=int, default=None, help="training rooms (full recipe: 40)")
    p.add_argument("--train-objects", type=int, default=None, help="training objects (full recipe: 40)")
    p.add_argument("--max-keypoints", type=int, default=None, help="keypoints per scan (full recipe: 3000)")
    p.add_argument("--overlap-steps", type=int, default=None, help="stage 1 steps (full recipe: 800)")
    p.add_argument("--sync-steps", type=int, default=None, help="stage 2 steps (full recipe: 6000)")
    p.add_argument("--init-noise-deg", type=float, default=None,
                   help="stage 2: perturb the spanning-tree init of training graphs by this many degrees (default 0)")
    p.add_argument("--hard-scans", type=float, default=None,
                   help="stage 2: share of training graphs with a few consistently failing scans (default 0)")
    p.add_argument("--edge-sets", type=str, default=None, metavar="TOPK,ALL,INLIERS",
                   help="stage 2: shares of training graphs built from the top-k pairs, all registered pairs and the "
                        "GT-inlier pairs (default 1,0,0)")
    p.add_argument("--rot-refine-iters", type=int, default=None,
                   help="Gauss-Newton steps of the network's weighted rotation refinement (full recipe: 3; 0 = the "
                        "paper's network)")
    p.add_argument("--weight-floor", type=float, default=None,
                   help="floor of the network's edge weights (MotionSyncNet(weight_floor=...); default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(run=run)
    return p


def recipe_from_args(args):
    """The :class:`~mdgd_pyg.train.recipe.Recipe` of the command line (``--quick`` or full, then overrides)."""
    from mdgd_pyg.train.recipe import Recipe

    r = Recipe.quick() if args.quick else Recipe.full()
    over = {}
    for opt, key in (("train_rooms", "train_rooms"), ("train_objects", "train_objects"), ("workers", "workers"),
                     ("seed", "seed")):
        if getattr(args, opt) is not None:
            over[key] = getattr(args, opt)
    if args.seed is not None:
        over["overlap"] = replace(r.overlap, seed=args.seed)
        over["sync"] = replace(r.sync, seed=args.seed)
        over["frontend"] = replace(r.frontend, seed=args.seed)
    if args.max_keypoints is not None:
        over["frontend"] = replace(over.get("frontend", r.frontend), max_keypoints=args.max_keypoints)
    if args.overlap_steps is not None:
        over["overlap"] = replace(over.get("overlap", r.overlap), steps=args.overlap_steps)
    if args.sync_steps is not None:
        over["sync"] = replace(over.get("sync", r.sync), steps=args.sync_steps)
    if args.init_noise_deg is not None:
        over["init_noise_deg"] = args.init_noise_deg
    if args.hard_scans is not None:
        over["hard_scans"] = args.hard_scans
    if args.edge_sets is not None:
        try:
            shares = tuple(float(x) for x in args.edge_sets.split(","))
        except ValueError:
            shares = ()
        if len(shares) != 3 or min(shares) < 0 or sum(shares) <= 0:
            raise SystemExit(f"mdgd train: --edge-sets wants three non-negative shares like 0.5,0.25,0.25, got "
                             f"{args.edge_sets!r}")
        over["edge_sets"] = shares
    if args.rot_refine_iters is not None:
        over["sync_net"] = {**r.sync_net, "rot_refine_iters": args.rot_refine_iters}
    if args.weight_floor is not None:
        over["sync_net"] = {**over.get("sync_net", r.sync_net), "weight_floor": args.weight_floor}
    if over:
        r = replace(r, **over)
        if r.name in ("full", "quick") and any(k not in ("workers",) for k in over):
            r = replace(r, name=f"{r.name}-custom")
    return r


def _fmt(x) -> str:
    return f"{x:.3f}" if isinstance(x, float) else str(x)


def print_summary(prov: dict, file=sys.stdout) -> None:
    st = prov.get("stages", {})
    ov = st.get("overlap", {}).get("validation", {})
    if ov:
        print("overlap ranking on held-out scenes (mean over scenes):", file=file)
        keys = list(next(iter(ov.values())))
        print("  " + "score".ljust(12) + "".join(k.rjust(14) for k in keys), file=file)
        for name, row in ov.items():
            print("  " + name.ljust(12) + "".join(_fmt(row[k]).rjust(14) for k in keys), file=file)
    sv = st.get("sync", {}).get("validation", {})
    if sv:
        print(f"synchronisation on {sv['n_graphs']} held-out graphs (mean {sv['n_nodes_mean']:.1f} scans):",
              file=file)
        keys = ("rr", "re_mean", "re_median", "te_mean_vox", "te_median_vox")
        print("  " + "method".ljust(12) + "".join(k.rjust(14) for k in keys), file=file)
        for name in ("learned", "hr-irls", "init"):
            if name in sv:
                print("  " + name.ljust(12) + "".join(_fmt(sv[name][k]).rjust(14) for k in keys), file=file)


def run(args) -> int:
    import torch

    from mdgd_pyg.train.recipe import run_recipe

    torch.set_num_threads(max(1, args.threads))
    r = recipe_from_args(args)
    out = args.out if args.out is not None else Path("runs/train_quick" if args.quick else "runs/train")
    command = "mdgd " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["train"] else \
        f"mdgd train {args.stage}" + (" --quick" if args.quick else "")
    t0 = time.perf_counter()
    prov = run_recipe(r, cache_dir=args.cache_dir, out_dir=out, stages=STAGES[args.stage], command=command,
                      progress=not args.quiet)
    print(f"mdgd train {args.stage}: recipe '{r.name}' done in {time.perf_counter() - t0:.0f} s; outputs in {out}")
    print_summary(prov)
    return 0
