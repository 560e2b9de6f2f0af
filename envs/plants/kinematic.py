"""``kinematic``: the paper's Eq. (1) bicycle at CW plus a steering actuator.

State ``[B, 5]`` = (x_m, y_m, heading_rad, speed_m_s, steer_rad), all at the centre of the
wheelbase (the paper's CoG = CW assumption, so ``beta = atan(tan(delta) / 2)`` whatever lf/lr are).
The vehicle part is ``glc_torchrl.models.bicycle.kinematic_bicycle_rhs``, the same function the GVM
prior and the MPC use.

Per substep of length h = dt / n: (1) the actuator moves the applied angle towards the saturated
command (exact first-order lag ``steer_time_constant_s``, then the rate limit
``steer_rate_max_rad_s``), (2) Eq. (1) is integrated with that angle held (zero-order hold) by RK4
(default) or explicit Euler (``integrator="euler"``; with one substep, no lag and no rate limit
this is exactly the paper's discretisation X_{k+1} = X_k + f(X_k, delta_k) t_s), (3) speed is
clamped at 0 (brake stops the car, it never reverses; RK4 stages see max(v, 0)). Default substep: at most 0.05 s.
"""
from __future__ import annotations

import torch

from envs.plants import _common as C
from glc_torchrl.models.bicycle import kinematic_bicycle_rhs

__all__ = ["KinematicPlant"]

_KEYS = ("wheelbase_m", "mass_kg", "drag_coef", "frontal_area_m2", "max_brake_decel_m_s2",
         "steer_max_rad", "steer_rate_max_rad_s", "steer_time_constant_s")


def _step_generic(ops, s4, steer, cmd_raw, throttle, brake, p, dt_s, n_sub, rk4, tensor):
    """One env step; ``s4`` is (x, y, theta, v) stacked [4, B] (tensor) or a list of floats."""
    wb, m, cd, af, ab, smax, rate, tau = p
    h = dt_s / n_sub
    cmd = ops.clamp(cmd_raw, -smax, smax)
    lag_gain = ops.lag_gain(h, tau)
    rate_step = rate * h
    for _ in range(n_sub):
        steer = C.steer_actuator(ops, steer, cmd, lag_gain, rate_step)

        if tensor:
            def f(s, steer=steer):
                x, y, th, v = s.unbind(0)
                # RK4 stages may see v < 0 while braking to rest: no backwards motion
                return torch.stack(kinematic_bicycle_rhs(x, y, th, v.clamp(min=0.0), steer, throttle, brake, wb, m, cd, af, ab, ops), 0)
            s4 = (C.rk4_tensor if rk4 else C.euler_tensor)(f, s4, h)
            s4[3].clamp_(min=0.0)  # s4 is a fresh tensor
        else:
            def f(s, steer=steer):
                return kinematic_bicycle_rhs(s[0], s[1], s[2], ops.clamp_min(s[3], 0.0), steer, throttle, brake, wb, m, cd, af, ab, ops)
            s4 = (C.rk4_tuple if rk4 else C.euler_tuple)(f, s4, h)
            s4[3] = ops.clamp_min(s4[3], 0.0)
    return s4, steer


class KinematicPlant(C.TorchPlant):
    """Eq. (1) with actuator; see the module docstring.

    Args:
        integrator: ``"rk4"`` (default) or ``"euler"``.
        substeps: substeps per ``step``; 0 = the fewest of at most ``max_substep_s``.
        max_substep_s: default substep bound (s).
        compile: ``torch.compile`` the batched step (None: env var GLC_COMPILE=1).
    """

    name = "kinematic"
    param_keys = _KEYS
    state_dim = 5
    state_names = ("x_m", "y_m", "heading_rad", "speed_m_s", "steer_rad")

    def __init__(self, integrator: str = "rk4", substeps: int = 0, max_substep_s: float = 0.05,
                 compile: bool | None = None):
        if integrator not in ("rk4", "euler"):
            raise ValueError(f"integrator must be 'rk4' or 'euler', got {integrator!r}")
        self.integrator = integrator
        super().__init__(substeps, max_substep_s, compile)

    # -- interface ---------------------------------------------------------------------------------
    def initial_state(self, pose, speed_m_s, params):
        z = torch.zeros_like(speed_m_s)
        return torch.stack([pose[:, 0], pose[:, 1], pose[:, 2], speed_m_s, z], dim=-1)

    def _step_columns(self, ops, s, a, p, dt_s, n_sub):
        thr = ops.clamp(a[1], 0.0, 1.0)
        brk = ops.clamp(a[2], 0.0, 1.0)
        s4, steer = _step_generic(ops, s[:4], s[4], a[0], thr, brk, p, dt_s, n_sub, self.integrator == "rk4", False)
        return [*s4, steer]

    def observe(self, state, params):
        x, y, th, v, z = state.t().contiguous().unbind(0)  # contiguous rows: fast trig
        tan_z = torch.tan(z)
        # Eq. (1): theta_dot = v tan(delta) cos(beta) / l_wb
        return {"x_m": x, "y_m": y, "heading_rad": th, "speed_m_s": v,
                "yaw_rate_rad_s": v * tan_z * torch.cos(torch.atan(0.5 * tan_z)) / params.get("wheelbase_m").to(state.dtype),
                "steer_rad": z}

    # -- batched torch path ------------------------------------------------------------------------
    def _torch_core(self, state, action, pmat, dt_s: float, n_sub: int):
        """``state [5, B]``, ``action [3, B]``, ``pmat [k, B]`` -> next state ``[5, B]``."""
        p = tuple(pmat.unbind(0))
        thr = action[1].clamp(0.0, 1.0)
        brk = action[2].clamp(0.0, 1.0)
        s4, steer = _step_generic(C.TORCH, state[:4], state[4], action[0], thr, brk, p, dt_s, n_sub,
                                  self.integrator == "rk4", True)
        return torch.cat([s4, steer[None]], dim=0)
