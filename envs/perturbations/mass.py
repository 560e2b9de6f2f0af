"""The car's mass and yaw inertia scaled together (a load): the plant's, never the controller's."""
from __future__ import annotations

from dataclasses import dataclass

from envs.perturbations.base import Perturbation, register
from envs.perturbations.friction import blend
from glc_torchrl.validation import in_range


@register
@dataclass(frozen=True)
class Mass(Perturbation):
    kind = "mass"
    channel = "dynamics"
    description = "vehicle mass and yaw inertia scaled (the controller keeps the nominal values)"
    plant_keys = ("mass_kg", "yaw_inertia_kg_m2")

    scale: float = in_range(1.3, "[0.5, 3]")

    @staticmethod
    def apply(plant_params, p, w):
        for key in Mass.plant_keys:
            if key in plant_params.keys():
                plant_params.set_(key, blend(plant_params.get(key), p.get("scale"), w))
