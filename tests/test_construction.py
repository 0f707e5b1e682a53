"""Full / Pruned / Sparse pose-graph construction rules."""

import numpy as np
import pytest
import torch

from mdgd_pyg.errors import GraphError
from mdgd_pyg.geometry import make_se3, random_rotation, relative_pose
from mdgd_pyg.graph import build_pose_graph, full_pairs, pruned_mask, topk_edges, unique_pairs
from mdgd_pyg.graph.construction import median_nn_distance


def _poses(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return make_se3(random_rotation(n, g), torch.randn(n, 3, generator=g, dtype=torch.float64))


def test_full_pairs():
    p = full_pairs(5)
    assert p.shape == (2, 10)
    assert (p[0] < p[1]).all()
    assert len({tuple(x) for x in p.t().tolist()}) == 10


@pytest.mark.parametrize("n,k,k_eff", [(4, 10, 2), (15, 10, 7), (30, 10, 10), (5, 10, 2), (1, 10, 0)])
def test_topk_k_eff_rule(n, k, k_eff):
    score = torch.rand(n, n, generator=torch.Generator().manual_seed(n))
    ei = topk_edges(score, k)
    assert ei.shape == (2, n * k_eff)
    assert (ei[0] != ei[1]).all()


def test_topk_orientation_and_selection():
    score = torch.tensor([[9.0, 0.1, 0.9, 0.5],
                          [0.1, 9.0, 0.2, 0.3],
                          [0.9, 0.2, 9.0, 0.4],
                          [0.5, 0.3, 0.4, 9.0]])  # large diagonal must be ignored
    ei = topk_edges(score, 2)  # k_eff = 2
    chosen = {u: sorted(ei[0, ei[1] == u].tolist()) for u in range(4)}
    assert chosen == {0: [2, 3], 1: [2, 3], 2: [0, 3], 3: [0, 2]}


def test_topk_ties_go_to_smaller_index():
    ei = topk_edges(torch.ones(6, 6), 2)
    assert ei[0, ei[1] == 0].tolist() == [1, 2]
    assert ei[0, ei[1] == 3].tolist() == [0, 1]


def test_unique_pairs():
    ei = torch.tensor([[1, 0, 2, 3, 2, 4], [0, 1, 0, 2, 3, 4]])
    assert unique_pairs(ei).t().tolist() == [[0, 1], [0, 2], [2, 3]]
    assert unique_pairs(torch.zeros(2, 0, dtype=torch.long)).shape == (2, 0)


def test_pruned_mask_threshold_and_unit():
    sigma = torch.tensor([0.01, 0.049, 0.05, 0.2, float("inf"), float("nan")])
    assert pruned_mask(sigma).tolist() == [True, True, False, False, False, False]
    assert pruned_mask(sigma * 10, unit=10.0).tolist() == [True, True, False, False, False, False]


def test_median_nn_distance():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, (500, 3))
    T = _poses(1)[0]
    moved_back = (pts - T[:3, 3].numpy()) @ T[:3, :3].numpy()  # T^{-1} applied: T maps it back onto pts
    assert median_nn_distance(torch.from_numpy(moved_back), torch.from_numpy(pts), T) < 1e-9
    far = torch.from_numpy(pts + 10.0)
    assert median_nn_distance(far, torch.from_numpy(pts), torch.eye(4, dtype=torch.float64)) == float("inf")


def _registered(n):
    gt = _poses(n)
    pairs = full_pairs(n)
    rel = relative_pose(gt[pairs[0]], gt[pairs[1]])  # T_ij maps j into i
    return gt, pairs, rel


def test_full_graph_both_directions_consistent():
    gt, pairs, rel = _registered(5)
    conf = torch.rand(pairs.shape[1], 3, dtype=torch.float64)
    g = build_pose_graph(5, pairs, rel, conf, mode="full", gt_pose=gt)
    assert g.num_edges == 20
    assert torch.allclose(g.rel_pose, g.gt_rel_pose(), atol=1e-12)
    assert torch.equal(g.edge_conf[:10], conf) and torch.equal(g.edge_conf[10:], conf)


def test_pruned_graph_keeps_small_sigma_pairs():
    gt, pairs, rel = _registered(4)
    sigma = torch.tensor([0.01, 0.3, 0.02, 0.06, 0.04, 0.5])
    g = build_pose_graph(4, pairs, rel, mode="pruned", sigma=sigma, gt_pose=gt)
    kept = {tuple(sorted(x)) for x in g.edge_index.t().tolist()}
    assert kept == {tuple(pairs[:, i].tolist()) for i in (0, 2, 4)}
    assert g.num_edges == 6
    assert torch.allclose(g.rel_pose, g.gt_rel_pose(), atol=1e-12)


def test_sparse_graph_uses_topk_and_inverts_where_needed():
    n = 8
    gt, pairs, rel = _registered(n)
    score = torch.rand(n, n, generator=torch.Generator().manual_seed(3))
    w = torch.arange(pairs.shape[1], dtype=torch.float64)
    g = build_pose_graph(n, pairs, rel, mode="sparse", score=score, k=3, gt_pose=gt,
                         pair_attrs={"edge_weight": w})
    assert torch.equal(g.edge_index, topk_edges(score, 3))
    assert torch.allclose(g.rel_pose, g.gt_rel_pose(), atol=1e-12)
    lut = {tuple(p): i for i, p in enumerate(pairs.t().tolist())}
    for e, (s, t) in enumerate(g.edge_index.t().tolist()):
        assert g.edge_weight[e] == lut[(min(s, t), max(s, t))]


def test_sparse_needs_registered_pairs():
    gt, pairs, rel = _registered(6)
    with pytest.raises(GraphError, match="not a registered pair"):
        build_pose_graph(6, pairs[:, :3], rel[:3], mode="sparse", score=torch.rand(6, 6), k=2)
    with pytest.raises(GraphError):
        build_pose_graph(6, pairs, rel, mode="sparse")
    with pytest.raises(GraphError):
        build_pose_graph(6, pairs, rel, mode="bogus")
