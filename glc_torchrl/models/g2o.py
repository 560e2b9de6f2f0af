"""G2O (graph to output), the paper's Sec. II-A network, dense and batched for tiny fixed graphs.

Each of the ``L`` layers computes, per node type ``t``::

    Z_t <- ReLU( sum_{edge types (s, r, t)} GAT_{(s, r, t)}(Z_s, Z_t, e_{(s, r, t)})  +  Linear_t(Z_t) )

and ``phi = Z`` after the last layer (ReLU included, as the paper's Eq. for Z_L).

**GAT per edge type** is exactly PyG's ``GATConv((F_src, F_dst), C, heads=H, concat=True,
edge_dim=D, add_self_loops=False, negative_slope=0.2, dropout=0, bias=True)``::

    x'_j = W_src x_j,  x'_i = W_dst x_i              (per head h: [C] slices of [H*C])
    e_ij^h = LeakyReLU_0.2( a_src^h . x'_j^h + a_dst^h . x'_i^h + a_edge^h . (W_e e_ij)^h )
    alpha_ij^h = softmax of e_ij^h over the incoming edges j -> i of THIS edge type
    out_i = ||_h sum_j alpha_ij^h x'_j^h  + bias        (heads concatenated: H*C = layer width)

and the outputs of all edge types that end in the same node type are summed (PyG's
``HeteroConv(..., aggr="sum")``; each edge type keeps its own bias, as there). Source and
destination transforms are separate (``lin_src``, ``lin_dst``) also when the source and destination
types coincide, i.e. the ``(F_src, F_dst)`` tuple form of ``GATConv``. A destination node with no
incoming edge of a type gets only that type's bias (as in PyG).

**"Linear((Z)^f)"** (open in the paper, see /work/shared/paper/README.md): read as a per-node linear
skip, one ``nn.Linear(F_t, width)`` (with bias) per node type, shared by the nodes of that type --
the common GAT + Linear pattern (PyG's GAT examples, ``GATConv(..., residual=True)`` with a bias).
The alternative reading (one linear map of the flattened N x F node matrix reshaped to N x M) is
not implemented.

**Edge types without features** (the paper's actuator <-> actuator edges) use ``edge_dim = 0``:
no edge term in the logits (``GATConv(edge_dim=None)``). A learned constant edge feature would be
equivalent: a term that is the same on every edge of a type cancels in that type's softmax. For the
same reason a CONSTANT edge feature such as the paper's sampling period ``t_s`` on the
actuator -> wheel and current -> desired edges has no effect at all on the output (kept for
fidelity); only edge features that differ between the incoming edges of a node (the wheel
distances) change the attention.

**Layout.** Node features ``x[type]``: ``[*batch, n_type, F_type]``; edge features
``edge_attr[(src, name, dst)]``: ``[*batch, n_edges, edge_dim]`` or a constant ``[n_edges, edge_dim]``
(broadcast), edge order as in the spec. The adjacency is constant (index buffers + a dense
destination x edge mask), so there is no scatter, no python loop over the batch and no
data-dependent control flow; the module is pure (no in-place op on its inputs) and works under
``torch.func.functional_call`` + ``torch.func.vmap``. ``make_ensemble`` / ``ensemble_forward``
run E independent copies of the weights in one call (the recipe is in their docstrings).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import torch
from torch import Tensor, nn
from torch.nn import functional as F

__all__ = [
    "EdgeType",
    "HeteroGraphSpec",
    "HeteroGATLayer",
    "G2O",
    "flatten_nodes",
    "edge_key",
    "make_ensemble",
    "ensemble_forward",
]

EdgeType = tuple[str, str, str]

#: logit added to the (destination, edge) pairs that are not incident: exp() of it is exactly 0
#: in float32 and float64, and it cannot overflow float32 when a logit is added
_MASKED_LOGIT = -1.0e30


def edge_key(edge_type: EdgeType) -> str:
    """ModuleDict-safe name of an edge type: ``"src__name__dst"``."""
    return "__".join(edge_type)


@dataclass(frozen=True)
class HeteroGraphSpec:
    """A fixed heterogeneous graph.

    ``node_types``: ``{type: (n_nodes, feature_dim)}`` (insertion order is the canonical order).
    ``edge_types``: ``{(src_type, name, dst_type): ((src_idx, dst_idx), ...)}`` -- directed edges,
    indices within the node types; the listed order is the order of the edge features.
    ``edge_dims``: ``{edge_type: edge_dim}`` (0 or missing: no edge feature).
    """

    node_types: Mapping[str, tuple[int, int]]
    edge_types: Mapping[EdgeType, tuple[tuple[int, int], ...]]
    edge_dims: Mapping[EdgeType, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for et, pairs in self.edge_types.items():
            if len(et) != 3:
                raise ValueError(f"edge type {et!r} must be (src_type, name, dst_type)")
            s, _, d = et
            if s not in self.node_types or d not in self.node_types:
                raise ValueError(f"edge type {et!r} refers to an unknown node type")
            if len(pairs) == 0:
                raise ValueError(f"edge type {et!r} has no edges")
            ns, nd = self.node_types[s][0], self.node_types[d][0]
            for i, j in pairs:
                if not (0 <= i < ns and 0 <= j < nd):
                    raise ValueError(f"edge ({i}, {j}) of {et!r} out of range ({ns}, {nd})")
        for et in self.edge_dims:
            if et not in self.edge_types:
                raise ValueError(f"edge_dims names an unknown edge type {et!r}")

    def num_nodes(self, node_type: str) -> int:
        return self.node_types[node_type][0]

    def feature_dim(self, node_type: str) -> int:
        return self.node_types[node_type][1]

    def num_edges(self, edge_type: EdgeType) -> int:
        return len(self.edge_types[edge_type])

    def edge_dim(self, edge_type: EdgeType) -> int:
        return int(self.edge_dims.get(edge_type, 0))

    def edge_index(self, edge_type: EdgeType) -> Tensor:
        """``[2, n_edges]`` int64 (row 0 source, row 1 destination), PyG's layout."""
        return torch.tensor(self.edge_types[edge_type], dtype=torch.long).reshape(-1, 2).t().contiguous()

    @property
    def total_nodes(self) -> int:
        return sum(n for n, _ in self.node_types.values())


def _glorot_(t: Tensor) -> Tensor:
    """PyG's ``glorot``: U(-a, a), a = sqrt(6 / (size(-2) + size(-1)))."""
    a = math.sqrt(6.0 / (t.size(-2) + t.size(-1)))
    with torch.no_grad():
        return t.uniform_(-a, a)


class _GATEdge(nn.Module):
    """The parameters of one edge type's GAT (names as PyG's GATConv, for weight copying)."""

    def __init__(self, f_src: int, f_dst: int, heads: int, channels: int, edge_dim: int):
        super().__init__()
        hc = heads * channels
        self.heads, self.channels, self.edge_dim = heads, channels, edge_dim
        self.lin_src = nn.Linear(f_src, hc, bias=False)
        self.lin_dst = nn.Linear(f_dst, hc, bias=False)
        self.att_src = nn.Parameter(torch.empty(1, heads, channels))
        self.att_dst = nn.Parameter(torch.empty(1, heads, channels))
        if edge_dim > 0:
            self.lin_edge = nn.Linear(edge_dim, hc, bias=False)
            self.att_edge = nn.Parameter(torch.empty(1, heads, channels))
        else:
            self.lin_edge = None
            self.register_parameter("att_edge", None)
        self.bias = nn.Parameter(torch.empty(hc))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for lin in (self.lin_src, self.lin_dst, self.lin_edge):
            if lin is not None:
                nn.init.xavier_uniform_(lin.weight)
        for att in (self.att_src, self.att_dst, self.att_edge):
            if att is not None:
                _glorot_(att)
        nn.init.zeros_(self.bias)


class HeteroGATLayer(nn.Module):
    """One G2O layer: ReLU(sum over edge types of GAT + per-node-type Linear skip)."""

    def __init__(self, spec: HeteroGraphSpec, in_dims: Mapping[str, int], out_dim: int, heads: int,
                 negative_slope: float = 0.2):
        super().__init__()
        if out_dim % heads != 0:
            raise ValueError(f"layer width {out_dim} is not a multiple of heads={heads}")
        self.spec = spec
        self.heads, self.channels, self.out_dim = heads, out_dim // heads, out_dim
        self.negative_slope = negative_slope
        self.edge_types: list[EdgeType] = list(spec.edge_types)
        self._has_empty: dict[str, bool] = {}
        self.gat = nn.ModuleDict()
        for et in self.edge_types:
            s, _, d = et
            self.gat[edge_key(et)] = _GATEdge(in_dims[s], in_dims[d], heads, self.channels, spec.edge_dim(et))
            idx = spec.edge_index(et)
            nd = spec.num_nodes(d)
            # dense [n_dst, n_edges] incidence: edge e ends in node i
            mask = torch.zeros(nd, idx.shape[1], dtype=torch.bool)
            mask[idx[1], torch.arange(idx.shape[1])] = True
            self.register_buffer(f"src_{edge_key(et)}", idx[0].clone(), persistent=False)
            self.register_buffer(f"dst_{edge_key(et)}", idx[1].clone(), persistent=False)
            # additive mask: 0 on the edges into node i, a large negative number elsewhere (float
            # buffer: it follows the module's dtype); a python flag (static) says whether some
            # destination has no incoming edge (its softmax row is then zeroed)
            neg = torch.where(mask, 0.0, _MASKED_LOGIT).unsqueeze(-1)  # [n_dst, n_e, 1]
            self.register_buffer(f"neg_{edge_key(et)}", neg, persistent=False)
            self.register_buffer(f"mask_{edge_key(et)}", mask.unsqueeze(-1).to(torch.get_default_dtype()),
                                 persistent=False)
            self._has_empty[edge_key(et)] = bool((~mask.any(dim=1)).any())
        self.skip = nn.ModuleDict({t: nn.Linear(in_dims[t], out_dim) for t in spec.node_types})

    def _gat(self, et: EdgeType, x_src: Tensor, x_dst: Tensor, e: Tensor | None) -> Tensor:
        k = edge_key(et)
        p: _GATEdge = self.gat[k]  # type: ignore[assignment]
        src = getattr(self, f"src_{k}")
        dst = getattr(self, f"dst_{k}")
        H, C = self.heads, self.channels
        xs = F.linear(x_src, p.lin_src.weight).unflatten(-1, (H, C))  # [..., n_src, H, C]
        xd = F.linear(x_dst, p.lin_dst.weight).unflatten(-1, (H, C))  # [..., n_dst, H, C]
        a_s = (xs * p.att_src).sum(-1)  # [..., n_src, H]
        a_d = (xd * p.att_dst).sum(-1)  # [..., n_dst, H]
        logit = a_s.index_select(-2, src) + a_d.index_select(-2, dst)  # [..., n_e, H]
        if p.lin_edge is not None:
            if e is None:
                raise KeyError(f"edge type {et!r} needs edge features of dim {p.edge_dim}")
            ee = F.linear(e, p.lin_edge.weight).unflatten(-1, (H, C))  # [(...,) n_e, H, C]
            logit = logit + (ee * p.att_edge).sum(-1)
        logit = F.leaky_relu(logit, self.negative_slope)
        # softmax over the incoming edges of each destination, dense [..., n_dst, n_e, H]
        alpha = torch.softmax(logit.unsqueeze(-3) + getattr(self, f"neg_{k}"), dim=-2)
        if self._has_empty[k]:
            alpha = alpha * getattr(self, f"mask_{k}")  # a row without edges -> 0 (PyG: bias only)
        msg = xs.index_select(-3, src)  # [..., n_e, H, C]
        out = (alpha.unsqueeze(-1) * msg.unsqueeze(-4)).sum(-3)  # [..., n_dst, H, C]
        return out.flatten(-2) + p.bias

    def forward(self, x: Mapping[str, Tensor], edge_attr: Mapping[EdgeType, Tensor]) -> dict[str, Tensor]:
        out: dict[str, Tensor] = {t: self.skip[t](x[t]) for t in self.spec.node_types}
        for et in self.edge_types:
            s, _, d = et
            out[d] = out[d] + self._gat(et, x[s], x[d], edge_attr.get(et))
        return {t: torch.relu(v) for t, v in out.items()}


class G2O(nn.Module):
    """The paper's G2O on a fixed heterogeneous graph.

    ``G2O(spec, hidden_dim, heads, num_layers, out_dim)``: layers 1..L-1 have width ``hidden_dim``,
    layer L has width ``out_dim`` (= the paper's M); each width must be a multiple of ``heads``
    (``heads`` heads of ``width // heads`` channels, concatenated).

    ``forward(x, edge_attr)`` -> ``{node_type: [*batch, n_type, out_dim]}`` (phi, after the last
    ReLU). ``x[type]``: ``[*batch, n_type, F_type]``; ``edge_attr[edge_type]``:
    ``[*batch, n_edges, edge_dim]`` or ``[n_edges, edge_dim]``; edge types with ``edge_dim == 0``
    need no entry.
    """

    def __init__(self, spec: HeteroGraphSpec, hidden_dim: int, heads: int, num_layers: int, out_dim: int,
                 negative_slope: float = 0.2):
        super().__init__()
        if num_layers < 1:
            raise ValueError("num_layers must be >= 1")
        self.spec = spec
        self.out_dim = out_dim
        dims = {t: f for t, (_, f) in spec.node_types.items()}
        layers = []
        for l in range(num_layers):
            width = out_dim if l == num_layers - 1 else hidden_dim
            layers.append(HeteroGATLayer(spec, dims, width, heads, negative_slope))
            dims = {t: width for t in spec.node_types}
        self.layers = nn.ModuleList(layers)

    def forward(self, x: Mapping[str, Tensor], edge_attr: Mapping[EdgeType, Tensor] | None = None
                ) -> dict[str, Tensor]:
        edge_attr = {} if edge_attr is None else edge_attr
        z: Mapping[str, Tensor] = x
        for layer in self.layers:
            z = layer(z, edge_attr)
        return dict(z)


def flatten_nodes(phi: Mapping[str, Tensor], order: Sequence[str]) -> Tensor:
    """The paper's ``(phi)^f``: ``[*batch, sum_t n_t * M]``, node types in ``order``, nodes in spec order."""
    return torch.cat([phi[t].flatten(-2) for t in order], dim=-1)


# ----------------------------------------------------------------------------------------------
# E independent learners in one call (torch.func)
# ----------------------------------------------------------------------------------------------


def make_ensemble(module_factory: Callable[[], nn.Module], E: int
                  ) -> tuple[nn.Module, dict[str, Tensor], dict[str, Tensor]]:
    """E independently initialised copies of ``module_factory()``, parameters stacked.

    Returns ``(base, params, buffers)``: ``base`` is a stateless skeleton (parameters on the
    ``meta`` device), ``params[name]`` is ``[E, *shape]`` (leaf tensors with ``requires_grad``;
    hand ``params.values()`` to one optimiser -- the learners share no parameter, so their
    gradients stay independent and element-wise optimisers such as Adam behave as E separate
    ones), ``buffers`` are the (constant, identical) buffers of one copy, not stacked.

    Recipe (what ``ensemble_forward`` does)::

        params, _ = torch.func.stack_module_state(models)
        f = lambda p, *a: torch.func.functional_call(base, (p, buffers), a)
        out = torch.func.vmap(f, in_dims=(0, None, None))(params, x, edge_attr)
    """
    if E < 1:
        raise ValueError("E must be >= 1")
    models = [module_factory() for _ in range(E)]
    params, _ = torch.func.stack_module_state(models)
    buffers = {k: v.detach().clone() for k, v in models[0].named_buffers()}
    base = copy.deepcopy(models[0]).to("meta")
    return base, params, buffers


def ensemble_forward(base: nn.Module, params: Mapping[str, Tensor], buffers: Mapping[str, Tensor], *args,
                     in_dims: int | None | Sequence[int | None] = None, **kwargs):
    """Run the E learners of ``make_ensemble`` in one vmapped call.

    ``args`` are the module's forward arguments (pytrees: dicts of tensors are fine). ``in_dims``:
    ``None`` (default) -- every learner sees the same inputs; ``0`` -- inputs carry a leading [E]
    dimension (learner e sees ``args[...][e]``); or one entry per positional arg. ``kwargs`` are
    passed unbatched. Outputs get a leading [E] dimension.
    """
    if in_dims is None or isinstance(in_dims, int):
        arg_dims = tuple(in_dims for _ in args)
    else:
        arg_dims = tuple(in_dims)
        if len(arg_dims) != len(args):
            raise ValueError("in_dims needs one entry per positional argument")
    bufs = dict(buffers)

    def f(p, *a):
        return torch.func.functional_call(base, (p, bufs), a, kwargs)

    return torch.func.vmap(f, in_dims=(0, *arg_dims))(dict(params), *args)
