"""Predetermined, diverse manoeuvres for pre-training the GVM (the paper's Sec. IV).

The paper drives the car with "pre-determined throttle and steering values" and learns the GVM on
the fly. On a circuit an open-loop steer schedule leaves the track within seconds, so
``ExcitationDrive`` keeps a Stanley + PID underneath and ADDS a predetermined schedule to them:

- steer: consecutive segments of ``segment_s`` seconds cycling through the four shapes the issue
  names -- a step (held +a then -a), a sine, a chirp (0.2 -> 2 Hz) and random holds (a new value
  every 0.5-2 s) -- each of a random amplitude;
- speed: every segment the PID tracks the reference speed times a random factor in
  ``speed_scale``, so the manoeuvres are seen across speeds (the PID's throttle and brake are the
  measured disturbance the GVM learns with).

Amplitudes are lateral accelerations (m/s^2), turned into a road-wheel angle with the kinematic
relation ``delta = a L / v^2`` at the current speed (floored at 5 m/s): the same schedule excites a
car at 10 m/s and at 60 m/s equally hard instead of spinning the fast one. The schedule is drawn
once from ``seed`` (numpy PCG64), so a pre-training run is reproducible; it is indexed by the env's
``step_count``, per row.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from glc_torchrl.controllers.pid import PID_IN_KEYS, make_pid
from glc_torchrl.controllers.stanley import make_stanley

__all__ = ["ExcitationDrive", "excitation_schedule", "SHAPES"]

SHAPES = ("step", "sine", "chirp", "hold")
_MIN_SPEED_M_S = 5.0


def excitation_schedule(num_steps: int, dt_s: float, *, seed: int = 0, segment_s: float = 8.0,
                        accel_m_s2: tuple[float, float] = (0.3, 2.0),
                        speed_scale: tuple[float, float] = (0.5, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """``(lateral_accel_m_s2 [num_steps], speed_factor [num_steps])`` of the predetermined drive.

    Segment ``i`` has shape ``SHAPES[i % 4]``, an amplitude uniform in ``accel_m_s2`` and a speed
    factor uniform in ``speed_scale``. Every segment starts and ends at 0 (a ramp of 0.5 s at both
    ends) so the shapes do not jump into each other.
    """
    if num_steps < 1 or dt_s <= 0 or segment_s <= 0:
        raise ValueError(f"excitation: need num_steps >= 1, dt_s > 0, segment_s > 0; got {num_steps}, {dt_s}, "
                         f"{segment_s}")
    rng = np.random.default_rng(np.random.PCG64(int(seed)))
    n_seg = max(1, int(round(segment_s / dt_s)))
    t = np.arange(n_seg) * dt_s
    ramp = np.clip(np.minimum(t, segment_s - t) / 0.5, 0.0, 1.0)
    accel, speed = [], []
    for i in range(int(math.ceil(num_steps / n_seg))):
        amp = float(rng.uniform(*accel_m_s2))
        shape = SHAPES[i % len(SHAPES)]
        if shape == "step":
            sig = np.where(t < 0.5 * segment_s, amp, -amp)
        elif shape == "sine":
            sig = amp * np.sin(2 * math.pi * t / float(rng.uniform(1.0, 4.0)))
        elif shape == "chirp":  # instantaneous frequency f0 -> f1 linearly over the segment
            f0, f1 = 0.2, 2.0
            sig = amp * np.sin(2 * math.pi * (f0 * t + 0.5 * (f1 - f0) / segment_s * t * t))
        else:  # random holds
            sig = np.empty(n_seg)
            k = 0
            while k < n_seg:
                n = max(1, int(round(float(rng.uniform(0.5, 2.0)) / dt_s)))
                sig[k:k + n] = amp * float(rng.uniform(-1.0, 1.0))
                k += n
        accel.append(sig * ramp)
        speed.append(np.full(n_seg, float(rng.uniform(*speed_scale))))
    return np.concatenate(accel)[:num_steps], np.concatenate(speed)[:num_steps]


class ExcitationDrive(TensorDictModuleBase):
    """Stanley + PID plus the predetermined schedule (module doc). Writes ``steer_cmd_rad``,
    ``throttle``, ``brake``; use it as the whole policy (it contains its own PID).

    Args:
        num_steps: length of the schedule; later steps repeat it from the start.
        dt_s: the env's sampling period (s).
        seed, segment_s, accel_m_s2, speed_scale: see ``excitation_schedule``.
    """

    def __init__(self, num_steps: int, dt_s: float = 0.1, *, seed: int = 0, segment_s: float = 8.0,
                 accel_m_s2: tuple[float, float] = (0.3, 2.0), speed_scale: tuple[float, float] = (0.5, 1.0)):
        super().__init__()
        self.stanley = make_stanley()
        self.pid = make_pid(dt_s=dt_s)
        accel, speed = excitation_schedule(num_steps, dt_s, seed=seed, segment_s=segment_s,
                                           accel_m_s2=tuple(accel_m_s2), speed_scale=tuple(speed_scale))
        self.register_buffer("accel_m_s2", torch.as_tensor(accel, dtype=torch.float64))
        self.register_buffer("speed_factor", torch.as_tensor(speed, dtype=torch.float64))
        self.in_keys = list(dict.fromkeys([*self.stanley.in_keys, *PID_IN_KEYS, ("params", "wheelbase_m")]))
        self.out_keys = ["steer_cmd_rad", "throttle", "brake"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        k = td.get("step_count").reshape(-1).long() % self.accel_m_s2.shape[0]
        v = td.get("speed_m_s")
        td = self.stanley(td)
        accel = self.accel_m_s2[k].to(v.dtype).reshape(v.shape)
        extra = accel * td.get(("params", "wheelbase_m")).to(v.dtype) / v.clamp_min(_MIN_SPEED_M_S) ** 2
        td.set("steer_cmd_rad", (td.get("steer_cmd_rad") + extra).clamp(-1.0, 1.0))
        ref = td.get("ref_speed_m_s")
        td.set("ref_speed_m_s", ref * self.speed_factor[k].to(ref.dtype).reshape(ref.shape))
        td = self.pid(td)
        td.set("ref_speed_m_s", ref)  # the observation is left as the env wrote it
        return td
