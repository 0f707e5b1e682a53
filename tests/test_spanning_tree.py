"""Maximum-spanning-tree initialiser: exact poses, tie-break, zero weights, centroid, forests, candidates."""

from pathlib import Path

import pytest
import torch

from mdgd_pyg.data.pose_graph import NODE_CONF_NAMES, PoseGraph
from mdgd_pyg.errors import GraphError
from mdgd_pyg.geometry import make_se3, random_rotation, relative_pose
from mdgd_pyg.graph import attach_tree_init, spanning_tree_init


def _poses(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return make_se3(random_rotation(n, g), torch.randn(n, 3, generator=g, dtype=torch.float64) * 2)


def _graph(edges, poses, conf=None):
    """Directed edges (s, t) with exact T_ts = P_t^{-1} P_s."""
    ei = torch.tensor(edges, dtype=torch.long).t().reshape(2, -1)
    rel = relative_pose(poses[ei[1]], poses[ei[0]])
    return PoseGraph.from_measurements(len(poses), ei, rel, edge_conf=conf, dtype=torch.float64)


def _gauge_free_error(est, gt):
    """Max |T_ij(est) - T_ij(gt)| over all pairs."""
    n = len(gt)
    i, j = torch.triu_indices(n, n, 1)
    return (relative_pose(est[i], est[j]) - relative_pose(gt[i], gt[j])).abs().max().item()


def test_exact_poses_noise_free_both_directions():
    gt = _poses(7)
    edges = [(0, 1), (2, 1), (2, 3), (4, 3), (5, 4), (5, 6), (0, 6), (3, 0), (6, 2)]
    edges += [(t, s) for s, t in edges[:3]]  # some reverse directions too
    g = _graph(edges, gt, conf=torch.rand(len(edges), 3, generator=torch.Generator().manual_seed(1)).double())
    init = spanning_tree_init(g)
    assert init.n_components == 1
    assert _gauge_free_error(init.poses, gt) < 1e-9
    r = init.roots[0]
    assert torch.allclose(init.poses[r], torch.eye(4, dtype=torch.float64))
    assert init.hops[r] == 0 and init.parent[r] == r and init.cum_weight[r] == 1
    # every non-root node sits one hop below its parent
    for v in range(7):
        if v != r:
            assert init.hops[v] == init.hops[init.parent[v]] + 1


def test_cum_weight_is_product_along_root_path():
    gt = _poses(4)
    edges = [(0, 1), (1, 2), (2, 3)]
    w = torch.tensor([0.5, 0.25, 0.8], dtype=torch.float64)
    init = spanning_tree_init(_graph(edges, gt), weight=w)
    assert init.roots == [1]  # path 0-1-2-3: centroid is 1 (tie with 2 -> smaller index)
    expected = torch.tensor([0.5, 1.0, 0.25, 0.25 * 0.8], dtype=torch.float64)
    assert torch.allclose(init.cum_weight, expected)
    assert init.hops.tolist() == [1, 0, 1, 2]


def test_centroid_of_path_graph_is_middle():
    gt = _poses(9)
    init = spanning_tree_init(_graph([(i, i + 1) for i in range(8)], gt))
    assert init.roots == [4]
    assert init.hops.max() == 4


def test_maximum_not_minimum_tree():
    gt = _poses(3)
    edges = [(0, 1), (1, 2), (0, 2)]
    init = spanning_tree_init(_graph(edges, gt), weight=torch.tensor([0.9, 0.1, 0.8]))
    assert init.tree_edges.t().tolist() == [[0, 1], [0, 2]]


def test_tie_break_is_deterministic_by_index():
    gt = _poses(4)
    edges = [(2, 3), (0, 3), (1, 2), (0, 1), (0, 2), (1, 3)]  # complete K4, listed out of order
    g = _graph(edges, gt)
    init = spanning_tree_init(g, weight=torch.ones(6))
    # sorted by (min, max): (0,1), (0,2), (0,3) is the star at 0
    assert init.tree_edges.t().tolist() == [[0, 1], [0, 2], [0, 3]]
    perm = torch.tensor([5, 3, 1, 0, 4, 2])
    g2 = _graph([edges[i] for i in perm], gt)
    assert spanning_tree_init(g2, weight=torch.ones(6)).tree_edges.tolist() == init.tree_edges.tolist()


def test_zero_weight_edges_are_used():
    gt = _poses(4)
    edges = [(0, 1), (1, 2), (2, 3)]
    init = spanning_tree_init(_graph(edges, gt), weight=torch.tensor([0.0, 1.0, 0.0]))
    assert init.n_components == 1 and init.tree_edges.shape[1] == 3
    assert _gauge_free_error(init.poses, gt) < 1e-9


def test_default_priority_is_overlap_times_icr():
    gt = _poses(3)
    edges = [(0, 1), (1, 2), (0, 2)]
    conf = torch.tensor([[0.9, 0.1, 0.0], [0.5, 0.5, 0.0], [0.4, 0.9, 0.0]], dtype=torch.float64)
    init = spanning_tree_init(_graph(edges, gt, conf))  # s = 0.09, 0.25, 0.36
    assert init.tree_edges.t().tolist() == [[0, 2], [1, 2]]


def test_disconnected_graph_gives_one_tree_per_component():
    gt = _poses(7)
    edges = [(0, 1), (1, 2), (3, 4), (4, 5), (5, 6)]
    init = spanning_tree_init(_graph(edges, gt))
    assert init.n_components == 2
    assert init.component.tolist() == [0, 0, 0, 1, 1, 1, 1]
    assert init.roots == [1, 4]
    for r in init.roots:
        assert torch.allclose(init.poses[r], torch.eye(4, dtype=torch.float64))
    sub = torch.tensor([3, 4, 5, 6])
    assert _gauge_free_error(init.poses[sub], gt[sub]) < 1e-9
    g = attach_tree_init(_graph(edges, gt), init)
    assert g.root.tolist() == [4]  # largest component
    assert (g.tree_parent == torch.arange(7)).sum() == 2


def test_isolated_node_is_its_own_component():
    gt = _poses(3)
    init = spanning_tree_init(_graph([(0, 1)], gt))
    assert init.n_components == 2 and init.roots == [0, 2]


def test_candidates_option_uses_the_larger_pair_set():
    gt = _poses(4)
    graph = _graph([(0, 1), (1, 2), (2, 3)], gt)
    cand_edges = [(0, 1), (1, 2), (2, 3), (0, 3), (0, 2)]
    cand = _graph(cand_edges, gt)
    w = torch.tensor([0.1, 0.1, 0.1, 0.9, 0.8])
    init = spanning_tree_init(graph, weight=w, candidates=cand)
    assert init.tree_edges.t().tolist() == [[0, 1], [0, 2], [0, 3]]  # (0,3), (0,2) are not pose-graph edges
    assert _gauge_free_error(init.poses, gt) < 1e-9
    with pytest.raises(GraphError):
        spanning_tree_init(graph, weight=torch.ones(3), candidates=cand)  # weight must match candidates


def test_attach_writes_node_attributes():
    gt = _poses(5)
    g = _graph([(0, 1), (1, 2), (2, 3), (3, 4)], gt)
    init = spanning_tree_init(g, weight=torch.full((4,), 0.5))
    attach_tree_init(g, init)
    assert g.init_pose.shape == (5, 4, 4)
    assert g.node_conf.shape == (5, len(NODE_CONF_NAMES))
    assert g.node_conf[:, NODE_CONF_NAMES.index("hops")].tolist() == [2, 1, 0, 1, 2]
    assert torch.allclose(g.node_conf[:, NODE_CONF_NAMES.index("cum_weight")],
                          torch.tensor([0.25, 0.5, 1, 0.5, 0.25], dtype=torch.float64))
    assert g.root.tolist() == [2] and g.tree_parent.tolist() == [1, 2, 2, 2, 3]


def test_nan_priority_is_refused():
    gt = _poses(2)
    with pytest.raises(GraphError):
        spanning_tree_init(_graph([(0, 1)], gt), weight=torch.tensor([float("nan")]))


DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "3dmatch_benchmark_gt"


@pytest.mark.skipif(not DATA.is_dir(), reason=f"real data not found at {DATA}")
def test_real_scene_noise_free_tree_gives_full_recall():
    """Real 3DMatch scene, exact measurements on a top-k graph: the tree alone must give RR = 1."""
    import numpy as np

    from mdgd_pyg.datasets.threedmatch import load_benchmark_scene
    from mdgd_pyg.graph import build_pose_graph, full_pairs
    from mdgd_pyg.metrics import registration_recall
    from mdgd_pyg.sim import MeasurementParams, simulate_measurements

    sc = load_benchmark_scene(DATA, "sun3d-hotel_umd-maryland_hotel3")  # the smallest scene (37 scans)
    n = sc.num_fragments
    gt = torch.from_numpy(sc.gt_poses)
    pairs = full_pairs(n)
    sim = simulate_measurements(gt, pairs, sc.gt_overlap, np.random.default_rng(0), MeasurementParams.noise_free())
    g = build_pose_graph(n, pairs, sim.rel_pose, sim.edge_conf, mode="sparse",
                         score=torch.from_numpy(sc.gt_overlap), k=10)
    init = spanning_tree_init(g)
    assert init.n_components == 1
    for bench in ("3DMatch", "3DLoMatch"):
        rr = registration_recall(init.poses, sc.logs[bench], sc.infos[bench])
        assert rr.recall == 1.0 and rr.n_pairs > 0
