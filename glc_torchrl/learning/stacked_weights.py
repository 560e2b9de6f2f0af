"""The weights of E independent copies of a network as one ``[E, P]`` tensor.

``FlatLayout(module)`` says where each parameter lies in a flat vector (``named_parameters`` order,
the order of ``torch.nn.utils.parameters_to_vector``); ``unflatten`` gives the ``{name: view}``
that ``torch.func.functional_call`` takes, so one learner's forward is the module's own forward on
its row of the ``[E, P]`` tensor, and E learners are that call under ``torch.func.vmap``. The
module itself is only the skeleton (its buffers and structure); the ``[E, P]`` tensor is the truth.
A submodule that can read its parameters as one vector (a G2O: ``FLAT_WEIGHTS``) is also given its
segment of that tensor, so its forward does not concatenate them again.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn.utils import parameters_to_vector, vector_to_parameters

from glc_torchrl.models.g2o import FLAT_WEIGHTS

__all__ = ["FlatLayout"]


class FlatLayout:
    """Names, shapes and offsets of a module's parameters in a flat vector of ``size`` entries."""

    def __init__(self, module: nn.Module):
        named = list(module.named_parameters())
        self.names = [k for k, _ in named]
        self.shapes = [tuple(p.shape) for _, p in named]
        self.numels = [math.prod(s) for s in self.shapes]
        self.size = int(sum(self.numels))
        # A submodule that reads its parameters as one vector (``FLAT_WEIGHTS``) is given its segment
        # of the flat vector instead of a view per parameter: its parameters lie together, in its own
        # order (``named_parameters`` is module by module). ``unflatten`` then splits the vector once
        # into the other parameters and these segments (one split: its backward is one cat).
        segments = {}
        for path, sub in module.named_modules():
            if FLAT_WEIGHTS in dict(sub.named_buffers(recurse=False)):
                own = [f"{path}.{k}" if path else k for k, _ in sub.named_parameters()]
                first = self.names.index(own[0])
                if own != self.names[first:first + len(own)]:
                    raise ValueError(f"FlatLayout: the parameters of {path!r} are not consecutive")
                segments[first] = (f"{path}.{FLAT_WEIGHTS}" if path else FLAT_WEIGHTS, len(own))
        #: (name given to ``functional_call``, shape of the piece after the leading dimensions) of each
        #: piece of ``unflatten``'s split, and the pieces' sizes
        self.pieces: list[tuple[str, tuple[int, ...]]] = []
        self.piece_sizes: list[int] = []
        i = 0
        while i < len(self.names):
            if i in segments:
                name, count = segments[i]
                size = int(sum(self.numels[i:i + count]))
                self.pieces.append((name, (size,)))
                self.piece_sizes.append(size)
                i += count
            else:
                self.pieces.append((self.names[i], self.shapes[i]))
                self.piece_sizes.append(self.numels[i])
                i += 1

    def flatten(self, module: nn.Module) -> Tensor:
        """The module's parameters as one detached vector ``[P]``."""
        return parameters_to_vector(module.parameters()).detach().clone()

    def unflatten(self, flat: Tensor, prefix: str = "") -> dict[str, Tensor]:
        """``{prefix + name: view of flat}`` for ``functional_call`` (``flat`` [P], or [..., P] views):
        every parameter, except those of a submodule that takes its segment (``FLAT_WEIGHTS``)."""
        parts = flat.split(self.piece_sizes, dim=-1)
        return {prefix + k: p.view(*flat.shape[:-1], *s) for (k, s), p in zip(self.pieces, parts)}

    def load(self, module: nn.Module, flat: Tensor) -> nn.Module:
        """Copy ``flat`` [P] into the module's parameters; returns the module."""
        with torch.no_grad():
            vector_to_parameters(flat.detach().to(next(module.parameters()).dtype), module.parameters())
        return module
