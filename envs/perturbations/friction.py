"""Tire-road friction scaled (the paper's D2 halves it): the plant's peak tire force."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from envs.perturbations.base import Perturbation, register
from glc_torchrl.validation import in_range


def blend(nominal: torch.Tensor, scale: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``nominal`` scaled by ``scale`` at full weight, by 1 at none, linearly between (the full
    weight multiplies by ``scale`` itself, so a preset from the start equals a plain scaling)."""
    return nominal * torch.where(w >= 1, scale, 1 + w * (scale - 1))


@register
@dataclass(frozen=True)
class Friction(Perturbation):
    kind = "friction"
    channel = "dynamics"
    description = "tire-road friction coefficient scaled"
    plant_keys = ("mu",)

    scale: float = in_range(0.5, "[0.05, 2]")

    @staticmethod
    def apply(plant_params, p, w):
        plant_params.set_("mu", blend(plant_params.get("mu"), p.get("scale"), w))
