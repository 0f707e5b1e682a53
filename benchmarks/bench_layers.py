"""Forward time and peak memory of MotionSyncNet vs HR-IRLS on synthetic pose graphs (CPU).

    .venv/bin/python benchmarks/bench_layers.py [--threads 1] [--repeats 5] [--out benchmarks/results/layers.md]

Graphs: N scans on a random walk, each with k = 10 in-edges from its nearest scans (by position), noisy relative
poses (2 deg, 2 cm), noisy initial poses. Rows: one scene of N = 30, 60, 120, 480 and a batch of 32 scenes of
N = 60 (one Batch for the network; HR-IRLS solves the 32 scenes one after another). The network (default sizes:
64-d, 4 heads, T = 4, abs_num 2, rel_num 1) runs in eval mode under no_grad with untrained weights (time does not
depend on the weights); "shipped config" is the same network with the training recipe's options (weighted
rotation refinement, measured inputs, residual feedback: ``Recipe().sync_net``), as shipped. Time: median of
``--repeats`` runs after one warm-up, wall clock and process CPU time (the CPU time is less sensitive to other
jobs on a shared machine). Peak memory: every configuration runs in a fresh subprocess (BLAS/OpenMP threads =
``--threads``); reported is the peak resident set size (``ru_maxrss``) minus the resident size after building the
inputs and the model, so it covers torch's and NumPy's allocators too (tracemalloc only sees Python objects).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

SIZES = [(30, 1), (60, 1), (120, 1), (480, 1), (60, 32)]
K = 10
# Without these NumPy's BLAS spins extra threads, which on a shared machine costs HR-IRLS ~20x.
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

NOTE = (
    "\nThe paper reports 0.03 s (MDGD, GPU) vs 4.63 s (HR-IRLS) per 3DMatch scene. Here both run on one CPU thread. "
    "The network costs about 1 M multiply-adds per edge and round (2.5 GFLOP for N = 30, k = 10, T = 4), so its "
    "time grows with the number of edges; HR-IRLS's with its spectral solves.\n"
)


def make_graph(n: int, k: int = K, seed: int = 0):
    from mdgd_pyg.data.pose_graph import PoseGraph
    from mdgd_pyg.geometry import make_se3, random_rotation, relative_pose, so3_exp

    g = torch.Generator().manual_seed(seed)
    pos = torch.cumsum(0.3 * torch.randn(n, 3, generator=g, dtype=torch.float64), 0)
    gt = make_se3(random_rotation(n, generator=g), pos)
    d = torch.cdist(pos, pos)
    d.fill_diagonal_(float("inf"))
    src = d.topk(min(k, n - 1), dim=0, largest=False).indices  # (k, n): k nearest scans of each target
    s, t = src.reshape(-1), torch.arange(n).repeat(src.shape[0])
    E = s.numel()
    noise = make_se3(so3_exp(0.035 * torch.randn(E, 3, generator=g, dtype=torch.float64)),
                     0.02 * torch.randn(E, 3, generator=g, dtype=torch.float64))
    rel = relative_pose(gt[t], gt[s]) @ noise
    init = gt @ make_se3(so3_exp(0.05 * torch.randn(n, 3, generator=g, dtype=torch.float64)),
                         0.05 * torch.randn(n, 3, generator=g, dtype=torch.float64))
    init = torch.linalg.inv(init[0]) @ init
    conf = torch.rand(E, 3, generator=g)
    node_conf = torch.stack((torch.rand(n, generator=g), torch.randint(0, 8, (n,), generator=g).float()), 1)
    scale = float((pos - pos.mean(0)).norm(dim=1).mean())
    return PoseGraph.from_measurements(n, torch.stack((s, t)), rel, edge_conf=conf, init_pose=init,
                                       node_conf=node_conf, scale=scale, root=torch.tensor([0]),
                                       edge_weight=conf[:, 0] * conf[:, 1])


def rss_kb() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") // 1024


def run_one(method: str, n: int, b: int, repeats: int, threads: int) -> dict:
    torch.set_num_threads(threads)
    graphs = [make_graph(n, seed=i) for i in range(b)]
    if method in ("net", "net-recipe"):
        from torch_geometric.data import Batch

        from mdgd_pyg.nn import MotionSyncNet
        from mdgd_pyg.train.recipe import Recipe

        torch.manual_seed(0)
        net = MotionSyncNet(**(Recipe().sync_net if method == "net-recipe" else {})).eval()
        data = Batch.from_data_list(graphs) if b > 1 else graphs[0]

        def fn():
            with torch.no_grad():
                net(data)
    else:
        from mdgd_pyg.sync import synchronize

        def fn():
            for gr in graphs:
                synchronize(gr, method="hr-irls")
    base = rss_kb()
    fn()  # warm-up (PyG's propagate templates, allocator)
    times, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"seconds": statistics.median(times), "cpu_seconds": statistics.median(cpu),
            "peak_mb": max(peak - base, 0) / 1024,
            "edges": sum(g.num_edges for g in graphs)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=None, help="write a markdown table here")
    ap.add_argument("--one", nargs=3, metavar=("METHOD", "N", "B"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        m, n, b = args.one
        print(json.dumps(run_one(m, int(n), int(b), args.repeats, args.threads)))
        return 0
    try:
        import mdgd_pyg.sync  # noqa: F401

        methods = ["net", "net-recipe", "hr-irls"]
    except ImportError:
        methods = ["net", "net-recipe"]
    rows = []
    for n, b in SIZES:
        res = {}
        for m in methods:
            reps = args.repeats if m != "hr-irls" or n * b <= 120 else 1  # HR-IRLS is slow on big inputs
            cmd = [sys.executable, __file__, "--one", m, str(n), str(b), "--repeats", str(reps),
                   "--threads", str(args.threads)]
            env = dict(os.environ, **{v: str(args.threads) for v in THREAD_VARS})
            out = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env).stdout
            out = out.strip().splitlines()[-1]
            res[m] = json.loads(out)
        rows.append((n, b, res))
        print(f"N={n:4d} B={b:2d} " + "  ".join(
            f"{m}: {r['seconds']:.4f} s (cpu {r['cpu_seconds']:.4f} s) {r['peak_mb']:.1f} MB"
            for m, r in res.items()), flush=True)
    head = ("| scenes x N | edges | MotionSyncNet s (cpu s) | MotionSyncNet peak MB | shipped config s (cpu s) | "
            "shipped config peak MB |")
    sep = "|---|---|---|---|---|---|"
    if "hr-irls" in methods:
        head += " hr-irls s (cpu s) | hr-irls peak MB | speed-up of the shipped config, wall (cpu) |"
        sep += "---|---|---|"
    lines = [head, sep]
    for n, b, res in rows:
        r, q = res["net"], res["net-recipe"]
        line = (f"| {b} x {n} | {r['edges']} | {r['seconds']:.4f} ({r['cpu_seconds']:.4f}) | {r['peak_mb']:.1f} | "
                f"{q['seconds']:.4f} ({q['cpu_seconds']:.4f}) | {q['peak_mb']:.1f} |")
        if "hr-irls" in res:
            h = res["hr-irls"]
            line += (f" {h['seconds']:.4f} ({h['cpu_seconds']:.4f}) | {h['peak_mb']:.1f} | "
                     f"{h['seconds'] / q['seconds']:.1f}x ({h['cpu_seconds'] / q['cpu_seconds']:.1f}x) |")
        lines.append(line)
    table = "\n".join(lines)
    print(table)
    if args.out:
        cpu = os.cpu_count()
        load = os.getloadavg()[0]
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(
            "# MotionSyncNet vs HR-IRLS: forward time and peak memory (CPU)\n\n"
            f"Command: `.venv/bin/python benchmarks/bench_layers.py --threads {args.threads} --repeats "
            f"{args.repeats} --out {args.out}`\n\n"
            f"Machine: {cpu} CPU cores, load average {load:.1f} at the end of the run (shared machine: absolute "
            f"times are noisy, the ratio is the point), torch {torch.__version__}, {args.threads} thread(s).\n"
            f"k = {K} in-edges per scan, untrained default-size network (eval, no_grad), median of "
            f"{args.repeats} runs (1 run for HR-IRLS beyond 120 scans); peak MB = peak RSS minus RSS after "
            "building the inputs, one subprocess per cell.\n\n"
            + table + "\n" + NOTE)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
