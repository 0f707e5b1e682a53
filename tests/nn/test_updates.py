import pytest
import torch

from mdgd_pyg.nn import MLP, AbsoluteUpdate, GRUCell, InvertedResidual, RelativeUpdate


@pytest.fixture
def data():
    torch.manual_seed(0)
    n, e = 6, 14
    ei = torch.stack((torch.randint(0, n, (e,)), torch.randint(0, n, (e,))))
    return n, ei, torch.randn(n, 16), torch.randn(n, 8), torch.randn(e, 16), torch.randn(e, 8)


def test_blocks():
    x = torch.randn(5, 3, 16)
    assert MLP(16, 8, 4)(x).shape == (5, 3, 4)
    block = InvertedResidual(16, out_norm=True)
    assert (block(x) - x >= 0).all()  # the overlap block adds a ReLU'd branch
    gru = GRUCell(4, 16)
    h = torch.randn(5, 16)
    with torch.no_grad():
        gru.mlpz.weight.zero_()
        gru.mlpz.bias.fill_(-50.0)  # update gate closed: the state is kept
    torch.testing.assert_close(gru(torch.randn(5, 4), h), h)


@pytest.mark.parametrize("node_feature", ["target", "source"])
def test_absolute_update(data, node_feature):
    n, ei, h, c, e, ce = data
    layer = AbsoluteUpdate(16, edge_dim=16, conf_dim=8, hidden=16, heads=4, node_feature=node_feature).eval()
    h2, c2 = layer(h, c, ei, e, ce)
    assert h2.shape == h.shape and c2.shape == c.shape
    torch.testing.assert_close(h2.mean(-1), torch.zeros(n), atol=1e-5, rtol=0)  # LayerNorm'ed
    (h2.sum() + c2.square().sum()).backward()
    assert all(p.grad is not None for p in layer.parameters())


def test_node_feature_choice_changes_the_message(data):
    n, ei, h, c, e, ce = data
    torch.manual_seed(1)
    a = AbsoluteUpdate(16, edge_dim=16, conf_dim=8, hidden=16, node_feature="target").eval()
    b = AbsoluteUpdate(16, edge_dim=16, conf_dim=8, hidden=16, node_feature="source").eval()
    b.load_state_dict(a.state_dict())
    assert not torch.allclose(a(h, c, ei, e, ce)[0], b(h, c, ei, e, ce)[0])


def test_relative_update_and_sharing(data):
    n, ei, h, c, e, ce = data
    conf_creator, conf_norm = MLP(16, 8, 8), torch.nn.LayerNorm(8)
    r1 = RelativeUpdate(16, node_dim=16, conf_dim=8, hidden=16, conf_creator=conf_creator, conf_norm=conf_norm)
    r2 = RelativeUpdate(16, node_dim=16, extra_dim=16, conf_dim=8, hidden=32, conf_creator=conf_creator,
                        conf_norm=conf_norm)
    assert r1.conf_creator is r2.conf_creator and r1.conf_norm is r2.conf_norm
    e1, ce1 = r1(e, ce, ei, h, c)
    e2, ce2 = r2(e, ce, ei, h, c, extra=e1)
    assert e1.shape == e.shape and ce2.shape == ce.shape
    # An edge's new state depends only on itself and its two endpoints.
    h_pert = h.clone()
    untouched = (ei != 0).all(0)
    h_pert[0] += 1.0
    e1p, _ = r1(e, ce, ei, h_pert, c)
    torch.testing.assert_close(e1p[untouched], e1[untouched])
    assert not torch.allclose(e1p[~untouched], e1[~untouched])
