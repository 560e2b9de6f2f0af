"""The paper's kinematic bicycle model, Eq. (1)-(4), written once.

State ``(x_m, y_m, theta_rad, v_m_s)`` at the centre of the wheelbase (CW), inputs the road-wheel
angle ``delta`` (rad), throttle ``T`` in [0, 1] and brake in [0, 1]:

    beta      = atan(tan(delta) / 2)                    (slip angle at CW, Eq. 2)
    x_dot     = v cos(theta + beta)
    y_dot     = v sin(theta + beta)
    theta_dot = v tan(delta) cos(beta) / l_wb
    v_dot     = a(T) - F_drag / m - brake * a_brake     (Eq. 3; the brake term is ours)
    a(T)      = 6.5 T^2 + 0.6 T + 0.08                   (m/s^2, the paper's CARLA fit, Eq. 4)
    F_drag    = 0.5 zeta A_f rho_air v^2

The body (``kinematic_bicycle_rhs``) is generic over a tiny ``ops`` namespace (``TORCH_OPS``,
``casadi_ops()`` for CasADi symbols), so the kinematic plant, the GVM
prior (torch, differentiable) and the MPC (CasADi) evaluate literally the same expression.
Integrators (``euler_step``, ``rk4_step``) are separate from the dynamics. Neither clamps v >= 0:
the plants do that after each (sub)step.
"""
from __future__ import annotations

from types import SimpleNamespace
from typing import Any, Callable, Mapping

import torch

__all__ = [
    "RHO_AIR_KG_M3",
    "STEER_LIMIT_RAD",
    "TORCH_OPS",
    "casadi_ops",
    "throttle_to_accel",
    "kinematic_bicycle_rhs",
    "kinematic_bicycle_derivative",
    "euler_step",
    "rk4_step",
]

RHO_AIR_KG_M3 = 1.225

#: The steer command limit (rad) of the paper's CARLA set-up, |delta| <= 1 rad: the env's action
#: bound, the GLC's output range, the GVM plant's input clamp.
STEER_LIMIT_RAD = 1.0

#: torch tensors (batched, differentiable).
TORCH_OPS = SimpleNamespace(sin=torch.sin, cos=torch.cos, tan=torch.tan, atan=torch.atan)


def casadi_ops() -> SimpleNamespace:
    """The ops namespace for CasADi symbols (imports casadi lazily)."""
    import casadi

    return SimpleNamespace(sin=casadi.sin, cos=casadi.cos, tan=casadi.tan, atan=casadi.atan)


def throttle_to_accel(throttle: Any) -> Any:
    """a(T) = 6.5 T^2 + 0.6 T + 0.08 (m/s^2). Positive even at T = 0 (the paper's fit)."""
    return (6.5 * throttle + 0.6) * throttle + 0.08


def kinematic_bicycle_rhs(x: Any, y: Any, theta: Any, v: Any, steer_rad: Any, throttle: Any, brake: Any,
                          wheelbase_m: Any, mass_kg: Any, drag_coef: Any, frontal_area_m2: Any,
                          max_brake_decel_m_s2: Any, ops: SimpleNamespace = TORCH_OPS) -> tuple:
    """Eq. (1) component-wise: returns ``(x_dot, y_dot, theta_dot, v_dot)``.

    Works on anything ``ops`` supports (torch tensors of any broadcastable shape, floats, CasADi
    symbols). ``x`` and ``y`` do not enter (translation invariance) but are kept for a uniform
    signature.
    """
    tan_d = ops.tan(steer_rad)
    beta = ops.atan(0.5 * tan_d)
    hdg = theta + beta
    x_dot = v * ops.cos(hdg)
    y_dot = v * ops.sin(hdg)
    theta_dot = v * tan_d * ops.cos(beta) / wheelbase_m
    f_drag = (0.5 * RHO_AIR_KG_M3) * drag_coef * frontal_area_m2 * v * v
    v_dot = throttle_to_accel(throttle) - f_drag / mass_kg - brake * max_brake_decel_m_s2
    return x_dot, y_dot, theta_dot, v_dot


def kinematic_bicycle_derivative(state: torch.Tensor, steer_rad: torch.Tensor, throttle: torch.Tensor,
                                 params: Mapping[str, Any], brake: torch.Tensor | float | None = None) -> torch.Tensor:
    """Eq. (1) on tensors: ``state [..., 4] = (x, y, theta, v)`` at CW -> ``d state/dt [..., 4]``.

    ``steer_rad``, ``throttle``, ``brake`` broadcast against ``state[..., 0]``; ``params`` is a
    mapping (TensorDict or dict) with ``wheelbase_m``, ``mass_kg``, ``drag_coef``,
    ``frontal_area_m2`` and, when ``brake`` is given, ``max_brake_decel_m_s2``. Differentiable.
    """
    x, y, theta, v = state.unbind(-1)
    if brake is None:
        brake, a_brake = 0.0, 0.0
    else:
        a_brake = params["max_brake_decel_m_s2"]
    d = kinematic_bicycle_rhs(x, y, theta, v, steer_rad, throttle, brake, params["wheelbase_m"],
                              params["mass_kg"], params["drag_coef"], params["frontal_area_m2"], a_brake)
    return torch.stack(torch.broadcast_tensors(*d), dim=-1)


def euler_step(f: Callable[..., Any], state: Any, *args: Any, dt: float, **kwargs: Any) -> Any:
    """One explicit Euler step ``state + dt * f(state, *args, **kwargs)`` (the paper's Eq. 9)."""
    return state + dt * f(state, *args, **kwargs)


def rk4_step(f: Callable[..., Any], state: Any, *args: Any, dt: float, **kwargs: Any) -> Any:
    """One classical Runge-Kutta 4 step of ``d state/dt = f(state, *args, **kwargs)`` (inputs held)."""
    k1 = f(state, *args, **kwargs)
    k2 = f(state + (0.5 * dt) * k1, *args, **kwargs)
    k3 = f(state + (0.5 * dt) * k2, *args, **kwargs)
    k4 = f(state + dt * k3, *args, **kwargs)
    return state + (dt / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
