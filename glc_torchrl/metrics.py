"""Run metrics of the paper (section V-C): MLE, RMSE overall / straight / turn, max steering rate.

Inputs are per-step arrays of one run: the signed lateral error of the centre of the wheelbase
(m), the segment label (True on turns, |kappa| >= 0.03 1/m), the commanded steer (rad) and the
control period t_s (s).
"""

from __future__ import annotations

import math

import numpy as np


def _mle_rmse(err: np.ndarray) -> dict[str, float | None]:
    if err.size == 0:
        return {"mle_m": None, "rmse_m": None, "steps": 0}
    return {"mle_m": float(np.max(np.abs(err))), "rmse_m": float(np.sqrt(np.mean(err**2))), "steps": int(err.size)}


def run_metrics(lateral_error_m, is_turn, steer_cmd_rad, dt_s: float) -> dict:
    """{"overall": {mle_m, rmse_m, steps}, "straight": ..., "turn": ..., "max_steer_rate_rad_s",
    "mean_signed_lateral_error_m", "mean_signed_lateral_error_second_half_m"}."""
    err = np.asarray(lateral_error_m, dtype=np.float64)
    turn = np.asarray(is_turn, dtype=bool)
    steer = np.asarray(steer_cmd_rad, dtype=np.float64)
    finite = np.isfinite(err)
    err_f, turn_f = err[finite], turn[finite]
    rate = np.abs(np.diff(steer)) / dt_s if steer.size > 1 else np.zeros(0)
    half = err_f[err_f.size // 2:]
    return {
        "overall": _mle_rmse(err_f),
        "straight": _mle_rmse(err_f[~turn_f]),
        "turn": _mle_rmse(err_f[turn_f]),
        "max_steer_rate_rad_s": float(np.max(rate)) if rate.size else 0.0,
        "mean_signed_lateral_error_m": float(np.mean(err_f)) if err_f.size else None,
        "mean_signed_lateral_error_second_half_m": float(np.mean(half)) if half.size else None,
    }


def percentiles_ms(times_s, qs=(50, 99)) -> dict[str, float | None]:
    t = np.asarray(times_s, dtype=np.float64) * 1e3
    return {f"p{q}": (float(np.percentile(t, q)) if t.size else None) for q in qs}


def finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)
