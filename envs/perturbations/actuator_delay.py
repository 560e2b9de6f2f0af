"""A steering actuator delay: the plant receives the command of ``delay_s`` ago.

The env holds the command for one period t_s (zero-order hold), so a delay of (n + f) t_s, n whole
and 0 <= f < 1, makes the command held over step k the mean of that delayed signal over the step:
(1 - f) u[k - n] + f u[k - n - 1]. Commands before the start are 0 (the wheels start straight).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from envs.perturbations.base import Perturbation, register
from glc_torchrl.validation import in_range


@register
@dataclass(frozen=True)
class ActuatorDelay(Perturbation):
    kind = "actuator_delay"
    channel = "action"
    description = "the steering command reaches the actuator delay_s late"
    order = 10  # first on the steering path: the command is late before anything acts on it

    delay_s: float = in_range(0.1, "[0, 2]", "s")

    @classmethod
    def initial_memory(cls, p, dt_s):
        longest = float(p.get("delay_s").max()) if p.get("delay_s").numel() else 0.0
        n = int(math.floor(longest / dt_s + 1e-9)) + 1  # u[k-1] .. u[k-n-1]
        return {"past_steer_rad": torch.zeros(*p.batch_size, n, dtype=torch.float64, device=p.device)}

    @staticmethod
    def apply(steer_rad, p, w, memory, dt_s):
        past = memory["past_steer_rad"]  # [B, N]: u[k-1], u[k-2], ...
        history = torch.cat([steer_rad.unsqueeze(-1), past], dim=-1)  # u[k], u[k-1], ...
        steps = p.get("delay_s") / dt_s
        n = torch.floor(steps + 1e-9)
        f = (steps - n).clamp_min(0.0)
        n = n.to(torch.int64).clamp(max=history.shape[-1] - 2)
        late = (1 - f) * history.gather(-1, n.unsqueeze(-1)).squeeze(-1) \
            + f * history.gather(-1, (n + 1).unsqueeze(-1)).squeeze(-1)
        return steer_rad + w * (late - steer_rad), {"past_steer_rad": history[..., :-1]}
