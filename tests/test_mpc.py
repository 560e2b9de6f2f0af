"""LTV-MPC baseline (glc_torchrl/controllers/mpc.py) on the kinematic plant, its config and fallback."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from envs.builders import make_perturbed_params
from envs.plants import make_plant
from envs.track_env import LAP_COMPLETED, TrackEnv
from glc_torchrl.controllers import make_pid
from glc_torchrl.controllers import mpc as mpc_mod
from glc_torchrl.controllers.mpc import MPCController, available_solvers, check_solver, make_mpc
from glc_torchrl.models.bicycle import kinematic_bicycle_rhs
from glc_torchrl.ops import MATH
from glc_torchrl.reference import REF_HEADING, build_reference
from glc_torchrl.tracks import Track, wrap_angle
from glc_torchrl.vehicles import get_vehicle

from conftest import stadium_arrays
from numerics import assert_close_across_paths

ROOT = Path(__file__).resolve().parents[1]
RATE_STEP = 0.5 * 0.1  # steer_rate_limit_rad_s * t_s


def circle_track(radius_m: float = 50.0, ds_m: float = 0.5) -> Track:
    """Counter-clockwise circle from the origin, heading 0 -> 2 pi (it passes pi)."""
    length = 2 * math.pi * radius_m
    n = int(round(length / ds_m))
    phi = np.arange(n) * (length / n) / radius_m
    xy = np.stack([radius_m * np.sin(phi), radius_m - radius_m * np.cos(phi)], axis=1)
    w = np.full(n, 6.0)
    return Track.from_arrays("circle", xy, phi, np.full(n, 1.0 / radius_m), w, w, length_m=length,
                             source="test:circle")


def long_straight_track() -> Track:
    xy, heading, kappa, length = stadium_arrays(straight_m=600.0, radius_m=60.0)
    w = np.full(len(heading), 6.0)
    return Track.from_arrays("long_straight", xy, heading, kappa, w, w, length_m=length, source="test:straight")


def _env(track, **kw) -> TrackEnv:
    params = make_perturbed_params(get_vehicle("tesla_model3"), "none", 1)
    return TrackEnv(track, build_reference(track), make_plant("kinematic"), params, seed=0, **kw)


def _policy(mpc=None, pre=None):
    mpc = mpc if mpc is not None else make_mpc(solver=_fast_solver())
    mods = ([pre] if pre is not None else []) + [mpc, make_pid()]
    return TensorDictSequential(*mods), mpc.module


def _fast_solver() -> str:
    for name in ("qpoases", "daqp", "osqp"):
        if name in available_solvers():
            return name
    return available_solvers()[0]


def _rollout(env, policy, steps, td=None):
    if td is None:
        return env.rollout(steps, policy, break_when_any_done=True)
    return env.rollout(steps, policy, tensordict=td, auto_reset=False, break_when_any_done=True)


def _offset_start(env, dy_m: float):
    """Reset, then move the car dy_m to the left of the centre line (heading 0 at the start)."""
    td = env.reset()
    td["plant_state"][:, 1] += dy_m
    td["pose"][:, 1] += dy_m
    return td


def _check_limits(steer, prev0: float = 0.0):
    steer = np.asarray(steer)
    du = np.diff(np.concatenate([[prev0], steer]))
    assert np.abs(steer).max() <= 1.0 + 1e-12
    assert np.abs(du).max() <= RATE_STEP + 1e-12
    return np.abs(du).max()


# ---------------------------------------------------------------------------------------------- tracking
def test_straight_line_converges_from_an_offset():
    env = _env(long_straight_track(), start_s_m=20.0)
    policy, ctrl = _policy()
    ro = _rollout(env, policy, 300, _offset_start(env, 1.0))
    e = ro["next", "lateral_error_m"][0].numpy()
    assert len(e) == 300
    assert abs(e[0]) > 0.9
    assert np.abs(e[-100:]).max() < 5e-3  # near-zero steady-state error
    assert np.abs(e).max() < 1.1  # no overshoot beyond the initial offset
    max_du = _check_limits(ro["steer_cmd_rad"][0].numpy())
    assert max_du > 0.9 * RATE_STEP  # the rate limit was active while correcting
    assert ctrl.stats()["solver_failures"] == 0


@pytest.mark.parametrize("plant", ["kinematic", "dynamic", "commonroad_mb"])
def test_offset_free_mpc_removes_a_steering_offset(plant):
    """D1's mechanism (a steering offset on the action channel): the paper's MPC keeps a steady
    lateral offset on a straight, the offset-free one estimates the offset and drives it out.
    On the multi-body plant the yaw follows the wheels over about two steps; an estimate that
    learned while the command moved read that lag as offset and fed the loop's oscillation until
    it ran at the rate limit (0.90 m at the end of these 300 steps, the paper's MPC 0.069 m), which
    the steady-command gate stops (0.0099 m); compared with the last command alone the estimate then
    still kept a slow cycle going, which the mean of the last three commands removes (0.0022 m). The
    paper's MPC is not rerun there (17 s a run)."""
    from envs.perturbations.steer_offset import SteerOffset

    params = make_perturbed_params(get_vehicle("tesla_model3"), [SteerOffset(offset_deg=2.5)], 1)
    track = long_straight_track()
    tail = {}
    models = ("steer_offset",) if plant == "commonroad_mb" else ("none", "steer_offset")
    for model in models:
        env = TrackEnv(track, build_reference(track), make_plant(plant), params, seed=0, start_s_m=20.0)
        policy, ctrl = _policy(make_mpc(solver=_fast_solver(), disturbance_model=model, disturbance_tau_s=1.0))
        ro = _rollout(env, policy, 300)
        e = ro["next", "lateral_error_m"][0].numpy()
        assert len(e) == 300
        tail[model] = np.abs(e[-100:]).max()
        _check_limits(ro["steer_cmd_rad"][0].numpy())
        if model == "steer_offset":
            est = ctrl.stats()["disturbance_rad"][0]
            assert est == pytest.approx(math.radians(2.5), rel=0.05)
        else:
            assert ctrl.stats()["disturbance_rad"] is None
    if plant == "commonroad_mb":
        assert tail["steer_offset"] < 0.005
        # no limit cycle: compared with the last command alone (disturbance_command_steps=1) the
        # estimate read the yaw's lag as offset and the command swung over 0.024 rad here
        assert np.ptp(ro["steer_cmd_rad"][0].numpy()[-100:]) < 0.01
        return
    assert tail["none"] > 0.02  # the paper's MPC: a steady offset (r_steer against the position cost)
    assert tail["steer_offset"] < 0.2 * tail["none"] and tail["steer_offset"] < 5e-3


def test_offset_free_mpc_without_offset_steers_as_the_papers_mpc():
    """No perturbation on the kinematic plant (the MPC's own model plus a steering lag): from a 1 m
    start offset on the straight the estimate sees only the lag of the correction (a few
    milliradians for a moment) and decays to nothing; the path stays within 3 cm of the paper's
    MPC's over the 1 m correction (1.7 cm here) and both settle on the line."""
    env = _env(long_straight_track(), start_s_m=20.0)
    steer, err = {}, {}
    for model in ("none", "steer_offset"):
        policy, ctrl = _policy(make_mpc(solver=_fast_solver(), disturbance_model=model))
        ro = _rollout(env, policy, 300, _offset_start(env, 1.0))
        steer[model] = ro["steer_cmd_rad"][0].numpy()
        err[model] = ro["next", "lateral_error_m"][0].numpy()
    assert abs(ctrl.stats()["disturbance_rad"][0]) < 1e-6
    assert np.abs(err["steer_offset"] - err["none"]).max() < 0.03
    _check_limits(steer["steer_offset"])
    assert max(np.abs(e[-100:]).max() for e in err.values()) < 5e-3


def test_bad_disturbance_options_are_errors():
    with pytest.raises(ValueError, match="disturbance_model"):
        MPCController(disturbance_model="lateral")
    with pytest.raises(ValueError, match="disturbance_tau_s"):
        MPCController(disturbance_model="steer_offset", disturbance_tau_s=0.0)
    with pytest.raises(ValueError, match="disturbance_max_steer_rate_rad_s"):
        MPCController(disturbance_model="steer_offset", disturbance_max_steer_rate_rad_s=-1.0)


def test_offset_estimate_learns_only_while_the_command_is_steady():
    """The yaw change is inverted through Eq. (1), a steady-state relation: the estimate moves only
    after two steps whose command changed by at most disturbance_max_steer_rate_rad_s * t_s."""
    ctrl = MPCController(solver=_fast_solver(), disturbance_model="steer_offset", disturbance_tau_s=1.0,
                         disturbance_max_steer_rate_rad_s=0.1)
    row = mpc_mod._RowState(solver=None)
    v, wb, d_true, dt = 5.0, 3.0, 0.04, 0.1  # below the lateral-acceleration gate

    def step(u_prev):  # the pose after a step driven with road-wheel angle u_prev + d_true (Eq. (1))
        yaw_rate = kinematic_bicycle_rhs(0.0, 0.0, 0.0, v, u_prev + d_true, 0.0, 0.0, wb, 1.0, 0.0, 0.0, 0.0,
                                         ops=MATH)[2]
        theta = (row.last_pose[2] if row.last_pose is not None else 0.0) + yaw_rate * dt
        ctrl.estimate_disturbance(row, np.array([0.0, 0.0, theta]), v, u_prev, wb)
        row.last_pose, row.last_speed = np.array([0.0, 0.0, theta]), v
        return row.disturbance_rad

    step(0.0)
    assert [step(u) for u in (0.0, 0.0)] == [0.0, pytest.approx(0.1 * d_true)]  # two steady commands before
    before = row.disturbance_rad
    assert step(0.03) == before  # a change of 0.03 rad in a step (0.3 rad/s): no update
    assert step(0.03) == before  # the step before it still changed
    assert step(0.035) > before  # 0.005 rad a step (0.05 rad/s), twice: learns again


@pytest.mark.parametrize("steps", [1, 3])
def test_offset_estimate_compares_the_yaw_with_the_commands_it_answers(steps):
    """A yaw that answers the mean of the last three commands (the multi-body plant's lag, roughly)
    plus an offset, under a command that swings inside the steady-command gate: compared with the
    mean of the last three commands the estimate settles on the offset; compared with the last one
    alone (disturbance_command_steps=1, the estimator before) it reads the lag as offset and swings
    with the command."""
    ctrl = MPCController(solver=_fast_solver(), disturbance_model="steer_offset", disturbance_tau_s=0.3,
                         disturbance_command_steps=steps)
    row = mpc_mod._RowState(solver=None)
    v, wb, d_true, dt = 5.0, 3.0, 0.04, 0.1
    cmds = [0.008 * math.sin(2.0 * math.pi * k / 8.0) for k in range(200)]  # <= 0.0063 rad a step
    theta, estimates = 0.0, []
    for k in range(3, len(cmds)):
        lagged = sum(cmds[k - 2:k + 1]) / 3.0  # the road wheels' angle the yaw answers in step k
        yaw_rate = kinematic_bicycle_rhs(0.0, 0.0, 0.0, v, lagged + d_true, 0.0, 0.0, wb, 1.0, 0.0, 0.0, 0.0,
                                         ops=MATH)[2]
        theta += yaw_rate * dt
        ctrl.estimate_disturbance(row, np.array([0.0, 0.0, theta]), v, cmds[k], wb)
        row.last_pose, row.last_speed = np.array([0.0, 0.0, theta]), v
        estimates.append(row.disturbance_rad)
    tail = np.array(estimates[-80:])
    if steps == 3:
        assert np.abs(tail - d_true).max() < 1e-9
    else:
        assert np.ptp(tail) > 0.003  # the lag read as offset: the estimate swings with the command
    with pytest.raises(ValueError, match="disturbance_command_steps"):
        MPCController(disturbance_model="steer_offset", disturbance_command_steps=0)


def test_circle_steady_state_and_heading_through_pi():
    track = circle_track(50.0)
    env = _env(track)
    policy, ctrl = _policy()
    ro = _rollout(env, policy, 400)
    reasons = ro["next", "terminated_reason"][0]
    assert int(reasons[-1]) == LAP_COMPLETED  # a whole lap: heading 0 -> 2 pi and the lap seam
    e = ro["next", "lateral_error_m"][0].numpy()
    steer = ro["steer_cmd_rad"][0].numpy()
    assert np.abs(e[100:]).max() < 5e-3
    ff = math.atan(get_vehicle("tesla_model3").wheelbase_m / 50.0)
    assert np.abs(steer[100:] - ff).max() < 0.01  # steady steer, no spin anywhere
    assert np.abs(ro["next", "heading_error_rad"][0].numpy()).max() < 0.05
    _check_limits(steer)


class _WrapHeadings(nn.Module):
    def forward(self, pose, ref_window):
        pose = pose.clone()
        ref_window = ref_window.clone()
        pose[..., 2] = wrap_angle(pose[..., 2])
        ref_window[..., REF_HEADING] = wrap_angle(ref_window[..., REF_HEADING])
        return pose, ref_window


def test_wrapped_headings_are_tracked_without_a_spin():
    """Observed headings wrapped to (-pi, pi]: the car and its reference jump at +-pi."""
    env = _env(circle_track(50.0))
    wrap = TensorDictModule(_WrapHeadings(), in_keys=["pose", "ref_window"], out_keys=["pose", "ref_window"])
    policy, _ = _policy(pre=wrap)
    ro = _rollout(env, policy, 400)
    assert int(ro["next", "terminated_reason"][0, -1]) == LAP_COMPLETED
    assert (ro["pose"][0, :, 2].abs() > 3.0).any()  # it did cross +-pi
    assert np.abs(ro["next", "lateral_error_m"][0, 100:].numpy()).max() < 5e-3
    assert np.abs(ro["steer_cmd_rad"][0].numpy()).max() < 0.1


def test_same_command_for_headings_shifted_by_two_pi():
    env = _env(circle_track(50.0), start_s_m=150.0)  # heading near pi
    td = env.reset()
    cmds = []
    for shift_car, shift_ref in [(0.0, 0.0), (2 * math.pi, 0.0), (0.0, -2 * math.pi), (-2 * math.pi, 2 * math.pi)]:
        t = td.clone()
        t["pose"][:, 2] += shift_car
        t["ref_window"][..., REF_HEADING] += shift_ref
        t["ref_window"][0, 20:, REF_HEADING] -= 2 * math.pi  # a seam inside the window
        cmds.append(float(make_mpc(solver=_fast_solver())(t)["steer_cmd_rad"][0]))
    assert np.allclose(cmds, cmds[0], atol=1e-9)


def test_limits_hold_over_a_stadium_lap(stadium_track):
    env = _env(stadium_track, start_s_m=20.0)
    policy, ctrl = _policy()
    ro = _rollout(env, policy, 2000, _offset_start(env, 2.0))
    assert int(ro["next", "terminated_reason"][0, -1]) == LAP_COMPLETED
    _check_limits(ro["steer_cmd_rad"][0].numpy())
    applied = ro["next", "steer_applied_rad"][0].numpy()
    assert np.abs(applied).max() <= 1.0 + 1e-9
    stats = ctrl.run_stats()
    assert stats["mpc"]["solver_failures"] == 0 and stats["mpc"]["solves"] == ro.shape[-1]
    assert stats["timing"]["mpc_solve_ms_p50"] > 0


# ---------------------------------------------------------------------------------------------- failures
def test_injected_failure_falls_back_and_is_counted(monkeypatch, caplog):
    env = _env(circle_track(50.0))
    mpc = make_mpc(solver=_fast_solver())
    policy, ctrl = _policy(mpc)
    td = env.reset()
    for _ in range(20):
        td = _next(env, env.step(policy(td)))
    prev_solution = ctrl._rows[0].u_prev_sol.copy()
    prev0 = float(td["prev_steer_cmd_rad"][0])

    def broken(*args, **kwargs):
        raise RuntimeError("injected")

    monkeypatch.setattr(ctrl, "_call_solver", broken)
    caplog.set_level(logging.WARNING, logger="glc_torchrl.controllers.mpc")
    cmds = []
    for k in range(45):
        td = policy(td)
        cmds.append(float(td["steer_cmd_rad"][0]))
        td = _next(env, env.step(td))
    # First fallbacks: the previous optimum shifted by one step each time.
    assert cmds[0] == pytest.approx(prev_solution[1], abs=1e-12)
    assert cmds[5] == pytest.approx(prev_solution[6], abs=1e-12)
    st = ctrl.stats()
    assert st["solver_failures"] == 45 and st["fallbacks"] == 45
    assert st["fallbacks_straight"] == 45 - (ctrl.p - 1)  # the shifted sequence ran out: straight ahead
    _check_limits(cmds, prev0=prev0)
    assert np.abs(cmds[-1]) < np.abs(cmds[ctrl.p - 2])  # steering back towards 0 within the rate limit
    assert any("fallback" in r.getMessage() for r in caplog.records)

    # A solver that reports failure (instead of raising) is a failure too, and recovery works.
    monkeypatch.setattr(ctrl, "_call_solver",
                        lambda row, *a: (np.zeros(ctrl.p), None, None, 3, False, "infeasible"))
    td = _next(env, env.step(policy(td)))
    assert ctrl.stats()["solver_failures"] == 46
    monkeypatch.undo()
    td = policy(td)
    assert ctrl.stats()["solver_failures"] == 46 and ctrl._rows[0].u_prev_sol is not None


def _next(env, td):
    from torchrl.envs.utils import step_mdp

    return step_mdp(td, exclude_action=True)


def test_failing_solver_never_crashes_a_run(monkeypatch):
    env = _env(circle_track(50.0))
    policy, ctrl = _policy()
    def always_fails(*args):
        raise ValueError("always")

    monkeypatch.setattr(ctrl, "_call_solver", always_fails)
    ro = env.rollout(60, policy, break_when_any_done=True)
    assert ro.shape[-1] > 10
    assert ctrl.stats()["fallbacks_straight"] == ro.shape[-1]
    _check_limits(ro["steer_cmd_rad"][0].numpy())


# ---------------------------------------------------------------------------------------------- solvers
@pytest.mark.parametrize("name", available_solvers())
def test_each_available_solver_builds_and_agrees(name):
    """Same QP data, each solver: the same steering; two steps with different data (no stale buffers)."""
    env = _env(circle_track(50.0))
    td = env.reset()
    ref_ctrl = MPCController(solver="qpoases" if "qpoases" in available_solvers() else name)
    ctrl = MPCController(solver=name)
    mod_ref = TensorDictModule(ref_ctrl, in_keys=mpc_mod.MPC_IN_KEYS, out_keys=mpc_mod.MPC_OUT_KEYS)
    mod = TensorDictModule(ctrl, in_keys=mpc_mod.MPC_IN_KEYS, out_keys=mpc_mod.MPC_OUT_KEYS)
    for dy in (0.0, 1.5):
        t = td.clone()
        t["pose"][:, 1] += dy
        t["step_count"][:] = 0  # fresh start each time: same operating point for both
        a = float(mod_ref(t.clone())["steer_cmd_rad"][0])
        b = float(mod(t.clone())["steer_cmd_rad"][0])
        assert b == pytest.approx(a, abs=2e-4), (name, dy)
    assert ctrl.stats()["solver_failures"] == 0


def test_unknown_or_unavailable_solver_is_a_clear_error(monkeypatch):
    with pytest.raises(ValueError, match="unknown solver 'gurobi_x'.*valid solvers"):
        check_solver("gurobi_x")
    # qrqp is a casadi plugin but not offered (it fails on this QP): a clear error, not a fallback
    assert "qrqp" not in mpc_mod.SOLVER_NAMES and "qrqp" not in available_solvers()
    with pytest.raises(ValueError, match="solver 'qrqp' is not offered: .*Failed to calculate search direction"):
        make_mpc(solver="qrqp")
    with pytest.raises(ValueError, match="unknown solver"):
        make_mpc(solver="nope")
    monkeypatch.setattr(mpc_mod, "solver_available", lambda name: False)
    with pytest.raises(ValueError, match="not available in this casadi build"):
        check_solver("osqp")


def test_bad_options_are_errors():
    with pytest.raises(ValueError, match="reference_sampling"):
        MPCController(reference_sampling="space")
    with pytest.raises(ValueError, match="integrator"):
        MPCController(integrator="rk45")


def test_time_sampling_and_euler_also_track():
    env = _env(circle_track(50.0))
    policy, _ = _policy(make_mpc(solver=_fast_solver(), reference_sampling="time", integrator="euler"))
    ro = _rollout(env, policy, 200)
    assert np.abs(ro["next", "lateral_error_m"][0, 100:].numpy()).max() < 0.05


def test_rollout_jacobian_is_the_jacobian_of_eq1():
    """The recursion-built J equals casadi's jacobian of the unrolled Eq. (1) rollout."""
    import casadi as ca

    p = 8
    fn = mpc_mod.make_rollout(p, 0.1)
    z0, U, V = np.array([1.0, -2.0, 3.0]), np.linspace(-0.2, 0.3, p), np.linspace(5.0, 12.0, p)
    Y, J, _ = fn(z0, U, V, 2.9)
    Us = ca.SX.sym("U", p)
    Ys = fn(z0, Us, V, 2.9)[0]
    J_ref = ca.Function("j", [Us], [ca.jacobian(Ys, Us)])(U)
    # the recursion against casadi's AD of the unrolled graph: p = 8 RK4 steps, 4 stages each
    assert_close_across_paths(np.asarray(J), np.asarray(J_ref), steps=4 * p, msg="J")
    # and the prediction is Eq. (1) integrated: compare one RK4 step with the torch model
    from glc_torchrl.models.bicycle import kinematic_bicycle_derivative, rk4_step

    s = torch.tensor([1.0, -2.0, 3.0, 5.0], dtype=torch.float64)
    params = {"wheelbase_m": 2.9, "mass_kg": 1.0, "drag_coef": 0.0, "frontal_area_m2": 0.0}
    f = lambda st, d: kinematic_bicycle_derivative(st, d, torch.tensor(0.0), params) * torch.tensor(  # noqa: E731
        [1.0, 1.0, 1.0, 0.0], dtype=torch.float64)
    s1 = rk4_step(f, s, torch.tensor(U[0], dtype=torch.float64), dt=0.1)
    assert_close_across_paths(np.asarray(Y).ravel()[:2], s1[:2].numpy(), steps=4, msg="one RK4 step")  # casadi vs torch


# ---------------------------------------------------------------------------------------------- config / run
def _compose(overrides):
    from hydra import compose, initialize_config_dir

    import glc_torchrl.config  # noqa: F401

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        return compose(config_name="config", overrides=overrides)


def test_controller_mpc_composes_and_each_available_solver_builds():
    from hydra.errors import ConfigCompositionException

    from envs.builders import make_policy

    cfg = _compose(["controller=mpc", "plant=kinematic"])
    assert cfg.controller.name == "mpc" and cfg.controller.horizon == 40
    assert (cfg.controller.q_pos, cfg.controller.qf_pos, cfg.controller.r_steer) == (2.5, 3.5, 1.0)
    env = _env(circle_track(50.0))
    for name in available_solvers():
        cfg = _compose(["controller=mpc", f"controller.solver={name}"])
        policy = make_policy(cfg.controller, env)
        lateral = policy[0].module
        assert isinstance(lateral, MPCController) and lateral.solver_name == name
    cfg = _compose(["controller=mpc", "controller.solver=cplex_or_whatever"])
    with pytest.raises(ValueError, match="unknown solver 'cplex_or_whatever'"):
        make_policy(cfg.controller, env)
    cfg = _compose(["controller=mpc", "controller.horizon=60"])
    with pytest.raises(ValueError, match="horizon"):
        make_policy(cfg.controller, env)  # longer than the env's reference window
    with pytest.raises(ConfigCompositionException):
        _compose(["controller=mpc", "controller.q_poss=1.0"])
    cfg = _compose(["controller=mpc", "+controller.solver_options={osqp: {eps_abs: 1e-5}}",
                    "controller.solver=osqp"]) if "osqp" in available_solvers() else None
    if cfg is not None:
        assert make_policy(cfg.controller, env)[0].module.solver_options == {"osqp": {"eps_abs": 1e-5}}


def test_controller_mpc_offset_free_composes_as_the_mpc_with_an_estimate():
    from envs.builders import make_policy

    cfg = _compose(["controller=mpc_offset_free"])
    base = _compose(["controller=mpc"])
    assert cfg.controller.name == "mpc_offset_free" and cfg.controller.disturbance_model == "steer_offset"
    assert base.controller.disturbance_model == "none"
    same = {k for k in base.controller if k not in ("name", "disturbance_model")}
    assert {k: cfg.controller[k] for k in same} == {k: base.controller[k] for k in same}  # the paper's MPC otherwise
    lateral = make_policy(cfg.controller, _env(circle_track(50.0)))[0].module
    assert isinstance(lateral, MPCController) and lateral.disturbance_model == "steer_offset"
    assert (lateral.disturbance_tau_s, lateral.disturbance_max_lat_accel_m_s2) == (1.0, 2.0)


def test_run_reports_mpc_figures(tmp_path, tracks_dir):
    import json

    from launch.run import run

    cfg = _compose(["controller=mpc", "track=kyalami", "plant=kinematic", "run.max_steps=40",
                    "run.progress=false", "logger=results_only"])
    res = run(cfg, tmp_path)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["mpc"]["solver"] == cfg.controller.solver
    assert on_disk["mpc"]["solver_failures"] == 0 and on_disk["mpc"]["fallbacks"] == 0
    assert "iterations_p50" in on_disk["mpc"]
    t = on_disk["timing"]
    assert {"policy_ms_p50", "policy_ms_p99", "wall_s", "mpc_solve_ms_p50", "mpc_solve_ms_p99"} <= set(t)
    assert 0 < t["mpc_solve_ms_p50"] <= t["mpc_solve_ms_p99"]
    assert res["steps"] == 40
