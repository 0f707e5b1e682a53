import math

import pytest
import torch
from torch_geometric.nn import GCNConv, global_mean_pool
from torch_geometric.utils import erdos_renyi_graph

from mdgd_pyg.nn import ConfidenceAttentionConv


def naive(conv: ConfidenceAttentionConv, x, edge_index, edge_attr=None, conf=None, edge_conf=None):
    """Loop-per-target implementation of the documented update rule (eval mode)."""
    H, d = conv.heads, conv.out_channels // conv.heads
    n = x.size(0)
    out = torch.zeros(n, conv.out_channels, dtype=x.dtype)
    new_conf = None if conf is None else conf.clone()
    for i in range(n):
        ids = (edge_index[1] == i).nonzero().flatten()
        if len(ids) == 0:
            out[i] = conv.w_concat.bias
            if conf is not None and conv.conf_update == "aggregate":
                new_conf[i] = 0
            continue
        j = edge_index[0, ids]
        if conv.message_mode == "edge":
            m = edge_attr[ids]
        else:
            m = x[j] if edge_attr is None else torch.cat((x[j], edge_attr[ids]), -1)
        q = conv.proj_q(x[i]).view(H, d)
        k = conv.proj_k(m).view(-1, H, d)
        v = conv.proj_v(m).view(-1, H, d)
        logit = (k * q).sum(-1) / math.sqrt(d)
        gate = torch.ones(len(ids), 1)
        if edge_conf is not None:
            gate = gate * torch.sigmoid(conv.proj_rel_c(edge_conf[ids]))
        if conf is not None:
            gate = gate * torch.sigmoid(conv.proj_abs_c(conf[j]))
        a = torch.softmax(logit * gate, 0)  # (deg, H)
        out[i] = conv.w_concat((a[..., None] * v).sum(0).reshape(-1))
        if conf is not None and conv.conf_update == "aggregate":
            cin = conf[j] if edge_conf is None else torch.cat((conf[j], edge_conf[ids]), -1)
            cv = conv.proj_conf(cin).view(-1, H, conf.size(1) // H)
            new_conf[i] = (a[..., None] * cv).sum(0).reshape(-1)
    return out, new_conf


@pytest.fixture
def graph():
    torch.manual_seed(0)
    n = 7
    edge_index = torch.tensor([[1, 2, 3, 0, 4, 5, 0, 6, 2], [0, 0, 0, 1, 1, 2, 3, 3, 6]])  # node 4, 5: no in-edges
    return (torch.randn(n, 12), edge_index, torch.randn(edge_index.size(1), 5), torch.randn(n, 8),
            torch.randn(edge_index.size(1), 8))


@pytest.mark.parametrize("message", ["source_edge", "edge"])
@pytest.mark.parametrize("conf_update", ["aggregate", "self"])
def test_matches_naive_update_rule(graph, message, conf_update):
    x, ei, ea, c, ce = graph
    conv = ConfidenceAttentionConv(12, 16, heads=4, edge_dim=5, conf_channels=8, message=message,
                                   conf_update=conf_update, dropout=0.5).eval()
    out, new_conf = conv(x, ei, ea, c, ce)
    ref_out, ref_conf = naive(conv, x, ei, ea, c, ce)
    assert out.shape == (7, 16) and new_conf.shape == (7, 8)
    torch.testing.assert_close(out, ref_out, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(new_conf, ref_conf, atol=1e-5, rtol=1e-5)
    if conf_update == "self":  # reference parity: the node's own confidence, unchanged in eval
        torch.testing.assert_close(new_conf, c)


def test_without_edge_features_or_confidences(graph):
    x, ei, _, _, _ = graph
    conv = ConfidenceAttentionConv(12, 8, heads=2).eval()
    out = conv(x, ei)  # without conf the layer returns a Tensor, like any PyG conv
    assert isinstance(out, torch.Tensor)
    torch.testing.assert_close(out, naive(conv, x, ei)[0], atol=1e-5, rtol=1e-5)


def test_gate_scales_logits(graph):
    """A gate of ~0 flattens the attention: the output is the mean of the values."""
    x, ei, ea, c, ce = graph
    conv = ConfidenceAttentionConv(12, 16, heads=4, edge_dim=5, conf_channels=8).eval()
    with torch.no_grad():
        conv.proj_rel_c.weight.zero_()
        conv.proj_rel_c.bias.fill_(-60.0)
    out, _ = conv(x, ei, ea, c, ce)
    ids = (ei[1] == 0).nonzero().flatten()
    v = conv.proj_v(torch.cat((x[ei[0, ids]], ea[ids]), -1)).mean(0)
    torch.testing.assert_close(out[0], conv.w_concat(v), atol=1e-5, rtol=1e-5)


def test_permutation_equivariance(graph):
    x, ei, ea, c, ce = graph
    conv = ConfidenceAttentionConv(12, 16, heads=4, edge_dim=5, conf_channels=8).eval()
    out, new_conf = conv(x, ei, ea, c, ce)
    perm = torch.randperm(7)
    inv = torch.argsort(perm)  # new label of old node i is inv[i]
    eperm = torch.randperm(ei.size(1))
    out_p, conf_p = conv(x[perm], inv[ei][:, eperm], ea[eperm], c[perm], ce[eperm])
    torch.testing.assert_close(out_p, out[perm], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(conf_p, new_conf[perm], atol=1e-5, rtol=1e-5)


def test_dropout_only_in_training(graph):
    x, ei, ea, c, ce = graph
    conv = ConfidenceAttentionConv(12, 16, heads=4, edge_dim=5, conf_channels=8, dropout=0.5,
                                   conf_update="self")
    conv.train()
    _, conf_train = conv(x, ei, ea, c, ce)
    assert not torch.allclose(conf_train, c)
    conv.eval()
    torch.testing.assert_close(conv(x, ei, ea, c, ce)[1], c)


def test_reset_parameters_and_gradients(graph):
    x, ei, ea, c, ce = graph
    conv = ConfidenceAttentionConv(12, 16, heads=4, edge_dim=5, conf_channels=8)
    before = [p.detach().clone() for p in conv.parameters()]
    conv.reset_parameters()
    assert any(not torch.equal(a, b) for a, b in zip(before, conv.parameters(), strict=True))
    assert torch.count_nonzero(conv.proj_q.bias) == 0
    out, new_conf = conv(x, ei, ea, c, ce)
    (out.square().sum() + new_conf.square().sum()).backward()
    for name, p in conv.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_bad_arguments():
    with pytest.raises(ValueError, match="divisible"):
        ConfidenceAttentionConv(8, 10, heads=4)
    with pytest.raises(ValueError, match="edge_dim"):
        ConfidenceAttentionConv(8, 8, heads=4, message="edge")
    conv = ConfidenceAttentionConv(8, 8, heads=2, edge_dim=3)
    with pytest.raises(ValueError, match="edge_attr"):
        conv(torch.randn(3, 8), torch.tensor([[0, 1], [1, 2]]))


class PlainGNN(torch.nn.Module):
    """A graph-classification model on a generic graph: the layer used like any PyG conv."""

    def __init__(self):
        super().__init__()
        self.att = ConfidenceAttentionConv(4, 16, heads=4, edge_dim=2)
        self.gcn = GCNConv(16, 16)
        self.out = torch.nn.Linear(16, 1)

    def forward(self, x, edge_index, edge_attr, batch):
        h = self.att(x, edge_index, edge_attr)
        h = self.gcn(torch.relu(h), edge_index).relu()
        return self.out(global_mean_pool(h, batch)).squeeze(-1)


def test_drop_in_use_in_a_plain_pyg_model():
    torch.manual_seed(1)
    graphs = []
    for _ in range(6):
        ei = erdos_renyi_graph(10, 0.3)
        graphs.append((torch.randn(10, 4), ei, torch.randn(ei.size(1), 2)))
    x = torch.cat([g[0] for g in graphs])
    ei = torch.cat([g[1] + 10 * k for k, g in enumerate(graphs)], 1)
    ea = torch.cat([g[2] for g in graphs])
    batch = torch.arange(6).repeat_interleave(10)
    y = torch.stack([g[0][:, 0].mean() for g in graphs])  # a target the model can learn
    model = PlainGNN()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(60):
        loss = torch.nn.functional.mse_loss(model(x, ei, ea, batch), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]


def _unfused(conv: ConfidenceAttentionConv):
    """The same layer forced onto ``propagate`` (a message hook disables the fused step)."""
    conv.register_message_forward_hook(lambda module, inputs, output: None)
    return conv


@pytest.mark.parametrize("edge_dim", [None, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
@pytest.mark.parametrize("target_sorted", [False, True])
def test_fused_default_path_equals_message_passing(edge_dim, dtype, target_sorted):
    """The default options (``message="source_edge"``, no confidences) run one fused autograd step; outputs and
    gradients (nodes, edge features, every parameter) are those of ``propagate``, for edges in any order."""
    torch.manual_seed(3)
    n, e = 12, 40
    x = torch.randn(n, 6, dtype=dtype, requires_grad=True)
    ei = torch.randint(0, n, (2, e))
    if target_sorted:
        ei = ei[:, ei[1].argsort()]
    ea = None if edge_dim is None else torch.randn(e, edge_dim, dtype=dtype, requires_grad=True)
    conv = ConfidenceAttentionConv(6, 8, heads=2, edge_dim=edge_dim).to(dtype)
    ref = _unfused(ConfidenceAttentionConv(6, 8, heads=2, edge_dim=edge_dim).to(dtype))
    ref.load_state_dict(conv.state_dict())
    assert conv._can_fuse(None, None, None) and not ref._can_fuse(None, None, None)
    outs, grads = [], []
    for layer in (conv, ref):
        x.grad = None
        if ea is not None:
            ea.grad = None
        out = layer(x, ei, ea)
        (out.float() * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
        outs.append(out.detach())
        grads.append([x.grad] + ([] if ea is None else [ea.grad]) + [p.grad for p in layer.parameters()])
    tol = dict(atol=5e-2, rtol=5e-2) if dtype == torch.bfloat16 else dict(atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(outs[0], outs[1], **tol)
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, **tol)


def test_fused_path_gradcheck_bipartite_and_sizes():
    torch.manual_seed(4)
    xs = torch.randn(5, 3, dtype=torch.float64, requires_grad=True)
    xd = torch.randn(4, 2, dtype=torch.float64, requires_grad=True)
    ei = torch.tensor([[0, 1, 4, 4, 2, 3], [0, 0, 1, 3, 3, 3]])
    ea = torch.randn(6, 2, dtype=torch.float64, requires_grad=True)
    conv = ConfidenceAttentionConv((3, 2), 4, heads=2, edge_dim=2).double()
    assert torch.autograd.gradcheck(lambda a, b, c: conv((a, b), ei, c), (xs, xd, ea))
    ref = _unfused(ConfidenceAttentionConv((3, 2), 4, heads=2, edge_dim=2).double())
    ref.load_state_dict(conv.state_dict())
    torch.testing.assert_close(conv((xs, xd), ei, ea, size=(5, 4)), ref((xs, xd), ei, ea, size=(5, 4)))
    for layer in (conv, ref):  # a size that disagrees with x: propagate's error on both paths
        with pytest.raises(ValueError, match="expected size 6"):
            layer((xs, xd), ei, ea, size=(5, 6))
    # the paths that keep propagate: training dropout, attention weights, confidences
    conv.dropout = 0.5
    assert not conv.train()._can_fuse(None, None, None) and conv.eval()._can_fuse(None, None, None)
    assert not conv._can_fuse(None, None, True) and not conv._can_fuse(torch.ones(1), None, None)
    with pytest.raises(IndexError, match="larger than 4"):
        conv((xs, xd), torch.tensor([[5], [0]]), ea[:1])


def test_fused_attention_weights_in_the_callers_edge_order():
    from mdgd_pyg.nn.conv._fused import fused_attention

    torch.manual_seed(5)
    x, ei, ea = torch.randn(7, 4), torch.randint(0, 7, (2, 30)), torch.randn(30, 2)
    conv = ConfidenceAttentionConv(4, 4, heads=2, edge_dim=2)
    _, (_, alpha) = conv(x, ei, ea, return_attention_weights=True)  # propagate
    q = conv.proj_q(x).view(-1, 2, 2) / math.sqrt(2)
    kx, vx = conv._node_kv(x)
    w_k, w_v = conv.proj_k.weight[:, 4:], conv.proj_v.weight[:, 4:]
    out, a = fused_attention(q, kx, vx, ea, w_k, w_v, ei[0], ei[1], 7, return_alpha=True)
    torch.testing.assert_close(a, alpha)
    assert fused_attention(q, kx, vx, ea, w_k, w_v, ei[0], ei[1], 7)[1] is None
    torch.testing.assert_close(conv.w_concat(out.reshape(7, 4)), conv(x, ei, ea))
