"""The weights of E independent copies of a network as one ``[E, P]`` tensor.

``FlatLayout(module)`` says where each parameter lies in a flat vector (``named_parameters`` order,
the order of ``torch.nn.utils.parameters_to_vector``); ``unflatten`` gives the ``{name: view}``
that ``torch.func.functional_call`` takes, so one learner's forward is the module's own forward on
its row of the ``[E, P]`` tensor, and E learners are that call under ``torch.func.vmap``. The
module itself is only the skeleton (its buffers and structure); the ``[E, P]`` tensor is the truth.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn.utils import parameters_to_vector, vector_to_parameters

__all__ = ["FlatLayout"]


class FlatLayout:
    """Names, shapes and offsets of a module's parameters in a flat vector of ``size`` entries."""

    def __init__(self, module: nn.Module):
        named = list(module.named_parameters())
        self.names = [k for k, _ in named]
        self.shapes = [tuple(p.shape) for _, p in named]
        self.numels = [math.prod(s) for s in self.shapes]
        self.size = int(sum(self.numels))

    def flatten(self, module: nn.Module) -> Tensor:
        """The module's parameters as one detached vector ``[P]``."""
        return parameters_to_vector(module.parameters()).detach().clone()

    def unflatten(self, flat: Tensor, prefix: str = "") -> dict[str, Tensor]:
        """``{prefix + name: view of flat}`` for ``functional_call`` (``flat`` [P], or [..., P] views)."""
        parts = flat.split(self.numels, dim=-1)
        return {prefix + k: p.view(*flat.shape[:-1], *s) for k, s, p in zip(self.names, self.shapes, parts)}

    def load(self, module: nn.Module, flat: Tensor) -> nn.Module:
        """Copy ``flat`` [P] into the module's parameters; returns the module."""
        with torch.no_grad():
            vector_to_parameters(flat.detach().to(next(module.parameters()).dtype), module.parameters())
        return module
