r"""Confidence-gated multi-head attention over a node's in-neighbours (MDGD's ConfidenceAttention).

Background: docs/method.md §6.4.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.nn import MessagePassing
from torch_geometric.nn.dense.linear import Linear as LazyCapableLinear
from torch_geometric.utils import add_self_loops as add_self_loops_fn
from torch_geometric.utils import softmax

from mdgd_pyg.nn.conv._edges import as_edge_index
from mdgd_pyg.nn.conv._fused import fused_attention

__all__ = ["ConfidenceAttentionConv"]


def _linear(in_channels: int, out_channels: int) -> nn.Module:
    """``nn.Linear`` for a known size (the parameters and random draws of the shipped layer), PyG's lazy
    ``Linear`` for ``-1``."""
    if in_channels is None or in_channels < 0:
        return LazyCapableLinear(-1, out_channels)
    return nn.Linear(in_channels, out_channels)


def _is_lazy(lin: nn.Module) -> bool:
    return isinstance(lin.weight, nn.parameter.UninitializedParameter)


def _pair(v):
    return v if isinstance(v, (tuple, list)) else (v, v)


class ConfidenceAttentionConv(MessagePassing):
    r"""The confidence attention of `"Matching Distance and Geometric Distribution Aided Learning Multiview
    Point Cloud Registration"` (MDGD, Li et al., RA-L 2024), as a graph convolution.

    For an edge :math:`j \rightarrow i` with message input :math:`m_{ij} = [x_j \,\|\, e_{ij}]` (or
    :math:`m_{ij} = e_{ij}` with ``message="edge"``), head :math:`h` of size :math:`d = F_{out}/H`:

    .. math::
        \ell^h_{ij} = \frac{(W_q x_i)_h^\top (W_k m_{ij})_h}{\sqrt{d}} \;
            \sigma(w_r^\top c_{ij} + b_r)\, \sigma(w_a^\top c_j + b_a),
        \qquad \alpha^h_{ij} = \operatorname{softmax}_{j \in \mathcal{N}(i)} \ell^h_{ij}

    .. math::
        x'_i = W_o \big\Vert_{h=1}^{H} \sum_{j \in \mathcal{N}(i)} \alpha^h_{ij} (W_v m_{ij})_h
            \;\big[+ W_s x_i\big], \qquad
        c'_i = \big\Vert_{h=1}^{H} \sum_{j \in \mathcal{N}(i)} \alpha^h_{ij} (W_c [c_j \,\|\, c_{ij}])_h

    The confidence gate *multiplies* the logits (a small gate pulls a logit towards 0), as in the reference. Each
    gate factor is used only when its confidence is passed to :meth:`forward`; without ``edge_conf`` the
    confidence projection :math:`W_c` reads :math:`c_j` alone (as if :math:`c_{ij} = 0`). With
    ``conf_update="self"`` the new confidence is the reference's :math:`c'_i = \Vert_h \sum_j \alpha^h_{ij}
    (c_i)_h`, i.e. :math:`c_i` itself in eval mode (dropout only rescales it in training; docs/method.md §6.4);
    nodes without in-edges keep :math:`c_i`. Dropout acts on :math:`\alpha` (training only). Edges
    :math:`j \rightarrow i` are ``edge_index[:, e] = [j, i]`` (``source_to_target``: node :math:`i` aggregates over
    its in-edges).

    With ``message="source_edge"`` the key and value projections are split, :math:`W [x_j \| e_{ij}] = W^x x_j +
    W^e e_{ij}`: :math:`W^x x` runs once per node and only :math:`W^e e` once per edge (the parameters are the
    same ``proj_k`` / ``proj_v``; the result equals the concatenated form up to float rounding).

    **Where it differs from** :class:`~torch_geometric.nn.conv.GATConv` / ``TransformerConv``:

    * ``add_self_loops`` defaults to ``False`` (GATConv: ``True``) and ``root_weight`` to ``False``
      (TransformerConv: ``True``): the defaults are MDGD's layer, whose trained weights ship with the library.
      Without either, a node without in-edges gets ``W_o``'s bias alone (its own features do not reach the
      output); set ``root_weight=True`` (adds :math:`W_s x_i`) or ``add_self_loops=True`` (self-loop edge and
      edge-confidence features: ``fill_value``, default their mean as in GATConv) to keep them.
    * The output is ``x'`` (a ``Tensor``) without ``conf``, and the pair ``(x', c')`` when ``conf`` is passed;
      ``return_attention_weights=True`` appends ``(edge_index, alpha)``, with ``alpha`` of shape ``(E, H)``
      (pre-dropout) and ``edge_index`` the plain ``(2, E)`` tensor actually used (self-loops included), also for
      sparse input (GATConv returns a sparse matrix there).
    * A sparse adjacency (``torch.sparse`` or ``SparseTensor``, read as ``adj_t``) is accepted only without
      per-edge inputs (``edge_attr``, ``edge_conf``): a sparse matrix fixes no edge order, so separate per-edge
      features would be misaligned; pass a ``(2, E)`` ``Tensor`` or ``EdgeIndex`` instead (a clear
      ``ValueError``). ``int32`` indices are accepted (converted to ``int64``).
    * There is no ``concat=False`` (heads are always concatenated and mixed by ``W_o``).
    * With ``message="source_edge"``, no confidences, no active dropout and no ``return_attention_weights``, the
      gathers, softmax and sums run as one fused autograd step (``mdgd_pyg/nn/conv/_fused.py``: the same outputs
      up to float rounding, a written-out backward with fewer ``E x C`` intermediates) instead of ``propagate``.
      That step has first derivatives only (double backward raises). Message-passing hooks (e.g.
      ``AttentionExplainer``), explain mode and ``torch.compile`` take ``propagate``, as do the other options.

    Args:
        in_channels (int or tuple): node feature size :math:`F_{in}`, or ``(F_src, F_dst)`` for bipartite input;
            ``-1`` for a lazy size (inferred on the first call).
        out_channels (int): output size :math:`F_{out}`, split over the heads (must be divisible by ``heads``).
        heads (int, optional): number of heads :math:`H`. (default: ``4``)
        edge_dim (int, optional): edge feature size; required for ``message="edge"``. (default: ``None``)
        conf_channels (int, optional): node confidence size :math:`C`; enables the :math:`w_a` gate and the
            confidence output. (default: ``None``)
        edge_conf_channels (int, optional): edge confidence size; enables the :math:`w_r` gate. Defaults to
            ``conf_channels``.
        dropout (float, optional): dropout on the attention weights. (default: ``0.0``; MDGD uses ``0.1``)
        message (str, optional): ``"source_edge"`` (:math:`m_{ij} = [x_j \| e_{ij}]`, or :math:`x_j` without
            edge features) or ``"edge"`` (:math:`m_{ij} = e_{ij}`: the caller built the message, as MDGD's
            absolute update does). (default: ``"source_edge"``)
        conf_update (str, optional): ``"aggregate"`` (neighbour and edge confidences, formula above) or
            ``"self"`` (reference parity). (default: ``"aggregate"``)
        root_weight (bool, optional): add the skip term :math:`W_s x_i` (TransformerConv's ``root_weight``).
            (default: ``False``)
        add_self_loops (bool, optional): remove existing self-loops and add one per node (homogeneous input
            only). (default: ``False``)
        fill_value (float or str, optional): edge features of the added self-loops (``"mean"``, ``"add"``,
            ... or a number, as in :func:`torch_geometric.utils.add_self_loops`). (default: ``"mean"``)
        **kwargs: passed to :class:`~torch_geometric.nn.conv.MessagePassing` (e.g. ``aggr`` is fixed to
            ``"add"``; ``flow`` must stay ``"source_to_target"``).

    Shapes:
        - **input:** node features :math:`(|\mathcal{V}|, F_{in})` or :math:`((|\mathcal{V}_s|, F_{s}),
          (|\mathcal{V}_t|, F_{t}))`, edge indices :math:`(2, |\mathcal{E}|)` (``Tensor``, ``EdgeIndex``) or a
          sparse adjacency, edge features :math:`(|\mathcal{E}|, D)` *(optional)*, node confidences
          :math:`(|\mathcal{V}|, C)` or a pair *(optional)*, edge confidences :math:`(|\mathcal{E}|, C_e)`
          *(optional)*
        - **output:** node features :math:`(|\mathcal{V}_t|, F_{out})`; with ``conf`` also node confidences
          :math:`(|\mathcal{V}_t|, C)`; with ``return_attention_weights`` also ``(edge_index (2, E), alpha (E, H))``
    """

    _alpha: Tensor | None

    def __init__(
        self,
        in_channels: int | tuple[int, int],
        out_channels: int,
        heads: int = 4,
        edge_dim: int | None = None,
        conf_channels: int | None = None,
        edge_conf_channels: int | None = None,
        dropout: float = 0.0,
        message: Literal["source_edge", "edge"] = "source_edge",
        conf_update: Literal["aggregate", "self"] = "aggregate",
        root_weight: bool = False,
        add_self_loops: bool = False,
        fill_value: float | str = "mean",
        **kwargs,
    ):
        if kwargs.setdefault("aggr", "add") != "add":
            raise ValueError("ConfidenceAttentionConv aggregates with attention weights; aggr must be 'add'")
        if kwargs.get("flow", "source_to_target") != "source_to_target":
            raise ValueError("ConfidenceAttentionConv supports flow='source_to_target' only")
        super().__init__(node_dim=0, **kwargs)
        if out_channels % heads:
            raise ValueError(f"out_channels={out_channels} must be divisible by heads={heads}")
        if message not in ("source_edge", "edge"):
            raise ValueError(f"message must be 'source_edge' or 'edge', got {message!r}")
        if message == "edge" and not edge_dim:
            raise ValueError("message='edge' needs edge_dim")
        if conf_update not in ("aggregate", "self"):
            raise ValueError(f"conf_update must be 'aggregate' or 'self', got {conf_update!r}")
        if edge_conf_channels is None:
            edge_conf_channels = conf_channels
        if conf_channels is not None and conf_channels % heads:
            raise ValueError(f"conf_channels={conf_channels} must be divisible by heads={heads}")
        in_src, in_dst = _pair(in_channels)
        self.in_channels, self.out_channels, self.heads = in_channels, out_channels, heads
        self.edge_dim, self.conf_channels, self.edge_conf_channels = edge_dim, conf_channels, edge_conf_channels
        self.dropout, self.message_mode, self.conf_update = dropout, message, conf_update
        self.root_weight, self.add_self_loops, self.fill_value = root_weight, add_self_loops, fill_value

        if message == "edge":
            msg_dim = edge_dim
        else:
            msg_dim = -1 if in_src < 0 else in_src + (edge_dim or 0)
        self.proj_q = _linear(in_dst, out_channels)
        self.proj_k = _linear(msg_dim, out_channels)
        self.proj_v = _linear(msg_dim, out_channels)
        self.w_concat = nn.Linear(out_channels, out_channels)
        self.proj_abs_c = nn.Linear(conf_channels, 1) if conf_channels else None
        self.proj_rel_c = nn.Linear(edge_conf_channels, 1) if edge_conf_channels else None
        self.proj_conf = None
        if conf_channels and conf_update == "aggregate":
            self.proj_conf = nn.Linear(conf_channels + (edge_conf_channels or 0), conf_channels)
        self.lin_skip = _linear(in_dst, out_channels) if root_weight else None
        self._alpha = None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        super().reset_parameters()
        # The reference initialises q/k/v with Xavier and zero bias; the rest keeps PyTorch's default.
        for lin in (self.proj_q, self.proj_k, self.proj_v):
            if not _is_lazy(lin):
                nn.init.xavier_uniform_(lin.weight)
                nn.init.zeros_(lin.bias)
        self.w_concat.reset_parameters()
        for lin in (self.proj_abs_c, self.proj_rel_c):
            if lin is not None:
                lin.reset_parameters()
        if self.proj_conf is not None:
            nn.init.xavier_uniform_(self.proj_conf.weight)
            nn.init.zeros_(self.proj_conf.bias)
        if self.lin_skip is not None and not _is_lazy(self.lin_skip):
            self.lin_skip.reset_parameters()

    # ------------------------------------------------------------------ lazy sizes
    def _materialize(self, x_src: Tensor, x_dst: Tensor) -> None:
        """Infer ``-1`` sizes from the first input (PyG's lazy ``Linear`` convention), then initialise."""
        reinit = []
        if _is_lazy(self.proj_q):
            self.proj_q(x_dst[:0])
            reinit.append(self.proj_q)
        if _is_lazy(self.proj_k):
            dummy = x_src.new_empty(0, x_src.size(-1) + (self.edge_dim or 0))
            self.proj_k(dummy)
            self.proj_v(dummy)
            reinit += [self.proj_k, self.proj_v]
        if self.lin_skip is not None and _is_lazy(self.lin_skip):
            self.lin_skip(x_dst[:0])
        with torch.no_grad():
            for lin in reinit:
                nn.init.xavier_uniform_(lin.weight)
                nn.init.zeros_(lin.bias)

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        x: Tensor | tuple[Tensor, Tensor],
        edge_index,
        edge_attr: Tensor | None = None,
        conf: Tensor | tuple[Tensor, Tensor] | None = None,
        edge_conf: Tensor | None = None,
        size: tuple[int, int] | None = None,
        return_attention_weights: bool | None = None,
    ):
        if self.edge_dim and edge_attr is None:
            raise ValueError("this layer was built with edge_dim; pass edge_attr")
        x_src, x_dst = _pair(x)
        conf_src, conf_dst = _pair(conf)
        per_edge = tuple(n for n, v in (("edge_attr", edge_attr), ("edge_conf", edge_conf)) if v is not None)
        edge_index, size = as_edge_index(edge_index, size, per_edge=per_edge, owner=type(self).__name__)
        if _is_lazy(self.proj_q) or _is_lazy(self.proj_k) or (self.lin_skip is not None
                                                              and _is_lazy(self.lin_skip)):
            self._materialize(x_src, x_dst)
        n_src = x_src.size(0) if size is None or size[0] is None else int(size[0])
        n_dst = x_dst.size(0) if size is None or size[1] is None else int(size[1])
        if conf_src is not None and conf_src.size(0) != n_src:
            raise ValueError(f"conf has {conf_src.size(0)} rows for {n_src} source nodes; for bipartite input pass "
                             f"conf=(conf_src, conf_dst)")
        if self.add_self_loops:
            if n_src != n_dst:
                raise ValueError("add_self_loops=True needs a homogeneous graph (as many source as target nodes)")
            edge_index, edge_attr, edge_conf = self._self_loops(edge_index, edge_attr, edge_conf, n_dst)

        H, d = self.heads, self.out_channels // self.heads
        q = self.proj_q(x_dst).view(-1, H, d)
        if self.message_mode == "edge":
            kx = vx = None
        else:
            kx, vx = self._node_kv(x_src)
            q = q * (1.0 / math.sqrt(d))  # the logit scale, folded into the (per-node) queries
        cx = None
        if conf_src is not None and self.proj_conf is not None and self.message_mode == "source_edge":
            cx = F.linear(conf_src, self.proj_conf.weight[:, : self.conf_channels], self.proj_conf.bias)
        if (self._can_fuse(conf, edge_conf, return_attention_weights) and x_src.size(0) == n_src
                and x_dst.size(0) == n_dst):  # (a size= that disagrees with x: propagate's error)
            f = self._src_channels()
            w_k = w_v = None
            if edge_attr is not None:
                w_k, w_v = self.proj_k.weight[:, f:], self.proj_v.weight[:, f:]
            agg, alpha = fused_attention(q, kx, vx, edge_attr, w_k, w_v, edge_index[0], edge_index[1], n_dst)
        else:
            agg = self.propagate(edge_index, q=q, kx=kx, vx=vx, x=(x_src, x_dst), edge_attr=edge_attr,
                                 conf=(conf_src, conf_dst), cx=cx, edge_conf=edge_conf, size=(n_src, n_dst))
            alpha, self._alpha = self._alpha, None
        out = self.w_concat(agg[..., :d].reshape(-1, self.out_channels))
        if self.lin_skip is not None:
            out = out + self.lin_skip(x_dst)
        new_conf = None
        if conf is not None:
            if conf_dst is None:
                raise ValueError("conf=(conf_src, None): give the target nodes' confidences too")
            if self.conf_update == "self":
                mass = agg[..., d]  # (N, H): dropout-perturbed attention mass, 1 in eval for nodes with in-edges
                has_in = torch.zeros(n_dst, dtype=torch.bool, device=out.device)
                has_in[edge_index[1]] = True
                mass = torch.where(has_in[:, None], mass, torch.ones_like(mass))
                new_conf = (conf_dst.view(-1, H, conf_dst.size(-1) // H) * mass[..., None]).reshape(conf_dst.shape)
            else:
                new_conf = agg[..., d:].reshape(-1, self.conf_channels)
        result = out if conf is None else (out, new_conf)
        if isinstance(return_attention_weights, bool) and return_attention_weights:
            return (*result, (edge_index, alpha)) if conf is not None else (out, (edge_index, alpha))
        return result

    def _can_fuse(self, conf, edge_conf, return_attention_weights) -> bool:
        """Whether :func:`fused_attention` may replace ``propagate``: the default path (``message="source_edge"``,
        no confidences, no active dropout), no message-passing hooks or explain mode that expect ``message()`` to
        run, and no request for the attention weights (the fused step returns them without a gradient)."""
        if self.message_mode != "source_edge" or conf is not None or edge_conf is not None:
            return False
        if self.training and self.dropout > 0 or return_attention_weights or self.explain:
            return False
        if torch.compiler.is_compiling():
            return False
        return not any((self._propagate_forward_pre_hooks, self._propagate_forward_hooks,
                        self._message_forward_pre_hooks, self._message_forward_hooks,
                        self._aggregate_forward_pre_hooks, self._aggregate_forward_hooks))

    def _self_loops(self, edge_index, edge_attr, edge_conf, n):
        """GATConv's self-loops: drop existing ones, add one per node with ``fill_value`` edge features."""
        keep = edge_index[0] != edge_index[1]
        edge_index = edge_index[:, keep]
        edge_attr = None if edge_attr is None else edge_attr[keep]
        edge_conf = None if edge_conf is None else edge_conf[keep]
        loops, edge_attr_l = add_self_loops_fn(edge_index, edge_attr, fill_value=self.fill_value, num_nodes=n)
        if edge_conf is not None:
            _, edge_conf = add_self_loops_fn(edge_index, edge_conf, fill_value=self.fill_value, num_nodes=n)
        return loops, edge_attr_l, edge_conf

    def _src_channels(self) -> int:
        """Columns of ``proj_k`` that multiply ``x_j`` (the rest multiply ``e_ij``)."""
        return self.proj_k.weight.size(1) - (self.edge_dim or 0)

    def _node_kv(self, x_src: Tensor) -> tuple[Tensor, Tensor]:
        """The per-node parts ``W^x x + b`` of the key and value projections."""
        f = self._src_channels()
        kx = F.linear(x_src, self.proj_k.weight[:, :f], self.proj_k.bias)
        vx = F.linear(x_src, self.proj_v.weight[:, :f], self.proj_v.bias)
        return kx, vx

    def message(self, q_i: Tensor, kx_j: Tensor | None, vx_j: Tensor | None, edge_attr: Tensor | None,
                conf_j: Tensor | None, cx_j: Tensor | None, edge_conf: Tensor | None, index: Tensor,
                ptr: Tensor | None, size_i: int | None) -> Tensor:
        H, d = self.heads, self.out_channels // self.heads
        if self.message_mode == "edge":
            # MDGD's absolute update: the shipped network's operations, unchanged.
            k = self.proj_k(edge_attr).view(-1, H, d)
            v = self.proj_v(edge_attr).view(-1, H, d)
            logit = (q_i * k).sum(-1) / math.sqrt(d)  # (E, H)
        else:
            if edge_attr is not None:
                f = self._src_channels()
                kx_j = torch.addmm(kx_j, edge_attr, self.proj_k.weight[:, f:].t())
                vx_j = torch.addmm(vx_j, edge_attr, self.proj_v.weight[:, f:].t())
            v = vx_j.view(-1, H, d)
            logit = (q_i * kx_j.view(-1, H, d)).sum(-1)  # q carries 1/sqrt(d)
        gate = None
        if edge_conf is not None and self.proj_rel_c is not None:
            gate = torch.sigmoid(self.proj_rel_c(edge_conf))
        if conf_j is not None and self.proj_abs_c is not None:
            g = torch.sigmoid(self.proj_abs_c(conf_j))
            gate = g if gate is None else gate * g
        if gate is not None:
            logit = logit * gate
        alpha = softmax(logit, index, ptr, size_i)
        self._alpha = alpha
        alpha = F.dropout(alpha, p=self.dropout, training=self.training)
        parts = [v * alpha[..., None]]
        if conf_j is not None:
            if self.conf_update == "self":
                parts.append(alpha[..., None])
            else:
                parts.append(self._conf_message(conf_j, cx_j, edge_conf).view(-1, H, self.conf_channels // H)
                             * alpha[..., None])
        return torch.cat(parts, -1) if len(parts) > 1 else parts[0]

    def _conf_message(self, conf_j: Tensor, cx_j: Tensor | None, edge_conf: Tensor | None) -> Tensor:
        """``W_c [c_j || c_ij] + b`` per edge (``W_c c_j + b`` without edge confidences)."""
        C = self.conf_channels
        use_edge = edge_conf is not None and self.edge_conf_channels is not None
        if use_edge and conf_j.size(-1) + edge_conf.size(-1) != self.proj_conf.in_features:
            raise ValueError(f"conf_update='aggregate' expects node and edge confidences of total size "
                             f"{self.proj_conf.in_features}, got {conf_j.size(-1)} + {edge_conf.size(-1)}")
        if not use_edge and conf_j.size(-1) != C:
            raise ValueError(f"conf has {conf_j.size(-1)} columns, the layer was built with conf_channels={C}")
        if self.message_mode == "edge":
            if use_edge:  # the shipped network's operation, unchanged
                return self.proj_conf(torch.cat((conf_j, edge_conf), -1))
            return F.linear(conf_j, self.proj_conf.weight[:, :C], self.proj_conf.bias)
        if use_edge:
            return torch.addmm(cx_j, edge_conf, self.proj_conf.weight[:, C:].t())
        return cx_j

    def __repr__(self) -> str:
        opts = [f"heads={self.heads}", f"edge_dim={self.edge_dim}", f"conf_channels={self.conf_channels}",
                f"edge_conf_channels={self.edge_conf_channels}", f"message={self.message_mode!r}",
                f"conf_update={self.conf_update!r}"]
        if self.root_weight:
            opts.append("root_weight=True")
        if self.add_self_loops:
            opts.append("add_self_loops=True")
        return f"{self.__class__.__name__}({self.in_channels}, {self.out_channels}, {', '.join(opts)})"
