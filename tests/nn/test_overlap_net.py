import pytest
import torch

from mdgd_pyg.nn import OverlapNet
from mdgd_pyg.nn.losses import overlap_loss


def test_shapes_range_and_size():
    net = OverlapNet().eval()
    assert 107_000 < sum(p.numel() for p in net.parameters()) < 109_000  # the reference's ~108 k
    x = torch.rand(5, 5, 8)
    x = (x + x.transpose(0, 1)) / 2
    o = net(x)
    assert o.shape == (5, 5) and ((o > 0) & (o < 1)).all()
    torch.testing.assert_close(o, o.T)  # symmetric input, eval mode -> symmetric output


def test_configurable_input_dim_and_error():
    net = OverlapNet(in_dim=11, dim=32, num_blocks=2)
    assert net(torch.rand(7, 11)).shape == (7,)
    with pytest.raises(ValueError, match="11 match statistics"):
        net(torch.rand(7, 8))


def test_dropout_in_train_mode_only():
    torch.manual_seed(0)
    net = OverlapNet()
    x = torch.rand(20, 8)
    net.train()
    assert not torch.allclose(net(x), net(x))
    net.eval()
    torch.testing.assert_close(net(x), net(x))


def test_learns_a_simple_overlap_function():
    torch.manual_seed(0)
    x = torch.rand(256, 8)
    y = x[:, 1]  # e.g. overlap ~ fraction of close matches
    net = OverlapNet(dropout=0.0)
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3)
    first = overlap_loss(net(x), y).item()
    for _ in range(150):
        loss = overlap_loss(net(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < first / 10
