"""Named perturbations, each a parameter edit with a declared channel.

A perturbation never changes code paths: it edits rows of the parameter TensorDict
(``td["params", ...]``), so one batch can hold several conditions side by side. The channel says
where the edited parameter acts:

- ``action``: on the command before the plant (the env adds ``steer_offset_rad`` to the steer);
- ``dynamics``: inside the plant (``mu`` scales the tire peak force);
- ``observation``: on what the controller sees (``pose_noise_std_m`` perturbs the observed pose;
  metrics always use the true pose).

Add one with :func:`register_perturbation`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal, Sequence

import torch
from tensordict import TensorDictBase

Channel = Literal["action", "dynamics", "observation"]


@dataclass(frozen=True)
class Perturbation:
    name: str
    channel: Channel
    description: str
    edit: Callable[[TensorDictBase, torch.Tensor], None]  # (params, row mask [B] bool) -> in place
    #: parameter keys the edit changes; a ``dynamics`` perturbation applies only to a plant that reads them
    params: tuple[str, ...] = ()


PERTURBATIONS: dict[str, Perturbation] = {}


class PerturbationError(ValueError):
    pass


def register_perturbation(p: Perturbation) -> Perturbation:
    if p.channel not in ("action", "dynamics", "observation"):
        raise PerturbationError(f"perturbation {p.name!r}: unknown channel {p.channel!r}")
    PERTURBATIONS[p.name] = p
    return p


def get_perturbation(name: str) -> Perturbation:
    try:
        return PERTURBATIONS[name]
    except KeyError:
        raise PerturbationError(
            f"unknown perturbation {name!r}; valid names: {', '.join(sorted(PERTURBATIONS))}"
        ) from None


def check_applies(names: str | Sequence[str], plant_name: str, plant_param_keys: Sequence[str]) -> None:
    """PerturbationError if a ``dynamics`` perturbation edits only parameters the plant never reads
    (its results would be labelled with it and equal to no perturbation). ``action`` and
    ``observation`` perturbations act in the env, so every plant feels them."""
    for name in dict.fromkeys([names] if isinstance(names, str) else list(names)):
        p = get_perturbation(str(name))
        if p.channel != "dynamics" or not p.params:
            continue
        if not set(p.params) & set(plant_param_keys):
            raise PerturbationError(
                f"perturb={p.name} ({p.description}; edits {', '.join(p.params)}) has no effect on "
                f"plant={plant_name}, which does not read {', '.join(p.params)}; use a plant that models it "
                "(dynamic or commonroad_mb)")


def apply_perturbations(params: TensorDictBase, names: str | Sequence[str], rows: torch.Tensor | None = None) -> TensorDictBase:
    """Apply perturbations in place to ``params`` (batch [B]).

    ``names`` is one name for every row, or a sequence of B names (one per row) so a batch can
    mix conditions. ``rows`` optionally restricts a single name to a boolean mask.
    """
    batch = params.batch_size[0]
    if isinstance(names, str):
        mask = torch.ones(batch, dtype=torch.bool) if rows is None else rows.bool()
        get_perturbation(names).edit(params, mask)
        return params
    if len(names) != batch:
        raise PerturbationError(f"got {len(names)} perturbation names for a batch of {batch} envs")
    for name in dict.fromkeys(names):
        mask = torch.tensor([n == name for n in names], dtype=torch.bool)
        get_perturbation(name).edit(params, mask)
    return params


def _add(key: str, value: float) -> Callable[[TensorDictBase, torch.Tensor], None]:
    def edit(params: TensorDictBase, mask: torch.Tensor) -> None:
        t = params.get(key)
        params.set_(key, torch.where(mask.to(t.device), t + value, t))

    return edit


def _scale(key: str, factor: float) -> Callable[[TensorDictBase, torch.Tensor], None]:
    def edit(params: TensorDictBase, mask: torch.Tensor) -> None:
        t = params.get(key)
        params.set_(key, torch.where(mask.to(t.device), t * factor, t))

    return edit


def _set(key: str, value: float) -> Callable[[TensorDictBase, torch.Tensor], None]:
    def edit(params: TensorDictBase, mask: torch.Tensor) -> None:
        t = params.get(key)
        params.set_(key, torch.where(mask.to(t.device), torch.full_like(t, value), t))

    return edit


register_perturbation(Perturbation("none", "action", "no perturbation", lambda params, mask: None))
register_perturbation(
    Perturbation("D1", "action", "paper D1: +2.5 deg added to the commanded steer (wheel misalignment)",
                 _add("steer_offset_rad", math.radians(2.5)), params=("steer_offset_rad",))
)
register_perturbation(
    Perturbation("D1neg", "action", "paper D1 with the other sign: -2.5 deg steering offset",
                 _add("steer_offset_rad", -math.radians(2.5)), params=("steer_offset_rad",))
)
register_perturbation(
    Perturbation("D2", "dynamics", "paper D2: tire-road friction halved from the start", _scale("mu", 0.5),
                 params=("mu",))
)
register_perturbation(
    Perturbation("pose_noise", "observation", "Gaussian noise (0.05 m, 0.005 rad) on the observed pose",
                 lambda params, mask: (_set("pose_noise_std_m", 0.05)(params, mask),
                                       _set("heading_noise_std_rad", 0.005)(params, mask)) and None,
                 params=("pose_noise_std_m", "heading_noise_std_rad"))
)
