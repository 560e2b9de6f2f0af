"""Plants (kinematic, dynamic, commonroad_mb), the bicycle model and the vehicle parameters."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from envs.plants import PLANTS, make_plant
from envs.plants import _common
from numerics import assert_close_across_paths
from glc_torchrl.models.bicycle import (
    euler_step,
    kinematic_bicycle_derivative,
    kinematic_bicycle_rhs,
    rk4_step,
    throttle_to_accel,
)
from glc_torchrl.vehicles import (
    PARAM_KEYS,
    VEHICLES,
    get_vehicle,
    make_params,
    with_overrides,
)

F64 = torch.float64
DT = 0.1
#: sequential stages of one plant step for tests/numerics.py: up to 4 substeps x 4 RK4 stages
STEP_STAGES = 16
G = 9.81
TORCH_PLANTS = ("kinematic", "dynamic")
ALL_PLANTS = ("kinematic", "dynamic", "commonroad_mb")


def _t(x):
    return torch.as_tensor(x, dtype=F64)


def _start(plant, params, speeds, heading=0.0):
    b = params.batch_size[0]
    pose = torch.zeros(b, 3, dtype=F64)
    pose[:, 2] = heading
    return plant.initial_state(pose, _t(speeds).expand(b).clone(), params)


def _roll(plant, state, params, action, n):
    """Run n steps with a constant or per-step (callable k -> [B,3]) action; returns list of observations."""
    obs = [plant.observe(state, params)]
    for k in range(n):
        a = action(k) if callable(action) else action
        state = plant.step(state, a, params, DT)
        obs.append(plant.observe(state, params))
    return state, {key: torch.stack([o[key] for o in obs]) for key in obs[0]}  # [T+1, B]


def _circle_radius(x, y):
    """Algebraic least-squares circle fit (Kasa)."""
    a = np.stack([x, y, np.ones_like(x)], 1)
    bvec = x * x + y * y
    c = np.linalg.lstsq(a, bvec, rcond=None)[0]
    xc, yc = c[0] / 2, c[1] / 2
    return math.sqrt(c[2] + xc * xc + yc * yc)


# --- vehicles ---------------------------------------------------------------------------------------
def test_get_vehicle_unknown_name():
    with pytest.raises(ValueError, match="nope.*tesla_model3"):
        get_vehicle("nope")


def test_vehicles_and_commonroad_values():
    assert set(VEHICLES) == {"tesla_model3", "toyota_prius", "ford_mustang", "ford_escort", "bmw_320i", "vw_vanagon"}
    from vehiclemodels.parameters_vehicle2 import parameters_vehicle2

    p = parameters_vehicle2()
    bmw = get_vehicle("bmw_320i")
    assert bmw.mass_kg == pytest.approx(p.m) and bmw.yaw_inertia_kg_m2 == pytest.approx(p.I_z)
    assert bmw.lf_m == pytest.approx(p.a) and bmw.steer_rate_max_rad_s == pytest.approx(0.4)
    tesla = get_vehicle("tesla_model3")
    assert tesla.mass_kg == 1845.0 and tesla.lf_m == tesla.lr_m == pytest.approx(3.005 / 2)
    for v in VEHICLES.values():
        assert abs(v.lf_m + v.lr_m - v.wheelbase_m) < 1e-9


def test_with_overrides():
    v = with_overrides("tesla_model3", mass_kg=1500, mu=0.5)
    assert v.mass_kg == 1500.0 and v.mu == 0.5 and v.wheelbase_m == get_vehicle("tesla_model3").wheelbase_m
    v = with_overrides("bmw_320i", wheelbase_m=3.0)
    assert v.lf_m + v.lr_m == pytest.approx(3.0)
    with pytest.raises(ValueError, match="bogus"):
        with_overrides("tesla_model3", bogus=1.0)


def test_make_params_several_vehicles():
    td = make_params(["tesla_model3", get_vehicle("bmw_320i"), "ford_mustang"], 5)
    assert td.batch_size == torch.Size([5])
    assert set(td.keys()) == set(PARAM_KEYS)
    for k in PARAM_KEYS:
        assert td[k].shape == (5,) and td[k].dtype == F64
    masses = td["mass_kg"].tolist()
    assert masses == [1845.0, pytest.approx(get_vehicle("bmw_320i").mass_kg), 1395.0, 1845.0,
                      pytest.approx(get_vehicle("bmw_320i").mass_kg)]
    assert make_params("tesla_model3", 3, dtype=torch.float32)["mu"].dtype == torch.float32


# --- bicycle model ----------------------------------------------------------------------------------
def test_bicycle_derivative_hand_computed():
    x, y, th, v, d, T = 1.0, 2.0, 0.3, 8.0, 0.2, 0.4
    veh = get_vehicle("tesla_model3")
    beta = math.atan(math.tan(d) / 2)
    drag = 0.5 * veh.drag_coef * veh.frontal_area_m2 * 1.225 * v * v
    expected = [v * math.cos(th + beta), v * math.sin(th + beta), v * math.tan(d) * math.cos(beta) / veh.wheelbase_m,
                6.5 * T * T + 0.6 * T + 0.08 - drag / veh.mass_kg]
    params = make_params(veh, 1)
    got = kinematic_bicycle_derivative(_t([[x, y, th, v]]), _t([d]), _t([T]), params)
    assert got[0].tolist() == pytest.approx(expected, rel=1e-12)
    got_f = kinematic_bicycle_rhs(x, y, th, v, d, T, 0.0, veh.wheelbase_m, veh.mass_kg, veh.drag_coef,
                                  veh.frontal_area_m2, veh.max_brake_decel_m_s2,
                                  SimpleNamespace(sin=math.sin, cos=math.cos, tan=math.tan, atan=math.atan))
    assert list(got_f) == pytest.approx(expected, rel=1e-12)
    assert throttle_to_accel(0.0) == pytest.approx(0.08)
    # integrators: exact on a linear ODE to their order
    f = lambda s: -s  # noqa: E731
    assert float(euler_step(f, _t(1.0), dt=0.1)) == pytest.approx(0.9)
    assert float(rk4_step(f, _t(1.0), dt=0.1)) == pytest.approx(math.exp(-0.1), rel=1e-6)


def test_bicycle_casadi_twin_matches():
    casadi = pytest.importorskip("casadi")
    from glc_torchrl.models.bicycle import casadi_ops

    veh = get_vehicle("tesla_model3")
    s = casadi.SX.sym("s", 4)
    u = casadi.SX.sym("u", 2)
    rhs = kinematic_bicycle_rhs(s[0], s[1], s[2], s[3], u[0], u[1], 0.0, veh.wheelbase_m, veh.mass_kg, veh.drag_coef,
                                veh.frontal_area_m2, veh.max_brake_decel_m_s2, casadi_ops())
    fn = casadi.Function("f", [s, u], [casadi.vertcat(*rhs)])
    got = np.array(fn([1.0, 2.0, 0.3, 8.0], [0.2, 0.4])).ravel()
    ref = kinematic_bicycle_derivative(_t([[1.0, 2.0, 0.3, 8.0]]), _t([0.2]), _t([0.4]), make_params(veh, 1))[0]
    np.testing.assert_allclose(got, ref.numpy(), rtol=1e-12)


# --- kinematic plant specifics ---------------------------------------------------------------------
@pytest.mark.parametrize("batch", [1, 32])  # python-float path and torch path
def test_kinematic_plant_equals_eq1_euler(batch):
    veh = with_overrides("tesla_model3", steer_time_constant_s=0.0, steer_rate_max_rad_s=1e3)
    params = make_params(veh, batch)
    plant = make_plant("kinematic", integrator="euler", substeps=1)
    x, y, th, v, d, T = 1.0, 2.0, 0.3, 8.0, 0.2, 0.4
    state = _t([[x, y, th, v, 0.0]]).repeat(batch, 1)
    nxt = plant.step(state, _t([[d, T, 0.0]]).repeat(batch, 1), params, DT)
    beta = math.atan(math.tan(d) / 2)
    drag = 0.5 * veh.drag_coef * veh.frontal_area_m2 * 1.225 * v * v
    expected = [x + DT * v * math.cos(th + beta), y + DT * v * math.sin(th + beta),
                th + DT * v * math.tan(d) * math.cos(beta) / veh.wheelbase_m,
                v + DT * (6.5 * T * T + 0.6 * T + 0.08 - drag / veh.mass_kg), d]
    for row in nxt.tolist():
        assert row == pytest.approx(expected, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("name", TORCH_PLANTS)
@pytest.mark.parametrize("batch", [1, 32])
def test_steering_rate_limit_and_lag(name, batch):
    plant = make_plant(name)
    veh = with_overrides("tesla_model3", steer_time_constant_s=0.0, steer_rate_max_rad_s=1.5)
    params = make_params(veh, batch)
    state = _start(plant, params, 10.0)
    a = _t([[0.8, 0.1, 0.0]]).repeat(batch, 1)
    steers = []
    for _ in range(8):
        state = plant.step(state, a, params, DT)
        steers.append(plant.observe(state, params)["steer_rad"][0].item())
    assert steers[0] == pytest.approx(0.15, rel=1e-9)  # 1.5 rad/s * 0.1 s
    assert all(b - a <= 0.15 + 1e-9 for a, b in zip([0.0] + steers, steers))
    assert steers[-1] == pytest.approx(0.8)
    # pure lag (rate limit far away): exact first-order response 0.8 (1 - exp(-t / tau))
    veh = with_overrides("tesla_model3", steer_time_constant_s=0.05, steer_rate_max_rad_s=100.0)
    params = make_params(veh, batch)
    state = plant.step(_start(plant, params, 10.0), a, params, DT)
    assert plant.observe(state, params)["steer_rad"][0].item() == pytest.approx(0.8 * (1 - math.exp(-2.0)), rel=1e-9)
    # command beyond the actuator limit saturates at steer_max_rad
    state = _start(plant, params, 10.0)
    for _ in range(10):
        state = plant.step(state, _t([[5.0, 0.1, 0.0]]).repeat(batch, 1), params, DT)
    assert plant.observe(state, params)["steer_rad"][0].item() == pytest.approx(veh.steer_max_rad)


# --- all plants -------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ALL_PLANTS)
def test_accelerates_from_standstill_and_brakes_to_rest(name):
    plant = make_plant(name)
    params = make_params("tesla_model3", 1)
    state = _start(plant, params, 0.0)
    state, obs = _roll(plant, state, params, _t([[0.0, 0.6, 0.0]]), 30)
    v = obs["speed_m_s"][:, 0]
    assert v[-1] > 0.8 * 3.0 * throttle_to_accel(0.6) - 1.0  # ~ a(T) t, less drag
    assert torch.all(v[1:] - v[:-1] > -1e-6)
    # full brake: stops (within ~1.5 s from ~8 m/s at ~8.8 m/s^2) and never reverses
    state, obs = _roll(plant, state, params, _t([[0.0, 0.0, 1.0]]), 25)
    v = obs["speed_m_s"][:, 0]
    assert torch.all(v >= 0.0)
    assert v[-1] < 1e-6 and v[-10:].max() < 1e-6
    x = obs["x_m"][:, 0]
    assert torch.all(x[1:] - x[:-1] >= -1e-6)  # no backwards motion


@pytest.mark.parametrize("name", ALL_PLANTS)
def test_constant_steer_circle_radius_at_low_speed(name):
    plant = make_plant(name)
    veh = get_vehicle("tesla_model3")
    params = make_params(veh, 1)
    delta = 0.15
    state = _start(plant, params, 3.0)
    n = 90 if name == "commonroad_mb" else 150
    # T = 0: the map's 0.08 m/s^2 against rolling resistance and drag, speed stays ~3 m/s
    state, obs = _roll(plant, state, params, _t([[delta, 0.0, 0.0]]), n)
    k0 = 20  # past the steering transient
    x, y = obs["x_m"][k0:, 0].numpy(), obs["y_m"][k0:, 0].numpy()
    radius = _circle_radius(x, y)
    assert radius == pytest.approx(veh.wheelbase_m / math.tan(delta), rel=0.04)
    assert 1.5 < obs["speed_m_s"][-1, 0] < 5.0


@pytest.mark.parametrize("name", ALL_PLANTS)
def test_observe_pose_is_at_cw(name):
    plant = make_plant(name)
    veh = get_vehicle("ford_escort")  # lf = 0.88 m, lr = 1.51 m: CW is 0.31 m behind the CoG
    params = make_params(veh, 2)
    pose = _t([[3.0, -2.0, 0.7], [0.0, 0.0, -2.0]])
    state = plant.initial_state(pose, _t([5.0, 0.0]), params)
    obs = plant.observe(state, params)
    torch.testing.assert_close(torch.stack([obs["x_m"], obs["y_m"], obs["heading_rad"]], -1), pose)
    if name != "kinematic":  # CoG-state plants: state x, y is the CoG
        d = 0.5 * (veh.lf_m - veh.lr_m)
        torch.testing.assert_close(state[:, 0], pose[:, 0] - d * torch.cos(pose[:, 2]))
        torch.testing.assert_close(state[:, 1], pose[:, 1] - d * torch.sin(pose[:, 2]))
    assert obs["speed_m_s"].tolist() == pytest.approx([5.0, 0.0])
    assert set(obs) == {"x_m", "y_m", "heading_rad", "speed_m_s", "yaw_rate_rad_s", "steer_rad"}


@pytest.mark.parametrize("name", TORCH_PLANTS)
def test_stable_0_to_30_m_s_with_full_steer_sweeps(name):
    plant = make_plant(name)
    speeds = _t([0.0, 1.0, 2.0, 2.7, 4.0, 10.0, 20.0, 30.0] * 3)
    b = speeds.shape[0]
    params = make_params(["tesla_model3", "bmw_320i", "vw_vanagon"], b)
    state = plant.initial_state(torch.zeros(b, 3, dtype=F64), speeds, params)
    freq = torch.linspace(0.1, 1.5, b, dtype=F64)

    def action(k):
        t = k * DT
        return torch.stack([1.0 * torch.sin(2 * math.pi * freq * t), torch.full_like(freq, 0.5),
                            torch.zeros_like(freq)], -1)

    state, obs = _roll(plant, state, params, action, 150)
    assert torch.all(plant.is_finite(state))
    for v in obs.values():
        assert torch.isfinite(v).all()
    assert obs["speed_m_s"].max() < 60.0


@pytest.mark.slow
def test_commonroad_mb_stable_at_30_m_s_with_steer_sweep():
    plant = make_plant("commonroad_mb")
    params = make_params("tesla_model3", 1)
    state = _start(plant, params, 30.0)
    state, obs = _roll(plant, state, params, lambda k: _t([[0.5 * math.sin(2 * math.pi * 0.5 * k * DT), 0.3, 0.0]]), 30)
    assert torch.all(plant.is_finite(state))


@pytest.mark.parametrize("name", ALL_PLANTS)
@pytest.mark.parametrize("batch", [2, 24])
def test_nan_in_nan_out_without_raising(name, batch):
    if name == "commonroad_mb" and batch > 2:
        pytest.skip("one batch size is enough for the python-loop plant")
    plant = make_plant(name)
    params = make_params("tesla_model3", batch)
    state = _start(plant, params, 10.0)
    state[0, 0] = math.nan
    action = _t([[0.1, 0.3, 0.0]]).repeat(batch, 1)
    action[1, 1] = math.nan  # a NaN throttle
    nxt = plant.step(state, action, params, DT)
    fin = plant.is_finite(nxt)
    assert not fin[0] and not fin[1]
    assert torch.all(fin[2:])
    # a command of +inf is only a saturated command
    action[1, 1] = 0.3
    action[1, 0] = math.inf
    assert bool(plant.is_finite(plant.step(state, action, params, DT))[1])


def test_half_mu_saturates_lateral_acceleration():
    plant = make_plant("dynamic")
    veh = get_vehicle("tesla_model3")
    params = make_params([veh, with_overrides(veh, mu=veh.mu / 2)], 2)
    state = _start(plant, params, 20.0)
    # large steer at 20 m/s: kinematic demand v^2 tan(0.25) / L ~ 34 m/s^2, far beyond mu g
    state, obs = _roll(plant, state, params, _t([[0.25, 0.3, 0.0]]), 30)
    ay = (obs["yaw_rate_rad_s"] * obs["speed_m_s"])[-10:].abs().mean(0)  # steady a_y ~ r v
    assert ay[1] < 1.15 * 0.5 * veh.mu * G
    assert ay[0] < 1.15 * veh.mu * G
    assert ay[0] > 1.6 * ay[1]


@pytest.mark.parametrize("name", TORCH_PLANTS)
def test_batch_rows_independent_and_paths_agree(name):
    plant = make_plant(name)
    gen = torch.Generator().manual_seed(0)
    b = 24  # > MATH_PATH_MAX_B: the batched torch path
    assert b > _common.MATH_PATH_MAX_B
    params = make_params(["tesla_model3", "bmw_320i", "ford_mustang", "toyota_prius"], b)
    params["mu"] = params["mu"] * (0.5 + torch.rand(b, generator=gen, dtype=F64))
    pose = torch.randn(b, 3, generator=gen, dtype=F64) * 10
    state = plant.initial_state(pose, torch.rand(b, generator=gen, dtype=F64) * 30, params)
    action = torch.stack([torch.randn(b, generator=gen, dtype=F64) * 0.3, torch.rand(b, generator=gen, dtype=F64),
                          (torch.rand(b, generator=gen, dtype=F64) - 0.7).clamp(min=0)], -1)
    for _ in range(3):
        state = plant.step(state, action, params, DT)
    full = plant.step(state, action, params, DT)
    for i in range(b):
        one = plant.step(state[i:i + 1], action[i:i + 1], params[i:i + 1], DT)  # python-float path
        assert_close_across_paths(one[0], full[i], steps=STEP_STAGES, msg=f"row {i}")
    # a different batch composition does not change a row (beyond the rounding rule, tests/numerics.py)
    perm = torch.randperm(b, generator=gen)
    assert_close_across_paths(plant.step(state[perm], action[perm], params[perm], DT), full[perm], steps=STEP_STAGES,
                              msg="permuted batch")


@pytest.mark.parametrize("name", TORCH_PLANTS)
@pytest.mark.parametrize("b", [1, 24])
def test_step_tensors_columns_and_stacked_agree(name, b):
    """``step_tensors`` (a compiled env step's plant) takes the step on [B] columns up to
    COLUMNS_MAX_B rows and on stacked [n, B] tensors above: both forms of one maths, eagerly here."""
    plant = make_plant(name)
    gen = torch.Generator().manual_seed(1)
    params = make_params(["tesla_model3", "bmw_320i"], b)
    state = plant.initial_state(torch.randn(b, 3, generator=gen, dtype=F64) * 10,
                                torch.rand(b, generator=gen, dtype=F64) * 30, params)
    action = torch.stack([torch.randn(b, generator=gen, dtype=F64) * 0.3, torch.rand(b, generator=gen, dtype=F64),
                          (torch.rand(b, generator=gen, dtype=F64) - 0.7).clamp(min=0)], -1)
    n = plant.n_substeps(DT, plant.max_substep_s, plant.substeps)
    pmat = _common.params_matrix(params, plant.param_keys, F64)
    stacked = plant._batched(plant._torch_core, state, action, pmat, DT, n)
    columns = plant._batched(plant._column_core, state, action, pmat, DT, n)
    assert_close_across_paths(columns, stacked, steps=STEP_STAGES, msg="columns")
    assert_close_across_paths(plant.step_tensors(state, action, params, DT), plant.step(state, action, params, DT),
                              steps=STEP_STAGES, msg="step_tensors")


@pytest.mark.parametrize("name", ALL_PLANTS)
def test_deterministic(name):
    plant = make_plant(name)
    params = make_params("tesla_model3", 2)
    state = _start(plant, params, 8.0)
    a = _t([[0.2, 0.4, 0.0], [-0.1, 0.0, 0.5]])
    assert torch.equal(plant.step(state, a, params, DT), plant.step(state, a, params, DT))
    assert torch.equal(make_plant(name).step(state, a, params, DT), plant.step(state, a, params, DT))


def test_make_plant_registry_and_unknown_name():
    assert set(PLANTS) == set(ALL_PLANTS)
    for name in ALL_PLANTS:
        p = make_plant(name)
        assert p.name == name and len(p.state_names) == p.state_dim
    with pytest.raises(ValueError, match="warp_drive.*commonroad_mb.*dynamic.*kinematic"):
        make_plant("warp_drive")
    assert make_plant("dynamic", substeps=8).substeps == 8


@pytest.mark.slow
@pytest.mark.parametrize("name", TORCH_PLANTS)
def test_compiled_step_matches_eager(name):
    """torch.compile path (opt-in; compiles for ~5 s (kinematic) to ~60 s (dynamic))."""
    b = 32
    eager, compiled = make_plant(name), make_plant(name, compile=True)
    assert compiled.compiled and not eager.compiled
    params = make_params(["tesla_model3", "bmw_320i"], b)
    state = _start(eager, params, torch.linspace(0, 30, b, dtype=F64))
    action = torch.stack([torch.linspace(-1, 1, b, dtype=F64), torch.full((b,), 0.4, dtype=F64),
                          torch.zeros(b, dtype=F64)], -1)
    with torch.inference_mode():  # inductor reorders float ops: the rounding rule (tests/numerics.py)
        assert_close_across_paths(compiled.step(state, action, params, DT), eager.step(state, action, params, DT),
                                  steps=STEP_STAGES, msg="compiled")
