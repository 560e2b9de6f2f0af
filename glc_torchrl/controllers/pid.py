"""PID speed controller: reference speed -> throttle / brake, with anti-windup.

The paper holds the speed with a PID for every lateral controller. One signed command
u = kp e + ki int(e) + kd de/dt (e = v_ref - v, m/s) is split into throttle = max(u, 0) and
brake = max(-u, 0) * brake_gain. Anti-windup: the integral only accumulates while the command is
not saturated in the direction of the error, and it is clamped to +-integral_limit. The integral
(per env row) is reset on rows whose ``step_count`` is 0 (the first step of an episode).
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn

PID_IN_KEYS = ["ref_speed_m_s", "speed_m_s", "step_count"]
PID_OUT_KEYS = ["throttle", "brake"]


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
        error = ref_speed_m_s - speed_m_s
        first = step_count == 0
        if self._integral is None or self._integral.shape != error.shape:
            self._integral = torch.zeros_like(error)
            self._prev_error = error.clone()
        integral = torch.where(first, torch.zeros_like(error), self._integral)
        prev = torch.where(first, error, self._prev_error)
        derivative = (error - prev) / self.dt_s
        u_unsat = self.kp * error + self.ki * integral + self.kd * derivative
        # Conditional integration: stop integrating when saturated and the error pushes further.
        saturated = ((u_unsat >= 1.0) & (error > 0)) | ((u_unsat <= -1.0) & (error < 0))
        integral = torch.where(saturated, integral, integral + error * self.dt_s)
        integral = integral.clamp(-self.integral_limit, self.integral_limit)
        u = (self.kp * error + self.ki * integral + self.kd * derivative).clamp(-1.0, 1.0)
        self._integral, self._prev_error = integral.detach(), error.detach()
        throttle = u.clamp_min(0.0)
        brake = (-u * self.brake_gain).clamp(0.0, 1.0)
        return throttle, brake


def make_pid(kp: float = 0.5, ki: float = 0.1, kd: float = 0.0, dt_s: float = 0.1,
             integral_limit: float = 5.0, brake_gain: float = 1.0) -> TensorDictModule:
    return TensorDictModule(PIDSpeedController(kp, ki, kd, dt_s, integral_limit, brake_gain),
                            in_keys=PID_IN_KEYS, out_keys=PID_OUT_KEYS)
