import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs, step_mdp

from envs.builders import make_perturbed_params
from envs.perturbations.actuator_delay import ActuatorDelay
from envs.perturbations.steer_rate_limit import SteerRateLimit
from envs.plants import make_plant
from envs.track_env import LAP_COMPLETED, NON_FINITE, OFF_TRACK, TrackEnv
from glc_torchrl.controllers import compose, make_pid, make_stanley
from glc_torchrl.reference import build_reference
from glc_torchrl.vehicles import get_vehicle, make_params


def _env(track, plant="kinematic", batch=1, perturb="none", **kw):
    ref = build_reference(track)
    params = make_perturbed_params(get_vehicle("tesla_model3"), perturb, batch)
    return TrackEnv(track, ref, make_plant(plant), params, seed=0, **kw)


@pytest.mark.parametrize("plant,batch", [("kinematic", 1), ("dynamic", 3)])
def test_check_env_specs(stadium_track, plant, batch):
    check_env_specs(_env(stadium_track, plant, batch), seed=0)


def _drive(env, steps, policy=None):
    policy = policy or compose(make_stanley(), make_pid())
    return env.rollout(steps, policy, break_when_any_done=False)


def test_stanley_completes_stadium_lap_and_observations(stadium_track):
    env = _env(stadium_track, "kinematic", 2, start_s_m=20.0)  # on the straight: wheels off the turn
    td = env.reset()
    # Pose, wheels and Frenet agree at the start: on the centre line, wheels at the corners.
    assert torch.allclose(td["lateral_error_m"], torch.zeros(2, dtype=torch.float64), atol=1e-6)
    wheels = td["wheels_xy_m"][0]
    half_l = 0.5 * get_vehicle("tesla_model3").wheelbase_m
    assert torch.allclose(wheels[:, 0] - td["pose"][0, 0], torch.tensor([half_l, half_l, -half_l, -half_l],
                                                                         dtype=torch.float64), atol=1e-9)
    assert torch.allclose(td["wheels_sd_m"][0, :, 1].abs(),
                          torch.full((4,), 0.5 * get_vehicle("tesla_model3").track_front_m, dtype=torch.float64),
                          atol=1e-2)
    ro = _drive(env, 2000)
    reasons = ro["next", "terminated_reason"]
    assert (reasons == LAP_COMPLETED).any(dim=-1).all()
    first = int(torch.nonzero(reasons[0] == LAP_COMPLETED)[0])
    err = ro["next", "lateral_error_m"][0, :first]
    assert err.abs().max() < 0.5


def test_partial_reset_only_touches_masked_rows(stadium_track):
    env = _env(stadium_track, "kinematic", 3)
    td = env.reset()
    for _ in range(20):
        td = step_mdp(env.rand_step(td))
    before = td.clone()
    td.set("_reset", torch.tensor([[True], [False], [False]]))
    out = env.reset(td)
    assert out["step_count"].tolist() == [0, 20, 20]
    assert torch.equal(out["plant_state"][1:], before["plant_state"][1:])
    assert not torch.equal(out["plant_state"][0], before["plant_state"][0])


def test_same_seed_same_rollout(stadium_track):
    a = _drive(_env(stadium_track, "dynamic", 2, perturb="pose_noise"), 50)
    b = _drive(_env(stadium_track, "dynamic", 2, perturb="pose_noise"), 50)
    assert torch.equal(a["next", "pose"], b["next", "pose"])
    assert torch.equal(a["steer_cmd_rad"], b["steer_cmd_rad"])


def test_non_finite_state_terminates_with_reason(stadium_track):
    env = _env(stadium_track, "dynamic", 2)
    td = env.reset()
    td["params", "mass_kg"][1] = float("nan")
    ro = env.rollout(5, compose(make_stanley(), make_pid()), tensordict=td, auto_reset=False,
                     break_when_any_done=False)
    reasons = ro["next", "terminated_reason"]
    assert reasons[1, 0] == NON_FINITE and bool(ro["next", "terminated"][1, 0])
    assert torch.isfinite(ro["next", "plant_state"][1]).all()  # last finite state kept
    assert reasons[0, 0] != NON_FINITE


def test_params_are_a_state_key_carried_by_step_mdp(stadium_track):
    """The parameters are read by a step, not written into "next": step_mdp carries them to the next
    root; stepping "next" itself is refused with an error that says what to step."""
    env = _env(stadium_track, "kinematic", 2, perturb=["none", "D1"])
    policy = compose(make_stanley(), make_pid())
    td = policy(env.reset())
    out = env.step(td)
    assert "params" not in out["next"].keys()
    root = step_mdp(out)
    assert (root["params"] == td["params"]).all()
    with pytest.raises(KeyError, match="no 'params'.*step_mdp"):
        env.step(policy(out["next"].clone()))


def test_off_track_terminates(stadium_track):
    env = _env(stadium_track, "kinematic", 1)
    td = env.reset()
    reason = None
    for _ in range(200):
        td.update({"steer_cmd_rad": torch.tensor([0.15], dtype=torch.float64),
                   "throttle": torch.tensor([0.3], dtype=torch.float64),
                   "brake": torch.tensor([0.0], dtype=torch.float64)})
        stepped = env.step(td)
        nxt = stepped["next"]
        if nxt["done"].any():
            reason = int(nxt["terminated_reason"][0])
            break
        td = step_mdp(stepped)
    assert reason == OFF_TRACK


def test_rows_on_two_tracks_equal_their_own_envs(stadium_track):
    """A mixed batch: rows 0 and 2 on the stadium, row 1 on a smaller one; each row drives as in an
    env of its own track (to the rounding rule: other batch sizes)."""
    from conftest import stadium_arrays
    from glc_torchrl.tracks import Track
    from numerics import assert_close_across_paths

    xy, heading, kappa, length = stadium_arrays(straight_m=80.0, radius_m=25.0)
    w = np.full(len(heading), 5.0)
    small = Track.from_arrays("small", xy, heading, kappa, w, w, length_m=length, source="test:small")
    tracks, refs = [stadium_track, small], [build_reference(stadium_track), build_reference(small)]
    params = make_perturbed_params(get_vehicle("tesla_model3"), ["none", "D1", "D1"], 3)
    mixed = TrackEnv(tracks, refs, make_plant("dynamic"), params, seed=0, start_s_m=20.0, row_track=[0, 1, 0])
    check_env_specs(mixed, seed=0)
    assert mixed.lap_length_m.tolist() == [stadium_track.length_m, small.length_m, stadium_track.length_m]
    ro = _drive(mixed, 80)
    for track, ref, rows in ((stadium_track, refs[0], [0, 2]), (small, refs[1], [1])):
        own = TrackEnv(track, ref, make_plant("dynamic"), params[rows].clone(), seed=0, start_s_m=20.0)
        alone = _drive(own, 80)
        for key in ("lateral_error_m", "progress_s_m", "wheels_sd_m", "ref_window", "plant_state"):
            assert_close_across_paths(ro[key][rows], alone[key], steps=80, msg=f"{track.name} {key}")
    with pytest.raises(ValueError, match="row_track must give each of the 3 rows an index into the 2 tracks"):
        TrackEnv(tracks, refs, make_plant("dynamic"), params, row_track=[0, 2, 0])


@pytest.mark.slow  # compiles (~40-60 s each)
@pytest.mark.parametrize("plant,perturb,two_tracks", [("dynamic", "pose_noise", False),
                                                      ("kinematic", ["D1", [ActuatorDelay(delay_s=0.15),
                                                                             SteerRateLimit(rate_rad_s=0.4)]], True),
                                                      ("dynamic", ["D2", "D1"], True)])
def test_compiled_step_equals_eager(stadium_track, plant, perturb, two_tracks):
    """env.compile: the plant's step, the observation and the termination as one compiled graph
    drive the same lap as eagerly (to the rounding rule: another code path), with an observation
    perturbation measured twice, the action channel (an offset; a delay and a rate limit, which carry
    memory through the graph), a dynamics channel, and rows on two tracks."""
    from conftest import stadium_arrays
    from glc_torchrl.compiling import cxx_on_path
    from glc_torchrl.tracks import Track
    from numerics import assert_close_across_paths

    if not cxx_on_path():
        pytest.skip("no C++ compiler for torch.compile")
    tracks, rows = stadium_track, None
    if two_tracks:
        xy, heading, kappa, length = stadium_arrays(straight_m=80.0, radius_m=25.0)
        w = np.full(len(heading), 5.0)
        tracks, rows = [stadium_track, Track.from_arrays("small", xy, heading, kappa, w, w, length_m=length,
                                                         source="test:small")], [0, 1]
    runs = []
    for compiled in (False, True):
        refs = [build_reference(t) for t in tracks] if two_tracks else build_reference(tracks)
        env = TrackEnv(tracks, refs, make_plant(plant), make_perturbed_params(get_vehicle("tesla_model3"), perturb, 2),
                       seed=0, row_track=rows, compile_observation=compiled)
        policy = compose(make_stanley(), make_pid())
        td = policy(env.reset())
        tds = []
        for _ in range(40):
            out = env.step(td)
            tds.append(out["next"].clone())
            td = policy(step_mdp(out))
        runs.append(torch.stack(tds))
        if compiled:
            assert env._fused.failed is None and env._fused.compile_s is not None
            assert env._fused._ahead_failed is None  # compiled ahead of time and kept on disk
    for key in runs[0].keys(True, True):
        a, b = runs[0].get(key), runs[1].get(key)
        if a.is_floating_point():
            assert_close_across_paths(b, a, steps=40, msg=str(key))
        else:
            assert torch.equal(a, b), key


def test_compiled_step_key_names_what_the_trace_bakes_in(stadium_track):
    """The key of the env's compiled functions on disk (``TrackEnv._compile_key``): equal for envs
    whose step traces the same graph (other episode limits, start, vehicle: tensors the step reads),
    different where the trace would differ (another track's geometry, plant, perturbation kind, batch,
    t_s), so a second process never loads a graph traced for another env."""
    from conftest import stadium_arrays
    from glc_torchrl.tracks import Track

    def key(track=stadium_track, plant="kinematic", perturb="none", batch=1, vehicle="tesla_model3", **kw):
        params = make_perturbed_params(get_vehicle(vehicle), perturb, batch)
        return TrackEnv(track, build_reference(track), make_plant(plant), params, seed=0, **kw)._compile_key()[0]

    base = key()
    assert key(max_steps=7, start_s_m=12.0, off_track_margin_m=0.3, vehicle="toyota_prius") == base
    xy, heading, kappa, length = stadium_arrays(straight_m=150.0, radius_m=41.0)
    w = np.full(len(heading), 6.0)
    other = Track.from_arrays("stadium", xy, heading, kappa, w, w, length_m=length, source="test:stadium")
    for changed in (key(track=other), key(plant="dynamic"), key(perturb="D1"), key(perturb="D2"), key(batch=2),
                    key(dt_s=0.05)):
        assert changed != base


@pytest.mark.slow  # compiles once (~30-60 s)
def test_compiled_step_loads_from_disk_and_reads_the_limits_at_call_time(stadium_track, tmp_path, monkeypatch):
    """A second env of the same key loads the compiled step and observation saved by the first (no
    trace), and the limits that are tensors (max steps, lap end) are read at each call, not baked in:
    the loaded step truncates at the second env's max_steps, as its eager twin does. The second env
    is built on a fresh copy of the track, as a new process has it (none of the lookup tables a
    projection makes), the first on one that a global projection has used: the saved functions'
    guards read those tables, and they must load whatever ran before."""
    import dataclasses

    from glc_torchrl.compiling import cxx_on_path
    from numerics import assert_close_across_paths

    if not cxx_on_path():
        pytest.skip("no C++ compiler for torch.compile")
    from glc_torchrl.tracks import project

    monkeypatch.setenv("GLC_COMPILE_CACHE", str(tmp_path))
    used = dataclasses.replace(stadium_track)
    project(used, used.xy_m[:2])
    first = _env(used, compile_observation=True)
    _drive(first, 3)
    assert first._fused._ahead_failed is None and first._fused.loaded == 0
    files = sorted(p.name for p in tmp_path.iterdir())
    assert len(files) == 2, files  # the step and the observation
    runs = []
    for compiled in (False, True):
        fresh = dataclasses.replace(stadium_track)
        assert not any(k.endswith("_cache") for k in vars(fresh))
        env = _env(fresh, compile_observation=compiled, max_steps=6, start_s_m=30.0)
        runs.append(_drive(env, 8))
        if compiled:
            assert env._fused.loaded == 1 and env._measure.loaded == 1
            assert env._fused.failed is None and env._fused._ahead_failed is None
    assert sorted(p.name for p in tmp_path.iterdir()) == files
    eager, loaded = runs
    assert loaded["next", "truncated"].reshape(-1).tolist() == [False] * 5 + [True] + [False] * 2
    assert torch.equal(loaded["next", "truncated"], eager["next", "truncated"])
    for k in ("lateral_error_m", "progress_s_m", "plant_state"):
        assert_close_across_paths(loaded["next", k], eager["next", k], steps=8, msg=k)
