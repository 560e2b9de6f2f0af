"""Stanley lateral controller (Thrun et al. 2006), as the paper's baseline (section V-B-2).

delta = psi + atan(k * e_ct / (v + eps)) at the front axle, with psi the heading of the path minus
the heading of the car and e_ct the cross-track error of the front axle, positive when the car is
right of the path. In our Frenet convention (d positive left, heading error = car - path) this is
delta = -heading_error - atan(k * d_front / (v + eps)).

The law is written once (``_stanley_law``) over ``glc_torchrl.ops``: ``[B]`` tensors, or for a few
rows on the CPU without autograd, python floats (``use_math_path``, as the PID).
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from glc_torchrl.ops import MATH, TORCH, float_columns, use_math_path

STANLEY_IN_KEYS = ["front_lateral_error_m", "front_heading_error_rad", "speed_m_s"]
STANLEY_OUT_KEYS = ["steer_cmd_rad"]


def _stanley_law(ops, c: "StanleyController", lateral_m, heading_rad, speed_m_s):
    """The steering command (rad) from the front axle's lateral and heading error and the speed:
    floats (``MATH``) or ``[B]`` tensors (``TORCH``)."""
    delta = -heading_rad - ops.atan2(c.gain_k * lateral_m, ops.clamp_min(speed_m_s, 0.0) + c.softening_m_s)
    return ops.clamp(delta, -c.steer_limit_rad, c.steer_limit_rad)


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
        if speed_m_s.dim() == 1 and use_math_path(front_lateral_error_m, front_heading_error_rad, speed_m_s):
            rows = [(_stanley_law(MATH, self, d, h, v),) for d, h, v in
                    zip(front_lateral_error_m.tolist(), front_heading_error_rad.tolist(), speed_m_s.tolist())]
            return float_columns(rows, speed_m_s)[0]
        return _stanley_law(TORCH, self, front_lateral_error_m, front_heading_error_rad, speed_m_s)


def make_stanley(gain_k: float = 1.0, softening_m_s: float = 0.1, steer_limit_rad: float = 1.0) -> TensorDictModule:
    return TensorDictModule(StanleyController(gain_k, softening_m_s, steer_limit_rad),
                            in_keys=STANLEY_IN_KEYS, out_keys=STANLEY_OUT_KEYS)
