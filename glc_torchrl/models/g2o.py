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
``torch.func.functional_call`` + ``torch.func.vmap`` (the online learners run E copies of the
weights that way, ``glc_torchrl.learning``). Gradients come from autograd.

**One computation for all edge types.** ``G2O.forward`` runs every layer as a few large ops
(``FusedG2OLayout``: the parameters -- stored per edge type with PyG's names, ``_GATEdge`` --
gathered into per-layer blocks, one batched matmul over the node types, one gather for all
attention logits, one masked softmax for all (edge type, destination) groups, one matmul for all
messages). It equals PyG's ``HeteroConv`` of ``GATConv`` to float rounding (tests/test_g2o.py).
Featured edge types of different widths are padded to the widest with zero weights.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, NamedTuple, Sequence

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

__all__ = [
    "EdgeType",
    "HeteroGraphSpec",
    "HeteroGATLayer",
    "G2O",
    "FLAT_WEIGHTS",
    "flatten_nodes",
    "edge_key",
    "FusedG2OLayout",
    "FusedLayer",
    "FusedConsts",
    "fused_layer",
]

EdgeType = tuple[str, str, str]

#: logit added to the (destination, edge) pairs that are not incident: exp() of it is exactly 0
#: in float32 and float64, and it cannot overflow float32 when a logit is added
_MASKED_LOGIT = -1.0e30


#: the buffer under which a G2O takes its parameters as one flat vector (``G2O.forward``)
FLAT_WEIGHTS = "flat_weights"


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
    """The parameters of one G2O layer: a GAT per edge type (``gat[edge_key]``, PyG's names) and a
    per-node-type Linear skip (``skip[type]``); ``G2O.forward`` computes it (``fused_layer``)."""

    def __init__(self, spec: HeteroGraphSpec, in_dims: Mapping[str, int], out_dim: int, heads: int,
                 negative_slope: float = 0.2):
        super().__init__()
        if out_dim % heads != 0:
            raise ValueError(f"layer width {out_dim} is not a multiple of heads={heads}")
        self.heads, self.channels, self.out_dim = heads, out_dim // heads, out_dim
        self.negative_slope = negative_slope
        self.gat = nn.ModuleDict({edge_key(et): _GATEdge(in_dims[et[0]], in_dims[et[2]], heads, self.channels,
                                                         spec.edge_dim(et)) for et in spec.edge_types})
        self.skip = nn.ModuleDict({t: nn.Linear(in_dims[t], out_dim) for t in spec.node_types})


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
        self._fused = fz = FusedG2OLayout(self)
        self._fz_refs = [(self.get_submodule(n.rpartition(".")[0]), n.rpartition(".")[2]) for n in fz.param_names]
        self.register_buffer("_fz_pad", fz.pad_index.clone(), persistent=False)
        #: the parameters as one vector [P] (``named_parameters`` order), where a caller has them so:
        #: ``torch.func.functional_call`` may pass it under this name (``FlatLayout.unflatten`` does),
        #: and the forward reads it instead of concatenating its parameters. Empty otherwise.
        self.register_buffer(FLAT_WEIGHTS, torch.empty(0), persistent=False)
        for li, c in enumerate(fz.layers):
            for k in FusedConsts._fields:
                v = getattr(c, k)
                v = v.to(torch.get_default_dtype()) if k in FusedConsts.FLOAT else v.clone()
                self.register_buffer(f"_fz_{k}{li}", v, persistent=False)

    def forward(self, x: Mapping[str, Tensor], edge_attr: Mapping[EdgeType, Tensor] | None = None
                ) -> dict[str, Tensor]:
        edge_attr = {} if edge_attr is None else edge_attr
        fz = self._fused
        t0, nt0, _ = fz.node_info[0]
        batch = x[t0].shape[:-2]
        R = math.prod(batch)
        X = fz.nodes({t: x[t].reshape(R, n, x[t].shape[-1]) for t, n, _ in fz.node_info}, 1, R)
        Eall = fz.edges(edge_attr, 1, R)
        ts = [getattr(self, FLAT_WEIGHTS)]
        if ts[0].shape[-1] != fz.P:  # no flat vector given: the parameters themselves
            ts = [getattr(m, n).reshape(-1) for m, n in self._fz_refs]
        flat = torch.cat(ts + [ts[0].new_zeros(1)])  # the last entry: what the blocks read where no weight is
        blocks = fz.split(flat.index_select(0, self._fz_pad).unsqueeze(0))
        consts = [FusedConsts(*(getattr(self, f"_fz_{k}{li}") for k in FusedConsts._fields))
                  for li in range(len(fz.layers))]
        Z = fz.run(blocks, X, Eall, consts)  # [1, R, T, n, M]
        return {t: Z[0, :, ti, :n].reshape(*batch, n, self.out_dim) for ti, (t, n, _) in enumerate(fz.node_info)}


# ----------------------------------------------------------------------------------------------
# The fused computation (what G2O.forward runs)
# ----------------------------------------------------------------------------------------------


@dataclass
class FusedLayer:
    """Static structure of one layer in the fused layout (see ``FusedG2OLayout``)."""

    T: int  # node types
    n: int  # nodes per type (padded)
    F: int  # input width (padded)
    W: int  # output width
    H: int
    C: int
    S: int  # attention slots per node type: its edge types as a source, then as a destination
    n_e: int  # edges of all types (spec order)
    G: int  # (edge type, destination node) softmax groups
    D: int  # edge feature width (0: no featured edge type)
    slope: float
    neg: Tensor  # [G, 1, n_e]: 0 on the edges of group g, _MASKED_LOGIT elsewhere
    msg_idx: Tensor  # [n_e] (source node, source slot) in the [T*n*S] table
    edge_k: Tensor  # [n_e] index of the edge's type among the featured ones (0 if featureless)
    dst_idx: Tensor  # [n_e] (destination node, destination slot) in the [T*n*S] table
    dst_mask: Tensor  # [T*n, n_e]: 1 at the edge's destination node


class FusedConsts(NamedTuple):
    """A layer's constant tensors (``FusedG2OLayout.consts``). The sum of an edge's source and
    destination logits is two gathers (``msg_idx``, ``dst_idx``) of the per-slot logits, and the
    softmax weights reach their destination node through ``dst_mask``: every edge belongs to one
    (edge type, destination) group and every group to one node."""

    neg: Tensor
    msg_idx: Tensor
    edge_k: Tensor
    dst_idx: Tensor
    dst_mask: Tensor

    #: the floating-point fields (the rest are indices)
    FLOAT = ("neg", "dst_mask")


class FusedG2OLayout:
    """The whole of a G2O layer as a few large ops (the maths of ``HeteroGATLayer``, reordered).

    Parameters are gathered (one ``index_select`` of the flat parameter vector, entries that do not
    exist read a constant 0) into, per layer: ``W [T, F, S*HC + W]`` -- per node type the source
    or destination transform of each edge type it takes part in (its attention *slots*) and its
    skip Linear; ``att [T, S, H, C]`` the matching attention vectors; ``bias [T, 1 + K, W]`` its skip
    bias and the biases of the edge types that end in it; ``we [K_e, H, C, D]``, ``ae [K_e, H, C]``
    the edge transforms and attention vectors of the featured edge types. Node types are padded
    to the same node count and width with zeros (padded nodes are never read). One layer then is::

        P      = X @ W                                     (one bmm over the node types)
        a      = (P_slots * att).sum(C)                    (source / destination logits, all slots)
        logit  = inc @ a + e . (W_e^T a_e)                 (a_src + a_dst + a_edge of every edge)
        alpha  = softmax over each (edge type, destination) group (one masked softmax)
        out    = sg @ alpha, then alpha @ (P_slots of the sources)   (one matmul for all messages)

    where ``inc @ a`` and ``sg @ alpha`` (0/1 matrices) run as gathers (``FusedConsts``: the same
    numbers, two resp. one non-zero term per sum)
        Z      = ReLU(out + P_skip + skip bias + sum of the edge types' biases)

    equal to the per-edge-type computation up to float rounding (the edge term is
    ``e . (W_e^T a_e)`` instead of ``(W_e e) . a_e``; sums run in another order).
    ``param_names`` are the G2O's parameter names in ``named_parameters`` order (the flat vector).
    Featured edge types of different widths are padded to the widest (their extra weights read 0).
    """

    def __init__(self, g2o: "G2O"):
        spec = g2o.spec
        named = list(g2o.named_parameters())
        self.param_names = [k for k, _ in named]
        shapes = {k: tuple(p.shape) for k, p in named}
        offsets = dict(zip(self.param_names, np.cumsum([0] + [p.numel() for _, p in named[:-1]]).tolist()))
        self.P = int(sum(p.numel() for _, p in named))
        zero = self.P

        def index_of(name: str) -> np.ndarray:
            shp = shapes[name]
            return int(offsets[name]) + np.arange(int(np.prod(shp))).reshape(shp)

        types = list(spec.node_types)
        ets = list(spec.edge_types)
        T = len(types)
        n = max(spec.num_nodes(t) for t in types)
        self.types, self.n = types, n
        self.node_info = [(t, spec.num_nodes(t), spec.feature_dim(t)) for t in types]
        feat = [et for et in ets if spec.edge_dim(et) > 0]
        # featured edge types of different widths: every one padded to the widest (zero weights)
        D = max((spec.edge_dim(et) for et in feat), default=0)
        self.D = D
        self.edge_info = [(et, spec.num_edges(et), spec.edge_dim(et)) for et in ets]
        self.n_e = sum(spec.num_edges(et) for et in ets)
        blocks: list[tuple[str, tuple[int, ...], np.ndarray]] = []
        self.layers: list[FusedLayer] = []
        for li, layer in enumerate(g2o.layers):
            pre = f"layers.{li}."
            H, C, W = layer.heads, layer.channels, layer.out_dim
            HC = H * C
            in_dims = [shapes[pre + f"skip.{t}.weight"][1] for t in types]
            Fm = max(in_dims)
            slots = [[("src", et) for et in ets if et[0] == t] + [("dst", et) for et in ets if et[2] == t]
                     for t in types]
            S = max(1, max(len(sl) for sl in slots))
            Wb = np.full((T, Fm, S * HC + W), zero, dtype=np.int64)
            att = np.full((T, S, H, C), zero, dtype=np.int64)
            bias = np.full((T, 1 + len(ets), W), zero, dtype=np.int64)
            for ti, t in enumerate(types):
                Ft = in_dims[ti]
                for si, (role, et) in enumerate(slots[ti]):
                    k = edge_key(et)
                    Wb[ti, :Ft, si * HC:(si + 1) * HC] = index_of(pre + f"gat.{k}.lin_{role}.weight").T
                    att[ti, si] = index_of(pre + f"gat.{k}.att_{role}").reshape(H, C)
                Wb[ti, :Ft, S * HC:] = index_of(pre + f"skip.{t}.weight").T
                bias[ti, 0] = index_of(pre + f"skip.{t}.bias")
                for ki, et in enumerate(ets):
                    if et[2] == t:
                        bias[ti, 1 + ki] = index_of(pre + f"gat.{edge_key(et)}.bias")
            blocks += [(f"W{li}", Wb.shape, Wb), (f"att{li}", att.shape, att), (f"bias{li}", bias.shape, bias)]
            if feat:
                we = np.full((len(feat), H, C, D), zero, dtype=np.int64)
                for k, et in enumerate(feat):
                    d_k = spec.edge_dim(et)
                    we[k, ..., :d_k] = index_of(pre + f"gat.{edge_key(et)}.lin_edge.weight").reshape(H, C, d_k)
                ae = np.stack([index_of(pre + f"gat.{edge_key(et)}.att_edge").reshape(H, C) for et in feat])
                blocks += [(f"we{li}", we.shape, we), (f"ae{li}", ae.shape, ae)]
            slot_of = {(ti, role, et): si for ti in range(T) for si, (role, et) in enumerate(slots[ti])}
            pairs, groups, edge_group, edge_k = [], {}, [], []
            for et in ets:
                s_t, d_t = types.index(et[0]), types.index(et[2])
                for i_s, i_d in spec.edge_types[et]:
                    pairs.append(((s_t * n + i_s) * S + slot_of[(s_t, "src", et)],
                                  (d_t * n + i_d) * S + slot_of[(d_t, "dst", et)]))
                    edge_group.append(groups.setdefault((et, d_t * n + i_d), len(groups)))
                    edge_k.append(feat.index(et) if et in feat else 0)
            n_e, G = len(pairs), len(groups)
            neg = torch.full((G, 1, n_e), _MASKED_LOGIT, dtype=torch.float64)
            for e, g in enumerate(edge_group):
                neg[g, 0, e] = 0.0
            sg = torch.zeros(T * n, G, dtype=torch.float64)
            for (_, node), g in groups.items():
                sg[node, g] = 1.0
            dst_mask = sg[:, edge_group].clone()  # [T*n, n_e]
            self.layers.append(FusedLayer(
                T=T, n=n, F=Fm, W=W, H=H, C=C, S=S, n_e=n_e, G=G, D=D, slope=float(layer.negative_slope),
                neg=neg, msg_idx=torch.tensor([a for a, _ in pairs]), edge_k=torch.tensor(edge_k),
                dst_idx=torch.tensor([b for _, b in pairs]), dst_mask=dst_mask))
        self.block_names = [b[0] for b in blocks]
        self.block_shapes = [tuple(b[1]) for b in blocks]
        self.block_sizes = [int(np.prod(b[1])) for b in blocks]
        self.block_index = np.concatenate([b[2].reshape(-1) for b in blocks]).astype(np.int64)  # zero slot: P
        self.pad_index = torch.from_numpy(self.block_index.copy())

    def consts(self, dtype: torch.dtype = torch.float32) -> list[FusedConsts]:
        """Per layer its ``FusedConsts`` (floating-point ones in ``dtype``)."""
        return [FusedConsts(*(getattr(c, k).to(dtype) if k in FusedConsts.FLOAT else getattr(c, k)
                              for k in FusedConsts._fields)) for c in self.layers]

    def split(self, eng: Tensor) -> dict[str, Tensor]:
        """Gathered parameters ``[E, sum(block sizes)]`` -> blocks ``{name: [E, *shape]}`` (views)."""
        E = eng.shape[0]
        return {k: part.view(E, *s) for k, s, part in
                zip(self.block_names, self.block_shapes, eng.split(self.block_sizes, dim=1))}

    def nodes(self, x: Mapping[str, Tensor], E: int, R: int) -> Tensor:
        """``{type: [E*R, n_t, F_t]}`` -> ``[E, R, T, n, F]`` (zero padded)."""
        L0 = self.layers[0]
        parts = []
        for t, nt, _ in self.node_info:
            v = x[t]
            pad_f, pad_n = L0.F - v.shape[-1], self.n - nt
            parts.append(F.pad(v, (0, pad_f, 0, pad_n)) if (pad_f or pad_n) else v)
        return torch.stack(parts, dim=1).view(E, R, L0.T, self.n, L0.F)

    def edges(self, edge_attr: Mapping[EdgeType, Tensor], E: int, R: int) -> Tensor | None:
        """Edge features of every edge type in spec order, ``[E, R, n_e, D]`` (0 on featureless types);
        each ``[E*R, n_e_k, D]`` or a constant ``[n_e_k, D]``."""
        if self.D == 0:
            return None
        parts = []
        ref = None
        for et, ne, d in self.edge_info:
            if d > 0:
                if et not in edge_attr:
                    raise KeyError(f"edge type {et!r} needs edge features of dim {d}")
                v = edge_attr[et]
                v = v.expand(E * R, ne, d) if v.dim() == 2 else v.reshape(E * R, ne, d)
                ref = v
                parts.append(F.pad(v, (0, self.D - d)) if d < self.D else v)
            else:
                parts.append(None)
        z = {ne: ref.new_zeros(E * R, ne, self.D) for _, ne, d in self.edge_info if d == 0}
        parts = [z[ne] if p is None else p for p, (_, ne, _) in zip(parts, self.edge_info)]
        return torch.cat(parts, dim=1).view(E, R, self.n_e, self.D)

    def run(self, blocks: Mapping[str, Tensor], X: Tensor, Eall: Tensor | None,
            consts: Sequence[tuple[Tensor, ...]]) -> Tensor:
        """``X [E, R, T, n, F]`` -> phi ``[E, R, T, n, M]``."""
        for li, L in enumerate(self.layers):
            X = fused_layer(L, consts[li], blocks[f"W{li}"], blocks[f"att{li}"], blocks[f"bias{li}"],
                            blocks.get(f"we{li}"), blocks.get(f"ae{li}"), X, Eall)
        return X


def fused_layer(L: FusedLayer, consts: tuple[Tensor, ...], Wb: Tensor, att: Tensor, bias: Tensor,
                we: Tensor | None, ae: Tensor | None, X: Tensor, Eall: Tensor | None) -> Tensor:
    """One G2O layer on ``X [E, R, T, n, F]`` with blocks ``[E, ...]`` (``FusedG2OLayout``)."""
    neg, msg_idx, edge_k = consts.neg, consts.msg_idx, consts.edge_k
    E, R = X.shape[0], X.shape[1]
    T, n, S, H, C, W = L.T, L.n, L.S, L.H, L.C, L.W
    HC, SH = H * C, S * H * C
    if R == 1:
        P = torch.bmm(X.reshape(E * T, n, L.F), Wb.reshape(E * T, L.F, SH + W)).view(E, 1, T, n, SH + W)
    else:
        P = torch.einsum("ertnf,etfc->ertnc", X, Wb)
    PS = P[..., :SH].reshape(E, R, T * n * S, HC)
    PS7 = PS.view(E, R, T, n, S, H, C)
    att7 = att.view(E, 1, T, 1, S, H, C)
    a = (PS7 * att7).sum(-1).view(E, R, T * n * S, H)
    logit = a.index_select(2, msg_idx) + a.index_select(2, consts.dst_idx)  # inc @ a: [E, R, n_e, H]
    if we is not None:
        w = (we * ae.unsqueeze(-1)).sum(-2).index_select(1, edge_k)  # [E, n_e, H, D]
        if L.D == 1:
            logit = logit + Eall * w.view(E, 1, L.n_e, H)
        else:
            logit = logit + (Eall.unsqueeze(-2) * w.unsqueeze(1)).sum(-1)
    l2 = F.leaky_relu(logit, L.slope)
    # softmax over the edges (last dim, the fast one) of each (edge type, destination) group
    alpha = torch.softmax(l2.transpose(-1, -2).unsqueeze(-3) + neg, dim=-1)  # [E, R, G, H, n_e]
    # sg @ alpha: an edge's alpha is 0 outside its group, so the sum over groups is its group's
    # value, placed at its destination node: [E, R, H, T*n, n_e]
    anp = alpha.sum(2).unsqueeze(-2) * consts.dst_mask
    msgp = PS.index_select(2, msg_idx).view(E, R, L.n_e, H, C).permute(0, 1, 3, 2, 4)
    out = torch.matmul(anp, msgp)  # [E, R, H, T*n, C]
    out = out.permute(0, 1, 3, 2, 4).reshape(E, R, T, n, W)
    return torch.relu(out + P[..., SH:] + bias.sum(2).view(E, 1, T, 1, W))


def flatten_nodes(phi: Mapping[str, Tensor], order: Sequence[str]) -> Tensor:
    """The paper's ``(phi)^f``: ``[*batch, sum_t n_t * M]``, node types in ``order``, nodes in spec order."""
    return torch.cat([phi[t].flatten(-2) for t in order], dim=-1)
