import torch
from torch_geometric.data import Batch

from mdgd_pyg.nn import SyncOutput, SyncRound
from mdgd_pyg.nn.losses import loss_pairs, motion_loss, overlap_loss


def perfect_round(g) -> SyncRound:
    gt = g.gt_pose
    s, t = g.edge_index
    rel = torch.linalg.inv(gt[t]) @ gt[s]
    return SyncRound(gt[:, :3, :3], gt[:, :3, 3], gt[:, :3, 3], rel[:, :3, :3], rel[:, :3, 3],
                     torch.ones(g.num_edges))


def as_output(rounds):
    last = rounds[-1]
    return SyncOutput(last.rot, last.trans, last.trans_coarse, last.rel_rot, last.rel_trans, last.edge_weight,
                      rounds=rounds)


def test_zero_for_ground_truth_and_gauge_free(pose_graph_factory):
    g = pose_graph_factory(7, 3)
    r = perfect_round(g)
    assert motion_loss(as_output([r]), g).total.item() < 1e-5
    G = torch.tensor([[0.0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])
    moved = G @ r.pose
    r2 = SyncRound(moved[:, :3, :3], moved[:, :3, 3], moved[:, :3, 3], r.rel_rot, r.rel_trans, r.edge_weight)
    assert motion_loss(as_output([r2]), g).total.item() < 1e-5


def test_terms_discount_and_weights(pose_graph_factory):
    g = pose_graph_factory(7, 3)
    r = perfect_round(g)
    bad = SyncRound(r.rot, r.trans + torch.randn(7, 3), r.trans_coarse, r.rel_rot, r.rel_trans, r.edge_weight)
    one = motion_loss(as_output([bad]), g)
    assert one.rotation.item() < 1e-6 and one.translation.item() > 0
    torch.testing.assert_close(one.total, 0.2 * one.translation)
    two = motion_loss(as_output([bad, r]), g, gamma=0.5)
    torch.testing.assert_close(two.total, 0.5 * one.total)  # round 0 weighs gamma^(T-1)
    # Translation errors are measured in units of the scene scale by default.
    metres = motion_loss(as_output([bad]), g, normalize_translation=False)
    torch.testing.assert_close(metres.translation, one.translation * g.scale[0], rtol=1e-5, atol=0)


def test_rotation_error_from_the_relative_head(pose_graph_factory):
    g = pose_graph_factory(7, 3)
    r = perfect_round(g)
    flipped = r.rel_rot.clone()
    flipped[0] = -flipped[0]
    bad = SyncRound(r.rot, r.trans, r.trans_coarse, flipped, r.rel_trans, r.edge_weight)
    loss = motion_loss(as_output([bad]), g)
    expected = 2 * r.rel_rot[0].abs().sum() / (9 * g.num_edges)
    torch.testing.assert_close(loss.rotation, expected)


def test_coarse_rotation_term_when_the_refinement_is_on(pose_graph_factory):
    g = pose_graph_factory(7, 3)
    r = perfect_round(g)
    off = r.rot.clone()
    off[0] = -off[0]  # a wrong head rotation for node 0, refined rotations exact
    with_coarse = SyncRound(r.rot, r.trans, r.trans_coarse, r.rel_rot, r.rel_trans, r.edge_weight, rot_coarse=off)
    pairs = loss_pairs(g)
    i, j = pairs
    gt = g.gt_pose[:, :3, :3].to(off.dtype)
    want = 0.5 * (off[i].transpose(-1, -2) @ off[j] - gt[i].transpose(-1, -2) @ gt[j]).abs().mean()
    loss = motion_loss(as_output([with_coarse]), g, coarse_weight=0.5, pairs=pairs)
    assert want > 0.01
    torch.testing.assert_close(loss.rotation, want)
    assert motion_loss(as_output([r]), g).rotation.item() < 1e-6


def test_pairs_small_and_large_graphs(pose_graph_factory):
    small, large = pose_graph_factory(5, 2), pose_graph_factory(30, 3, seed=1)
    p = loss_pairs(small)
    assert p.shape == (2, 20) and (p[0] != p[1]).all()
    b = Batch.from_data_list([small, large])
    p = loss_pairs(b, all_pairs_max_nodes=10, generator=torch.Generator().manual_seed(0))
    assert p.shape == (2, 20 + 2 * 90)
    assert (p[0] != p[1]).all()
    assert (b.batch[p[0]] == b.batch[p[1]]).all()  # never across scenes
    assert (p[:, 20:110] == large.edge_index.flip(0) + 5).all()


def test_overlap_loss():
    pred, gt = torch.tensor([0.2, 0.9]), torch.tensor([0.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(overlap_loss(pred, gt), torch.tensor((0.5 * 0.04 + 0.5 * 0.01) / 2))


def test_batch_of_scenes(pose_graph_factory):
    graphs = [pose_graph_factory(5, 2, seed=1, extent=1.0), pose_graph_factory(6, 2, seed=2, extent=10.0)]
    b = Batch.from_data_list(graphs)
    assert motion_loss(as_output([perfect_round(b)]), b).total.item() < 1e-5
    # The same translation error costs 10x less in the scene with 10x the scale.
    losses = []
    for k in range(2):
        r = perfect_round(b)
        shift = torch.zeros(b.num_nodes, 3)
        shift[b.ptr[k]] = 1.0
        bad = SyncRound(r.rot, r.trans + shift, r.trans, r.rel_rot, r.rel_trans, r.edge_weight)
        losses.append(motion_loss(as_output([bad]), b).translation)
    assert losses[0] > 5 * losses[1] > 0  # L1 of a rotated unit vector lies in [1, sqrt(3)]
