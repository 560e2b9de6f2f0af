"""Gaussian noise on what the sensors report: pose (x, y), heading and speed."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from envs.perturbations.base import Perturbation, register
from glc_torchrl.validation import in_range


@register
@dataclass(frozen=True)
class SensorNoise(Perturbation):
    kind = "sensor_noise"
    channel = "observation"
    description = "zero-mean Gaussian noise on the measured pose, heading and speed"

    pose_std_m: float = in_range(0.05, "[0, 5]", "m")
    heading_std_rad: float = in_range(0.005, "[0, 0.5]", "rad")
    speed_std_m_s: float = in_range(0.0, "[0, 5]", "m/s")

    @staticmethod
    def apply(measured, p, w, generator):
        B = measured["x_m"].shape[0]
        out = dict(measured)
        sd_xy, sd_psi, sd_v = w * p.get("pose_std_m"), w * p.get("heading_std_rad"), w * p.get("speed_std_m_s")
        if bool((sd_xy > 0).any() or (sd_psi > 0).any()):
            g = torch.randn((B, 3), generator=generator, dtype=torch.float64).to(sd_xy.device)
            out["x_m"] = out["x_m"] + sd_xy * g[:, 0]
            out["y_m"] = out["y_m"] + sd_xy * g[:, 1]
            out["heading_rad"] = out["heading_rad"] + sd_psi * g[:, 2]
        if bool((sd_v > 0).any()):
            g = torch.randn((B,), generator=generator, dtype=torch.float64).to(sd_v.device)
            out["speed_m_s"] = out["speed_m_s"] + sd_v * g
        return out
