"""A constant bias on what the sensors report: the pose shifted in the car's frame, heading, speed."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from envs.perturbations.base import Perturbation, register
from glc_torchrl.validation import in_range


@register
@dataclass(frozen=True)
class SensorBias(Perturbation):
    kind = "sensor_bias"
    channel = "observation"
    description = "a constant bias on the measured pose (in the car's frame), heading and speed"

    lateral_m: float = in_range(0.1, "[-5, 5]", "m")  # to the car's left
    longitudinal_m: float = in_range(0.0, "[-20, 20]", "m")  # ahead of the car
    heading_rad: float = in_range(0.0, "[-0.5, 0.5]", "rad")
    speed_m_s: float = in_range(0.0, "[-10, 10]", "m/s")

    @staticmethod
    def apply(measured, p, w, generator):
        psi = measured["heading_rad"]
        lon, lat = w * p.get("longitudinal_m"), w * p.get("lateral_m")
        c, s = torch.cos(psi), torch.sin(psi)
        return {**measured, "x_m": measured["x_m"] + lon * c - lat * s, "y_m": measured["y_m"] + lon * s + lat * c,
                "heading_rad": psi + w * p.get("heading_rad"), "speed_m_s": measured["speed_m_s"] + w * p.get("speed_m_s")}
