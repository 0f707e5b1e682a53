r"""The gather-attend-scatter of :class:`ConfidenceAttentionConv`'s default path as one autograd step.

For edges :math:`j \rightarrow i` (``src[e] = j``, ``dst[e] = i``), with the per-node parts ``kx = W^x_k x + b_k``,
``vx = W^x_v x + b_v`` and the (already scaled) queries ``q``:

.. math::
    k_e = kx_j + W^e_k e_{ij}, \quad v_e = vx_j + W^e_v e_{ij}, \quad
    \alpha_e = \operatorname{softmax}_{e \in \mathrm{in}(i)} \langle q_i, k_e \rangle_h, \quad
    o_i = \textstyle\sum_{e \in \mathrm{in}(i)} \alpha_e v_e

The message-passing formulation (``propagate`` with ``message()``) lets autograd record every per-edge
intermediate: about a dozen ``E x C`` tensors are allocated and written per forward + backward, and its sums
(``scatter_add_`` / ``index_add_``) sort the index on every call. Here, with the same formula and the same
parameters:

* the edges are put in target order once (a stable sort, so a target's in-edges keep their order);
* the keys and values are gathered with ``index_select`` and the edge terms accumulated *into* them
  (``addmm_``), the logit product's buffer is reused for the values;
* the sums over in-edges are products with the ``(N, E)`` incidence matrix in CSR form (MKL on CPU, float32 /
  float64; ``index_add_`` elsewhere);
* the backward is written out (softmax backward included) and reuses one ``E x C`` buffer for the value, key and
  query gradients.

The logits and the softmax are PyG's, computed in the same order, so the outputs equal the message-passing path's
up to float rounding (bit for bit in the benchmark of ``benchmarks/bench_conv.py``). Only first derivatives
(``once_differentiable``); ``alpha`` is returned without a gradient.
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

    def __init__(self, index: Tensor, n: int, dtype: torch.dtype, order: Tensor | None = None):
        self.index, self.n, self.csr = index, n, None
        if index.device.type == "cpu" and dtype in (torch.float32, torch.float64):
            if order is None:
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
                w_v: Tensor | None, src: Tensor, dst: Tensor, n_dst: int, return_alpha: bool):
        n_q, H, d = q.shape
        if n_q != n_dst or kx.size(0) != vx.size(0):
            raise ValueError(f"fused_attention: {n_q} queries for {n_dst} targets, {kx.size(0)} keys and "
                             f"{vx.size(0)} values")
        C, E = H * d, src.numel()
        # Edges in target order: the gathers and sums over a target's in-edges then read consecutive rows, and the
        # target CSR needs no sort. Stable, so a target's in-edges keep their order and every sum is unchanged.
        order, ea = None, edge_attr
        if E > 1 and not bool((dst[1:] >= dst[:-1]).all()):
            order = torch.sort(dst, stable=True).indices
            src, dst = src.index_select(0, order), dst.index_select(0, order)
            ea = None if edge_attr is None else edge_attr.index_select(0, order)
        k = _gather(kx, src)
        if ea is not None:
            k.addmm_(ea, w_k.t())
        q_i = _gather(q.reshape(n_q, C), dst).view(E, H, d)  # 2-D: index_select's fast row copy
        buf = q_i * k.view(E, H, d)
        alpha = softmax(buf.sum(-1), dst, None, n_dst)  # (E, H)
        v = _gather(vx, src, out=buf.view(E, C))  # the product is spent: its buffer takes the values
        if ea is not None:
            v.addmm_(ea, w_v.t())
        by_dst = _SumBy(dst, n_dst, buf.dtype, order=torch.arange(E, device=dst.device))
        out = by_dst(buf * alpha.unsqueeze(-1))
        ctx.save_for_backward(w_k, w_v)
        ctx.by_dst, ctx.order, ctx.src, ctx.dst, ctx.ea = by_dst, order, src, dst, ea
        ctx.q_i, ctx.k, ctx.v, ctx.alpha = q_i, k, v, alpha
        ctx.sizes = (n_q, kx.size(0), n_dst, H, d)
        if not return_alpha:
            alpha = alpha.new_empty(0)
        elif order is not None:
            alpha = torch.empty_like(alpha).index_copy_(0, order, alpha)  # back in the caller's edge order
        ctx.mark_non_differentiable(alpha)
        return out, alpha

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor, _grad_alpha: Tensor | None):
        w_k, w_v = ctx.saved_tensors
        edge_attr, src, dst = ctx.ea, ctx.src, ctx.dst
        q_i, k, v, alpha = ctx.q_i, ctx.k, ctx.v, ctx.alpha
        n_q, n_src, n_dst, H, d = ctx.sizes
        E, C = src.numel(), H * d
        need_q, need_kx, need_vx, need_e, need_wk, need_wv = ctx.needs_input_grad[:6]
        g = grad_out.reshape(n_dst, C).index_select(0, dst).view(E, H, d)  # the one E x C buffer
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
        if grad_e is not None and ctx.order is not None:
            grad_e = torch.empty_like(grad_e).index_copy_(0, ctx.order, grad_e)
        return grad_q, grad_kx, grad_vx, grad_e, grad_wk, grad_wv, None, None, None, None


def fused_attention(q: Tensor, kx: Tensor, vx: Tensor, edge_attr: Tensor | None, w_k: Tensor | None,
                    w_v: Tensor | None, src: Tensor, dst: Tensor, n_dst: int, return_alpha: bool = False
                    ) -> tuple[Tensor, Tensor | None]:
    """``(o, alpha)``: the aggregated values ``(n_dst, H, d)`` and the attention weights ``(E, H)``.

    ``q``: ``(N_dst, H, d)`` queries, already scaled by ``1/sqrt(d)``; ``kx`` / ``vx``: ``(N_src, H*d)``;
    ``edge_attr``: ``(E, D)`` or ``None``; ``w_k`` / ``w_v``: ``(H*d, D)`` edge columns of the key / value weights.
    ``alpha`` (in the caller's edge order) carries no gradient; it is ``None`` unless ``return_alpha``.
    """
    out, alpha = _FusedAttention.apply(q, kx, vx, edge_attr, w_k, w_v, src, dst, n_dst, return_alpha)
    return out, alpha if return_alpha else None
