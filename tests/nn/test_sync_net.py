import pytest
import torch
from torch_geometric.data import Batch

from mdgd_pyg.data.pose_graph import PoseGraph
from mdgd_pyg.errors import GraphError
from mdgd_pyg.geometry import make_se3, random_rotation
from mdgd_pyg.nn import MotionSyncNet
from mdgd_pyg.nn.losses import motion_loss


def small_net(**kw):
    torch.manual_seed(0)
    args = dict(dim=16, conf_dim=16, heads=4, num_rounds=2, abs_num=2, rel_num=1)
    args.update(kw)
    return MotionSyncNet(**args)


# The paper's network, and with the weighted rotation refinement on the measured relative poses (the recipe's).
VARIANTS = [{}, {"rot_refine_iters": 2, "refine_inputs": "measured"},
            {"rot_refine_iters": 2, "refine_inputs": "measured", "residual_feedback": True}]


def test_default_size_matches_reference():
    # MAIT has ~1.045 M parameters; the aggregate confidence projection adds 2 x (128 x 64 + 64).
    assert sum(p.numel() for p in MotionSyncNet(conf_update="self").parameters()) == 1_045_111
    assert sum(p.numel() for p in MotionSyncNet().parameters()) == 1_045_111 + 2 * (128 * 64 + 64)


def test_shapes_train_and_eval(pose_graph_factory):
    g = pose_graph_factory(9, 3)
    net = small_net().train()
    out = net(g)
    assert len(out.rounds) == 2
    assert out.rot.shape == (9, 3, 3) and out.trans.shape == (9, 3) and out.trans_coarse.shape == (9, 3)
    assert out.rel_rot.shape == (27, 3, 3) and out.rel_trans.shape == (27, 3) and out.edge_weight.shape == (27,)
    assert out.pose.shape == (9, 4, 4)
    eye = torch.eye(3).expand(9, 3, 3)
    torch.testing.assert_close(out.rot.transpose(-1, -2) @ out.rot, eye, atol=1e-5, rtol=0)
    assert ((out.edge_weight > 0) & (out.edge_weight < 1)).all()
    net.eval()
    with torch.no_grad():
        out = net(g)
    assert len(out.rounds) == 1 and out.rounds[0].rot is out.rot


def relabel(g: PoseGraph, perm: torch.Tensor) -> PoseGraph:
    """New node a is old node perm[a]."""
    inv = torch.argsort(perm)
    eperm = torch.randperm(g.num_edges, generator=torch.Generator().manual_seed(3))
    return PoseGraph.from_measurements(
        g.num_nodes, inv[g.edge_index][:, eperm], g.rel_pose[eperm], edge_conf=g.edge_conf[eperm],
        init_pose=g.init_pose[perm], gt_pose=g.gt_pose[perm], node_conf=g.node_conf[perm], scale=float(g.scale),
        root=inv[g.root]), eperm


@pytest.mark.parametrize("kw", VARIANTS)
def test_relabelling_nodes_permutes_output(pose_graph_factory, kw):
    g = pose_graph_factory(8, 3, seed=1)
    net = small_net(**kw).eval()
    perm = torch.randperm(8, generator=torch.Generator().manual_seed(2))
    gp, eperm = relabel(g, perm)
    with torch.no_grad():
        a, b = net(g), net(gp)
    torch.testing.assert_close(b.rot, a.rot[perm], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(b.trans, a.trans[perm], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(b.edge_weight, a.edge_weight[eperm], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(b.rel_trans, a.rel_trans[eperm], atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("kw", VARIANTS)
def test_batch_equals_graphs_one_by_one(pose_graph_factory, kw):
    graphs = [pose_graph_factory(n, 3, seed=n, extent=e) for n, e in ((6, 1.0), (10, 3.0), (7, 8.0))]
    net = small_net(**kw).eval()
    with torch.no_grad():
        out = net(Batch.from_data_list(graphs))
        singles = [net(g) for g in graphs]
    for field in ("rot", "trans", "trans_coarse", "rel_rot", "rel_trans", "edge_weight"):
        torch.testing.assert_close(getattr(out, field), torch.cat([getattr(s, field) for s in singles]),
                                   atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("kw", VARIANTS)
def test_global_gauge_change_moves_the_output(pose_graph_factory, kw):
    g = pose_graph_factory(8, 3, seed=4)
    G = make_se3(random_rotation(1, dtype=torch.float32)[0], torch.tensor([1.0, -2.0, 0.5]))
    g2 = g.clone()
    g2.init_pose = G @ g.init_pose
    net = small_net(**kw).eval()
    with torch.no_grad():
        a, b = net(g), net(g2)
    torch.testing.assert_close(b.pose, G @ a.pose, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(b.rel_rot, a.rel_rot)


@pytest.mark.parametrize("kw", VARIANTS)
def test_translations_are_scale_normalised(pose_graph_factory, kw):
    g = pose_graph_factory(8, 3, seed=5)
    g2 = g.clone()
    g2.rel_pose = g.rel_pose.clone()
    g2.rel_pose[:, :3, 3] *= 10
    g2.init_pose = g.init_pose.clone()
    g2.init_pose[:, :3, 3] *= 10
    g2.scale = g.scale * 10
    net = small_net(**kw).eval()
    with torch.no_grad():
        a, b = net(g), net(g2)
    torch.testing.assert_close(b.rot, a.rot, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(b.trans, 10 * a.trans, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(b.rel_trans, 10 * a.rel_trans, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("conf_update,kw", [("aggregate", {}), ("self", {}), ("aggregate", VARIANTS[1]),
                                            ("aggregate", VARIANTS[2]),
                                            ("aggregate", {**VARIANTS[2], "trans_weight": True})])
def test_gradients_reach_every_parameter(pose_graph_factory, conf_update, kw):
    g = pose_graph_factory(7, 3, seed=6)
    net = small_net(conf_update=conf_update, **kw).train()
    motion_loss(net(g), g).total.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_missing_inputs_raise(pose_graph_factory):
    g = pose_graph_factory(6, 2)
    del g.node_conf
    with pytest.raises(GraphError, match="node_conf"):
        small_net()(g)
    g = pose_graph_factory(6, 2)
    g.edge_conf = g.edge_conf[:, :2]
    with pytest.raises(GraphError, match="columns"):
        small_net()(g)


@pytest.mark.slow
def test_overfits_one_graph(pose_graph_factory):
    g = pose_graph_factory(6, 2)
    net = small_net(dim=32, conf_dim=32, num_rounds=2, abs_num=1, dropout=0.0).train()
    steps = 150
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    losses = []
    for _ in range(steps):
        loss = motion_loss(net(g), g).total
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    assert min(losses[-10:]) < losses[0] / 10, (losses[0], losses[-10:])


def test_runs_on_the_spanning_tree_initialiser(pose_graph_factory):
    st = pytest.importorskip("mdgd_pyg.graph.spanning_tree")
    g = pose_graph_factory(10, 3, seed=7)
    del g.init_pose, g.node_conf, g.root
    st.attach_tree_init(g, st.spanning_tree_init(g))
    root = int(g.root)
    torch.testing.assert_close(g.init_pose[root], torch.eye(4))
    net = small_net().eval()
    with torch.no_grad():
        out = net(g)
        out_none = small_net(gauge="none").eval()(g)  # root pose is I: the gauge fix is a no-op
    assert torch.isfinite(out.pose).all()
    torch.testing.assert_close(out.pose, out_none.pose, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("inputs", ["measured", "predicted"])
def test_rotation_refinement_is_wired_to_its_inputs(pose_graph_factory, inputs):
    """The returned rotations are refine_rotations of the head's output with the network's edge weights, on the
    measured or the predicted relative rotations; the paper's network returns the head's rotations."""
    from mdgd_pyg.nn import refine_rotations, refine_translations

    g = pose_graph_factory(8, 3, seed=9)  # init_pose[0] = I: the root gauge is the identity
    with torch.no_grad():
        out = small_net(rot_refine_iters=3, refine_inputs=inputs).eval()(g)
        plain = small_net().eval()(g)
    rel = g.rel_pose.float()
    R_in = rel[:, :3, :3] if inputs == "measured" else out.rel_rot
    want = refine_rotations(out.rot_coarse, g.edge_index, R_in, out.edge_weight, iters=3)
    torch.testing.assert_close(out.rot, want, atol=1e-5, rtol=0)
    assert (out.rot - out.rot_coarse).abs().max() > 1e-3
    t_in = rel[:, :3, 3] if inputs == "measured" else out.rel_trans
    torch.testing.assert_close(out.trans, refine_translations(out.rot, out.trans_coarse, g.edge_index, t_in,
                                                              out.edge_weight), atol=1e-4, rtol=1e-4)
    assert plain.rot_coarse is None
    with pytest.raises(ValueError, match="refine_inputs"):
        MotionSyncNet(refine_inputs="gt")


def test_residual_feedback_changes_the_later_rounds_only(pose_graph_factory):
    """Same weights: the first round is identical with and without the feedback, the last one is not."""
    g = pose_graph_factory(8, 3, seed=10)
    fb = small_net(rot_refine_iters=2, refine_inputs="measured", residual_feedback=True).eval()
    plain = small_net(rot_refine_iters=2, refine_inputs="measured").eval()
    plain.load_state_dict({k: v for k, v in fb.state_dict().items() if not k.startswith("residual_proj")})
    with torch.no_grad():
        a, b = fb(g, all_rounds=True), plain(g, all_rounds=True)
    torch.testing.assert_close(a.rounds[0].rot, b.rounds[0].rot)
    assert (a.rot - b.rot).abs().max() > 1e-4
    with pytest.raises(RuntimeError, match="residual_proj"):
        plain.load_state_dict(fb.state_dict())


def test_translation_weight_head_feeds_only_the_translation_refinement(pose_graph_factory):
    """With trans_weight the translation refinement uses its own weights; without it, the rotation weights."""
    from mdgd_pyg.nn import refine_translations

    g = pose_graph_factory(8, 3, seed=11)
    t_meas = g.rel_pose.float()[:, :3, 3]
    for trans_weight in (False, True):
        with torch.no_grad():
            out = small_net(rot_refine_iters=2, refine_inputs="measured", trans_weight=trans_weight).eval()(g)
        same = refine_translations(out.rot, out.trans_coarse, g.edge_index, t_meas, out.edge_weight)
        gap = float((out.trans - same).abs().max())
        assert (gap > 1e-4) if trans_weight else (gap < 1e-4)


def test_weight_floor_bounds_the_edge_weights(pose_graph_factory):
    """floor + (1 - floor) * sigmoid: no weight below the floor; 0 is the paper's sigmoid."""
    g = pose_graph_factory(8, 3, seed=12)
    net = small_net(rot_refine_iters=2, refine_inputs="measured").eval()
    with torch.no_grad():
        w0 = net(g).edge_weight
        net.weight_floor = 0.1
        w1 = net(g).edge_weight
    assert float(w1.min()) >= 0.1
    torch.testing.assert_close(w1, 0.1 + 0.9 * w0)  # without residual feedback the confidences do not change
    with pytest.raises(ValueError, match="weight_floor"):
        small_net(weight_floor=1.0)
