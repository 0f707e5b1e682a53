"""Synthetic pose graphs for the network tests: random poses, k random in-neighbours per node, noisy measurements."""

from __future__ import annotations

import pytest
import torch

from mdgd_pyg.data.pose_graph import PoseGraph
from mdgd_pyg.geometry import make_se3, random_rotation, relative_pose, so3_exp


def random_pose_graph(n: int = 8, k: int = 3, rot_noise: float = 0.05, trans_noise: float = 0.05,
                      init_noise: float = 0.2, extent: float = 3.0, seed: int = 0) -> PoseGraph:
    """``n`` scans with ``k`` distinct random in-neighbours each (edge s -> t carries a noisy ``T_ts``)."""
    g = torch.Generator().manual_seed(seed)
    gt = make_se3(random_rotation(n, generator=g), (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5)
                  * extent)
    src, dst = [], []
    for t in range(n):
        others = torch.tensor([i for i in range(n) if i != t])
        pick = others[torch.randperm(n - 1, generator=g)[:k]]
        src += pick.tolist()
        dst += [t] * len(pick)
    s, t = torch.tensor(src), torch.tensor(dst)
    rel = relative_pose(gt[t], gt[s])
    E = s.numel()
    noise = make_se3(so3_exp(rot_noise * torch.randn(E, 3, generator=g, dtype=torch.float64)),
                     trans_noise * torch.randn(E, 3, generator=g, dtype=torch.float64))
    rel = rel @ noise
    # Initial poses: the ground truth, perturbed, expressed in the frame of node 0 (a spanning tree's root).
    init = gt @ make_se3(so3_exp(init_noise * torch.randn(n, 3, generator=g, dtype=torch.float64)),
                         init_noise * torch.randn(n, 3, generator=g, dtype=torch.float64))
    init = torch.linalg.inv(init[0]) @ init
    gt = torch.linalg.inv(gt[0]) @ gt
    edge_conf = torch.rand(E, 3, generator=g)
    node_conf = torch.stack((torch.rand(n, generator=g), torch.randint(0, 4, (n,), generator=g).float()), 1)
    return PoseGraph.from_measurements(n, torch.stack((s, t)), rel, edge_conf=edge_conf, init_pose=init,
                                       gt_pose=gt, node_conf=node_conf, scale=extent, root=torch.tensor([0]))


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """Every network test runs on one torch thread (the shared ``one_thread`` fixture)."""


@pytest.fixture
def pose_graph_factory():
    return random_pose_graph
