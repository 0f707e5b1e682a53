"""Candidate retrieval recall: the fraction of the all-pairs top-k graph's pairs that the candidates keep.

For each scan set: the pipeline's features (default settings, normals toward each scan's origin), mutual matching
of **all** pairs, the training-free overlap score and its top-k graph (``k = 10``, ``k_eff = min(k, N / 2)``) as the
reference; then :func:`mdgd_pyg.frontend.retrieval.candidate_pairs` at several ``m`` (candidates per scan), with
the bag of words alone and with the sub-sampled matching screen over a ``3 m`` shortlist: its recall of the
reference pairs, the share of all pairs it matches and its time.

Two references: **top-k**, every pair of the all-pairs top-k graph (the issue's definition), and, on generated sets
(where the GT overlap is known), **top-k ∩ overlap**: those of its pairs whose GT overlap is at least 0.1. In a
folder of unrelated scenes a scan has fewer than k overlapping partners, and its remaining top-k slots go to pairs
at the chance level of the score, whose ranking no cheaper score can reproduce: they are registered, fail, and
change nothing.

Sets: the 6 kitchen fragments and 10 bunny scans (``../shared/data``, skipped when absent), generated rooms and
objects (seeds 0-2), and mixed folders of unrelated generated scenes (4 rooms; 2 rooms + 2 objects), where most
pairs do not overlap.

Run:  .venv/bin/python benchmarks/bench_retrieval.py [--out benchmarks/results/retrieval.md] [--keypoints 2500]
          [--sets NAME ...] [--screen 500]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
K = 10
M_VALUES = (3, 5, 10, 20, 30)
MIN_OVERLAP = 0.1


def _block(overlaps):
    n = sum(len(o) for o in overlaps)
    out, at = np.zeros((n, n)), 0
    for o in overlaps:
        out[at:at + len(o), at:at + len(o)] = o
        at += len(o)
    return out


def scan_sets():
    """``(name, scans, gt_overlap (N, N) or None)``."""
    from mdgd_pyg.datasets import load_bunny, load_kitchen_fragments
    from mdgd_pyg.io.scans import read_scan
    from mdgd_pyg.synth import generate_scene

    kitchen = DATA / "3dmatch_redkitchen_frag0-5"
    if kitchen.is_dir():
        yield "kitchen (real)", [read_scan(p) for p in load_kitchen_fragments(kitchen).paths], None
    if (DATA / "stanford_bunny").is_dir():
        yield "bunny (real)", [read_scan(p) for p in load_bunny(DATA / "stanford_bunny").paths], None
    for kind in ("room", "object"):
        for seed in (0, 1, 2):
            sc = generate_scene(kind, seed)
            yield f"{kind} {seed}", list(sc.scans), sc.gt_overlap
    rooms = [generate_scene("room", seed) for seed in (0, 1, 2, 3)]
    yield "4 rooms in one folder", [s for r in rooms for s in r.scans], _block([r.gt_overlap for r in rooms])
    mixed = rooms[:2] + [generate_scene("object", seed) for seed in (0, 1)]
    yield "2 rooms + 2 objects", [s for r in mixed for s in r.scans], _block([r.gt_overlap for r in mixed])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "retrieval.md")
    ap.add_argument("--keypoints", type=int, default=2500)
    ap.add_argument("--screen", type=int, default=500, help="keypoints per scan in the screen")
    ap.add_argument("--sets", nargs="+", default=None, help="only these sets (names as in the table)")
    args = ap.parse_args(argv)
    from mdgd_pyg.config import PipelineConfig
    from mdgd_pyg.frontend.retrieval import candidate_pairs, retrieval_recall
    from mdgd_pyg.frontend.stages import compute_scene_features, match_scene_pairs
    from mdgd_pyg.graph.construction import topk_edges, unique_pairs
    from mdgd_pyg.graph.scores import count_overlap_score, symmetric_score

    config = PipelineConfig(max_keypoints=args.keypoints, k=K, progress=False)
    lines = [f"# Candidate retrieval recall (`python benchmarks/bench_retrieval.py --keypoints {args.keypoints} "
             f"--screen {args.screen}`)", "",
             f"Reference: the unordered pairs of the all-pairs top-k graph (k = {K}) of the count overlap score; "
             f"`∩ overlap`: those with GT overlap >= {MIN_OVERLAP} (generated sets). Cells: recall / share of all "
             "pairs matched; `all` where m >= N - 1 (every pair). `bow`: the bag of words alone; `screen`: "
             f"{args.screen}-keypoint matching of a 3 m bag-of-words shortlist. Times: full matching of all pairs, "
             "and the retrieval at m = 10.", "",
             "| set | N | all pairs | reference pairs | retrieval | reference | "
             + " | ".join(f"m = {m}" for m in M_VALUES) + " | retrieval s (m = 10) | all-pairs matching s |",
             "|---|---|---|---|---|---|" + "---|" * len(M_VALUES) + "---|---|"]
    for name, scans, gt_overlap in scan_sets():
        if args.sets and name not in args.sets:
            continue
        n = len(scans)
        feats = compute_scene_features(scans, config, viewpoints=[np.zeros(3)] * n)
        f = feats.features
        all_pairs = [(i, j) for i in range(len(f)) for j in range(i + 1, len(f))]
        t0 = time.perf_counter()
        _, st = match_scene_pairs(f, all_pairs, feats.voxel_size, config)
        t_all = time.perf_counter() - t0
        score = symmetric_score(count_overlap_score(st.n_matches, st.consistency, st.n_keypoints))
        ref = [tuple(p) for p in unique_pairs(topk_edges(torch.as_tensor(score), K)).t().tolist()]
        refs = {"top-k": ref}
        if gt_overlap is not None:
            refs["top-k ∩ overlap"] = [p for p in ref if gt_overlap[p] >= MIN_OVERLAP]
        for method, kw in (("bow", {}), ("screen", {"screen": args.screen, "voxel_size": feats.voxel_size})):
            got, t10 = {}, float("nan")
            for m in M_VALUES:
                t0 = time.perf_counter()
                got[m] = candidate_pairs(f, m, seed=config.seed, **kw)
                if m == 10:
                    t10 = time.perf_counter() - t0
            for rname, r in refs.items():
                cells = ["all" if m >= len(f) - 1 else
                         f"{retrieval_recall(got[m], r):.3f} / {len(got[m]) / len(all_pairs):.2f}" for m in M_VALUES]
                lines.append(f"| {name} | {len(f)} | {len(all_pairs)} | {len(r)} | {method} | {rname} | "
                             + " | ".join(cells) + f" | {t10:.2f} | {t_all:.1f} |")
                print(lines[-1], flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
