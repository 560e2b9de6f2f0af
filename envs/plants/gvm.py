"""The GVM as a plant: the learned world model in place of the car (the paper's GLC pre-training).

Sec. IV pre-trains the GLC "on the already trained GVM", with X_k replaced by the GVM's own
prediction X_hat_k. ``GVMPlant`` makes that a plain ``TrackEnv``: the env's state IS the GVM's
rollout, and everything a controller sees (wheel Frenet coordinates, heading error, desired point)
is computed from it by the env exactly as for the real plants, so the GLC, its loss and the
Collector loop need nothing special.

The GVM's graph G_m needs the observation at step k (wheel nodes in Frenet coordinates), which a
plant never sees, so this plant declares ``needs_observation = True`` and ``TrackEnv._step`` passes
the current observation TensorDict. Not in the ``PLANTS`` registry: it is built around a trained
``GraphVehicleModel`` (``make_glc_learner`` uses it), not by name from a config.

State ``[B, 6]``: x_m, y_m, heading_rad, speed_m_s (the GVM's X), yaw_rate_rad_s (the heading change
of the last step / dt) and steer_rad (the last applied command, clipped to 1 rad as ``GVMLoss`` does).
The GVM runs without gradient; the steering offset of D1 (``envs/perturbations/steer_offset.py``, added by
the env to the action) reaches it as part of the steer, so pre-train at nominal parameters.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from envs.plants.base import Plant
from glc_torchrl.models.graphs import gvm_inputs_from_td
from glc_torchrl.models.bicycle import STEER_LIMIT_RAD
from glc_torchrl.models.gvm import GraphVehicleModel

__all__ = ["GVMPlant"]


class GVMPlant(Plant):
    name = "gvm"
    state_dim = 6
    state_names = ("x_m", "y_m", "heading_rad", "speed_m_s", "yaw_rate_rad_s", "steer_rad")
    needs_observation = True

    def __init__(self, gvm: GraphVehicleModel | list[GraphVehicleModel]):
        """``gvm``: one GVM for every row, or one per row (E learners' GVMs, batched pre-training)."""
        self.gvm = gvm

    def initial_state(self, pose, speed_m_s, params):
        z = torch.zeros_like(speed_m_s)
        return torch.stack([pose[:, 0], pose[:, 1], pose[:, 2], speed_m_s, z, z], dim=-1)

    def step(self, state, action, params, dt_s, observation: TensorDictBase | None = None):
        if observation is None:
            raise ValueError("gvm plant: step needs the observation at step k (its graph G_m); "
                             "TrackEnv passes it because needs_observation is True")
        steer = action[:, 0].clamp(-STEER_LIMIT_RAD, STEER_LIMIT_RAD)
        throttle, brake = action[:, 1].clamp(0.0, 1.0), action[:, 2].clamp(0.0, 1.0)
        with torch.no_grad():
            if isinstance(self.gvm, (list, tuple)):
                if len(self.gvm) != state.shape[0]:
                    raise ValueError(f"gvm plant: {len(self.gvm)} GVMs for {state.shape[0]} rows")
                X_hat = torch.cat([self._predict(g, observation[e:e + 1], state[e:e + 1], steer[e:e + 1],
                                                 throttle[e:e + 1], brake[e:e + 1], params[e:e + 1], dt_s)
                                   for e, g in enumerate(self.gvm)])  # each row on its own GVM
            else:
                X_hat = self._predict(self.gvm, observation, state, steer, throttle, brake, params, dt_s)
        yaw_rate = (X_hat[:, 2] - state[:, 2]) / dt_s
        return torch.cat([X_hat, yaw_rate.unsqueeze(-1), steer.unsqueeze(-1)], dim=-1)

    @staticmethod
    def _predict(gvm, observation, state, steer, throttle, brake, params, dt_s):
        x, ea = gvm_inputs_from_td(observation, steer, throttle, dt_s, dtype=torch.float32)
        return gvm(x, ea, state[:, :4], steer, throttle, brake, params, dt_s)[0]

    def observe(self, state, params):
        return {"x_m": state[:, 0], "y_m": state[:, 1], "heading_rad": state[:, 2], "speed_m_s": state[:, 3],
                "yaw_rate_rad_s": state[:, 4], "steer_rad": state[:, 5]}
