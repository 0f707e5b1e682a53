"""The learned synchroniser as sync method "mdgd": shapes, rotations, refinement, components, options."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch_geometric.data import Batch

from mdgd_pyg.data.pose_graph import PoseGraph
from mdgd_pyg.errors import GraphError
from mdgd_pyg.geometry import make_se3, random_rotation, relative_pose, se3_inverse, so3_exp
from mdgd_pyg.graph import attach_tree_init, spanning_tree_init
from mdgd_pyg.nn import MotionSyncNet
from mdgd_pyg.sync import METHODS, synchronize
from mdgd_pyg.sync.learned import component_graph, derive_scale, learned_synchronize

WEIGHTS = Path(__file__).resolve().parents[1] / "mdgd_pyg" / "weights" / "sync.pt"


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """Every test here runs on one torch thread (the shared ``one_thread`` fixture)."""


@pytest.fixture(scope="module")
def net() -> MotionSyncNet:
    torch.manual_seed(0)
    return MotionSyncNet(dim=32, conf_dim=32, num_rounds=2).eval()


def scene_graph(n: int = 8, k: int = 3, noise: float = 0.0, seed: int = 0, tree: bool = True) -> PoseGraph:
    """Random scan->world poses, ``k`` random in-neighbours per node, optionally noisy ``T_ts``, random
    ``edge_conf``; with ``tree`` the spanning-tree init is attached (as the pipeline does)."""
    g = torch.Generator().manual_seed(seed)
    gt = make_se3(random_rotation(n, generator=g), 3.0 * torch.rand(n, 3, generator=g, dtype=torch.float64))
    src, dst = [], []
    for t in range(n):  # a ring keeps the graph connected, the rest is random
        others = [i for i in range(n) if i not in (t, (t + 1) % n)]
        pick = [(t + 1) % n] + [others[i] for i in torch.randperm(len(others), generator=g)[: k - 1].tolist()]
        src += pick
        dst += [t] * len(pick)
    ei = torch.tensor([src, dst])
    rel = relative_pose(gt[ei[1]], gt[ei[0]])
    if noise:
        E = ei.shape[1]
        rel = rel @ make_se3(so3_exp(noise * torch.randn(E, 3, generator=g, dtype=torch.float64)),
                             noise * torch.randn(E, 3, generator=g, dtype=torch.float64))
    conf = torch.rand(ei.shape[1], 3, generator=g, dtype=torch.float64)
    pg = PoseGraph.from_measurements(n, ei, rel, edge_conf=conf, gt_pose=gt, dtype=torch.float64)
    return attach_tree_init(pg, spanning_tree_init(pg)) if tree else pg


def rel_of(P: torch.Tensor) -> torch.Tensor:
    """All ``P_i^{-1} P_j`` ``(N, N, 4, 4)``: gauge-free."""
    return se3_inverse(P)[:, None] @ P[None, :]


def check_rotations(P: torch.Tensor) -> None:
    R = P[:, :3, :3]
    assert P.dtype == torch.float64 and torch.isfinite(P).all()
    assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3, dtype=P.dtype).expand_as(R), atol=1e-10)
    assert torch.allclose(torch.det(R), torch.ones(P.shape[0], dtype=P.dtype), atol=1e-10)
    assert torch.equal(P[:, 3], torch.tensor([0, 0, 0, 1.0], dtype=P.dtype).expand(P.shape[0], 4))


def test_registered_and_runs_on_a_graph(net):
    pg = scene_graph(noise=0.05)
    assert "mdgd" in METHODS
    P = learned_synchronize(pg, net)
    assert P.shape == (8, 4, 4)
    check_rotations(P)
    root = int(pg.root)
    assert torch.allclose(P[root], torch.eye(4, dtype=P.dtype), atol=1e-12)  # gauge of synchronize()
    assert torch.allclose(synchronize(pg, "mdgd", model=net), P)


def test_matches_the_network_output_up_to_gauge(net):
    pg = scene_graph(noise=0.05, seed=1)
    pg.scale = torch.tensor([2.0], dtype=torch.float64)  # the adapter derives one when absent; the net uses 1
    P = learned_synchronize(pg, net)
    with torch.no_grad():
        out = net(pg)
    assert torch.allclose(rel_of(P), rel_of(out.pose.double()), atol=1e-4)


def test_refined_translations_solve_the_weighted_least_squares(net):
    """With the network's rotations, relative translations and weights held fixed, the returned translations are
    the stationary point of sum_e w_e |t_s - t_t - R_t t_ts|^2 (the refinement); without it they are not."""
    pg = scene_graph(n=9, noise=0.05, seed=2)
    pg.scale = torch.tensor([2.0], dtype=torch.float64)
    with torch.no_grad():
        out = net(pg)
    s, t = pg.edge_index
    w = out.edge_weight.double()

    def grad_norm(P):
        R, tr = P[:, :3, :3], P[:, :3, 3]
        # Same gauge as the network output: map P into the network's frame via the root.
        r = tr[s] - tr[t] - (R[t] @ out.rel_trans.double()[..., None]).squeeze(-1)
        g = torch.zeros_like(tr).index_add_(0, s, w[:, None] * r).index_add_(0, t, -w[:, None] * r)
        return float(g.norm() / (w[:, None] * r).norm())

    anchor = out.pose.double()[int(pg.root)]
    P = anchor @ learned_synchronize(pg, net)
    P_coarse = anchor @ learned_synchronize(pg, net, refine=False)
    assert grad_norm(P) < 1e-3
    assert grad_norm(P_coarse) > 1e-2
    assert torch.allclose(P[:, :3, :3], P_coarse[:, :3, :3])  # refinement changes translations only
    assert net.refine  # the override is undone


def test_batch_equals_separate_graphs(net):
    graphs = [scene_graph(n=6, seed=3), scene_graph(n=8, noise=0.05, seed=4)]
    P = learned_synchronize(Batch.from_data_list(graphs), net)
    check_rotations(P)
    off = 0
    for g in graphs:
        Q = learned_synchronize(g, net)
        assert torch.allclose(rel_of(P[off:off + g.num_nodes]), rel_of(Q), atol=1e-5)
        off += g.num_nodes


def test_disconnected_graph_and_isolated_node(net):
    a, b = scene_graph(n=5, seed=5, tree=False), scene_graph(n=6, seed=6, tree=False)
    ei = torch.cat((a.edge_index, b.edge_index + 5), 1)
    pg = PoseGraph.from_measurements(12, ei, torch.cat((a.rel_pose, b.rel_pose)),
                                     edge_conf=torch.cat((a.edge_conf, b.edge_conf)), dtype=torch.float64)
    pg = attach_tree_init(pg, spanning_tree_init(pg))  # node 11 has no edge
    P = learned_synchronize(pg, net)
    check_rotations(P)
    assert torch.equal(P[11], torch.eye(4, dtype=P.dtype))
    for g, sl in ((a, slice(0, 5)), (b, slice(5, 11))):
        assert torch.allclose(rel_of(P[sl]), rel_of(learned_synchronize(g, net)), atol=1e-5)


def test_graph_without_tree_or_scale(net):
    pg = scene_graph(noise=0.02, seed=7, tree=False)
    assert getattr(pg, "init_pose", None) is None and getattr(pg, "scale", None) is None
    P = learned_synchronize(pg, net)
    check_rotations(P)
    probs = __import__("mdgd_pyg.sync", fromlist=["build_problems"]).build_problems(pg)[0]
    cg = component_graph(probs[0])
    assert cg.init_pose.shape == (8, 4, 4) and cg.node_conf.shape == (8, 2)
    assert float(cg.scale) == pytest.approx(derive_scale(pg.rel_pose))
    # the tree the adapter builds is the one the pipeline attaches: same result as with it attached
    tree = attach_tree_init(pg.clone(), spanning_tree_init(pg))
    assert torch.allclose(rel_of(P), rel_of(learned_synchronize(tree, net)), atol=1e-5)


def test_derive_scale():
    T = make_se3(torch.eye(3, dtype=torch.float64).expand(3, 3, 3),
                 torch.tensor([[1.0, 0, 0], [0, 2.0, 0], [0, 0, 4.0]], dtype=torch.float64))
    assert derive_scale(T) == pytest.approx(2.0)
    assert derive_scale(T, voxel_size=0.5) == pytest.approx(5.0)
    assert derive_scale(torch.eye(4, dtype=torch.float64)[None]) == 1.0


def test_drop_conf_and_threads(net):
    pg = scene_graph(noise=0.05, seed=8)
    torch.set_num_threads(2)
    P = learned_synchronize(pg, net)
    assert torch.get_num_threads() == 2
    Q = learned_synchronize(pg, net, drop_conf=("icr", "ipr"))
    assert not torch.allclose(P, Q)  # the network reads the confidences
    with pytest.raises(ValueError, match="unknown edge_conf column"):
        learned_synchronize(pg, net, drop_conf=("nope",))


def test_errors(net):
    pg = scene_graph(seed=9)
    del pg.edge_conf
    with pytest.raises(GraphError, match="edge_conf"):
        learned_synchronize(pg, net)


@pytest.mark.skipif(not WEIGHTS.exists(), reason="no shipped weights (mdgd_pyg/weights/sync.pt); train them first")
def shipped_errors(P: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    E = se3_inverse(rel_of(gt)) @ rel_of(P)
    return torch.rad2deg(torch.arccos(((E[..., 0, 0] + E[..., 1, 1] + E[..., 2, 2] - 1) / 2).clamp(-1, 1)))


def test_shipped_weights_noise_free_graph():
    """On a clean, confident graph the shipped network's weighted refinements make it exact (the rotation head
    alone is about a degree off)."""
    pg = scene_graph(n=10, k=4, seed=10)
    pg.edge_conf[:] = torch.tensor([0.6, 0.8, 0.3], dtype=torch.float64)
    pg.scale = torch.tensor([derive_scale(pg.rel_pose)], dtype=torch.float64)
    P = learned_synchronize(pg)
    check_rotations(P)
    assert shipped_errors(P, pg.gt_pose).max() < 0.01
    assert shipped_errors(learned_synchronize(pg, rot_refine_iters=0), pg.gt_pose).median() > 0.1


def test_shipped_weights_ignore_a_flagged_outlier_edge():
    """One edge 86 deg / 1 m off, with the low ICR and high IPR the front end gives such pairs: the shipped
    network's weights leave it out and the others stay exact."""
    pg = scene_graph(n=10, k=4, seed=10, tree=False)
    pg.edge_conf[:] = torch.tensor([0.6, 0.8, 0.3], dtype=torch.float64)
    bad = make_se3(so3_exp(torch.tensor([0.0, 1.5, 0.0], dtype=torch.float64)), torch.tensor([1.0, 0, 0]).double())
    pg.rel_pose[3] = bad @ pg.rel_pose[3]
    pg.edge_conf[3] = torch.tensor([0.2, 0.02, 0.8], dtype=torch.float64)
    pg.scale = torch.tensor([derive_scale(pg.rel_pose)], dtype=torch.float64)
    pg = attach_tree_init(pg, spanning_tree_init(pg))
    assert shipped_errors(learned_synchronize(pg), pg.gt_pose).max() < 0.01


def test_polish_recovers_a_noise_free_graph_from_perturbed_poses():
    """The optional classical polish (IRLS from the network's poses and weights) is exact on clean measurements."""
    from mdgd_pyg.sync import build_problems
    from mdgd_pyg.sync.learned import _polish

    pg = scene_graph(n=9, k=3, seed=11)
    prob = build_problems(pg)[0][0]
    g = torch.Generator().manual_seed(0)
    gt = pg.gt_pose[torch.from_numpy(prob.node_ids)]
    start = gt @ make_se3(so3_exp(0.15 * torch.randn(9, 3, generator=g, dtype=torch.float64)),
                          0.3 * torch.randn(9, 3, generator=g, dtype=torch.float64))
    w = torch.rand(prob.num_edges, generator=g, dtype=torch.float64).numpy() + 0.1
    P = torch.from_numpy(_polish(prob, start.numpy(), w, iters=30))
    assert torch.allclose(rel_of(P), rel_of(gt), atol=1e-6)


def test_polish_option_runs(net):
    pg = scene_graph(noise=0.02, seed=12)
    P = learned_synchronize(pg, net, polish=5)
    check_rotations(P)
    assert not torch.allclose(P, learned_synchronize(pg, net))


def test_weight_floor_override_is_applied_for_one_call(net):
    """learned_synchronize(weight_floor=f) runs the network with that floor and restores the model's own."""
    pg = scene_graph(n=9, noise=0.05, seed=4)
    assert net.weight_floor == 0.0
    P0 = learned_synchronize(pg, net)
    P1 = learned_synchronize(pg, net, weight_floor=0.5)
    assert net.weight_floor == 0.0
    assert not torch.allclose(P0, P1, atol=1e-6)
    net.weight_floor = 0.5
    try:
        assert torch.allclose(learned_synchronize(pg, net), P1)
    finally:
        net.weight_floor = 0.0


def test_preloading_builds_the_shipped_network_once(monkeypatch):
    """``preload_default_sync_model`` loads the network on a background thread; a caller that asks meanwhile waits
    for that load instead of building a second one, and a preload whose load fails leaves the error to the caller."""
    import threading

    import mdgd_pyg.sync.learned as L
    import mdgd_pyg.weights as W
    from mdgd_pyg.errors import FormatError

    calls, started, release = [], threading.Event(), threading.Event()

    def slow_load():
        calls.append(threading.current_thread().name)
        started.set()
        release.wait(5)
        return torch.nn.Identity()

    monkeypatch.setattr(L, "_DEFAULT_MODEL", {})
    monkeypatch.setattr(W, "load_sync_net", slow_load)
    L.preload_default_sync_model()
    assert started.wait(5)
    got = []
    asker = threading.Thread(target=lambda: got.append(L.default_sync_model()))
    asker.start()
    release.set()
    asker.join(5)
    assert calls == ["mdgd-preload-sync"] and isinstance(got[0], torch.nn.Identity)
    assert L.default_sync_model() is got[0]
    L.preload_default_sync_model()  # loaded: nothing to do
    assert len(calls) == 1

    def broken():
        raise FormatError("no weights")

    monkeypatch.setattr(L, "_DEFAULT_MODEL", {})
    monkeypatch.setattr(W, "load_sync_net", broken)
    L.preload_default_sync_model()
    with pytest.raises(FormatError, match="no weights"):
        L.default_sync_model()
