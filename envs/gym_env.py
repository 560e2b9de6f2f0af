"""gymnasium registration of the same world: one car, flat float32 observation, Box(3) action.

    import gymnasium as gym, envs.gym_env
    env = gym.make("glc/TrackDriving-v0", track="kyalami", plant="dynamic", perturb="D1")

Observation (float32): speed (m/s), yaw rate (rad/s), applied steer (rad), lateral error (m),
heading error (rad), front-axle lateral error (m), front-axle heading error (rad), curvature (1/m),
reference speed (m/s), then the next ``horizon`` reference points in the car frame (x, y in m).
Action: (steer rad in [-1, 1], throttle [0, 1], brake [0, 1]). Reward: -lateral_error^2.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torchrl.envs.utils import step_mdp

from envs.track_env import TERMINATION_REASONS, TrackEnv

ENV_ID = "glc/TrackDriving-v0"
_SCALARS = ("speed_m_s", "yaw_rate_rad_s", "steer_applied_rad", "lateral_error_m", "heading_error_rad",
            "front_lateral_error_m", "front_heading_error_rad", "curvature_1_m", "ref_speed_m_s")


class TrackDrivingEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, track: str = "montreal", plant: str = "dynamic", vehicle: str = "tesla_model3",
                 perturb: str = "none", horizon: int = 10, max_steps: int | None = None,
                 tracks_source: str = "auto"):
        from envs.builders import make_perturbed_params
        from envs.plants import make_plant
        from glc_torchrl.reference import build_reference
        from glc_torchrl.tracks import load_track
        from glc_torchrl.vehicles import get_vehicle

        trk = load_track(track, source=tracks_source)
        ref = build_reference(trk)
        params = make_perturbed_params(get_vehicle(vehicle), perturb, 1)
        self._env = TrackEnv(trk, ref, make_plant(plant), params, horizon=max(horizon, 1), max_steps=max_steps)
        self.horizon = int(horizon)
        n = len(_SCALARS) + 2 * self.horizon
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32)
        self.action_space = spaces.Box(np.array([-1.0, 0.0, 0.0], dtype=np.float32),
                                       np.array([1.0, 1.0, 1.0], dtype=np.float32), dtype=np.float32)
        self._td = None

    def _obs(self, td) -> np.ndarray:
        scalars = torch.stack([td.get(k)[0] for k in _SCALARS])
        x, y, psi = td.get("pose")[0]
        win = td.get("ref_window")[0, : self.horizon, :2]
        dx, dy = win[:, 0] - x, win[:, 1] - y
        c, s = torch.cos(psi), torch.sin(psi)
        local = torch.stack([c * dx + s * dy, -s * dx + c * dy], dim=-1).reshape(-1)
        return torch.cat([scalars, local]).to(torch.float32).numpy()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(seed)
        self._td = self._env.reset()
        return self._obs(self._td), {}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(3)
        td = self._td.clone()
        td.set("steer_cmd_rad", torch.tensor([a[0]], dtype=torch.float64))
        td.set("throttle", torch.tensor([a[1]], dtype=torch.float64))
        td.set("brake", torch.tensor([a[2]], dtype=torch.float64))
        out = self._env.step(td)
        nxt = out.get("next")
        self._td = step_mdp(out)  # the next root: the observation plus the params it carries
        reward = float(nxt.get("reward")[0, 0])
        terminated = bool(nxt.get("terminated")[0, 0])
        truncated = bool(nxt.get("truncated")[0, 0])
        info = {"terminated_reason": TERMINATION_REASONS[int(nxt.get("terminated_reason")[0])]}
        return self._obs(nxt), reward, terminated, truncated, info


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="envs.gym_env:TrackDrivingEnv")
