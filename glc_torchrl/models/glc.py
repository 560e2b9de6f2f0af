"""Graph-based Lateral Controller (GLC) network, the paper's Sec. III-B.

    phi_c   = G2O_c(G_c)                                  (GLC_SPEC: 4 current + 4 desired nodes)
    w       = MLP_c((phi_c^desired)^f - (phi_c^current)^f)   (4 M -> 1)
    delta_k = clamp(2 w, -1, 1)  (rad)
    delta_k = clamp(2 w + atan(l kappa(s + n v t_s)), -1, 1)  (ours, ``feedforward_steps`` n, None = off)
    delta_k <- delta_{k-1} + a (delta_k - delta_{k-1}),  a = t_s / (tau + t_s)  (ours, ``steer_filter_s`` tau > 0)
    delta_k <- delta_{k-1} + clamp(delta_k - delta_{k-1}, -r t_s, r t_s)  (ours, ``steer_rate_limit_rad_s`` r > 0)

**Curvature feedforward (ours).** With n given (>= 0) the network's output is added to the
kinematic steer ``atan(l kappa)`` of the reference curvature n steps of ``v t_s`` ahead of the car's
progress (``ref_window``, wheelbase l); the paper's MPC steers within 1 mrad (rms) of it at n = 0
(docs/design_record.md). The network then learns the feedback around a command that already turns into a corner as
the path does, as an MPC's reference steer; the loss and its GVM rollout see the whole command, so
the gradient reaching the network is unchanged (d delta / d w = 2 inside the clamp).

**Rate-limited command (ours).** With r > 0 the command moves from the previous one by at most
r t_s per step, so the steering rate is bounded by construction; the GVM rollout of the loss sees
the limited command. The limiter's gradient is taken as the identity (straight-through): the GLC
learns the command it wants as without the limit, and the limit shapes what the car gets. Two
designs with the true gradient failed the pre-training's closed loop (docs/design_record.md): a
smooth limiter prev + c tanh((delta - prev) / c) (its gradient vanishes far from prev: 83 and 34
exits from the circuit in 1500 steps for seeds 0 and 1) and the network's output as the rate,
prev + c tanh(w) (12 to 19 exits; our guess: its warm start on Stanley's states, whose previous
command was already close to right, taught it small increments, not to correct its own command).

**Low-pass command (ours).** With tau > 0 the command is the network's passed through a first-order
low-pass of time constant tau (backward Euler of tau d delta / dt = u - delta, its state the previous
command ``prev_steer_cmd_rad``). A one-step jump of the network's command reaches the car as a
fraction a of it per step, so the chatter and the single-step spikes of the steering rate shrink
by construction. It is linear: its gradient is a everywhere (it neither vanishes nor is replaced,
unlike the limiter's), and the loss's GVM rollout sees the filtered command, in the closed-loop
rollout at every step with the rollout's own previous command as the filter's state.

``GraphLateralController.command(rows, ...)`` is the one place the steering command is computed
from the env's observation (desired point, G_c features, network): the policy and ``GLCLoss`` both
call it.
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import torch
from torch import Tensor, nn

from glc_torchrl.models.g2o import G2O, EdgeType, flatten_nodes
from glc_torchrl.models.graphs import desired_from_td, glc_inputs_from_td, make_glc_spec
from glc_torchrl.models.gvm import make_mlp
from glc_torchrl.reference import REF_CURVATURE

__all__ = ["GraphLateralController", "curvature_feedforward", "hardtanh2", "low_pass", "rate_limited"]


def hardtanh2(w: Tensor) -> Tensor:
    """The continuous reading of the paper's HardTanh: ``clamp(2 w, -1, 1)``."""
    return torch.clamp(2.0 * w, -1.0, 1.0)


def rate_limited(delta: Tensor, prev: Tensor, max_step_rad: float) -> Tensor:
    """``prev + clamp(delta - prev, -c, c)`` with ``c`` = ``max_step_rad`` (> 0); its gradient with
    respect to ``delta`` is the identity (straight-through; module doc)."""
    c = float(max_step_rad)
    limited = prev + torch.clamp(delta - prev, -c, c)
    return delta + (limited - delta).detach()


def low_pass(delta: Tensor, prev: Tensor, t_s: float, tau_s: float) -> Tensor:
    """``prev + a (delta - prev)``, ``a = t_s / (tau_s + t_s)``: one step of a first-order low-pass of
    time constant ``tau_s`` (s, > 0) whose state is ``prev`` (module doc)."""
    a = float(t_s) / (float(tau_s) + float(t_s))
    return prev + a * (delta - prev)


def curvature_feedforward(rows: Mapping, t_s: float, steps: float) -> Tensor:
    """``atan(l kappa)`` [N] float32 (rad): the kinematic steer of the reference curvature ``steps``
    periods of ``v t_s`` ahead of the car's progress, on the rows' ``ref_window`` (wheelbase ``l``
    from ``params``)."""
    kappa = desired_from_td(rows, "lookahead", t_s, steps)[..., REF_CURVATURE]  # the reference point n steps ahead
    return torch.atan(rows["params"]["wheelbase_m"] * kappa).float()


class GraphLateralController(nn.Module):
    """GLC: ``forward(x, edge_attr) -> delta [*batch]`` (float32, rad, in [-1, 1]).

    Args:
        hidden_dim, heads, num_layers, out_dim: G2O_c (``out_dim`` = the paper's M_c).
        mlp_hidden, mlp_layers: MLP_c hidden width and number of hidden layers.
        current_to_desired: ``"all"`` (16 edges, default) or ``"same"`` (``make_glc_spec``).
        preview_steps: one ``preview`` node of G_c per n, the reference point n steps of ``v t_s``
            ahead (``graphs.preview_features``); empty (default): G_c as the paper's.
        out_init_scale: the last layer of MLP_c is scaled by this at construction (1 = PyTorch's
            default init; smaller starts the untrained controller near delta = 0).
    """

    def __init__(self, hidden_dim: int = 32, heads: int = 2, num_layers: int = 2, out_dim: int = 16,
                 mlp_hidden: int = 64, mlp_layers: int = 2, current_to_desired: str = "all",
                 out_init_scale: float = 0.1, preview_steps: Sequence[float] = ()):
        super().__init__()
        self.preview_steps = tuple(float(n) for n in preview_steps)
        if not all(math.isfinite(n) and n > 0.0 for n in self.preview_steps):
            raise ValueError(f"GraphLateralController: preview_steps must be > 0, got {list(preview_steps)}")
        self.config = dict(kind="glc", hidden_dim=int(hidden_dim), heads=int(heads), num_layers=int(num_layers),
                           out_dim=int(out_dim), mlp_hidden=int(mlp_hidden), mlp_layers=int(mlp_layers),
                           current_to_desired=str(current_to_desired))
        if self.preview_steps:  # only then: the checkpoints of the paper's G_c keep their signature
            self.config["preview_steps"] = list(self.preview_steps)
        self.spec = make_glc_spec(current_to_desired, len(self.preview_steps))
        self.g2o = G2O(self.spec, hidden_dim, heads, num_layers, out_dim)
        self.mlp = make_mlp(4 * out_dim, mlp_hidden, mlp_layers, 1)
        with torch.no_grad():
            self.mlp[-1].weight.mul_(out_init_scale)
            self.mlp[-1].bias.mul_(out_init_scale)

    def raw(self, x: Mapping[str, Tensor], edge_attr: Mapping[EdgeType, Tensor]) -> Tensor:
        """w = MLP_c(phi_desired^f - phi_current^f): ``[*batch]`` before the HardTanh."""
        phi = self.g2o(x, edge_attr)
        z = flatten_nodes(phi, ("desired",)) - flatten_nodes(phi, ("current",))
        return self.mlp(z).squeeze(-1)

    def forward(self, x: Mapping[str, Tensor], edge_attr: Mapping[EdgeType, Tensor]) -> Tensor:
        return hardtanh2(self.raw(x, edge_attr))

    def command(self, rows: Mapping, t_s: float, desired: str = "algorithm1", lookahead_steps: float = 1.0,
                steer_rate_limit_rad_s: float = 0.0, feedforward_steps: float | None = None,
                steer_filter_s: float = 0.0) -> tuple[Tensor, Tensor]:
        """``(delta [N] float32 rad, Y_d [N, 6])`` for the observation rows (env keys, batch [N]).

        ``desired``/``lookahead_steps``: how Y_d is chosen (``graphs.desired_from_td``).
        ``steer_rate_limit_rad_s`` > 0: the command rate-limited from ``prev_steer_cmd_rad`` (module doc).
        ``feedforward_steps`` (None = off): the curvature feedforward n steps ahead (module doc).
        ``steer_filter_s`` > 0: the command low-passed from ``prev_steer_cmd_rad`` (module doc).
        """
        y_d = desired_from_td(rows, desired, t_s, lookahead_steps)
        x, ea = glc_inputs_from_td(rows, t_s, spec=self.spec, dtype=torch.float32, desired=y_d,
                                   preview_steps=self.preview_steps)
        w = self.raw(x, ea)
        if feedforward_steps is not None:  # hardtanh2(w + ff / 2) = clamp(2 w + ff, -1, 1): scaling by 2 is exact
            w = w + 0.5 * curvature_feedforward(rows, t_s, feedforward_steps)
        delta = hardtanh2(w)
        if steer_filter_s > 0.0:
            delta = low_pass(delta, rows["prev_steer_cmd_rad"].to(delta.dtype), t_s, steer_filter_s)
        if steer_rate_limit_rad_s > 0.0:
            delta = rate_limited(delta, rows["prev_steer_cmd_rad"].to(delta.dtype), steer_rate_limit_rad_s * float(t_s))
        return delta, y_d
