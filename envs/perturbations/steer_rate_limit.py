"""A slow steering actuator: the command it passes on changes by at most ``rate_rad_s`` per second."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from envs.perturbations.base import Perturbation, register
from glc_torchrl.validation import in_range


@register
@dataclass(frozen=True)
class SteerRateLimit(Perturbation):
    kind = "steer_rate_limit"
    channel = "action"
    description = "the steering command passed to the plant changes by at most rate_rad_s"
    order = 20  # after a delay, before the mechanical offset

    rate_rad_s: float = in_range(0.3, "(0, 100]", "rad/s")

    @classmethod
    def initial_memory(cls, p, dt_s):
        return {"passed_steer_rad": torch.zeros(*p.batch_size, dtype=torch.float64, device=p.device)}

    @staticmethod
    def apply(steer_rad, p, w, memory, dt_s):
        last = memory["passed_steer_rad"]
        step = p.get("rate_rad_s") * dt_s
        limited = last + (steer_rad - last).clamp(-step, step)
        out = steer_rad + w * (limited - steer_rad)
        return out, {"passed_steer_rad": out}
