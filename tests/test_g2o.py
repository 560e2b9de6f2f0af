"""G2O (dense, batched) against PyG's HeteroConv(GATConv) + per-type Linear + ReLU, vmap ensembles."""
from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from torch import nn

from glc_torchrl.models.g2o import G2O, HeteroGraphSpec, edge_key, flatten_nodes
from glc_torchrl.models.graphs import GLC_SPEC, GVM_NODE_ORDER, GVM_SPEC, make_glc_spec
from numerics import assert_close_across_paths

import torch_geometric.nn as pyg_nn  # noqa: E402  (a test dependency: pyproject [test])

# a small irregular graph: a node with no incoming edge of a type, a repeated edge, edge_dim 2 and 0
ODD_SPEC = HeteroGraphSpec(
    node_types={"a": (3, 5), "b": (2, 2)},
    edge_types={
        ("a", "x", "b"): ((0, 0), (1, 0), (2, 0), (2, 0)),  # b1 gets nothing from a; repeated edge 2->0
        ("b", "y", "a"): ((0, 1), (1, 1), (1, 2)),  # a0 gets nothing
        ("a", "z", "a"): ((0, 1), (1, 0), (2, 2)),  # a self loop given explicitly
    },
    edge_dims={("a", "x", "b"): 2, ("b", "y", "a"): 0, ("a", "z", "a"): 1},
)

SPECS = {"G_m": GVM_SPEC, "G_c": GLC_SPEC, "G_c_same": make_glc_spec("same"), "odd": ODD_SPEC}


def random_inputs(spec: HeteroGraphSpec, B: int, dtype=torch.float64, seed: int = 0, requires_grad=False):
    g = torch.Generator().manual_seed(seed)
    x = {t: torch.randn(B, n, f, generator=g, dtype=dtype) for t, (n, f) in spec.node_types.items()}
    e = {et: torch.randn(B, spec.num_edges(et), spec.edge_dim(et), generator=g, dtype=dtype)
         for et in spec.edge_types if spec.edge_dim(et) > 0}
    if requires_grad:
        for v in (*x.values(), *e.values()):
            v.requires_grad_(True)
    return x, e


class PygG2O(nn.Module):
    """The reference: per layer HeteroConv({etype: GATConv}, aggr='sum') + per-type Linear, ReLU."""

    def __init__(self, spec: HeteroGraphSpec, hidden_dim: int, heads: int, num_layers: int, out_dim: int):
        super().__init__()
        self.spec = spec
        dims = {t: f for t, (_, f) in spec.node_types.items()}
        self.convs = nn.ModuleList()
        self.skips = nn.ModuleList()
        for l in range(num_layers):
            width = out_dim if l == num_layers - 1 else hidden_dim
            convs = {}
            for et in spec.edge_types:
                s, _, d = et
                ed = spec.edge_dim(et)
                convs[et] = pyg_nn.GATConv((dims[s], dims[d]), width // heads, heads=heads, concat=True,
                                           edge_dim=ed if ed > 0 else None, add_self_loops=False)
            self.convs.append(pyg_nn.HeteroConv(convs, aggr="sum"))
            self.skips.append(nn.ModuleDict({t: nn.Linear(dims[t], width) for t in spec.node_types}))
            dims = {t: width for t in spec.node_types}

    def forward(self, x, edge_index, edge_attr):
        for conv, skip in zip(self.convs, self.skips):
            h = conv(x, edge_index, edge_attr_dict=edge_attr)
            x = {t: torch.relu(h[t] + skip[t](x[t])) for t in x}
        return x


def param_pairs(ours: G2O, ref: PygG2O):
    pairs = []
    for layer, conv, skip in zip(ours.layers, ref.convs, ref.skips):
        for et in ours.spec.edge_types:
            a, b = layer.gat[edge_key(et)], conv.convs[et]
            names = ["lin_src.weight", "lin_dst.weight", "att_src", "att_dst", "bias"]
            if ours.spec.edge_dim(et) > 0:
                names += ["lin_edge.weight", "att_edge"]
            else:
                assert b.lin_edge is None and a.lin_edge is None
            for n in names:
                pairs.append((a.get_parameter(n), b.get_parameter(n)))
        for t in ours.spec.node_types:
            pairs.append((layer.skip[t].weight, skip[t].weight))
            pairs.append((layer.skip[t].bias, skip[t].bias))
    return pairs


def to_disjoint_union(spec: HeteroGraphSpec, x, e):
    B = next(iter(x.values())).shape[0]
    xp = {t: v.reshape(B * v.shape[1], v.shape[2]) for t, v in x.items()}
    ei, ea = {}, {}
    for et in spec.edge_types:
        s, _, d = et
        idx = spec.edge_index(et)
        off = torch.arange(B).view(B, 1)
        src = (idx[0].view(1, -1) + off * spec.num_nodes(s)).reshape(-1)
        dst = (idx[1].view(1, -1) + off * spec.num_nodes(d)).reshape(-1)
        ei[et] = torch.stack([src, dst])
        if et in e:
            ea[et] = e[et].reshape(B * e[et].shape[1], e[et].shape[2])
    return xp, ei, ea


@pytest.mark.parametrize("name", list(SPECS))
def test_matches_pyg_outputs_and_gradients(name):
    spec = SPECS[name]
    torch.manual_seed(1)
    hidden, heads, L, out = 8, 2, 2, 6
    ours = G2O(spec, hidden, heads, L, out).double()
    ref = PygG2O(spec, hidden, heads, L, out).double()
    pairs = param_pairs(ours, ref)
    n_ours = sum(1 for _ in ours.parameters())
    n_ref = sum(1 for _ in ref.parameters())
    assert len(pairs) == n_ours == n_ref
    with torch.no_grad():
        for a, b in pairs:
            assert a.shape == b.shape
            a.normal_()  # non-default values (PyG's bias init is zero)
            b.copy_(a)

    B = 5
    x, e = random_inputs(spec, B, requires_grad=True, seed=2)
    phi = ours(x, e)
    xp, ei, ea = to_disjoint_union(spec, x, e)
    phi_ref = ref(xp, ei, ea)
    g = torch.Generator().manual_seed(3)
    w = {t: torch.randn(phi[t].shape, generator=g, dtype=torch.float64) for t in spec.node_types}
    for t in spec.node_types:
        assert phi[t].shape == (B, spec.num_nodes(t), out)
        # L = 2 layers; PyG's kernels and a disjoint union: another path (tests/numerics.py)
        assert_close_across_paths(phi[t].reshape(-1, out), phi_ref[t], steps=L, msg=f"phi[{t}]")
        assert phi[t].abs().sum() > 0
    inputs = [*x.values(), *e.values()]
    ours_params = [a for a, _ in pairs]
    ref_params = [b for _, b in pairs]
    loss = sum((phi[t] * w[t]).sum() for t in spec.node_types)
    loss_ref = sum((phi_ref[t] * w[t].reshape(-1, out)).sum() for t in spec.node_types)
    g_ours = torch.autograd.grad(loss, inputs + ours_params, allow_unused=True)
    g_ref = torch.autograd.grad(loss_ref, inputs + ref_params, allow_unused=True)
    # forward + backward; scale: the backward pass's size (a gradient that cancels is judged against
    # the terms it cancels from, not against its own rounding noise)
    g_scale = max(float(g.abs().max()) for g in g_ref if g is not None)
    for i, (ga, gb) in enumerate(zip(g_ours, g_ref)):
        assert (ga is None) == (gb is None), i
        if ga is not None:
            assert_close_across_paths(ga, gb, steps=3 * L, scale=g_scale, msg=f"grad {i}")
    # gradients reach every parameter
    assert all(ga is not None for ga in g_ours[len(inputs):])


def test_constant_edge_features_broadcast():
    torch.manual_seed(0)
    m = G2O(GVM_SPEC, 16, 2, 2, 8).double()
    x, e = random_inputs(GVM_SPEC, 4)
    const = {et: v[0] for et, v in e.items()}  # [n_e, D], same for every graph
    full = {et: v.expand(4, -1, -1) for et, v in const.items()}
    a, b = m(x, const), m(x, full)
    for t in a:  # broadcast against expanded edge features: other kernels, 2 layers
        assert_close_across_paths(a[t], b[t], steps=2, msg=t)


def test_missing_edge_features_raise():
    m = G2O(GVM_SPEC, 8, 2, 1, 8)
    x, e = random_inputs(GVM_SPEC, 2, dtype=torch.float32)
    e.pop(next(iter(e)))
    with pytest.raises(KeyError):
        m(x, e)


def test_widths_must_divide_heads():
    with pytest.raises(ValueError):
        G2O(GVM_SPEC, 10, 3, 2, 9)


def test_shapes_flatten_and_extra_batch_dims():
    torch.manual_seed(0)
    m = G2O(GVM_SPEC, 32, 2, 2, 16)
    x, e = random_inputs(GVM_SPEC, 3, dtype=torch.float32)
    phi = m(x, e)
    assert phi["wheel"].shape == (3, 4, 16) and phi["actuator"].shape == (3, 2, 16)
    flat = flatten_nodes(phi, GVM_NODE_ORDER)
    assert flat.shape == (3, 6 * 16)
    torch.testing.assert_close(flat[:, :64], phi["wheel"].reshape(3, 64))
    torch.testing.assert_close(flat[:, 64:], phi["actuator"].reshape(3, 32))
    # leading dims [2, 3] behave as a batch of 6
    x2 = {t: v.unsqueeze(0).expand(2, *v.shape) for t, v in x.items()}
    e2 = {t: v.unsqueeze(0).expand(2, *v.shape) for t, v in e.items()}
    phi2 = m(x2, e2)
    for t in phi:  # a batch of 6 against one of 3: 2 layers
        assert_close_across_paths(phi2[t][1], phi[t], steps=2, msg=t)


def test_float32_matches_float64():
    torch.manual_seed(0)
    m = G2O(GLC_SPEC, 32, 2, 2, 16)
    m64 = G2O(GLC_SPEC, 32, 2, 2, 16).double()
    m64.load_state_dict({k: v.double() for k, v in m.state_dict().items()})
    x, e = random_inputs(GLC_SPEC, 4, dtype=torch.float32, requires_grad=True)
    phi = m(x, e)
    assert all(v.dtype == torch.float32 for v in phi.values())
    sum(v.sum() for v in phi.values()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in m.parameters())
    phi64 = m64({k: v.double() for k, v in x.items()}, {k: v.double() for k, v in e.items()})
    for t in phi:  # the float32 computation's rounding, 2 layers
        assert_close_across_paths(phi[t], phi64[t], steps=2, dtype=torch.float32, msg=t)


def test_inputs_not_modified():
    m = G2O(GVM_SPEC, 8, 2, 2, 8)
    x, e = random_inputs(GVM_SPEC, 2, dtype=torch.float32)
    xc = {k: v.clone() for k, v in x.items()}
    m(x, e)
    for k in x:
        assert torch.equal(x[k], xc[k])


@pytest.mark.parametrize("spec", [GVM_SPEC, GLC_SPEC], ids=["G_m", "G_c"])
def test_vmap_ensemble_equals_separate_models(spec):
    E, B = 4, 3
    torch.manual_seed(0)

    def factory():
        return G2O(spec, 16, 2, 2, 8)

    models = [factory() for _ in range(E)]
    params, _ = torch.func.stack_module_state(models)  # the learners' recipe: stacked weights + vmap
    base = models[0]

    def ensemble_forward(params, x, e, in_dims=None):
        f = lambda p, xx, ee: torch.func.functional_call(base, p, (xx, ee))  # noqa: E731
        return torch.func.vmap(f, in_dims=(0, in_dims, in_dims))(params, x, e)

    assert all(p.shape[0] == E for p in params.values())
    # the learners are different
    assert not torch.equal(params["layers.0.skip." + next(iter(spec.node_types)) + ".weight"][0],
                           params["layers.0.skip." + next(iter(spec.node_types)) + ".weight"][1])

    # shared inputs
    x, e = random_inputs(spec, B, dtype=torch.float32)
    out = ensemble_forward(params, x, e)
    for i, mdl in enumerate(models):
        ref = mdl(x, e)
        for t in ref:  # vmap (batched kernels) against one model: 2 layers
            assert out[t].shape == (E, *ref[t].shape)
            assert_close_across_paths(out[t][i], ref[t], steps=2, msg=f"{i} {t}")

    # per-learner inputs (leading [E]) and gradients per learner
    xs, es = random_inputs(spec, E * B, dtype=torch.float32, seed=5)
    xs = {k: v.reshape(E, B, *v.shape[1:]) for k, v in xs.items()}
    es = {k: v.reshape(E, B, *v.shape[1:]) for k, v in es.items()}
    out = ensemble_forward(params, xs, es, in_dims=0)
    loss = sum((v ** 2).sum() for v in out.values())
    grads = torch.autograd.grad(loss, list(params.values()))
    for i, mdl in enumerate(models):
        ref = mdl({k: v[i] for k, v in xs.items()}, {k: v[i] for k, v in es.items()})
        for t in ref:
            assert_close_across_paths(out[t][i], ref[t], steps=2, msg=f"{i} {t} per-learner")
        li = sum((v ** 2).sum() for v in ref.values())
        gi = torch.autograd.grad(li, list(mdl.parameters()))
        named = dict(zip([n for n, _ in mdl.named_parameters()], gi))
        g_scale = max(float(g.abs().max()) for g in gi)  # the backward pass's size (see above)
        for (n, _), g in zip(params.items(), grads):  # the gradients: forward + backward, 3 x 2 stages
            assert_close_across_paths(g[i], named[n], steps=6, scale=g_scale, msg=f"{i} grad {n}")


def test_a_g2o_reads_its_segment_of_the_flat_weights_as_its_parameters():
    """``FlatLayout`` gives a G2O its parameters as one segment of the learner's flat vector (no view
    per parameter, no concatenation in its forward): the same outputs and gradients as the module's
    own parameters, for one learner and for E learners under vmap."""
    from glc_torchrl.learning.stacked_weights import FlatLayout
    from glc_torchrl.models.g2o import FLAT_WEIGHTS
    from glc_torchrl.models.glc import GraphLateralController

    torch.manual_seed(0)
    glc = GraphLateralController(16, 2, 2, 8)
    layout = FlatLayout(glc)
    w = layout.flatten(glc).requires_grad_()
    named = layout.unflatten(w)
    assert f"g2o.{FLAT_WEIGHTS}" in named and not any(k.startswith("g2o.layers.") for k in named)
    assert named[f"g2o.{FLAT_WEIGHTS}"].numel() == sum(p.numel() for p in glc.g2o.parameters())
    assert sum(v.numel() for v in named.values()) == layout.size
    x, e = random_inputs(glc.spec, 3, dtype=torch.float32)
    out = torch.func.functional_call(glc, named, (x, e))
    ref = glc(x, e)
    assert_close_across_paths(out, ref, steps=3)
    (g,) = torch.autograd.grad((out ** 2).sum(), w)
    ref_g = torch.autograd.grad((ref ** 2).sum(), list(glc.parameters()))
    ref_g = torch.cat([t.reshape(-1) for t in ref_g])
    assert_close_across_paths(g, ref_g, steps=8, scale=float(ref_g.abs().max()))
    # E learners: each row of [E, P] under vmap is that learner's own module
    models = [GraphLateralController(16, 2, 2, 8) for _ in range(3)]
    W = torch.stack([layout.flatten(m) for m in models])
    outs = torch.func.vmap(lambda wi: torch.func.functional_call(glc, layout.unflatten(wi), (x, e)))(W)
    for i, m in enumerate(models):
        assert_close_across_paths(outs[i], m(x, e), steps=3, msg=str(i))


def test_library_does_not_import_torch_geometric():
    code = ("import sys, glc_torchrl.models.g2o, glc_torchrl.models.graphs; "
            "assert 'torch_geometric' not in sys.modules; "
            "assert not any(m.startswith(('envs', 'launch')) for m in sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True)
