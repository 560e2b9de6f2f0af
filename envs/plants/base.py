"""The plant interface: every simulator of the car behind the env (see ARCHITECTURE.md).

All plants are batched over ``B`` envs, float64, and stateless: the state is a ``[B, n]`` tensor the
env keeps in its TensorDict, and vehicle parameters come per row from the parameter TensorDict
(``glc_torchrl.vehicles.make_params``), so perturbations are edits of that TensorDict.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

__all__ = ["Plant", "OBS_KEYS", "ACTION_NAMES", "POSE_NAMES"]

#: Keys of ``Plant.observe``; each a ``[B]`` tensor.
OBS_KEYS = ("x_m", "y_m", "heading_rad", "speed_m_s", "yaw_rate_rad_s", "steer_rad")
#: Columns of the ``action`` tensor given to ``Plant.step``.
ACTION_NAMES = ("steer_rad", "throttle", "brake")
#: Columns of the ``pose`` tensor given to ``Plant.initial_state`` (at the centre of the wheelbase).
POSE_NAMES = ("x_m", "y_m", "heading_rad")


class Plant:
    """Abstract plant.

    Attributes:
        name: registry name.
        state_dim: ``n``, columns of the state tensor.
        state_names: names of the state columns (with units).

    ``step`` never raises on NaN/inf input: non-finite values propagate to the output, and the env
    detects them with ``is_finite``. Steer commands beyond the actuator limit ``steer_max_rad`` are
    saturated by the plant; throttle and brake are clipped to [0, 1].
    """

    name: str = "plant"
    state_dim: int = 0
    state_names: tuple[str, ...] = ()
    #: Keys of the parameter TensorDict the plant reads (``step`` and ``observe``); a ``dynamics``
    #: perturbation that edits none of them would do nothing, and is refused
    #: (``envs.perturbations.check_applies``).
    param_keys: tuple[str, ...] = ()
    #: True: ``TrackEnv`` calls ``step(..., observation=td)`` with the observation at step k (a
    #: learned model whose inputs are in track coordinates, ``envs.plants.gvm.GVMPlant``).
    needs_observation: bool = False
    #: True: ``step_tensors`` is the step as pure torch ops on ``[B, ...]`` tensors (no python-float
    #: path, no host sync), so ``TrackEnv(compile_observation=True)`` traces it with the observation
    #: into one compiled graph.
    traceable: bool = False

    def initial_state(self, pose: torch.Tensor, speed_m_s: torch.Tensor, params: TensorDictBase) -> torch.Tensor:
        """State ``[B, n]`` of cars at ``pose [B, 3]`` = (x_m, y_m, heading_rad) at CW, moving
        straight ahead at ``speed_m_s [B]`` with the wheels straight."""
        raise NotImplementedError

    def step(self, state: torch.Tensor, action: torch.Tensor, params: TensorDictBase, dt_s: float) -> torch.Tensor:
        """Advance ``state [B, n]`` by ``dt_s`` seconds under ``action [B, 3]`` = (steer_cmd_rad,
        throttle, brake), held over the step. Returns the next state ``[B, n]``."""
        raise NotImplementedError

    def step_tensors(self, state: torch.Tensor, action: torch.Tensor, params, dt_s: float) -> torch.Tensor:
        """``step`` on the batched torch path only (``traceable`` plants); ``params`` maps at least
        ``param_keys`` to ``[B]`` tensors (a TensorDict or a dict)."""
        raise NotImplementedError(f"{type(self).__name__} has no traceable step")

    def observe(self, state: torch.Tensor, params: TensorDictBase) -> dict[str, torch.Tensor]:
        """``OBS_KEYS`` -> ``[B]`` tensors: pose at CW, speed of CW, yaw rate, applied road-wheel angle."""
        raise NotImplementedError

    def is_finite(self, state: torch.Tensor) -> torch.Tensor:
        """``bool [B]``: every column of the row is finite."""
        return torch.isfinite(state).all(dim=-1)

    @staticmethod
    def n_substeps(dt_s: float, max_substep_s: float, substeps: int) -> int:
        """``substeps`` if > 0, else the fewest substeps of at most ``max_substep_s`` seconds."""
        if substeps > 0:
            return int(substeps)
        return max(1, int(math.ceil(dt_s / max_substep_s - 1e-9)))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, state_dim={self.state_dim})"
