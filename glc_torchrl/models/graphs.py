"""The paper's two graphs (Sec. III-A G_m of the GVM, Sec. III-B G_c of the GLC) and their features.

Wheel order everywhere: front_left, front_right, rear_left, rear_right (the env's ``wheels_*``).
Wheel centres in the body frame at the centre of the wheelbase (CW), x forward, y left:
FL (L/2, tf/2), FR (L/2, -tf/2), RL (-L/2, tr/2), RR (-L/2, -tr/2).

**Wheel node features** (paper Eq. for Z^{w,f}, Z^{w,r}): ``[s_w - s, d_w - d, v, theta]`` with
``theta`` the heading RELATIVE to the reference heading at the car's s, i.e. the heading error
(ego heading minus reference heading, wrapped), plus the previous steer command on the two front
wheels (the paper's ``theta_k + delta_{k-1}``). The relative heading is our choice (the paper
writes theta without saying): with it every feature is invariant to a global translation and
rotation of car and path, and there is no 2 pi wrap of an absolute heading. ``s_w - s``,
``d_w - d`` are the env's ``wheels_sd_m`` (each wheel projected onto the centre line).

**G_m** (``GVM_SPEC``; node types ``wheel`` [4 x 4] and ``actuator`` [2 x 1]: steer, throttle):
- ``("wheel", "near", "wheel")``: all 12 ordered pairs, feature the distance between the two wheel
  centres (m, from wheelbase and tracks; constant in time as in the paper);
- ``("actuator", "drives", "wheel")``: each actuator to each wheel (8), feature ``t_s`` (s);
- ``("actuator", "couples", "actuator")``: both directions (2), no feature (``edge_dim = 0``).

**G_c** (``GLC_SPEC``; node types ``current`` [4 x 4], features as above, and ``desired`` [4 x 3]:
``[s_w - s, d_w - d, theta]``, no velocity):
- ``("current", "near", "current")`` and ``("desired", "near", "desired")``: all 12 ordered pairs,
  feature the wheel distance (m);
- ``("current", "to", "desired")``: unidirectional, feature ``t_s``. The paper's figure is not
  available; we connect EACH current wheel to EACH desired wheel (16 edges, default, as the
  actuators -> wheels of G_m) so the attention chooses what each desired wheel reads;
  ``make_glc_spec(current_to_desired="same")`` gives the same-wheel-only variant (4 edges, where
  each desired node has one incoming edge of that type and its attention is trivially 1).

**Preview nodes** (ours, ``make_glc_spec(preview_points=K)``, ``GraphLateralController(preview_steps=...)``):
K nodes of type ``preview`` [K x 3], one per n of ``preview_steps``: the reference point n steps of
``v t_s`` ahead of the car's progress (on ``ref_window``), with features ``[s_p - s, wrap(heading_p -
ref_heading(s)), atan(l kappa_p)]``: how far ahead, how far the path turns before it, and the
kinematic steer its curvature asks for (rad). ``("preview", "ahead", "desired")``: each preview
node to each desired wheel (4 K edges), feature ``n t_s`` (s). The paper's G_c has none (K = 0);
with them the network sees the road beyond its one desired point, as the MPC's 40-point horizon does.

**Desired wheels** (from Algorithm 1's point ``desired`` = (x, y, heading, v, kappa, s), which lies
on the centre line): the wheels of a car whose CW is at the desired point with the reference
heading there. In the Frenet frame of the path that car is aligned with the path, so to first order
(error O(kappa * L * track), the Frenet frame's own curvature correction) its wheels are at
``(s_d +- L/2, 0 +- track/2)``; relative to the CURRENT car's ``s`` (its unwrapped progress, the
space of the ``desired`` s column) and ``d`` (its lateral error):

    s_w - s = (s_d - s) + {+L/2, +L/2, -L/2, -L/2}
    d_w - d = (0 - d)   + {+tf/2, -tf/2, +tr/2, -tr/2}
    theta   = wrap(heading_d - ref_heading(s))          (same reference as the current wheels)

so the lateral error reaches the controller through the desired nodes (the current wheel
features are relative to CW and do not contain d), and the desired theta previews the path's
heading change up to the desired point. Desired front wheels get no steer term (delta_k is what
the controller is computing).

Builders take plain ``[B]`` / ``[B, 4, 2]`` tensors (``*_graph_inputs``) or the env TensorDict
(``*_inputs_from_td``) and return ``(x, edge_attr)`` for ``G2O.forward``; they use only relative
quantities (differences of s, d and headings), never x, y or an absolute heading. They keep the
input dtype unless ``dtype`` is given (the env is float64, learned models float32).
"""
from __future__ import annotations

from typing import Any, Mapping

import torch
from torch import Tensor

from glc_torchrl.models.g2o import EdgeType, HeteroGraphSpec
from glc_torchrl.reference import REF_CURVATURE, interpolate_window, project_on_window

__all__ = [
    "WHEELS",
    "DESIRED_MODES",
    "desired_from_td",
    "WHEEL_WHEEL_PAIRS",
    "GVM_WHEEL_EDGE",
    "GVM_ACT_WHEEL_EDGE",
    "GVM_ACT_ACT_EDGE",
    "GVM_SPEC",
    "GVM_NODE_ORDER",
    "GLC_CUR_EDGE",
    "GLC_DES_EDGE",
    "GLC_CUR_DES_EDGE",
    "GLC_PREVIEW_EDGE",
    "PREVIEW_FEATURES",
    "preview_features",
    "GLC_SPEC",
    "make_glc_spec",
    "wheel_offsets_body",
    "body_points_world",
    "wheel_distances",
    "gvm_graph_inputs",
    "glc_graph_inputs",
    "gvm_inputs_from_td",
    "glc_inputs_from_td",
    "observation_on_window",
]

WHEELS = ("front_left", "front_right", "rear_left", "rear_right")
#: all ordered pairs (i, j), i != j, of the four wheels, row-major
WHEEL_WHEEL_PAIRS: tuple[tuple[int, int], ...] = tuple((i, j) for i in range(4) for j in range(4) if i != j)

GVM_WHEEL_EDGE: EdgeType = ("wheel", "near", "wheel")
GVM_ACT_WHEEL_EDGE: EdgeType = ("actuator", "drives", "wheel")
GVM_ACT_ACT_EDGE: EdgeType = ("actuator", "couples", "actuator")
#: node types in the order of the paper's (phi_m)^f (6 nodes: 4 wheels, steer, throttle)
GVM_NODE_ORDER = ("wheel", "actuator")

GVM_SPEC = HeteroGraphSpec(
    node_types={"wheel": (4, 4), "actuator": (2, 1)},
    edge_types={
        GVM_WHEEL_EDGE: WHEEL_WHEEL_PAIRS,
        GVM_ACT_WHEEL_EDGE: tuple((a, w) for a in range(2) for w in range(4)),
        GVM_ACT_ACT_EDGE: ((0, 1), (1, 0)),
    },
    edge_dims={GVM_WHEEL_EDGE: 1, GVM_ACT_WHEEL_EDGE: 1, GVM_ACT_ACT_EDGE: 0},
)

GLC_CUR_EDGE: EdgeType = ("current", "near", "current")
GLC_DES_EDGE: EdgeType = ("desired", "near", "desired")
GLC_CUR_DES_EDGE: EdgeType = ("current", "to", "desired")
GLC_PREVIEW_EDGE: EdgeType = ("preview", "ahead", "desired")
#: features of a preview node (``preview_features``)
PREVIEW_FEATURES = 3


def make_glc_spec(current_to_desired: str = "all", preview_points: int = 0) -> HeteroGraphSpec:
    """G_c; ``current_to_desired``: ``"all"`` (16 edges, default) or ``"same"`` (wheel i -> wheel i);
    ``preview_points`` K > 0 adds K ``preview`` nodes (``preview_features``), each with an edge to
    each desired wheel (``GLC_PREVIEW_EDGE``, feature: how far ahead the point is, s)."""
    if current_to_desired == "all":
        cd = tuple((i, j) for i in range(4) for j in range(4))
    elif current_to_desired == "same":
        cd = tuple((i, i) for i in range(4))
    else:
        raise ValueError(f"current_to_desired must be 'all' or 'same', got {current_to_desired!r}")
    k = int(preview_points)
    if k < 0:
        raise ValueError(f"preview_points must be >= 0, got {preview_points!r}")
    nodes = {"current": (4, 4), "desired": (4, 3)}
    edges = {GLC_CUR_EDGE: WHEEL_WHEEL_PAIRS, GLC_DES_EDGE: WHEEL_WHEEL_PAIRS, GLC_CUR_DES_EDGE: cd}
    dims = {GLC_CUR_EDGE: 1, GLC_DES_EDGE: 1, GLC_CUR_DES_EDGE: 1}
    if k:
        nodes["preview"] = (k, PREVIEW_FEATURES)
        edges[GLC_PREVIEW_EDGE] = tuple((p, w) for p in range(k) for w in range(4))
        dims[GLC_PREVIEW_EDGE] = 1
    return HeteroGraphSpec(node_types=nodes, edge_types=edges, edge_dims=dims)


GLC_SPEC = make_glc_spec("all")

_SIGN_X = (1.0, 1.0, -1.0, -1.0)  # front +, rear -
_SIGN_Y = (1.0, -1.0, 1.0, -1.0)  # left +, right -


def wrap_angle_t(a: Tensor) -> Tensor:
    """Angles (rad) wrapped to (-pi, pi] by atan2(sin, cos): smooth, for the learned models' features
    and losses (the env's float64 heading errors use ``glc_torchrl.tracks.wrap_angle``)."""
    return torch.atan2(torch.sin(a), torch.cos(a))


def _as_batch(v: Any, ref: Tensor) -> Tensor:
    """A float / [B] / [] value as a [B] tensor of ``ref``'s dtype and device."""
    t = torch.as_tensor(v, dtype=ref.dtype, device=ref.device)
    return t.expand(ref.shape[0]) if t.dim() == 0 else t


def wheel_offsets_body(wheelbase_m: Tensor, track_front_m: Tensor, track_rear_m: Tensor) -> Tensor:
    """Wheel centres relative to CW in the body frame (x forward, y left): [B, 4, 2]."""
    hx = 0.5 * wheelbase_m
    x = torch.stack([hx, hx, -hx, -hx], dim=-1)
    y = 0.5 * torch.stack([track_front_m, -track_front_m, track_rear_m, -track_rear_m], dim=-1)
    return torch.stack([x, y], dim=-1)


def body_points_world(x: Tensor, y: Tensor, theta: Tensor, offsets_body: Tensor) -> Tensor:
    """Points fixed to cars at (x, y, theta) [B] (m, rad), given in the body frame ``offsets_body``
    [B, P, 2] (x forward, y left, relative to CW), in the world frame: [B, P, 2]."""
    c, s = torch.cos(theta).unsqueeze(-1), torch.sin(theta).unsqueeze(-1)
    ox, oy = offsets_body[..., 0], offsets_body[..., 1]
    return torch.stack([x.unsqueeze(-1) + ox * c - oy * s, y.unsqueeze(-1) + ox * s + oy * c], dim=-1)


def wheel_distances(wheelbase_m: Tensor, track_front_m: Tensor, track_rear_m: Tensor,
                    pairs: tuple[tuple[int, int], ...] = WHEEL_WHEEL_PAIRS) -> Tensor:
    """Distance between the wheel centres of each pair (m): [B, n_pairs, 1]."""
    p = wheel_offsets_body(wheelbase_m, track_front_m, track_rear_m)
    i = torch.tensor([a for a, _ in pairs], device=p.device)
    j = torch.tensor([b for _, b in pairs], device=p.device)
    diff = p.index_select(-2, i) - p.index_select(-2, j)
    return torch.linalg.vector_norm(diff, dim=-1, keepdim=True)


def _current_wheel_features(wheels_sd_m: Tensor, speed_m_s: Tensor, heading_error_rad: Tensor,
                            prev_steer_rad: Tensor) -> Tensor:
    """[B, 4, 4]: (s_w - s, d_w - d, v, heading error (+ previous steer on the front wheels))."""
    zero = torch.zeros_like(prev_steer_rad)
    steer = torch.stack([prev_steer_rad, prev_steer_rad, zero, zero], dim=-1)  # [B, 4]
    theta = heading_error_rad.unsqueeze(-1) + steer
    v = speed_m_s.unsqueeze(-1).expand_as(theta)
    return torch.cat([wheels_sd_m, v.unsqueeze(-1), theta.unsqueeze(-1)], dim=-1)


def _cast(x: dict, edge_attr: dict, dtype: torch.dtype | None) -> tuple[dict, dict]:
    if dtype is None:
        return x, edge_attr
    return ({k: v.to(dtype) for k, v in x.items()}, {k: v.to(dtype) for k, v in edge_attr.items()})


def gvm_graph_inputs(wheels_sd_m: Tensor, speed_m_s: Tensor, heading_error_rad: Tensor, prev_steer_rad: Tensor,
                     steer_rad: Tensor, throttle: Tensor, wheelbase_m: Tensor, track_front_m: Tensor,
                     track_rear_m: Tensor, t_s: float | Tensor, *, dtype: torch.dtype | None = None
                     ) -> tuple[dict[str, Tensor], dict[EdgeType, Tensor]]:
    """Features of G_m (``GVM_SPEC``) for a batch [B].

    ``steer_rad``, ``throttle``: the actuator nodes (the action of step k whose effect the GVM
    predicts); ``prev_steer_rad``: delta_{k-1} added to the front wheels' heading.
    Returns ``x = {"wheel": [B, 4, 4], "actuator": [B, 2, 1]}`` and
    ``edge_attr = {wheel->wheel: [B, 12, 1] distances, actuator->wheel: [B, 8, 1] t_s}``.
    """
    ref = speed_m_s
    x = {
        "wheel": _current_wheel_features(wheels_sd_m, speed_m_s, heading_error_rad, prev_steer_rad),
        "actuator": torch.stack([_as_batch(steer_rad, ref), _as_batch(throttle, ref)], dim=-1).unsqueeze(-1),
    }
    ts = _as_batch(t_s, ref)
    edge_attr = {
        GVM_WHEEL_EDGE: wheel_distances(wheelbase_m, track_front_m, track_rear_m),
        GVM_ACT_WHEEL_EDGE: ts.view(-1, 1, 1).expand(-1, GVM_SPEC.num_edges(GVM_ACT_WHEEL_EDGE), 1),
    }
    return _cast(x, edge_attr, dtype)


def glc_graph_inputs(wheels_sd_m: Tensor, speed_m_s: Tensor, heading_error_rad: Tensor, prev_steer_rad: Tensor,
                     lateral_error_m: Tensor, progress_s_m: Tensor, ref_heading_rad: Tensor, desired: Tensor,
                     wheelbase_m: Tensor, track_front_m: Tensor, track_rear_m: Tensor, t_s: float | Tensor, *,
                     spec: HeteroGraphSpec = GLC_SPEC, dtype: torch.dtype | None = None
                     ) -> tuple[dict[str, Tensor], dict[EdgeType, Tensor]]:
    """Features of G_c (``spec``, default ``GLC_SPEC``) for a batch [B].

    ``lateral_error_m`` (d) and ``progress_s_m`` (unwrapped s) of the current CW,
    ``ref_heading_rad``: the reference heading at the current s (= ego heading - heading error),
    ``desired`` [B, 6]: Algorithm 1's point (x, y, heading, v, kappa, s; s unwrapped).
    Returns ``x = {"current": [B, 4, 4], "desired": [B, 4, 3]}`` and edge features
    (distances [B, 12, 1] on both wheel<->wheel types, ``t_s`` [B, n_cd, 1] on current->desired).
    """
    ref = speed_m_s
    sx = torch.tensor(_SIGN_X, dtype=ref.dtype, device=ref.device)
    sy = torch.tensor(_SIGN_Y, dtype=ref.dtype, device=ref.device)
    track = torch.stack([track_front_m, track_front_m, track_rear_m, track_rear_m], dim=-1)  # [B, 4]
    ds = (desired[..., 5] - progress_s_m).unsqueeze(-1) + sx * (0.5 * wheelbase_m).unsqueeze(-1)
    dd = (-lateral_error_m).unsqueeze(-1) + sy * 0.5 * track
    theta = wrap_angle_t(desired[..., 2] - ref_heading_rad).unsqueeze(-1).expand_as(ds)
    x = {
        "current": _current_wheel_features(wheels_sd_m, speed_m_s, heading_error_rad, prev_steer_rad),
        "desired": torch.stack([ds, dd, theta], dim=-1),
    }
    dist = wheel_distances(wheelbase_m, track_front_m, track_rear_m)
    ts = _as_batch(t_s, ref)
    edge_attr = {
        GLC_CUR_EDGE: dist,
        GLC_DES_EDGE: dist,
        GLC_CUR_DES_EDGE: ts.view(-1, 1, 1).expand(-1, spec.num_edges(GLC_CUR_DES_EDGE), 1),
    }
    return _cast(x, edge_attr, dtype)


def _params(td: Mapping, key: str) -> Tensor:
    return td["params"][key]  # a TensorDict or a nested dict of tensors (``objectives.read_rows``)


def gvm_inputs_from_td(td: Mapping, steer_rad: Tensor, throttle: Tensor, t_s: float | Tensor, *,
                       dtype: torch.dtype | None = None) -> tuple[dict[str, Tensor], dict[EdgeType, Tensor]]:
    """``gvm_graph_inputs`` from the env TensorDict (keys of ARCHITECTURE.md) at step k."""
    return gvm_graph_inputs(td["wheels_sd_m"], td["speed_m_s"], td["heading_error_rad"], td["prev_steer_cmd_rad"],
                            steer_rad, throttle, _params(td, "wheelbase_m"), _params(td, "track_front_m"),
                            _params(td, "track_rear_m"), t_s, dtype=dtype)


#: how the desired point Y_d is chosen (``desired_from_td``)
DESIRED_MODES = ("algorithm1", "lookahead")


def desired_from_td(td: Mapping, mode: str = "algorithm1", t_s: float = 0.1, lookahead_steps: float = 1.0) -> Tensor:
    """Y_d [B, 6] (x, y, heading, v, kappa, s).

    ``"algorithm1"``: the env's ``desired`` (the paper's Algorithm 1: the first waypoint past s; it
    lies 0 to v t_s ahead and jumps back by one waypoint spacing whenever one is passed, so the
    GLC's desired nodes see a saw-tooth in ``s_w - s``). ``"lookahead"`` (ours): the reference
    interpolated on ``ref_window`` exactly ``lookahead_steps * v * t_s`` ahead of the current s,
    consistent with where the car is after ``lookahead_steps`` steps, and smooth in time.
    """
    if mode == "algorithm1":
        return td["desired"]
    if mode == "lookahead":
        s_q = td["progress_s_m"] + float(lookahead_steps) * float(t_s) * td["speed_m_s"].clamp_min(0.0)
        return interpolate_window(td["ref_window"], s_q)
    raise ValueError(f"unknown desired-point mode {mode!r}; valid: {', '.join(DESIRED_MODES)}")


def _reference_heading(td: Mapping) -> Tensor:
    """The reference heading at the car's s (rad): its heading minus its heading error."""
    return td["pose"][..., 2] - td["heading_error_rad"]


def preview_features(td: Mapping, t_s: float, steps: tuple[float, ...], *, dtype: torch.dtype | None = None
                     ) -> tuple[Tensor, Tensor]:
    """The road ahead as G_c's ``preview`` nodes: for each n of ``steps``, the reference point
    ``n v t_s`` ahead of the car's progress on ``ref_window`` (``desired_from_td("lookahead")``).
    Returns the node features ``[B, K, 3]``: ``(s_p - s`` (m), ``wrap(heading_p - ref_heading(s))``
    (rad: how far the path turns before it), ``atan(l kappa_p)`` (rad: the kinematic steer its
    curvature asks for, wheelbase ``l``)``)``, relative quantities as the desired nodes'; and the
    edge features of ``GLC_PREVIEW_EDGE`` ``[B, 4 K, 1]``: ``n t_s`` (s), the same for a point's four edges."""
    s = td["progress_s_m"]
    ref_heading = _reference_heading(td)
    wheelbase = _params(td, "wheelbase_m")
    feats = []
    for n in steps:
        p = desired_from_td(td, "lookahead", t_s, float(n))  # [B, 6]
        feats.append(torch.stack([p[..., 5] - s, wrap_angle_t(p[..., 2] - ref_heading),
                                  torch.atan(wheelbase * p[..., REF_CURVATURE])], dim=-1))
    x = torch.stack(feats, dim=-2)
    ahead = torch.tensor([float(n) * float(t_s) for n in steps for _ in range(4)], dtype=x.dtype, device=x.device)
    edge = ahead.view(1, -1, 1).expand(x.shape[0], -1, 1)
    return (x, edge) if dtype is None else (x.to(dtype), edge.to(dtype))


def glc_inputs_from_td(td: Mapping, t_s: float | Tensor, *, spec: HeteroGraphSpec = GLC_SPEC,
                       dtype: torch.dtype | None = None, desired: Tensor | None = None,
                       preview_steps: tuple[float, ...] = ()) -> tuple[dict[str, Tensor], dict[EdgeType, Tensor]]:
    """``glc_graph_inputs`` from the env TensorDict; the reference heading is ``pose[:, 2] - heading_error``.
    ``desired``: Y_d [B, 6] (default: the env's Algorithm-1 ``desired``). ``preview_steps`` (a spec
    with as many ``preview`` nodes): their features (``preview_features``)."""
    desired = td["desired"] if desired is None else desired
    x, edge_attr = glc_graph_inputs(td["wheels_sd_m"], td["speed_m_s"], td["heading_error_rad"],
                                    td["prev_steer_cmd_rad"], td["lateral_error_m"], td["progress_s_m"],
                                    _reference_heading(td), desired,
                                    _params(td, "wheelbase_m"), _params(td, "track_front_m"),
                                    _params(td, "track_rear_m"), t_s, spec=spec, dtype=dtype)
    if preview_steps:
        x["preview"], edge_attr[GLC_PREVIEW_EDGE] = preview_features(td, float(t_s), tuple(preview_steps), dtype=dtype)
    return x, edge_attr


def observation_on_window(rows: Mapping, state: Tensor, prev_steer_rad: Tensor) -> dict:
    """The observation keys the GLC reads (``glc_inputs_from_td``, ``desired_from_td("lookahead")``)
    of a car in ``state`` [B, 4] (x, y, theta, v; m, rad, m/s) whose previous command was
    ``prev_steer_rad`` [B], on the reference window and vehicle of ``rows`` (their ``ref_window``,
    ``params``): the CW and the four wheel centres projected with ``reference.project_on_window``.
    A predicted state's observation, for a rollout that re-evaluates the GLC at each of its steps
    (``GLCLoss(horizon_loss="closed_loop")``). Returns ``rows`` with ``pose``, ``speed_m_s``,
    ``progress_s_m``, ``lateral_error_m``, ``heading_error_rad``, ``wheels_sd_m`` and
    ``prev_steer_cmd_rad`` replaced; Algorithm 1's ``desired`` is not recomputed."""
    x, y, theta, v = state.unbind(-1)
    p = rows["params"]
    off = wheel_offsets_body(p["wheelbase_m"], p["track_front_m"], p["track_rear_m"]).to(state.dtype)  # [B, 4, 2]
    wheels = body_points_world(x, y, theta, off)
    points = torch.cat([torch.stack([x, y], dim=-1).unsqueeze(-2), wheels], dim=-2)  # CW, then the wheels
    s_p, d_p, h_p = project_on_window(rows["ref_window"].to(state.dtype), points)
    out = dict(rows)
    out.update(pose=torch.stack([x, y, theta], dim=-1), speed_m_s=v, progress_s_m=s_p[..., 0],
               lateral_error_m=d_p[..., 0], heading_error_rad=wrap_angle_t(theta - h_p[..., 0]),
               wheels_sd_m=torch.stack([s_p[..., 1:] - s_p[..., :1], d_p[..., 1:] - d_p[..., :1]], dim=-1),
               prev_steer_cmd_rad=prev_steer_rad.to(state.dtype))
    return out
