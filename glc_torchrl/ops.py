"""Maths written once over an ``ops`` namespace, run on ``[B]`` tensors (``TORCH``) or, for a
handful of rows, on python floats row by row (``MATH``).

At B = 1 an eager torch op costs microseconds of dispatch, so a law of tens of ops (the plants'
RK4 steps, the PID, Stanley) is several times cheaper on floats. ``use_math_path`` is the rule for when a
batch takes the float path. The plants (``envs/plants``) and the PID share them.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import torch

__all__ = ["TORCH", "MATH", "MATH_PATH_MAX_B", "use_math_path", "float_columns"]


def _clamp_f(x: float, lo: float, hi: float) -> float:
    # NaN passes through (comparisons are False), as torch.clamp does
    return lo if x < lo else (hi if x > hi else x)


TORCH = SimpleNamespace(sin=torch.sin, cos=torch.cos, tan=torch.tan, atan=torch.atan, atan2=torch.atan2, tanh=torch.tanh,
                        sqrt=torch.sqrt, exp=torch.exp, abs=torch.abs,
                        clamp=lambda x, lo, hi: torch.clamp(x, lo, hi),
                        clamp_min=lambda x, lo: torch.clamp(x, min=lo),
                        minimum=torch.minimum, where=torch.where,
                        # 1 - exp(-h / tau): tau = 0 -> exp(-inf) = 0 -> 1 (no lag)
                        lag_gain=lambda h, tau: 1.0 - torch.exp(-h / tau))
MATH = SimpleNamespace(sin=math.sin, cos=math.cos, tan=math.tan, atan=math.atan, atan2=math.atan2, tanh=math.tanh,
                       sqrt=lambda x: math.sqrt(x) if x > 0.0 else (0.0 if x == 0.0 else math.nan),
                       exp=lambda x: math.exp(x) if x > -745.0 else 0.0, abs=abs,
                       clamp=_clamp_f, clamp_min=lambda x, lo: lo if x < lo else x,
                       minimum=lambda a, b: b if b < a else a,
                       where=lambda cond, a, b: a if cond else b,
                       lag_gain=lambda h, tau: 1.0 - math.exp(-h / tau) if tau > 0.0 else 1.0)

#: Up to this many rows (CPU, no autograd), a batch takes the python-float path.
MATH_PATH_MAX_B = 16


def use_math_path(*tensors: torch.Tensor) -> bool:
    """Whether a batch (its tensors, rows first) takes the python-float path: at most
    ``MATH_PATH_MAX_B`` rows, on the CPU, none of them needing a gradient. At B = 1 it measured
    0.10 ms per dynamic plant step against 0.15 ms for the compiled kernel and ~2 ms eager torch."""
    first = tensors[0]
    return (first.shape[0] <= MATH_PATH_MAX_B and first.device.type == "cpu"
            and not (torch.is_grad_enabled() and any(t.requires_grad for t in tensors)))


def float_columns(rows: list[tuple[float, ...]], like: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The columns of ``rows`` (one tuple of floats per batch row) as ``[B]`` tensors of ``like``'s
    dtype and device, in the fewest tensor calls (each costs microseconds at B = 1): one
    ``torch.full`` per column for one row, else the rows of one ``[n, B]`` tensor."""
    like = dict(dtype=like.dtype, device=like.device)
    if len(rows) == 1:
        return tuple(torch.full((1,), v, **like) for v in rows[0])
    return tuple(torch.tensor(list(zip(*rows)), **like))
