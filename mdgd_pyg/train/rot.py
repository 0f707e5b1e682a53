r"""Training :class:`~mdgd_pyg.nn.RotationSyncNet` (``mdgd-rot``) on synthetic 1DSfM-like view graphs
(:mod:`mdgd_pyg.sim.view_graph`; docs/method.md §22.4).

* **Data**: a pool of ``pool`` graphs (seeded), each with its classical initialisation (``init``, as at inference)
  and features computed once; training draws graphs from the pool, validation uses ``val`` graphs of another seed.
* **Loss** per round ``t`` (weight ``gamma^(T - t)``): the gauge-free rotation error
  ``sin(θ_ab / 2)`` of ``R_a^T R_b`` against the GT over the measured pairs and as many random pairs (an L1-like
  loss on the angle, so the median is what it cares about), plus ``bce`` times the binary cross-entropy of the
  round's weights against the measurement being within ``inlier_deg`` of the GT.
* Adam, gradient clipping, the checkpoint with the best validation median camera error is kept.

Run:  python -m mdgd_pyg.train.rot --out runs/rot [--minutes 40] [--pool 300] [--seed 0]
(``--out mdgd_pyg/weights`` replaces the shipped ``rot.pt`` and ``rot_provenance.json``.)
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

from mdgd_pyg.geometry import geodesic_angle, matrix_to_quaternion, quaternion_conjugate, quaternion_multiply

__all__ = ["RotTrainConfig", "RotSample", "make_sample", "make_pool", "rotation_loss", "train_rot_net"]


@dataclass
class RotTrainConfig:
    minutes: float = 40.0
    max_steps: int = 100_000
    pool: int = 300
    val: int = 8
    n_min: int = 60
    n_max: int = 400
    max_edges: int = 25_000
    init: str = "l1-irls"
    lr: float = 1e-3
    weight_decay: float = 1e-6
    grad_clip: float = 1.0
    gamma: float = 0.8
    bce: float = 0.1
    inlier_deg: float = 5.0
    val_every: int = 100
    seed: int = 0
    threads: int = 1


@dataclass
class RotSample:
    """One training graph: the network's inputs, ``q_gt (N, 4)`` scan -> world, ``label (E,)`` inlier float."""

    inputs: object
    q_gt: torch.Tensor
    label: torch.Tensor
    R_gt: np.ndarray


def make_sample(rng: np.random.Generator, cfg: RotTrainConfig):
    from mdgd_pyg.sim.view_graph import sfm_settings, sfm_view_graph
    from mdgd_pyg.sync.learned_rot import initial_rotations, rotation_inputs

    st = sfm_settings(rng, (cfg.n_min, cfg.n_max), cfg.max_edges)
    g = sfm_view_graph(rng, **st)
    # RR = R_b R_a^T (world -> camera, ij = (a, b)) is the library's R_ij ~ P_i^T P_j with i = b, j = a, P = R^T.
    i, j, R = g.ij[:, 1], g.ij[:, 0], g.RR
    P = g.R_gt.transpose(0, 2, 1)
    R0 = initial_rotations(g.n, i, j, R, np.ones(i.size), 0, cfg.init)
    inputs = rotation_inputs(g.n, i, j, R, R0, seed=int(rng.integers(1 << 31)))
    err = np.degrees(np.asarray(geodesic_angle(P[i].transpose(0, 2, 1) @ P[j], R)))
    q_gt = torch.as_tensor(np.asarray(matrix_to_quaternion(P)), dtype=torch.float32)
    return RotSample(inputs, q_gt, torch.as_tensor(err < cfg.inlier_deg, dtype=torch.float32), P), st


def make_pool(count: int, seed: int, cfg: RotTrainConfig, log=None) -> list[RotSample]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(count):
        s, st = make_sample(rng, cfg)
        out.append(s)
        if log and (k + 1) % 25 == 0:
            log(f"pool {k + 1}/{count} (last: n {st['n']}, {s.label.numel()} measurements)")
    return out


def rotation_loss(q: torch.Tensor, q_gt: torch.Tensor, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
    """Mean ``sin(θ / 2)`` of the relative rotations of pairs ``(i, j)`` against the GT (gauge-free)."""
    est = quaternion_multiply(quaternion_conjugate(q[i]), q[j])
    gt = quaternion_multiply(quaternion_conjugate(q_gt[i]), q_gt[j])
    d = (est * gt).sum(-1) / (est.norm(dim=-1) * gt.norm(dim=-1))
    return torch.sqrt((1 - d * d).clamp_min(1e-8)).mean()


def camera_errors(q: torch.Tensor, R_gt: np.ndarray) -> np.ndarray:
    """Per-camera errors (degrees) after the L1 alignment of the benchmarks."""
    from mdgd_pyg.geometry import quaternion_to_matrix
    from mdgd_pyg.metrics import rotation_errors_aligned

    return rotation_errors_aligned(np.asarray(quaternion_to_matrix(q.detach().double()).numpy()), R_gt, align="l1")


def _evaluate(net, val: list[RotSample]) -> tuple[float, float, float, float]:
    net.eval()
    means, meds, m0, d0 = [], [], [], []
    with torch.no_grad():
        for s in val:
            q, _ = net(*s.inputs.args())
            e = camera_errors(q, s.R_gt)
            e0 = camera_errors(s.inputs.q0, s.R_gt)
            means.append(np.nanmean(e)), meds.append(np.nanmedian(e))
            m0.append(np.nanmean(e0)), d0.append(np.nanmedian(e0))
    net.train()
    return float(np.mean(means)), float(np.mean(meds)), float(np.mean(m0)), float(np.mean(d0))


def train_rot_net(cfg: RotTrainConfig, out: Path, log=print):
    """Train and write ``out/rot.pt`` and ``out/rot_provenance.json``; returns the best model."""
    from mdgd_pyg.nn.checkpoint import save_checkpoint
    from mdgd_pyg.nn.rot_net import RotationSyncNet

    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    t_start = time.perf_counter()
    pool = make_pool(cfg.pool, cfg.seed, cfg, log)
    val = make_pool(cfg.val, cfg.seed + 100_000, cfg, None)
    log(f"pool ready in {time.perf_counter() - t_start:.0f} s")
    net = RotationSyncNet()
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed + 1)
    best = (math.inf, None)
    curve = []
    base = _evaluate(net, val)
    log(f"val init ({cfg.init}): mean {base[2]:.3f} median {base[3]:.3f} deg")
    deadline = t_start + 60 * cfg.minutes
    step, run_loss = 0, 0.0
    while step < cfg.max_steps and time.perf_counter() < deadline:
        s = pool[int(rng.integers(len(pool)))]
        q, weights = net(*s.inputs.args())
        i, j = s.inputs.edge_index
        N = s.q_gt.shape[0]
        ri = torch.from_numpy(rng.integers(N, size=i.numel()))
        rj = torch.from_numpy(rng.integers(N, size=i.numel()))
        T = len(weights)
        loss = torch.zeros(())
        for t, w in enumerate(weights):
            bce = torch.nn.functional.binary_cross_entropy(w.clamp(1e-6, 1 - 1e-6), s.label)
            loss = loss + cfg.gamma ** (T - 1 - t) * cfg.bce * bce
        loss = loss + rotation_loss(q, s.q_gt, i, j) + rotation_loss(q, s.q_gt, ri, rj)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
        opt.step()
        step += 1
        run_loss += float(loss.detach())
        if step % cfg.val_every == 0:
            mean, med, _, _ = _evaluate(net, val)
            curve.append({"step": step, "loss": run_loss / cfg.val_every, "val_mean": mean, "val_median": med,
                          "s": round(time.perf_counter() - t_start, 1)})
            log(f"step {step}: loss {run_loss / cfg.val_every:.4f} val mean {mean:.3f} median {med:.3f} deg "
                f"({time.perf_counter() - t_start:.0f} s)")
            run_loss = 0.0
            if med < best[0]:
                best = (med, {k: v.detach().clone() for k, v in net.state_dict().items()}, mean, step)
    if best[1] is not None:
        net.load_state_dict(best[1])
    net.eval()
    out.mkdir(parents=True, exist_ok=True)
    prov = {
        "format": "mdgd_pyg.provenance/1",
        "description": "RotationSyncNet (mdgd-rot) trained on synthetic 1DSfM-like view graphs "
                       "(mdgd_pyg.sim.view_graph); no real data",
        "command": "python -m mdgd_pyg.train.rot " + " ".join(sys.argv[1:]),
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": f"{platform.machine()}, torch threads {cfg.threads}",
        "config": asdict(cfg),
        "steps": step,
        "seconds": round(time.perf_counter() - t_start, 1),
        "validation": {"init_mean_deg": base[2], "init_median_deg": base[3],
                       "best_median_deg": best[0] if best[1] is not None else None,
                       "best_mean_deg": best[2] if best[1] is not None else None,
                       "best_step": best[3] if best[1] is not None else None},
        "curve": curve,
    }
    save_checkpoint(out / "rot.pt", net, meta={"provenance": "rot_provenance.json"})
    (out / "rot_provenance.json").write_text(json.dumps(prov, indent=1) + "\n")
    log(f"wrote {out / 'rot.pt'} ({step} steps)")
    return net


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="train mdgd-rot's RotationSyncNet on synthetic view graphs")
    ap.add_argument("--out", type=Path, required=True)
    for f, v in asdict(RotTrainConfig()).items():
        ap.add_argument("--" + f.replace("_", "-"), type=type(v), default=v)
    a = vars(ap.parse_args(argv))
    out = a.pop("out")
    train_rot_net(RotTrainConfig(**a), out, log=lambda m: print(m, flush=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
