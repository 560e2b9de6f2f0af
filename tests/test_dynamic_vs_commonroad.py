"""Our ``dynamic`` plant against CommonRoad's single-track drift model (STD) with the same parameters.

Common set: CommonRoad parameters_vehicle2 (BMW 320i) via ``from_commonroad(2)``, with the overrides
that make the two models the same physics: no drag and no rolling resistance (STD has neither),
load transfer about the sprung-mass CoG height ``h_s`` (STD uses h_s, not h_cg), and the steering
actuator bypassed (lag 0, rate limit 100 rad/s) because STD takes the steering *rate* as input: STD
gets the exact derivative of a smooth steering profile delta(t); our plant gets the command
delta(t_k + dt/2) each 0.1 s step (the held angle is then centred on the step). STD is integrated by
scipy LSODA (rtol 1e-8); ours by its own fixed-step RK4 (4 substeps of 0.025 s).

STD's input acceleration also spins up its wheels (inertia I_y_w): it is scaled by
1 + 2 I_y_w / (m R_w^2) (2.6 %) so both cars accelerate alike. Remaining model differences: STD has wheel-spin states and CommonRoad's combined-slip functions,
ours commands the axle force and uses a friction ellipse; STD's longitudinal S_hx/S_vx offsets.

Tolerances (also in ARCHITECTURE.md), checked at every 0.1 s sample over 5 s, at 10-20 m/s
(including a step steer at 20 m/s that saturates the tires):
position of CW < 0.5 m, yaw-rate RMS error < 10 % of the RMS yaw rate, speed error < 0.1 m/s.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from envs.plants.dynamic import DynamicPlant
from glc_torchrl.models.bicycle import throttle_to_accel
from glc_torchrl.vehicles import from_commonroad, make_params

vehiclemodels = pytest.importorskip("vehiclemodels")
from scipy.integrate import solve_ivp  # noqa: E402
from vehiclemodels.init_std import init_std  # noqa: E402
from vehiclemodels.parameters_vehicle2 import parameters_vehicle2  # noqa: E402
from vehiclemodels.vehicle_dynamics_std import vehicle_dynamics_std  # noqa: E402

DT = 0.1
T_END = 5.0
POS_TOL_M = 0.5
YAW_RMS_REL_TOL = 0.10
SPEED_TOL_M_S = 0.1


def _common_vehicle():
    p = parameters_vehicle2()
    return p, from_commonroad(2, name="bmw_320i_std", drag_coef=0.0, rolling_resistance=0.0, h_cg_m=float(p.h_s),
                              steer_time_constant_s=0.0, steer_rate_max_rad_s=100.0)


def _run_pair(v0, steer_fn, steer_rate_fn, throttle):
    p, veh = _common_vehicle()
    n = int(round(T_END / DT))
    t_grid = np.arange(n + 1) * DT
    # STD turns its acceleration input into wheel torque m R_w a, part of which spins up its two
    # wheels (inertia I_y_w each): the car then accelerates at a m / (m + 2 I_y_w / R_w^2). Our
    # plant's a(T) is the car's acceleration (the paper's fit is observed acceleration), so scale.
    accel = throttle_to_accel(throttle) * (1.0 + 2.0 * p.I_y_w / (p.m * p.R_w ** 2))
    lf, lr = p.a, p.b
    d_cw = 0.5 * (lf - lr)

    # CommonRoad STD: x = (x, y, delta, v, psi, psi_dot, beta, omega_f, omega_r), CoG; CW at the origin
    x0 = init_std([-d_cw, 0.0, float(steer_fn(0.0)), v0, 0.0, 0.0, 0.0], p)
    sol = solve_ivp(lambda t, x: vehicle_dynamics_std(list(x), [steer_rate_fn(t), accel], p), (0.0, T_END), x0,
                    method="LSODA", t_eval=t_grid, rtol=1e-8, atol=1e-8)
    assert sol.success, sol.message
    xs, ys, psi, v, r, beta = sol.y[0], sol.y[1], sol.y[4], sol.y[3], sol.y[5], sol.y[6]
    cr_x = xs + d_cw * np.cos(psi)
    cr_y = ys + d_cw * np.sin(psi)
    vx, vy = v * np.cos(beta), v * np.sin(beta)
    cr_speed = np.hypot(vx, vy + d_cw * r)

    plant = DynamicPlant()
    params = make_params(veh, 1)
    state = plant.initial_state(torch.zeros(1, 3, dtype=torch.float64), torch.tensor([v0], dtype=torch.float64), params)
    state[0, 6] = float(steer_fn(0.0))
    obs = [plant.observe(state, params)]
    for k in range(n):
        cmd = float(steer_fn(t_grid[k] + 0.5 * DT))
        state = plant.step(state, torch.tensor([[cmd, throttle, 0.0]], dtype=torch.float64), params, DT)
        obs.append(plant.observe(state, params))
    ours = {key: np.array([float(o[key][0]) for o in obs]) for key in obs[0]}
    pos_err = np.hypot(ours["x_m"] - cr_x, ours["y_m"] - cr_y)
    yaw_rms_err = float(np.sqrt(np.mean((ours["yaw_rate_rad_s"] - r) ** 2)))
    yaw_rms = float(np.sqrt(np.mean(r ** 2)))
    speed_err = np.abs(ours["speed_m_s"] - cr_speed)
    return pos_err, yaw_rms_err, yaw_rms, speed_err


def _check(pos_err, yaw_rms_err, yaw_rms, speed_err, straight=False):
    msg = (f"max position error {pos_err.max():.3f} m, yaw-rate RMS error {yaw_rms_err:.4f} rad/s "
           f"(RMS yaw rate {yaw_rms:.4f}), max speed error {speed_err.max():.4f} m/s")
    print(msg)
    assert pos_err.max() < POS_TOL_M, msg
    assert yaw_rms_err < YAW_RMS_REL_TOL * yaw_rms + (1e-3 if straight else 0.0), msg
    assert speed_err.max() < SPEED_TOL_M_S, msg


def _ramp(t0, target, rate=0.4):
    """delta(t): 0 until t0, then ramps at ``rate`` to ``target`` (a step steer through STD's rate limit)."""
    t1 = t0 + abs(target) / rate

    def steer(t):
        return 0.0 if t <= t0 else (math.copysign(rate * (t - t0), target) if t < t1 else target)

    def steer_rate(t):
        return math.copysign(rate, target) if t0 < t < t1 else 0.0

    return steer, steer_rate


def test_step_steer_15_m_s():
    steer, steer_rate = _ramp(0.5, 0.04)
    _check(*_run_pair(15.0, steer, steer_rate, 0.0))


def test_sine_steer_15_m_s():
    amp, w = 0.04, 2 * math.pi * 0.5
    _check(*_run_pair(15.0, lambda t: amp * math.sin(w * t), lambda t: amp * w * math.cos(w * t), 0.0))


def test_acceleration_run_10_to_20_m_s_with_steer():
    # T = 0.5 -> a = 2.005 m/s^2: 10 -> 20 m/s in 5 s, with a gentle constant turn
    steer, steer_rate = _ramp(0.2, 0.02)
    _check(*_run_pair(10.0, steer, steer_rate, 0.5))


def test_step_steer_at_the_friction_limit_20_m_s():
    # 0.1 rad at 20 m/s asks for ~15 m/s^2 > mu g: both tire models saturate
    steer, steer_rate = _ramp(0.5, 0.1)
    _check(*_run_pair(20.0, steer, steer_rate, 0.0))
