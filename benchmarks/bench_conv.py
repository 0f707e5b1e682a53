"""Forward + backward time of ConfidenceAttentionConv against GATConv and TransformerConv at the same width (CPU).

    .venv/bin/python benchmarks/bench_conv.py [--nodes 10000] [--edges 100000] [--repeats 7] [--out FILE]

Sizes (issue 12): 64 input and output channels, 4 heads (16 per head; GATConv / TransformerConv get
``out_channels=16, heads=4``, concatenated to 64), edge features of 16 dims, one torch thread. Every repeat runs
each layer once, in turn (interleaved, so slow phases of a shared machine hit all layers alike); the time is the
median over repeats after one warm-up (the minimum is shown too: on a shared machine it is the least disturbed
run). "propagate (before)" is the same layer forced onto its message-passing path (a no-op message hook), which is
what the default options ran before the fused step; "concatenated" is the layer's original formula
``W [x_j || e_ij]`` per edge with the same parameters. Both outputs are compared with the layer's.
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import statistics
import time
from pathlib import Path

import torch
from torch_geometric.nn import GATConv, TransformerConv
from torch_geometric.utils import scatter, softmax

from mdgd_pyg.nn import ConfidenceAttentionConv


def concatenated(conv: ConfidenceAttentionConv, x, edge_index, edge_attr):
    """The layer before the split: key and value projections on ``[x_j || e_ij]`` once per edge."""
    s, t = edge_index
    H, d = conv.heads, conv.out_channels // conv.heads
    q = conv.proj_q(x).view(-1, H, d)
    m = torch.cat((x.index_select(0, s), edge_attr), -1)
    k, v = conv.proj_k(m).view(-1, H, d), conv.proj_v(m).view(-1, H, d)
    a = softmax((q.index_select(0, t) * k).sum(-1) / math.sqrt(d), t, num_nodes=x.size(0))
    return conv.w_concat(scatter(v * a[..., None], t, 0, x.size(0), "sum").reshape(-1, conv.out_channels))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, default=10_000)
    ap.add_argument("--edges", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", type=Path, default=None, help="append a markdown table to this file")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    N, E, F, H, De = args.nodes, args.edges, 64, 4, 16
    x = torch.randn(N, F, requires_grad=True)
    ei = torch.randint(0, N, (2, E))
    ea = torch.randn(E, De)
    ours = ConfidenceAttentionConv(F, F, heads=H, edge_dim=De)
    before = ConfidenceAttentionConv(F, F, heads=H, edge_dim=De)
    before.load_state_dict(ours.state_dict())
    before.register_message_forward_hook(lambda module, inputs, output: None)  # forces propagate
    layers = {}
    gat = GATConv(F, F // H, heads=H, edge_dim=De, add_self_loops=False)
    tr = TransformerConv(F, F // H, heads=H, edge_dim=De, root_weight=False)
    layers["GATConv"] = lambda: gat(x, ei, ea)
    layers["TransformerConv"] = lambda: tr(x, ei, ea)
    layers["ConfidenceAttentionConv"] = lambda: ours(x, ei, ea)
    layers["ConfidenceAttentionConv, propagate (before)"] = lambda: before(x, ei, ea)
    layers["ConfidenceAttentionConv, concatenated (before)"] = lambda: concatenated(ours, x, ei, ea)
    with torch.no_grad():
        y = ours(x, ei, ea)
        diff = (y - concatenated(ours, x, ei, ea)).abs().max().item()
        diff_before = (y - before(x, ei, ea)).abs().max().item()
    load0 = os.getloadavg()[0]
    times: dict[str, list[float]] = {k: [] for k in layers}
    for r in range(args.repeats + 1):
        for name, fn in layers.items():
            start = time.perf_counter()
            fn().square().sum().backward()
            if r:
                times[name].append(time.perf_counter() - start)
    med = {k: statistics.median(v) for k, v in times.items()}
    low = {k: min(v) for k, v in times.items()}
    lines = ["| layer | forward+backward s (median) | / GATConv | / TransformerConv | min s | min / GATConv's min |",
             "|---|---|---|---|---|---|"]
    for k, v in med.items():
        lines.append(f"| {k} | {v:.4f} | {v / med['GATConv']:.2f} | {v / med['TransformerConv']:.2f} | "
                     f"{low[k]:.4f} | {low[k] / low['GATConv']:.2f} |")
    table = "\n".join(lines)
    note = (f"\nN = {N}, E = {E}, 64 channels, 4 heads, edge_dim 16, one thread, {args.repeats} interleaved repeats; "
            f"max |output - propagate (before)| = {diff_before:.1e}, max |output - concatenated| = {diff:.1e}; "
            f"load average {load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end; torch {torch.__version__}, "
            f"{datetime.date.today().isoformat()}.\n")
    print(table + note)
    if args.out:
        with open(args.out, "a") as f:
            f.write("\n## ConfidenceAttentionConv against GATConv and TransformerConv (forward + backward)\n\n"
                    f"Command: `.venv/bin/python benchmarks/bench_conv.py --repeats {args.repeats} --out {args.out}`"
                    f"\n\n{table}\n{note}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
