"""A steering offset (wheel misalignment, the paper's D1): added to the command before the plant."""
from __future__ import annotations

import math
from dataclasses import dataclass

from envs.perturbations.base import Perturbation, register
from glc_torchrl.validation import in_range


@register
@dataclass(frozen=True)
class SteerOffset(Perturbation):
    kind = "steer_offset"
    channel = "action"
    description = "a constant offset added to the commanded road-wheel angle (wheel misalignment)"
    order = 30  # last on the steering path: the mechanical offset after the actuator

    offset_deg: float = in_range(2.5, "[-30, 30]", "deg")

    def values(self) -> dict[str, float]:
        return {"offset_rad": math.radians(self.offset_deg)}

    @staticmethod
    def apply(steer_rad, p, w, memory, dt_s):
        return steer_rad + w * p.get("offset_rad"), memory
