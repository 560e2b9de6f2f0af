"""Graph Vehicle Model (GVM), the paper's Sec. III-A.

    phi_m   = G2O_m(G_m)                                    (GVM_SPEC: 4 wheel + 2 actuator nodes)
    Gamma   = 1 + MLP_m((phi_m)^f)          in R^4          (6 M -> 4)
    chi_dot = Gamma (.) f_bicycle(X_k, u_k)  [+ b]          (Eq. 5; ``b`` only with ``bias=True``)
    X_hat_{k+1} = X_k + chi_dot * t_s                        (Eq. 9)

``X = (x_m, y_m, theta_rad, v_m_s)`` at CW (``theta`` is the env's pose heading; the model never
wraps it, so compare headings with a wrapped difference, as ``GVMLoss`` does) and
``f_bicycle = glc_torchrl.models.bicycle.kinematic_bicycle_derivative`` (Eq. 1-4, with the brake
term of the plants).

**Initialisation (our choice, the paper gives none).** ``Gamma = 1 + out`` where ``out`` is the
last linear layer of MLP_m, zero-initialised (weights and bias), so an untrained GVM is EXACTLY the
bicycle prior (``1.0 * f == f`` bit for bit). Consequence: at the very first gradient step only
that last layer receives a non-zero gradient (its input is non-zero, its output weights are zero,
so nothing flows below it); from the second step on G2O_m and the rest of MLP_m learn too.

**Bias variant** (``bias=True``, not in the paper, default off): MLP_m has 8 outputs, the last 4
an additive ``b`` (also zero-initialised) in the units of ``chi_dot`` (m/s, m/s, rad/s, m/s^2). A
multiplicative Gamma cannot represent a steering offset on a straight (``theta_dot = 0`` whatever
Gamma is, when the command is 0); ``b`` can.

**Dtypes.** The networks run in float32 (inputs cast); the bicycle prior and the integration run in
the dtype of ``X_k`` (float64 from the env), Gamma and b are cast up, so a 5 km circuit loses no
position resolution. Gradients pass through the casts.
"""
from __future__ import annotations

from typing import Any, Mapping

import torch
from torch import Tensor, nn

from glc_torchrl.models.bicycle import kinematic_bicycle_derivative
from glc_torchrl.models.g2o import G2O, EdgeType, flatten_nodes
from glc_torchrl.models.graphs import GVM_NODE_ORDER, GVM_SPEC
from glc_torchrl.models.small_matmul import FusableLinear

__all__ = ["GraphVehicleModel", "make_mlp", "BICYCLE_PARAM_KEYS"]

#: parameter keys the bicycle prior reads (``td["params", k]``); never a perturbation's (``td["params", "perturb"]``)
BICYCLE_PARAM_KEYS = ("wheelbase_m", "mass_kg", "drag_coef", "frontal_area_m2", "max_brake_decel_m_s2")


def make_mlp(in_dim: int, hidden: int, layers: int, out_dim: int, zero_last: bool = False) -> nn.Sequential:
    """``layers`` hidden Linear+ReLU of width ``hidden``, then a Linear to ``out_dim`` (no activation)."""
    mods: list[nn.Module] = []
    d = in_dim
    for _ in range(layers):
        mods += [FusableLinear(d, hidden), nn.ReLU()]
        d = hidden
    last = FusableLinear(d, out_dim)
    if zero_last:
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
    mods.append(last)
    return nn.Sequential(*mods)


class GraphVehicleModel(nn.Module):
    """GVM: ``forward(x, edge_attr, state, steer, throttle, brake, params, t_s) -> (X_hat, Gamma)``.

    Args:
        hidden_dim, heads, num_layers, out_dim: G2O_m (``out_dim`` = the paper's M_m).
        mlp_hidden, mlp_layers: MLP_m hidden width and number of hidden layers.
        bias: the additive bias channel (see module doc).
        frame: ``"global"`` (the paper: Gamma scales x_dot, y_dot as printed) or ``"body"`` (ours:
            Gamma and b act on the longitudinal / lateral velocity; see ``apply_correction``).
    """

    def __init__(self, hidden_dim: int = 32, heads: int = 2, num_layers: int = 2, out_dim: int = 16,
                 mlp_hidden: int = 64, mlp_layers: int = 2, bias: bool = False, frame: str = "global"):
        super().__init__()
        if frame not in ("global", "body"):
            raise ValueError(f"GVM frame must be 'global' or 'body', got {frame!r}")
        self.config = dict(kind="gvm", hidden_dim=int(hidden_dim), heads=int(heads), num_layers=int(num_layers),
                           out_dim=int(out_dim), mlp_hidden=int(mlp_hidden), mlp_layers=int(mlp_layers),
                           bias=bool(bias), frame=frame)
        self.bias = bool(bias)
        self.frame = frame
        self.g2o = G2O(GVM_SPEC, hidden_dim, heads, num_layers, out_dim)
        n_nodes = GVM_SPEC.total_nodes  # 6
        self.mlp = make_mlp(n_nodes * out_dim, mlp_hidden, mlp_layers, 8 if self.bias else 4, zero_last=True)

    def correction(self, x: Mapping[str, Tensor], edge_attr: Mapping[EdgeType, Tensor]
                   ) -> tuple[Tensor, Tensor | None]:
        """``(Gamma [B, 4], b [B, 4] or None)`` in float32 from the graph inputs."""
        p = next(self.parameters())
        x = {k: v.to(p.dtype) for k, v in x.items()}
        edge_attr = {k: v.to(p.dtype) for k, v in edge_attr.items()}
        phi = self.g2o(x, edge_attr)
        out = self.mlp(flatten_nodes(phi, GVM_NODE_ORDER))
        gamma = 1.0 + out[..., :4]
        b = out[..., 4:] if self.bias else None
        return gamma, b

    def forward(self, x: Mapping[str, Tensor], edge_attr: Mapping[EdgeType, Tensor], state: Tensor,
                steer_rad: Tensor, throttle: Tensor, brake: Tensor | None, params: Mapping[str, Any],
                t_s: float, steps: int = 1, trajectory: bool = False) -> tuple[Tensor, Tensor]:
        """One-step prediction (``steps`` > 1: an open-loop rollout, see below).

        ``x, edge_attr``: G_m features (``gvm_inputs_from_td`` / ``gvm_graph_inputs``) built with the
        SAME steer and throttle; ``state`` [B, 4] = (x, y, theta, v) at step k; ``params`` a mapping
        with ``BICYCLE_PARAM_KEYS``. Returns ``(X_hat_{k+steps} [B, 4] in state's dtype, Gamma [B, 4])``.

        ``steps`` > 1 (ours, the GLC's multi-step loss): Euler steps with the actuators held and the
        correction (Gamma, b) of step k held, so only the bicycle prior is re-evaluated along the
        rollout (the graph features of predicted states would need the track geometry).
        ``trajectory``: return every predicted state, ``[steps, B, 4]`` (X_hat_{k+1} ... X_hat_{k+steps}).
        """
        gamma, b = self.correction(x, edge_attr)
        steer = steer_rad.to(state.dtype)
        thr = throttle.to(state.dtype)
        brk = None if brake is None else brake.to(state.dtype)
        g = gamma.to(state.dtype)
        bb = None if b is None else b.to(state.dtype)
        X, path = state, []
        for _ in range(int(steps)):
            chi_dot = self.apply_correction(g, bb, kinematic_bicycle_derivative(X, steer, thr, params, brk), X[..., 2])
            X = X + chi_dot * t_s
            if trajectory:
                path.append(X)
        return (torch.stack(path) if trajectory else X), gamma

    def apply_correction(self, g: Tensor, b: Tensor | None, f: Tensor, theta: Tensor) -> Tensor:
        """chi_dot from Gamma, b and the prior's f. ``frame="global"`` (the paper): element-wise on
        (x_dot, y_dot, theta_dot, v_dot). ``"body"`` (ours): the first two entries of Gamma and b act
        on the velocity's components along and across the car's heading, then rotate back to x, y,
        so a learnt correction does not depend on which way the car points on the map."""
        if self.frame == "global":
            chi = g * f
            return chi if b is None else chi + b
        c, s = torch.cos(theta), torch.sin(theta)
        lon = c * f[..., 0] + s * f[..., 1]
        lat = -s * f[..., 0] + c * f[..., 1]
        rest = g[..., 2:] * f[..., 2:]
        lon, lat = g[..., 0] * lon, g[..., 1] * lat
        if b is not None:
            lon, lat, rest = lon + b[..., 0], lat + b[..., 1], rest + b[..., 2:]
        return torch.cat([torch.stack([c * lon - s * lat, s * lon + c * lat], dim=-1), rest], dim=-1)

    @staticmethod
    def prior(state: Tensor, steer_rad: Tensor, throttle: Tensor, brake: Tensor | None, params: Mapping[str, Any],
              t_s: float) -> Tensor:
        """The bare bicycle prior's one-step (Euler) prediction, Gamma = 1."""
        f = kinematic_bicycle_derivative(state, steer_rad.to(state.dtype), throttle.to(state.dtype), params,
                                         None if brake is None else brake.to(state.dtype))
        return state + f * t_s
