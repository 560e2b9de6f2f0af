"""Shared pieces of the torch plants: the steering actuator, integrator drivers, the row runner.

Each torch plant writes its per-step maths once, generic over an ``ops`` namespace
(``glc_torchrl.ops``), and runs it
either on ``[B]`` tensors (``TORCH``; batched, optionally ``torch.compile``d) or, for a handful of
cars, on python floats row by row (``MATH``): at B = 1 eager torch costs ~3-5 us per op and a
4-substep RK4 step needs ~1000 ops, while the same maths on floats is ~10x cheaper. Both paths
evaluate the same expressions (tests hold them equal to 1e-10).
"""
from __future__ import annotations

import math
import os
from typing import Callable, Sequence

import torch

from envs.plants.base import Plant
from glc_torchrl.ops import MATH, MATH_PATH_MAX_B, TORCH, use_math_path  # noqa: F401  (the plants' ops)

#: Up to this many rows a compiled env step takes the plant's step on columns (``TorchPlant``).
#: Compiled, the stacked form keeps every RK4 stage in a buffer of its own; the columns need none,
#: but inductor recomputes their shared terms for each output. The env step with its observation,
#: dynamic plant, torch.compile, 1 thread (2-core EPYC): B = 1 0.20 against 0.24 ms, B = 64 0.38
#: both, B = 4096 11.8 against 8.5 ms.
COLUMNS_MAX_B = 16


def compile_requested(flag: bool | None) -> bool:
    """The constructor flag if given, else the environment variable GLC_COMPILE=1."""
    if flag is not None:
        return bool(flag)
    return os.environ.get("GLC_COMPILE", "0").strip().lower() in ("1", "true", "yes", "on")


def steer_actuator(ops, steer, cmd, lag_gain, rate_step):
    """Advance the applied road-wheel angle over one substep of length h.

    ``lag_gain = 1 - exp(-h / tau)`` (exact first-order lag; tau = 0 gives 1, i.e. no lag);
    ``rate_step = steer_rate_max * h``. ``cmd`` is already saturated to +-steer_max, so the result
    stays inside the limit (it moves from ``steer`` towards ``cmd``).
    """
    return steer + ops.clamp((cmd - steer) * lag_gain, -rate_step, rate_step)


def rk4_tuple(f: Callable[[Sequence[float]], Sequence[float]], s: Sequence[float], h: float) -> list[float]:
    """One RK4 step on a tuple of floats (the MATH path)."""
    k1 = f(s)
    k2 = f([a + 0.5 * h * b for a, b in zip(s, k1)])
    k3 = f([a + 0.5 * h * b for a, b in zip(s, k2)])
    k4 = f([a + h * b for a, b in zip(s, k3)])
    h6 = h / 6.0
    return [a + h6 * (b1 + 2.0 * (b2 + b3) + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4)]


def euler_tuple(f, s, h):
    return [a + h * b for a, b in zip(s, f(s))]


def rk4_tensor(f: Callable[[torch.Tensor], torch.Tensor], s: torch.Tensor, h: float) -> torch.Tensor:
    """One RK4 step on a stacked tensor (few, fused ops). The torch plants stack component-major,
    ``[n, B]``: each component is then a contiguous ``[B]`` row (strided columns of ``[B, n]`` make
    transcendental ops ~50x slower)."""
    k1 = f(s)
    k2 = f(torch.add(s, k1, alpha=0.5 * h))
    k3 = f(torch.add(s, k2, alpha=0.5 * h))
    k4 = f(torch.add(s, k3, alpha=h))
    return torch.add(s, k1 + 2.0 * (k2 + k3) + k4, alpha=h / 6.0)


def euler_tensor(f, s, h):
    return torch.add(s, f(s), alpha=h)


def params_matrix(params, keys: Sequence[str], dtype: torch.dtype) -> torch.Tensor:
    """``[len(keys), B]``: the parameters a step needs, pulled out of the TensorDict once per step
    (component-major, so each parameter is a contiguous row)."""
    return torch.stack([params.get(k).to(dtype) for k in keys], dim=0)


def run_rows(row_fn, state: torch.Tensor, action: torch.Tensor, pmat: torch.Tensor) -> torch.Tensor:
    """Apply ``row_fn(state_row, action_row, param_row) -> list`` per row on python floats.

    ``state [B, n]``, ``action [B, 3]``, ``pmat [k, B]`` (as ``params_matrix`` gives it).

    A row with a non-finite state or a NaN action, or whose maths fails (math domain / overflow), becomes NaN: the
    env detects it with ``is_finite``; nothing raises.
    """
    n = state.shape[-1]
    out = []
    for s, a, p in zip(state.tolist(), action.tolist(), pmat.t().tolist()):
        if not all(map(math.isfinite, s)) or any(map(math.isnan, a)):  # +-inf commands just saturate
            out.append([math.nan] * n)
            continue
        try:
            out.append(row_fn(s, a, p))
        except (ValueError, OverflowError, ZeroDivisionError):
            out.append([math.nan] * n)
    return torch.tensor(out, dtype=state.dtype, device=state.device).reshape(state.shape)


class TorchPlant(Plant):
    """A plant whose step is written once over ``ops``, ``_step_columns(ops, s, a, p, dt_s, n_sub)``
    on per-component columns: python floats for a handful of cars (``MATH``, ``_row``,
    ``use_math_path``) or ``[B]`` tensors (``TORCH``, ``_column_core``). Batches take
    ``_torch_core(state [n, B], action [3, B], pmat [k, B], dt_s, n_sub)``, the same maths on stacked
    tensors (component-major, see ``rk4_tensor``: fewer, larger ops). ``pmat`` rows are
    ``param_keys``, ``n_sub`` from ``substeps`` / ``max_substep_s``. Its ``step_tensors`` is the
    torch path alone (``traceable``), for a compiled graph: columns up to ``COLUMNS_MAX_B`` rows,
    stacked above."""

    traceable = True

    def __init__(self, substeps: int, max_substep_s: float, compile: bool | None):
        self.substeps = int(substeps)
        self.max_substep_s = float(max_substep_s)
        self.compiled = compile_requested(compile)
        self._core = torch.compile(self._torch_core, dynamic=False) if self.compiled else self._torch_core

    def _torch_core(self, state, action, pmat, dt_s: float, n_sub: int):
        raise NotImplementedError

    def _step_columns(self, ops, s, a, p, dt_s: float, n_sub: int) -> list:
        """The next state's components from the state's ``s``, the action's ``a`` (steer command,
        throttle, brake) and the parameters' ``p`` (``param_keys``): floats or ``[B]`` tensors."""
        raise NotImplementedError

    def _row(self, s, a, p, dt_s: float, n_sub: int) -> list:
        return self._step_columns(MATH, s, a, p, dt_s, n_sub)

    def _column_core(self, state, action, pmat, dt_s: float, n_sub: int):
        """``_torch_core`` on the components as ``[B]`` tensors, every op elementwise (a compiled
        env step of few rows, ``COLUMNS_MAX_B``)."""
        cols = self._step_columns(TORCH, list(state.unbind(0)), list(action.unbind(0)), list(pmat.unbind(0)),
                                  dt_s, n_sub)
        return torch.stack(cols, dim=0)

    def step(self, state, action, params, dt_s):
        n, pmat, action = self._inputs(state, action, params, dt_s)
        if use_math_path(state):
            return run_rows(lambda s, a, p: self._row(s, a, p, float(dt_s), n), state, action, pmat)
        return self._batched(self._core, state, action, pmat, dt_s, n)

    def step_tensors(self, state, action, params, dt_s):
        n, pmat, action = self._inputs(state, action, params, dt_s)
        core = self._column_core if state.shape[0] <= COLUMNS_MAX_B else self._torch_core
        return self._batched(core, state, action, pmat, dt_s, n)

    def _inputs(self, state, action, params, dt_s):
        n = self.n_substeps(dt_s, self.max_substep_s, self.substeps)
        return n, params_matrix(params, self.param_keys, state.dtype), action.to(state.dtype).expand(state.shape[0], 3)

    @staticmethod
    def _batched(core, state, action, pmat, dt_s, n_sub):
        # component-major inside: each component a contiguous row (see rk4_tensor)
        return core(state.t().contiguous(), action.t().contiguous(), pmat, float(dt_s), n_sub).t().contiguous()
