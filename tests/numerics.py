"""How the tests compare floats of two computations that are not the very same computation.

Why
---
Two computations of the same maths round differently as soon as anything but the numbers differs:
the shape or batch size (a batch of 3 against a batch of 1 picks other GEMM blockings and SIMD
tails), the thread count (other reduction splits), the CPU kernel path (``ATEN_CPU_CAPABILITY``,
MKL's instruction set / ``MKL_CBWR``), fusion or compilation (inductor reorders float ops), or the
code path (fused engine against the per-edge-type reference, rows of one batched run against one
job per cell). Which of them agree to the last bit is a property of one machine, not of the code:
exact equality across them passes on one CPU and fails on the next.

The rule
--------
Across shapes, batch sizes, thread counts, kernels or code paths, floats are compared with

    |actual - expected| <= ULPS_PER_STEP * eps(dtype) * steps * scale          (rtol = 0)

* ``eps(dtype)`` = ``torch.finfo(dtype).eps`` of the dtype the computation *runs* in: the lower
  precision of the two paths (float32 for the G2O networks, even where their output is float64).
* ``steps`` = the length of the computation: the number of sequential stages on the longer path
  whose rounding reaches the compared value at its scale -- each network layer (with its
  reductions) one stage, a backward pass twice its forward's (a gradient: 3 x the forward's
  stages), each time step of a rollout or closed loop one stage; for weights, each optimiser
  update one stage (the gradient's own rounding reaches a weight only times the learning rate).
* ``scale`` = the magnitude of the values the computation carries; by default ``max |x|`` over both
  sides of that tensor (normwise, so that entries near 0 -- gradients that cancel -- are judged
  against the size of their tensor, not against themselves). For a scalar that is its own size:
  a relative tolerance. Pass ``scale`` where the result cancels (is much smaller than the terms
  it was summed from).
* ``ULPS_PER_STEP`` = 64: rounding grows like sqrt(n) ulps for n reordered terms, so 64 ulps a stage
  covers reordering reductions of a few thousand terms per stage. Measured on an AVX2 AMD EPYC,
  natively and under ``make test-portability``'s settings, the worst comparison uses 0.07 of its
  budget (float64 G2O gradients against PyG's under ``MKL_CBWR=COMPATIBLE``): a 14-fold margin,
  while a real error (a wrong row, a missing term) is orders of magnitude above it.
  ``make test-portability`` prints the worst use per setting; ``GLC_NUMERICS_LOG=file`` appends
  every comparison's use to ``file``.

Exact equality (``torch.equal``, ``==``, ``assert_array_equal``) stays only where the very same
computation repeats: the same seed, the same process, the same shapes and code path (a rerun, a
checkpoint round trip, a fallback that runs the eager engine, data movement), or where IEEE
arithmetic is exact (``x * 1 + 0``). (MKL without ``MKL_CBWR`` may round by data alignment: an exact
comparison that fails only now and then points there.)

Learners over time
------------------
Online learning is not in the rounding regime for long: Adam normalises each gradient, so a gradient
that is one ulp different -- or that cancels to rounding noise -- moves its weight by a different
step, the next forward sees other weights, and one ulp grows by orders of magnitude over tens of
updates (a batched GLC learner against a single one, float32 weights at ``lr = 1e-4``: 1e-8 after
2 updates, 1e-5 after 10, 2e-4 after 30). Weights whose true gradient is 0 (GAT destination terms
that drop out of a softmax) get rounding noise as a gradient, which Adam turns into steps of up to
``lr`` from the first update on: :func:`assert_weights_close_across_paths` holds those to Adam's
step bound and the others to the rule. A test that compares learners over time therefore either

* stays short: weights and Adam state after at most ``ROUNDING_REGIME_UPDATES`` (3) updates; or
* compares what the drive produced (steering, losses, lap metrics) with
  :func:`assert_outcomes_close` -- ``OUTCOME_RTOL`` = 1e-3 of the value's size, 6 times the worst
  amplified rounding measured in the suite's runs (1.7e-4 of a 30-step steering trace under
  ``ATEN_CPU_CAPABILITY=default``; 3e-5 of a lap metric after 120 steps), and far below what a
  wrong row, a shared weight or a learner that does not learn changes (the test conditions'
  steering differs by > 1e-3 rad, 10 times the tolerance).

Each such test says at its comparison which of the two it does and why.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence

import numpy as np
import torch

#: rounding budget per sequential stage of a computation, in units of eps(dtype) x scale
ULPS_PER_STEP = 64
#: the updates an online learner stays in the rounding regime for (weights, Adam state)
ROUNDING_REGIME_UPDATES = 3
#: relative tolerance for drive outcomes of closed loops with online learning (see the docstring)
OUTCOME_RTOL = 1e-3


def rounding_tol(*, steps: int, dtype: torch.dtype, scale: float) -> float:
    """The rule's absolute tolerance: ``ULPS_PER_STEP * eps(dtype) * steps * scale``."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    return ULPS_PER_STEP * torch.finfo(dtype).eps * int(steps) * float(scale)


def _as_array(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64)


def _float_dtype(x) -> torch.dtype | None:
    if isinstance(x, torch.Tensor) and x.is_floating_point():
        return x.dtype
    if isinstance(x, np.ndarray) and np.issubdtype(x.dtype, np.floating):
        return {np.float16: torch.float16, np.float32: torch.float32}.get(x.dtype.type, torch.float64)
    if isinstance(x, np.floating):
        return _float_dtype(np.asarray(x))
    return None


def _lowest(*dtypes) -> torch.dtype:
    found = [d for d in dtypes if d is not None]
    return max(found, key=lambda d: torch.finfo(d).eps) if found else torch.float64


_QUIET = []  # differs_across_paths: its (intended) failures are not logged as uses


def _log(kind: str, err: float, tol: float, where: str) -> None:
    path = os.environ.get("GLC_NUMERICS_LOG")
    if not path or _QUIET:
        return
    test = os.environ.get("PYTEST_CURRENT_TEST", "?").rsplit(" (", 1)[0]
    used = (err / tol) if tol > 0 else (0.0 if err == 0 else math.inf)
    with open(path, "a") as f:
        f.write(json.dumps({"test": test, "kind": kind, "where": where, "err": err, "tol": tol, "used": used}) + "\n")


def _walk(actual, expected, where: str):
    """(where, actual leaf, expected leaf) of two nested structures of the same shape."""
    if isinstance(expected, Mapping):
        assert isinstance(actual, Mapping) and set(actual) == set(expected), \
            f"{where}: keys {sorted(actual) if isinstance(actual, Mapping) else type(actual)} != {sorted(expected)}"
        for k in expected:
            yield from _walk(actual[k], expected[k], f"{where}[{k!r}]")
    elif isinstance(expected, Sequence) and not isinstance(expected, (str, bytes)):
        assert isinstance(actual, Sequence) and len(actual) == len(expected), f"{where}: lengths differ"
        for i, (a, e) in enumerate(zip(actual, expected)):
            yield from _walk(a, e, f"{where}[{i}]")
    else:
        yield where, actual, expected


def _leaves(actual, expected, where: str):
    """Numeric leaves as float64 arrays; None, str, bool and int leaves must be equal."""
    for w, a, e in _walk(actual, expected, where):
        if e is None or a is None or isinstance(e, (str, bytes, bool)) or isinstance(a, (str, bytes, bool)) \
                or (isinstance(e, int) and isinstance(a, int)):
            assert a == e, f"{w}: {a!r} != {e!r}"
            continue
        av, ev = _as_array(a), _as_array(e)
        assert av.shape == ev.shape, f"{w}: shape {av.shape} != {ev.shape}"
        fin_a, fin_e = np.isfinite(av), np.isfinite(ev)
        same_nonfinite = np.array_equal(np.isnan(av), np.isnan(ev)) and np.array_equal(
            np.where(fin_a | np.isnan(av), 0.0, av), np.where(fin_e | np.isnan(ev), 0.0, ev))
        assert same_nonfinite, f"{w}: non-finite entries differ"
        yield w, a, e, av[fin_a], ev[fin_e]


def assert_close_across_paths(actual, expected, *, steps: int, dtype: torch.dtype | None = None,
                              scale: float | None = None, msg: str = "") -> None:
    """Assert the rule: ``|actual - expected| <= ULPS_PER_STEP * eps(dtype) * steps * scale``.

    ``actual`` / ``expected``: tensors, arrays, floats, or (nested) dicts / lists of them (lap
    metrics); None, str, bool and int leaves must be equal, NaN and inf must sit at the same places.
    ``dtype``: the dtype the computation runs in; default the lowest precision among the two sides'
    float leaves (python floats: float64) -- pass it where the computation is float32 but its
    output float64. ``scale``: default ``max |x|`` over both sides, per leaf (tensor or scalar).
    """
    for where, a, e, av, ev in _leaves(actual, expected, msg or "value"):
        dt = dtype or _lowest(_float_dtype(a), _float_dtype(e))
        s = float(scale) if scale is not None else float(max(np.abs(av).max(initial=0.0), np.abs(ev).max(initial=0.0)))
        tol = rounding_tol(steps=steps, dtype=dt, scale=s)
        err = float(np.abs(av - ev).max(initial=0.0))
        _log("rounding", err, tol, where)
        if err > tol:
            i = int(np.abs(av - ev).argmax())
            raise AssertionError(
                f"{where}: differs by {err:.3e} > {tol:.3e} = {ULPS_PER_STEP} x eps({str(dt).replace('torch.', '')}) "
                f"x steps {steps} x scale {s:.3e} (tests/numerics.py); at flat index {i}: "
                f"{av.reshape(-1)[i]!r} vs {ev.reshape(-1)[i]!r}")


def differs_across_paths(actual, expected, *, steps: int, dtype: torch.dtype | None = None,
                         scale: float | None = None) -> bool:
    """True where ``actual`` and ``expected`` differ by *more* than the rule allows (a real difference)."""
    _QUIET.append(True)
    try:
        assert_close_across_paths(actual, expected, steps=steps, dtype=dtype, scale=scale)
    except AssertionError:
        return True
    finally:
        _QUIET.pop()
    return False


def assert_weights_close_across_paths(actual, expected, *, exp_avg, updates: int, grad_steps: int, lr: float,
                                      dtype: torch.dtype = torch.float32, msg: str = "") -> None:
    """Weights (flat) of two learners after ``updates`` Adam updates from the same start, on two paths.

    Adam divides each gradient by its running RMS, so an element whose gradient is rounding noise
    (it cancels analytically: GAT destination terms that drop out of a softmax) moves by a noise
    step of up to ``lr`` an update on either path, from the first update on. Those elements --
    ``|exp_avg|`` (the first moment of ``expected``'s learner) within the rule's tolerance of a
    gradient, ``rounding_tol(steps=grad_steps, scale=max |exp_avg|)`` -- may differ by Adam's step
    bound, ``2 lr updates``; every other element is under the rule, ``steps=updates`` at the
    weights' scale (the gradient's own rounding reaches a weight only times ``lr``).
    """
    w, w_ref, m = (_as_array(x).reshape(-1) for x in (actual, expected, exp_avg))
    assert w.shape == w_ref.shape == m.shape, f"{msg}: shapes {w.shape}, {w_ref.shape}, {m.shape}"
    noise = np.abs(m) <= rounding_tol(steps=grad_steps, dtype=dtype, scale=float(np.abs(m).max(initial=0.0)))
    assert not noise.all(), f"{msg}: every gradient is at rounding level (nothing to compare)"
    assert_close_across_paths(w[~noise], w_ref[~noise], steps=updates, dtype=dtype,
                              scale=float(np.abs(w_ref).max(initial=0.0)), msg=f"{msg} (elements with a gradient)")
    if noise.any():
        err = float(np.abs(w[noise] - w_ref[noise]).max())
        bound = 2.0 * lr * updates
        _log("adam_bound", err, bound, f"{msg} ({int(noise.sum())} elements with a gradient at rounding level)")
        assert err <= bound, (f"{msg}: an element whose gradient is rounding noise moved by {err:.3e} more than "
                              f"Adam's step bound 2 lr updates = {bound:.3e}")


def assert_outcomes_close(actual, expected, *, rtol: float = OUTCOME_RTOL, atol: float = 0.0, msg: str = "") -> None:
    """Drive outcomes (steering, losses, lap metrics) of closed loops with online learning, whose
    rounding differences are amplified: ``|actual - expected| <= rtol * scale + atol``, ``scale`` =
    ``max |x|`` over both sides of a leaf (a metric: its own size; a time series: its largest
    value, so that a steering trace through 0 is judged against its size). Same structures as
    :func:`assert_close_across_paths`."""
    for where, a, e, av, ev in _leaves(actual, expected, msg or "value"):
        scale = float(max(np.abs(av).max(initial=0.0), np.abs(ev).max(initial=0.0)))
        bound = rtol * scale + atol
        diff = np.abs(av - ev)
        err = float(diff.max(initial=0.0))
        _log("outcome", err, bound, where)
        if err > bound:
            i = int(diff.argmax())
            raise AssertionError(f"{where}: {av.reshape(-1)[i]!r} vs {ev.reshape(-1)[i]!r} differ by {err:.3e} > "
                                 f"rtol {rtol:g} x scale {scale:.3e} + atol {atol:g} (outcome tolerance, "
                                 f"tests/numerics.py)")
