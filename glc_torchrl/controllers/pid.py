"""PID speed controller: reference speed -> throttle / brake, with anti-windup.

The paper holds the speed with a PID for every lateral controller. One signed command
u = kp e + ki int(e) + kd de/dt (e = v_ref - v, m/s) is split into throttle = max(u, 0) and
brake = max(-u, 0) * brake_gain. Anti-windup: the integral only accumulates while the command is
not saturated in the direction of the error, and it is clamped to +-integral_limit. The integral
(per env row) is reset on rows whose ``step_count`` is 0 (the first step of an episode).

The law is written once (``_pid_law``) over ``glc_torchrl.ops``, run on ``[B]`` tensors or, for up
to ``MATH_PATH_MAX_B`` rows on the CPU without autograd, row by row on python floats: at B = 1 a
tensor op costs microseconds of dispatch, and the law is about twenty of them (0.08 ms a step on
the 2-core EPYC, against about 0.01 ms on floats).
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from glc_torchrl.ops import MATH, TORCH, float_columns, use_math_path

PID_IN_KEYS = ["ref_speed_m_s", "speed_m_s", "step_count"]
PID_OUT_KEYS = ["throttle", "brake"]


def _pid_law(ops, c: "PIDSpeedController", error, integral, prev_error, first):
    """One update of the law: ``error`` = v_ref - v, the ``integral`` and ``prev_error`` of the last
    step, ``first`` (a new episode). Floats (``MATH``) or ``[B]`` tensors (``TORCH``);
    returns throttle, brake and the new integral."""
    integral = ops.where(first, 0.0, integral)
    p_term = c.kp * error
    d_term = None
    u_unsat = p_term + c.ki * integral
    if c.kd != 0.0:
        d_term = c.kd * ((error - ops.where(first, error, prev_error)) / c.dt_s)
        u_unsat = u_unsat + d_term
    # Conditional integration: stop integrating when saturated and the error pushes further
    # (|u| >= 1 with u and the error of one sign).
    saturated = (abs(u_unsat) >= 1.0) & (u_unsat * error > 0)
    integral = ops.where(saturated, integral, integral + error * c.dt_s)
    integral = ops.clamp(integral, -c.integral_limit, c.integral_limit)
    u = p_term + c.ki * integral
    u = ops.clamp(u if d_term is None else u + d_term, -1.0, 1.0)
    return ops.clamp_min(u, 0.0), ops.clamp(u * -c.brake_gain, 0.0, 1.0), integral


class PIDSpeedController(nn.Module):
    def __init__(self, kp: float = 0.5, ki: float = 0.1, kd: float = 0.0, dt_s: float = 0.1,
                 integral_limit: float = 5.0, brake_gain: float = 1.0):
        super().__init__()
        if dt_s <= 0:
            raise ValueError(f"pid: dt_s must be > 0, got {dt_s}")
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.dt_s = float(dt_s)
        self.integral_limit = float(integral_limit)
        self.brake_gain = float(brake_gain)
        self._integral: torch.Tensor | None = None
        self._prev_error: torch.Tensor | None = None

    def reset(self) -> None:
        self._integral = None
        self._prev_error = None

    def forward(self, ref_speed_m_s: torch.Tensor, speed_m_s: torch.Tensor, step_count: torch.Tensor):
        if self._integral is None or self._integral.shape != ref_speed_m_s.shape:
            self._integral = torch.zeros_like(ref_speed_m_s)
            self._prev_error = (ref_speed_m_s - speed_m_s).detach()
        if ref_speed_m_s.dim() == 1 and use_math_path(ref_speed_m_s, speed_m_s):
            errors = [r - v for r, v in zip(ref_speed_m_s.tolist(), speed_m_s.tolist())]
            prev = self._prev_error.tolist() if self.kd != 0.0 else errors  # read only where kd != 0
            rows = [_pid_law(MATH, self, e, i, p, n == 0)
                    for e, i, p, n in zip(errors, self._integral.tolist(), prev, step_count.tolist())]
            if self.kd != 0.0:
                rows = [(*r, e) for r, e in zip(rows, errors)]
                throttle, brake, self._integral, self._prev_error = float_columns(rows, ref_speed_m_s)
            else:
                throttle, brake, self._integral = float_columns(rows, ref_speed_m_s)
            return throttle, brake
        error = ref_speed_m_s - speed_m_s
        throttle, brake, integral = _pid_law(TORCH, self, error, self._integral, self._prev_error,
                                             step_count == 0)
        self._integral, self._prev_error = integral.detach(), error.detach()
        return throttle, brake


def make_pid(kp: float = 0.5, ki: float = 0.1, kd: float = 0.0, dt_s: float = 0.1,
             integral_limit: float = 5.0, brake_gain: float = 1.0) -> TensorDictModule:
    return TensorDictModule(PIDSpeedController(kp, ki, kd, dt_s, integral_limit, brake_gain),
                            in_keys=PID_IN_KEYS, out_keys=PID_OUT_KEYS)
