"""Composition of lateral + longitudinal controllers and per-step timing of a module."""

from __future__ import annotations

import time

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential


def compose(lateral: TensorDictModuleBase, longitudinal: TensorDictModuleBase) -> TensorDictSequential:
    """Lateral then longitudinal controller, one policy for the env / Collector."""
    return TensorDictSequential(lateral, longitudinal)


class TimedModule(TensorDictModuleBase):
    """Wraps a TensorDictModule and records the wall time of each call in ``self.times_s``.

    The Collector calls the policy once per env step; this measures the controller's compute time
    (the paper's "compute time") without instrumenting every controller.
    """

    def __init__(self, module: TensorDictModuleBase):
        super().__init__()
        self.module = module
        self.in_keys = list(module.in_keys)
        self.out_keys = list(module.out_keys)
        self.times_s: list[float] = []

    def forward(self, tensordict: TensorDictBase, *args, **kwargs) -> TensorDictBase:
        t0 = time.perf_counter()
        out = self.module(tensordict, *args, **kwargs)
        self.times_s.append(time.perf_counter() - t0)
        return out
