"""The paper's graphs G_m and G_c: specs, feature builders, geometry, invariance, G2O over them."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from glc_torchrl.models.g2o import G2O, flatten_nodes
from glc_torchrl.models.graphs import (
    GLC_CUR_DES_EDGE,
    GLC_CUR_EDGE,
    GLC_DES_EDGE,
    GLC_SPEC,
    GVM_ACT_ACT_EDGE,
    GVM_ACT_WHEEL_EDGE,
    GVM_NODE_ORDER,
    GVM_SPEC,
    GVM_WHEEL_EDGE,
    WHEEL_WHEEL_PAIRS,
    glc_graph_inputs,
    glc_inputs_from_td,
    gvm_graph_inputs,
    gvm_inputs_from_td,
    make_glc_spec,
    wheel_offsets_body,
)
from numerics import assert_close_across_paths

L, TF, TR = 2.875, 1.58, 1.60
DT = 0.1


def rot(a: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(a), torch.sin(a)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)  # [..., 2, 2]


def straight_path_td(B: int = 5, seed: int = 0, rotate: float = 0.0, shift=(0.0, 0.0), heading_turns: int = 0):
    """Cars near a straight centre line through ``shift`` with direction ``rotate`` (the world may be
    rotated / translated as a whole). Frenet is exact here: s along the line, d to its left."""
    g = torch.Generator().manual_seed(seed)
    d64 = dict(dtype=torch.float64)
    s = 100 + 50 * torch.rand(B, generator=g, **d64)
    d = torch.randn(B, generator=g, **d64) * 0.8
    he = torch.randn(B, generator=g, **d64) * 0.1
    prev = torch.randn(B, generator=g, **d64) * 0.05
    v = 5 + 5 * torch.rand(B, generator=g, **d64)
    wb = torch.full((B,), L, **d64)
    tf, tr = torch.full((B,), TF, **d64), torch.full((B,), TR, **d64)
    # wheels in the path frame: CW (s, d) + R(he) @ offsets; Frenet of a wheel = its path-frame coords
    off = wheel_offsets_body(wb, tf, tr)  # [B, 4, 2]
    wheels_sd = (rot(he).unsqueeze(1) @ off.unsqueeze(-1)).squeeze(-1)  # (s_w - s, d_w - d)
    s_d = s + 0.9 + torch.rand(B, generator=g, **d64)  # Algorithm 1: the first waypoint ahead
    # world frame: path direction ``rotate``, origin ``shift``
    phi = torch.tensor(rotate, **d64)
    R = rot(phi)
    o = torch.tensor(shift, **d64)
    cw_world = o + (R @ torch.stack([s, d], -1).unsqueeze(-1)).squeeze(-1)
    des_world = o + (R @ torch.stack([s_d, torch.zeros_like(s_d)], -1).unsqueeze(-1)).squeeze(-1)
    turn = 2 * math.pi * heading_turns
    pose = torch.stack([cw_world[:, 0], cw_world[:, 1], phi + he + turn], -1)
    desired = torch.stack([des_world[:, 0], des_world[:, 1], phi.expand(B) - turn, v, torch.zeros(B, **d64), s_d], -1)
    return TensorDict(
        {
            "pose": pose,
            "speed_m_s": v,
            "heading_error_rad": he,
            "prev_steer_cmd_rad": prev,
            "wheels_sd_m": wheels_sd,
            "lateral_error_m": d,
            "progress_s_m": s,
            "frenet_s_m": s,
            "desired": desired,
            "params": TensorDict({"wheelbase_m": wb, "track_front_m": tf, "track_rear_m": tr}, batch_size=[B]),
        },
        batch_size=[B],
    )


def test_specs_node_and_edge_counts():
    assert GVM_SPEC.total_nodes == 6 and GLC_SPEC.total_nodes == 8
    assert dict(GVM_SPEC.node_types) == {"wheel": (4, 4), "actuator": (2, 1)}
    assert dict(GLC_SPEC.node_types) == {"current": (4, 4), "desired": (4, 3)}
    assert GVM_SPEC.num_edges(GVM_WHEEL_EDGE) == 12
    assert GVM_SPEC.num_edges(GVM_ACT_WHEEL_EDGE) == 8
    assert GVM_SPEC.num_edges(GVM_ACT_ACT_EDGE) == 2 and GVM_SPEC.edge_dim(GVM_ACT_ACT_EDGE) == 0
    assert GLC_SPEC.num_edges(GLC_CUR_EDGE) == GLC_SPEC.num_edges(GLC_DES_EDGE) == 12
    assert GLC_SPEC.num_edges(GLC_CUR_DES_EDGE) == 16
    assert make_glc_spec("same").num_edges(GLC_CUR_DES_EDGE) == 4
    assert set(WHEEL_WHEEL_PAIRS) == {(i, j) for i in range(4) for j in range(4) if i != j}
    with pytest.raises(ValueError):
        make_glc_spec("some")


def test_gvm_features_and_distances():
    td = straight_path_td(B=4)
    B = 4
    steer = torch.linspace(-0.2, 0.2, B, dtype=torch.float64)
    thr = torch.linspace(0.0, 1.0, B, dtype=torch.float64)
    x, e = gvm_inputs_from_td(td, steer, thr, DT)
    assert x["wheel"].shape == (B, 4, 4) and x["actuator"].shape == (B, 2, 1)
    assert e[GVM_WHEEL_EDGE].shape == (B, 12, 1) and e[GVM_ACT_WHEEL_EDGE].shape == (B, 8, 1)
    assert GVM_ACT_ACT_EDGE not in e
    # the plain-tensor builder (t_s as a [B] tensor) gives the same
    xp, ep = gvm_graph_inputs(td["wheels_sd_m"], td["speed_m_s"], td["heading_error_rad"], td["prev_steer_cmd_rad"],
                              steer, thr, td["params", "wheelbase_m"], td["params", "track_front_m"],
                              td["params", "track_rear_m"], torch.full((B,), DT, dtype=torch.float64))
    for k in x:
        torch.testing.assert_close(xp[k], x[k])
    for k in e:
        torch.testing.assert_close(ep[k], e[k])
    torch.testing.assert_close(x["wheel"][..., :2], td["wheels_sd_m"])
    torch.testing.assert_close(x["wheel"][..., 2], td["speed_m_s"].unsqueeze(-1).expand(B, 4))
    he, prev = td["heading_error_rad"], td["prev_steer_cmd_rad"]
    torch.testing.assert_close(x["wheel"][:, :2, 3], (he + prev).unsqueeze(-1).expand(B, 2))
    torch.testing.assert_close(x["wheel"][:, 2:, 3], he.unsqueeze(-1).expand(B, 2))
    torch.testing.assert_close(x["actuator"][..., 0], torch.stack([steer, thr], -1))
    assert torch.all(e[GVM_ACT_WHEEL_EDGE] == DT)
    # distances = the wheel geometry, and = the distances between the wheels' (s, d) on a straight line
    dist = e[GVM_WHEEL_EDGE][..., 0]
    sd = td["wheels_sd_m"]
    for k, (i, j) in enumerate(WHEEL_WHEEL_PAIRS):
        torch.testing.assert_close(dist[:, k], torch.linalg.vector_norm(sd[:, i] - sd[:, j], dim=-1))
    k = WHEEL_WHEEL_PAIRS.index((0, 1))
    torch.testing.assert_close(dist[:, k], torch.full((B,), TF, dtype=torch.float64))
    k = WHEEL_WHEEL_PAIRS.index((3, 2))
    torch.testing.assert_close(dist[:, k], torch.full((B,), TR, dtype=torch.float64))
    k = WHEEL_WHEEL_PAIRS.index((0, 3))
    torch.testing.assert_close(dist[:, k], torch.full((B,), math.hypot(L, (TF + TR) / 2), dtype=torch.float64))
    k = WHEEL_WHEEL_PAIRS.index((2, 0))
    torch.testing.assert_close(dist[:, k], torch.full((B,), math.hypot(L, (TF - TR) / 2), dtype=torch.float64))


def test_glc_features():
    B = 5
    td = straight_path_td(B=B)
    x, e = glc_inputs_from_td(td, DT)
    assert x["current"].shape == (B, 4, 4) and x["desired"].shape == (B, 4, 3)
    assert e[GLC_CUR_EDGE].shape == e[GLC_DES_EDGE].shape == (B, 12, 1)
    assert e[GLC_CUR_DES_EDGE].shape == (B, 16, 1) and torch.all(e[GLC_CUR_DES_EDGE] == DT)
    xg, _ = gvm_inputs_from_td(td, torch.zeros(B), torch.zeros(B), DT)
    torch.testing.assert_close(x["current"], xg["wheel"])
    # desired wheels on a straight path: exact Frenet of the desired car's wheels minus the current s, d
    s, d, s_d = td["progress_s_m"], td["lateral_error_m"], td["desired"][:, 5]
    off = wheel_offsets_body(td["params", "wheelbase_m"], td["params", "track_front_m"], td["params", "track_rear_m"])
    torch.testing.assert_close(x["desired"][..., 0], (s_d - s).unsqueeze(-1) + off[..., 0])
    torch.testing.assert_close(x["desired"][..., 1], (-d).unsqueeze(-1) + off[..., 1])
    torch.testing.assert_close(x["desired"][..., 2], torch.zeros(B, 4, dtype=torch.float64), atol=1e-12, rtol=0)
    # a current car sitting on the desired point with the path heading has desired (s, d) = its own
    td0 = td.clone()
    td0["progress_s_m"] = s_d
    td0["lateral_error_m"] = torch.zeros(B, dtype=torch.float64)
    td0["heading_error_rad"] = torch.zeros(B, dtype=torch.float64)
    td0["pose"][:, 2] = td["desired"][:, 2]
    td0["wheels_sd_m"] = off
    x0, _ = glc_inputs_from_td(td0, DT)
    torch.testing.assert_close(x0["desired"][..., :2], x0["current"][..., :2])
    # same-wheel spec: 4 current->desired edges
    xs, es = glc_inputs_from_td(td, DT, spec=make_glc_spec("same"))
    assert es[GLC_CUR_DES_EDGE].shape == (B, 4, 1)


def test_desired_wheels_first_order_on_a_curve():
    """On a circle of radius R the documented approximation errs by O(L * track / R)."""
    R = 50.0
    alpha0 = 0.7
    s_d = R * alpha0
    p = torch.tensor([R * math.cos(alpha0), R * math.sin(alpha0)], dtype=torch.float64)
    t = torch.tensor([-math.sin(alpha0), math.cos(alpha0)], dtype=torch.float64)
    n = -p / R  # left normal of a CCW circle points to the centre
    wb, tf, tr = (torch.tensor([v], dtype=torch.float64) for v in (L, TF, TR))
    off = wheel_offsets_body(wb, tf, tr)[0]
    w = p + off[:, :1] * t + off[:, 1:] * n
    s_exact = R * torch.atan2(w[:, 1], w[:, 0])
    d_exact = R - torch.linalg.vector_norm(w, dim=-1)
    desired = torch.tensor([[p[0], p[1], alpha0 + math.pi / 2, 5.0, 1 / R, s_d]], dtype=torch.float64)
    z = torch.zeros(1, dtype=torch.float64)
    x, _ = glc_graph_inputs(torch.zeros(1, 4, 2, dtype=torch.float64), z + 5, z, z, z, z, desired[:, 2] - 0.1,
                            desired, wb, tf, tr, DT)
    err_s = (x["desired"][0, :, 0] - (s_exact - 0)).abs().max()
    err_d = (x["desired"][0, :, 1] - d_exact).abs().max()
    bound = L / 2 * max(TF, TR) / 2 / R * 1.5 + (L / 2) ** 2 / R
    assert err_s < bound and err_d < bound, (err_s, err_d, bound)
    torch.testing.assert_close(x["desired"][0, :, 2], torch.full((4,), 0.1, dtype=torch.float64))


@pytest.mark.parametrize("kind", ["gvm", "glc"])
def test_invariant_to_global_translation_rotation(kind):
    base = straight_path_td(B=6, seed=3)
    moved = straight_path_td(B=6, seed=3, rotate=2.3, shift=(-1234.5, 987.0), heading_turns=3)
    # the builders must not read x, y (nor absolute headings): scrambling them changes nothing
    scrambled = base.clone()
    scrambled["pose"][:, :2] = torch.randn(6, 2, dtype=torch.float64) * 1e4
    scrambled["desired"][:, :2] = torch.randn(6, 2, dtype=torch.float64) * 1e4
    outs = []
    for td in (base, moved, scrambled):
        if kind == "gvm":
            outs.append(gvm_inputs_from_td(td, torch.full((6,), 0.1), torch.full((6,), 0.3), DT))
        else:
            outs.append(glc_inputs_from_td(td, DT))
    (x0, e0), *rest = outs
    # the same maths on headings up to 3 turns: rounding at the headings' (or the features') scale,
    # a few stages (relative heading, rotate into the car frame; tests/numerics.py). x, y never enter.
    turns = max(float(td["pose"][:, 2].abs().max()) for td in (base, moved, scrambled))
    for x1, e1 in rest:
        for k in x0:
            assert_close_across_paths(x1[k], x0[k], steps=4, scale=max(turns, float(x0[k].abs().max())),
                                      msg=f"x[{k}]")
        for k in e0:
            assert_close_across_paths(e1[k], e0[k], steps=4, scale=max(turns, float(e0[k].abs().max())),
                                      msg=f"edge_attr[{k}]")


@pytest.mark.parametrize("kind", ["gvm", "glc"])
def test_g2o_over_each_graph_forward_backward(kind):
    torch.manual_seed(0)
    B = 7
    td = straight_path_td(B=B)
    if kind == "gvm":
        spec, order = GVM_SPEC, GVM_NODE_ORDER
        x, e = gvm_inputs_from_td(td, torch.zeros(B), torch.full((B,), 0.4), DT, dtype=torch.float32)
    else:
        spec, order = GLC_SPEC, ("current", "desired")
        x, e = glc_inputs_from_td(td, DT, dtype=torch.float32)
    assert all(v.dtype == torch.float32 for v in (*x.values(), *e.values()))
    m = G2O(spec, 32, 2, 2, 16)
    phi = m(x, e)
    flat = flatten_nodes(phi, order)
    assert flat.shape == (B, spec.total_nodes * 16)
    if kind == "glc":  # the paper's MLP_c input: (phi_desired)^f - (phi_current)^f, [B, 4 M]
        assert (flatten_nodes(phi, ["desired"]) - flatten_nodes(phi, ["current"])).shape == (B, 4 * 16)
    flat.square().mean().backward()
    grads = [p.grad for p in m.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(g.abs().sum() for g in grads) > 0
