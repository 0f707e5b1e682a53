r"""The gather-attend-scatter of :class:`ConfidenceAttentionConv`'s default path as one autograd step.

For edges :math:`j \rightarrow i` (``src[e] = j``, ``dst[e] = i``), with the per-node parts ``kx = W^x_k x + b_k``,
``vx = W^x_v x + b_v`` and the (already scaled) queries ``q``:

.. math::
    k_e = kx_j + W^e_k e_{ij}, \quad v_e = vx_j + W^e_v e_{ij}, \quad
    \alpha_e = \operatorname{softmax}_{e \in \mathrm{in}(i)} \langle q_i, k_e \rangle_h, \quad
    o_i = \textstyle\sum_{e \in \mathrm{in}(i)} \alpha_e v_e

The forward runs the same ATen kernels in the same order as the message-passing formulation (gathers with
``index_select``, ``addmm`` accumulating into the gathered keys / values, PyG's ``softmax``, sums in edge order), so
the results agree with it bit for bit on CPU. What it saves is memory traffic: autograd through the composed
operations allocates and writes a dozen ``E x C`` tensors per step; here the backward writes into one ``E x C``
buffer reused for the value, key and query gradients, and scatters with ``index_add_``. Only first derivatives
(``once_differentiable``).
"""

from __future__ import annotations

import warnings

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable
from torch_geometric.utils import softmax

__all__ = ["fused_attention"]


def _gather(src: Tensor, index: Tensor, out: Tensor | None = None) -> Tensor:
    """``src.index_select(0, index)`` with PyG's message for out-of-range indices."""
    try:
        return torch.index_select(src, 0, index) if out is None else torch.index_select(src, 0, index, out=out)
    except (IndexError, RuntimeError) as e:
        if index.numel() > 0 and index.min() < 0:
            raise IndexError(f"Found negative indices in 'edge_index' (got {index.min().item()}). Please ensure "
                             f"that all indices in 'edge_index' point to valid indices in the interval "
                             f"[0, {src.size(0)}) in your node feature matrix and try again.") from e
        if index.numel() > 0 and index.max() >= src.size(0):
            raise IndexError(f"Found indices in 'edge_index' that are larger than {src.size(0) - 1} (got "
                             f"{index.max().item()}). Please ensure that all indices in 'edge_index' point to "
                             f"valid indices in the interval [0, {src.size(0)}) in your node feature matrix and "
                             f"try again.") from e
        raise


class _SumBy:
    """``out[i] = sum_{e: index[e] = i} src[e]`` for one index, reused across calls.

    On CPU in float32 / float64 it multiplies by the ``(n, E)`` incidence matrix in CSR form (MKL's sparse-dense
    product is several times faster than ``index_add_``, which sorts the index on every call); elsewhere it is
    ``index_add_``. The CSR keeps the edges of a row in edge order, so the sums are those of ``index_add_`` up to
    float rounding.
    """

    def __init__(self, index: Tensor, n: int, dtype: torch.dtype):
        self.index, self.n, self.csr = index, n, None
        if index.device.type == "cpu" and dtype in (torch.float32, torch.float64):
            order = torch.sort(index, stable=True).indices
            crow = index.new_zeros(n + 1)
            torch.cumsum(torch.bincount(index, minlength=n), 0, out=crow[1:])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
                self.csr = torch.sparse_csr_tensor(crow, order, torch.ones(index.numel(), dtype=dtype),
                                                   (n, index.numel()), check_invariants=False)

    def __call__(self, src: Tensor) -> Tensor:
        """``src``: ``(E, *)``; returns ``(n, *)``."""
        if self.csr is not None:
            return torch.sparse.mm(self.csr, src.flatten(1)).view(self.n, *src.shape[1:])
        return src.new_zeros(self.n, *src.shape[1:]).index_add_(0, self.index, src)


class _FusedAttention(torch.autograd.Function):
    @staticmethod
    def forward(ctx, q: Tensor, kx: Tensor, vx: Tensor, edge_attr: Tensor | None, w_k: Tensor | None,
                w_v: Tensor | None, src: Tensor, dst: Tensor, n_dst: int):
        n_q, H, d = q.shape
        if n_q != n_dst or kx.size(0) != vx.size(0):
            raise ValueError(f"fused_attention: {n_q} queries for {n_dst} targets, {kx.size(0)} keys and "
                             f"{vx.size(0)} values")
        C, E = H * d, src.numel()
        k = _gather(kx, src)
        if edge_attr is not None:
            k.addmm_(edge_attr, w_k.t())
        q_i = _gather(q, dst)  # (E, H, d)
        buf = q_i * k.view(E, H, d)
        alpha = softmax(buf.sum(-1), dst, None, n_dst)  # (E, H)
        v = _gather(vx, src, out=buf.view(E, C))  # the product is spent: its buffer takes the values
        if edge_attr is not None:
            v.addmm_(edge_attr, w_v.t())
        by_dst = _SumBy(dst, n_dst, buf.dtype)
        out = by_dst(buf * alpha.unsqueeze(-1))
        ctx.save_for_backward(edge_attr, w_k, w_v, src, dst)
        ctx.by_dst = by_dst
        ctx.q_i, ctx.k, ctx.v, ctx.alpha = q_i, k, v, alpha
        ctx.sizes = (n_q, kx.size(0), n_dst, H, d)
        ctx.mark_non_differentiable(alpha)
        return out, alpha

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor, _grad_alpha: Tensor | None):
        edge_attr, w_k, w_v, src, dst = ctx.saved_tensors
        q_i, k, v, alpha = ctx.q_i, ctx.k, ctx.v, ctx.alpha
        n_q, n_src, n_dst, H, d = ctx.sizes
        E, C = src.numel(), H * d
        need_q, need_kx, need_vx, need_e, need_wk, need_wv = ctx.needs_input_grad[:6]
        g = grad_out.reshape(n_dst, H, d).index_select(0, dst)  # (E, H, d): the one E x C buffer
        g_alpha = (g * v.view(E, H, d)).sum(-1)
        # softmax backward: d logit = alpha * (d alpha - sum_{in(i)} alpha d alpha)
        s = g_alpha.new_zeros(n_dst, H).index_add_(0, dst, alpha * g_alpha)
        g_logit = (alpha * (g_alpha - s.index_select(0, dst))).unsqueeze(-1)
        g2 = g.view(E, C)
        by_src = _SumBy(src, n_src, g.dtype) if need_kx or need_vx else None
        grad_q = grad_kx = grad_vx = grad_e = grad_wk = grad_wv = None
        g.mul_(alpha.unsqueeze(-1))  # d v
        if need_vx:
            grad_vx = by_src(g2)
        if edge_attr is not None:
            if need_wv:
                grad_wv = g2.t() @ edge_attr
            if need_e:
                grad_e = g2 @ w_v
        torch.mul(q_i, g_logit, out=g)  # d k
        if need_kx:
            grad_kx = by_src(g2)
        if edge_attr is not None:
            if need_wk:
                grad_wk = g2.t() @ edge_attr
            if need_e:
                grad_e.addmm_(g2, w_k)
        if need_q:
            torch.mul(k.view(E, H, d), g_logit, out=g)  # d q_i
            grad_q = ctx.by_dst(g)
        return grad_q, grad_kx, grad_vx, grad_e, grad_wk, grad_wv, None, None, None


def fused_attention(q: Tensor, kx: Tensor, vx: Tensor, edge_attr: Tensor | None, w_k: Tensor | None,
                    w_v: Tensor | None, src: Tensor, dst: Tensor, n_dst: int) -> tuple[Tensor, Tensor]:
    """``(o, alpha)``: the aggregated values ``(n_dst, H, d)`` and the attention weights ``(E, H)``.

    ``q``: ``(N_dst, H, d)`` queries, already scaled by ``1/sqrt(d)``; ``kx`` / ``vx``: ``(N_src, H*d)``;
    ``edge_attr``: ``(E, D)`` or ``None``; ``w_k`` / ``w_v``: ``(H*d, D)`` edge columns of the key / value weights.
    ``alpha`` carries no gradient.
    """
    return _FusedAttention.apply(q, kx, vx, edge_attr, w_k, w_v, src, dst, n_dst)
