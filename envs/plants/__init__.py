"""Plants behind one interface (``envs.plants.base.Plant``): ``kinematic``, ``dynamic``, ``commonroad_mb``.

``make_plant(name, **kwargs)`` builds one; ``PLANTS`` maps names to classes. Imports are light:
``commonroad_mb`` imports CommonRoad and scipy only when used.
"""
from __future__ import annotations

import importlib

from envs.plants.base import Plant

__all__ = ["PLANTS", "make_plant", "Plant"]

#: name -> "module:Class" (resolved lazily so importing the registry stays cheap).
PLANTS: dict[str, str] = {
    "kinematic": "envs.plants.kinematic:KinematicPlant",
    "dynamic": "envs.plants.dynamic:DynamicPlant",
    "commonroad_mb": "envs.plants.commonroad_mb:CommonRoadMBPlant",
}
DEFAULT_PLANT = "dynamic"


def plant_class(name: str) -> type[Plant]:
    if name not in PLANTS:
        raise ValueError(f"unknown plant {name!r}; valid plants: {', '.join(sorted(PLANTS))}")
    module, cls = PLANTS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def make_plant(name: str = DEFAULT_PLANT, **kwargs) -> Plant:
    """A new plant ``name`` (``kinematic``, ``dynamic``, ``commonroad_mb``).

    ``kwargs`` go to the constructor (e.g. ``substeps=0`` for the default, ``compile=True``);
    ``substeps``/``compile`` are accepted by every plant (``commonroad_mb`` ignores ``compile``).
    """
    return plant_class(name)(**kwargs)
