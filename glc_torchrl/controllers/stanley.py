"""Stanley lateral controller (Thrun et al. 2006), as the paper's baseline (section V-B-2).

delta = psi + atan(k * e_ct / (v + eps)) at the front axle, with psi the heading of the path minus
the heading of the car and e_ct the cross-track error of the front axle, positive when the car is
right of the path. In our Frenet convention (d positive left, heading error = car - path) this is
delta = -heading_error - atan(k * d_front / (v + eps)).
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn

STANLEY_IN_KEYS = ["front_lateral_error_m", "front_heading_error_rad", "speed_m_s"]
STANLEY_OUT_KEYS = ["steer_cmd_rad"]


class StanleyController(nn.Module):
    def __init__(self, gain_k: float = 1.0, softening_m_s: float = 0.1, steer_limit_rad: float = 1.0):
        super().__init__()
        if steer_limit_rad <= 0:
            raise ValueError(f"stanley: steer_limit_rad must be > 0, got {steer_limit_rad}")
        self.gain_k = float(gain_k)
        self.softening_m_s = float(softening_m_s)
        self.steer_limit_rad = float(steer_limit_rad)

    def forward(self, front_lateral_error_m: torch.Tensor, front_heading_error_rad: torch.Tensor,
                speed_m_s: torch.Tensor) -> torch.Tensor:
        delta = -front_heading_error_rad - torch.atan2(
            self.gain_k * front_lateral_error_m, speed_m_s.clamp_min(0.0) + self.softening_m_s)
        return delta.clamp(-self.steer_limit_rad, self.steer_limit_rad)


def make_stanley(gain_k: float = 1.0, softening_m_s: float = 0.1, steer_limit_rad: float = 1.0) -> TensorDictModule:
    return TensorDictModule(StanleyController(gain_k, softening_m_s, steer_limit_rad),
                            in_keys=STANLEY_IN_KEYS, out_keys=STANLEY_OUT_KEYS)
