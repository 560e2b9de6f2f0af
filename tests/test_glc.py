"""Graph-based Lateral Controller, GLCLoss and the online learner (models/glc.py, controllers/glc.py, learning/)."""
import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import step_mdp

from envs.builders import make_perturbed_params
from envs.plants import make_plant
from envs.track_env import LAP_COMPLETED, TrackEnv
from glc_torchrl.controllers import compose, make_pid
from glc_torchrl.controllers.glc import (
    GraphLateralController,
    OnlineGLCLearner,
    hardtanh2,
    make_glc_policy,
)
from glc_torchrl.models.glc import rate_limited
from glc_torchrl.models.graphs import desired_from_td, glc_inputs_from_td
from glc_torchrl.models.gvm import GraphVehicleModel
from glc_torchrl.objectives import GLCLoss
from glc_torchrl.reference import build_reference
from glc_torchrl.vehicles import get_vehicle
from numerics import assert_close_across_paths
from test_gvm import StanleySine




def _env(track, plant="kinematic", batch=1, perturb="none", **kw):
    params = make_perturbed_params(get_vehicle("tesla_model3"), perturb, batch)
    return TrackEnv(track, build_reference(track), make_plant(plant), params, seed=0, **kw)


def _stream(track, steps, batch=1, plant="kinematic"):
    env = _env(track, plant, batch, start_s_m=20.0)
    return env.rollout(steps, compose(StanleySine(), make_pid()), break_when_any_done=False)


def _nets(seed=0, **glc_kw):
    torch.manual_seed(seed)
    return GraphVehicleModel(), GraphLateralController(**glc_kw)


def test_hardtanh2_continuous_and_bounded():
    w = torch.linspace(-3, 3, 6001)
    d = hardtanh2(w)
    assert d.min() == -1.0 and d.max() == 1.0
    assert torch.allclose(d, torch.clamp(2 * w, -1, 1))
    assert (d[1:] - d[:-1]).abs().max() <= 2.01 * float(w[1] - w[0])  # no jump at |w| = 0.5
    assert hardtanh2(torch.tensor(0.25)) == 0.5 and hardtanh2(torch.tensor(0.6)) == 1.0


def test_glc_output_bounded_and_policy_dtype(stadium_track):
    ro = _stream(stadium_track, 10, batch=2)
    _, glc = _nets(out_init_scale=50.0)  # a large output layer saturates: still in [-1, 1]
    x, ea = glc_inputs_from_td(ro.reshape(-1), 0.1, dtype=torch.float32)
    d = glc(x, ea)
    assert d.shape == (20,) and d.dtype == torch.float32 and d.abs().max() <= 1.0
    policy = make_glc_policy(OnlineGLCLearner(GraphVehicleModel(), glc, 0.1))
    assert policy.out_keys == ["steer_cmd_rad"] and ("params", "wheelbase_m") in policy.in_keys
    td = policy(_env(stadium_track, batch=2).reset())
    assert td["steer_cmd_rad"].dtype == torch.float64 and td["steer_cmd_rad"].shape == (2,)
    assert not td["steer_cmd_rad"].requires_grad


@pytest.mark.parametrize("error", ["xy", "lateral"])
def test_glc_loss_grads_reach_glc_not_gvm(stadium_track, error):
    ro = _stream(stadium_track, 20)
    gvm, glc = _nets(out_init_scale=1.0)
    with torch.no_grad():  # a non-trivial GVM, so a gradient path into its weights exists
        gvm.mlp[-1].weight.normal_(0, 0.1)
    out = GLCLoss(glc, gvm, 0.1, error=error)(ro)
    out["loss_glc"].backward()
    assert all(p.grad is None for p in gvm.parameters())
    g2o = sum(p.grad.abs().sum() for p in glc.g2o.parameters() if p.grad is not None)
    assert g2o > 0 and glc.mlp[0].weight.grad.abs().sum() > 0 and glc.mlp[-1].weight.grad.abs().sum() > 0
    # the learner's GLC step leaves its GVM where the GVM step put it
    learner = OnlineGLCLearner(gvm, glc, 0.1, train_gvm=False, glc_error=error)
    w_gvm = learner.weights["gvm"].clone()
    assert bool(learner.update(ro)["glc_updated"][0]) and torch.equal(learner.weights["gvm"], w_gvm)


def test_learner_update_on_collector_batch(stadium_track):
    ro = _stream(stadium_track, 5, batch=2)  # [B=2, T=5] with "next": all rows to the one learner
    gvm, glc = _nets()
    learner = OnlineGLCLearner(gvm, glc, 0.1, gvm_epsilon=0.0)
    before = learner.weights["glc"].clone()
    info = learner.update(ro)
    for k in ("loss_gvm", "loss_glc", "gvm_position_rmse_m"):
        assert info[k].shape == (1,) and math.isfinite(float(info[k][0])), k
    assert int(info["num_valid_gvm"][0]) == 10
    assert bool(info["gvm_updated"][0]) and info["update_ms"] > 0
    assert not torch.equal(before, learner.weights["glc"])
    assert all(torch.equal(a, b) for a, b in zip(glc.parameters(), _nets()[1].parameters()))  # the template: untouched
    # the gate: a huge epsilon freezes the GVM
    gated = OnlineGLCLearner(*_nets(), 0.1, gvm_epsilon=1e3)
    w0 = gated.weights["gvm"].clone()
    assert not bool(gated.update(ro)["gvm_updated"][0]) and torch.equal(w0, gated.weights["gvm"])
    assert int(gated.optimizers["gvm"].steps[0]) == 0 and int(gated.optimizers["glc"].steps[0]) == 1


def test_checkpoint_round_trip_and_mismatch(stadium_track, tmp_path):
    ro = _stream(stadium_track, 5)
    learner = OnlineGLCLearner(*_nets(), 0.1)
    learner.update(ro)
    path = tmp_path / "ckpt.pt"
    torch.save(learner.state_dict(), path)
    other = OnlineGLCLearner(*_nets(seed=1), 0.1)
    other.load_state_dict(torch.load(path))
    for a, b in zip(learner.glc.state_dict().values(), other.glc.state_dict().values()):
        assert torch.equal(a, b)
    for a, b in zip(learner.gvm.state_dict().values(), other.gvm.state_dict().values()):
        assert torch.equal(a, b)
    x = learner.update(ro)
    y = other.update(ro)
    assert torch.equal(x["loss_glc"], y["loss_glc"]) and torch.equal(x["loss_gvm"], y["loss_gvm"])
    torch.manual_seed(0)
    wrong = OnlineGLCLearner(GraphVehicleModel(out_dim=8, bias=True), GraphLateralController(), 0.1)
    with pytest.raises(ValueError, match=r"gvm\.bias.*gvm\.out_dim|gvm\.out_dim"):
        wrong.load_state_dict(torch.load(path))


@pytest.mark.slow
def test_online_glc_keeps_the_car_on_a_stadium_lap(stadium_track):
    """Pre-train (GVM + GLC on a Stanley+dither lap, Sec. IV), then drive a lap with the GLC in the
    loop and one online update per step. ``error="lateral"`` (see objectives.py for why the
    paper's x-y error fails here)."""
    stream = _stream(stadium_track, 600)
    gvm, glc = _nets()
    learner = OnlineGLCLearner(gvm, glc, 0.1, lr_glc=1e-3, glc_error="lateral")
    for _ in range(50):
        learner.train_step("gvm", stream)
    for _ in range(200):
        learner.train_step("glc", stream)
    learner.reset_optimizer("glc", 1e-4)
    env = _env(stadium_track, start_s_m=20.0)
    policy = compose(make_glc_policy(learner), make_pid())
    td = env.reset()
    errs, reason = [], 0
    for _ in range(700):
        td = env.step(policy(td))
        info = learner.update(td)
        assert math.isfinite(float(info["loss_glc"][0]))
        errs.append(float(td["next", "lateral_error_m"][0]))
        if bool(td["next", "done"].any()):
            reason = int(td["next", "terminated_reason"][0])
            break
        td = step_mdp(td)
    e = np.array(errs)
    rmse = float(np.sqrt((e ** 2).mean()))
    print(f"\nGLC online lap (kinematic stadium): {len(e)} steps, reason {reason}, lateral RMSE {rmse:.4f} m, "
          f"max {np.abs(e).max():.4f} m")
    assert reason == LAP_COMPLETED
    assert rmse < 0.2


def _glc_cfg(overrides):
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    import glc_torchrl.config  # noqa: F401

    conf = Path(__file__).resolve().parents[1] / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base=None):
        return compose(config_name="config", overrides=[
            "controller=glc", "controller.compile=false", "track=kyalami", "run.max_steps=40", "run.progress=false", "logger=results_only",
            "controller.pretrain_steps=80", "controller.pretrain_gvm_steps=3", "controller.pretrain_glc_steps=5",
            "controller.pretrain_dither_steps=60", "controller.pretrain_finetune_dither_steps=30",
            "controller.pretrain_finetune_gvm_steps=3", "controller.pretrain_closed_loop_steps=10", *overrides])


def test_controller_glc_runs_in_the_collector_and_learns_online(tmp_path, tracks_dir):
    """`controller=glc`: pre-trained on a procedural circuit, then updated after every transition;
    results.json carries the GVM one-step error and the GLC/GVM timings."""
    from launch.run import run

    on = run(_glc_cfg([]), tmp_path / "on")
    off = run(_glc_cfg(["controller.online=false"]), tmp_path / "off")
    assert on["steps"] > 0 and on["gvm"]["updates"] == on["steps"] and off["gvm"]["updates"] == 0
    assert on["gvm"]["position_rmse_m"] > 0
    for key in ("glc_inference_ms_p50", "online_update_ms_p50"):
        assert on["timing"][key] is not None
    # The same pre-trained start; only online learning differs, and it changes the driving.
    trace_on = (tmp_path / "on" / "results.json").read_text()
    assert on["metrics"]["overall"]["rmse_m"] != off["metrics"]["overall"]["rmse_m"], trace_on[:200]


def test_glc_checkpoint_is_written_then_loaded(tmp_path, tracks_dir):
    from launch.run import run

    ckpt = tmp_path / "ckpt" / "glc.pt"
    a = run(_glc_cfg([f"controller.checkpoint={ckpt}", "controller.online=false"]), tmp_path / "a")
    assert ckpt.is_file()
    b = run(_glc_cfg([f"controller.checkpoint={ckpt}", "controller.online=false",
                      "controller.pretrain_glc_steps=0"]), tmp_path / "b")
    assert a["metrics"]["overall"] == b["metrics"]["overall"]  # loaded, not re-trained
    with pytest.raises(ValueError, match="architecture mismatch"):
        run(_glc_cfg([f"controller.checkpoint={ckpt}", "controller.out_dim=8"]), tmp_path / "c")


# ---------------------------------------------------------------------------------- variants
def test_variants_resolve_and_unknowns_are_errors():
    from glc_torchrl.controllers.glc import GLC_VARIANTS, resolve_variant

    assert set(GLC_VARIANTS) >= {"paper", "improved"}
    paper = resolve_variant("paper")
    assert paper["error"] == "xy" and paper["desired"] == "algorithm1" and paper["horizon_steps"] == 1
    assert paper["rate_weight"] == 0.0 and paper["gvm_bias"] is False
    assert resolve_variant("paper", error="lateral", rate_weight=None)["error"] == "lateral"
    assert resolve_variant("paper", rate_weight=None)["rate_weight"] == 0.0  # None keeps the preset
    with pytest.raises(ValueError, match="unknown variant 'fancy'"):
        resolve_variant("fancy")
    with pytest.raises(ValueError, match="'gain' is not a variant setting"):
        resolve_variant("paper", gain=1.0)
    with pytest.raises(ValueError, match="desired"):
        OnlineGLCLearner(GraphVehicleModel(), GraphLateralController(), 0.1, desired="far")


def test_interpolate_window_is_exact_on_waypoints_and_linear_between():
    from glc_torchrl.reference import REF_HEADING, REF_S, interpolate_window

    s = torch.arange(5, dtype=torch.float64)
    win = torch.zeros(2, 5, 6, dtype=torch.float64)
    win[..., REF_S] = s + 10.0
    win[..., 0] = 2.0 * s
    win[0, :, REF_HEADING] = torch.tensor([3.0, 3.1, -3.1, -3.0, -2.9])  # crosses the +-pi seam
    out = interpolate_window(win, torch.tensor([12.0, 12.25], dtype=torch.float64))
    assert out[0, 0] == 4.0 and out[1, 0] == pytest.approx(4.5)
    mid = interpolate_window(win[:1], torch.tensor([11.5], dtype=torch.float64))[0, REF_HEADING]
    assert abs(abs(float(mid)) - math.pi) < 0.05  # near +-pi, not the average 0
    before = interpolate_window(win, torch.tensor([0.0, 99.0], dtype=torch.float64))
    assert before[0, REF_S] == 10.0 and before[1, REF_S] == 14.0  # clamped to the window


def test_lookahead_desired_is_v_ts_ahead_and_smooth(stadium_track):
    from glc_torchrl.models.graphs import desired_from_td

    ro = _stream(stadium_track, 30).reshape(-1)
    alg1 = desired_from_td(ro, "algorithm1")
    look = desired_from_td(ro, "lookahead", 0.1, 1.0)
    ahead = look[:, 5] - ro["progress_s_m"]
    assert torch.allclose(ahead, 0.1 * ro["speed_m_s"], atol=1e-6)
    # Algorithm 1's point is a saw-tooth in (s_d - s); the lookahead one is not
    assert (alg1[:, 5] - ro["progress_s_m"]).diff().abs().max() > 0.3
    assert ahead.diff().abs().max() < 0.05


def test_rate_term_and_horizon_change_the_glc_loss(stadium_track):
    ro = _stream(stadium_track, 20)
    gvm, glc = _nets()
    base = GLCLoss(glc, gvm, 0.1, error="lateral")(ro)["loss_glc"]
    rate = GLCLoss(glc, gvm, 0.1, error="lateral", rate_weight=1.0)(ro)["loss_glc"]
    assert float(rate.detach()) > float(base.detach())
    multi = GLCLoss(glc, gvm, 0.1, error="lateral", desired="lookahead", lookahead_steps=3, horizon_steps=3)(ro)
    multi["loss_glc"].backward()
    assert all(p.grad is None for p in gvm.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in glc.parameters())
    with pytest.raises(ValueError, match="horizon_steps"):
        GLCLoss(glc, gvm, 0.1, horizon_steps=0)
    with pytest.raises(ValueError, match="rate_weight"):
        GLCLoss(glc, gvm, 0.1, rate_weight=float("nan"))


def test_rate_limited_moves_at_most_c_and_passes_the_gradient_straight_through():
    prev = torch.full((2001,), 0.1, dtype=torch.float64)
    delta = torch.linspace(-1, 1, 2001, dtype=torch.float64, requires_grad=True)
    out = rate_limited(delta, prev, 0.03)
    assert (out - prev).abs().max() <= 0.03 + 1e-15
    near = (delta.detach() - prev).abs() < 0.03
    assert torch.allclose(out.detach()[near], delta.detach()[near], rtol=0, atol=1e-15)  # within: the command
    assert torch.all(out[1:] >= out[:-1] - 1e-15)  # monotone, to rounding
    (out * torch.arange(2001.0, dtype=torch.float64)).sum().backward()
    assert torch.equal(delta.grad, torch.arange(2001.0, dtype=torch.float64))  # identity, saturated or not


def test_rate_limited_glc_command_moves_at_most_the_limit_per_step(stadium_track):
    ro = _stream(stadium_track, 20, batch=2).reshape(-1)
    ro["prev_steer_cmd_rad"] = torch.linspace(-0.5, 0.5, ro.shape[0], dtype=torch.float64)
    gvm, glc = _nets(out_init_scale=50.0)  # a saturating net: its raw commands jump far
    free, _ = glc.command(ro, 0.1, "lookahead", 3.0)
    limited, _ = glc.command(ro, 0.1, "lookahead", 3.0, steer_rate_limit_rad_s=0.2)
    step = (limited.double() - ro["prev_steer_cmd_rad"]).abs()
    assert (free.double() - ro["prev_steer_cmd_rad"]).abs().max() > 0.1
    assert step.max() <= 0.2 * 0.1 + 1e-6  # float32 command: rounding only
    gvm, glc = _nets()  # unsaturated, from the recorded commands
    ro = _stream(stadium_track, 20, batch=2).reshape(-1)
    loss = GLCLoss(glc, gvm, 0.1, error="lateral", desired="lookahead", lookahead_steps=3, horizon_steps=3,
                   steer_rate_limit_rad_s=0.2)(ro)["loss_glc"]
    loss.backward()  # the GVM rollout sees the limited command; the gradient reaches the GLC
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in glc.parameters())
    with pytest.raises(ValueError, match="steer_rate_limit_rad_s"):
        GLCLoss(glc, gvm, 0.1, steer_rate_limit_rad_s=-1.0)


def test_low_pass_glc_command_moves_a_fixed_fraction_toward_the_network_and_keeps_its_gradient(stadium_track):
    """``steer_filter_s`` tau: the command is prev + a (u - prev), a = t_s / (tau + t_s), u the
    command without the filter; its gradient is a times u's (linear: it neither vanishes nor is
    replaced), and the closed-loop rollout filters each of its commands from the one before."""
    ro = _stream(stadium_track, 20, batch=2).reshape(-1)
    ro["prev_steer_cmd_rad"] = torch.linspace(-0.5, 0.5, ro.shape[0], dtype=torch.float64)
    gvm, glc = _nets(out_init_scale=50.0)  # a saturating net: its raw commands jump far
    prev = ro["prev_steer_cmd_rad"].float()
    free, _ = glc.command(ro, 0.1, "lookahead", 3.0)
    filtered, _ = glc.command(ro, 0.1, "lookahead", 3.0, steer_filter_s=0.3)
    torch.testing.assert_close(filtered, prev + 0.25 * (free - prev))  # a = 0.1 / (0.3 + 0.1)
    assert (filtered - prev).abs().max() <= 0.25 * (free - prev).abs().max() + 1e-6
    gvm, glc = _nets()  # unsaturated: d delta / d w = 2 a inside the clamp
    ro = _stream(stadium_track, 20, batch=2).reshape(-1)
    w = glc.raw(*glc_inputs_from_td(ro, 0.1, spec=glc.spec, dtype=torch.float32,
                                      desired=desired_from_td(ro, "lookahead", 0.1, 3.0)))
    assert (2 * w).abs().max() < 1.0
    for p_ in glc.parameters():
        p_.grad = None
    glc.command(ro, 0.1, "lookahead", 3.0, steer_filter_s=0.3)[0].sum().backward()
    g_filtered = [p_.grad.clone() for p_ in glc.parameters()]
    for p_ in glc.parameters():
        p_.grad = None
    glc.command(ro, 0.1, "lookahead", 3.0)[0].sum().backward()
    for a, b in zip(g_filtered, (p_.grad for p_ in glc.parameters())):
        torch.testing.assert_close(a, 0.25 * b)
    kw = dict(error="lateral", desired="lookahead", lookahead_steps=3, horizon_steps=3)
    for horizon_loss in ("end", "closed_loop"):
        glc.zero_grad()
        loss = GLCLoss(glc, gvm, 0.1, steer_filter_s=0.3, horizon_loss=horizon_loss, **kw)(ro)["loss_glc"]
        loss.backward()  # the rollout sees the filtered command; the gradient reaches the network
        assert any(p_.grad is not None and p_.grad.abs().sum() > 0 for p_ in glc.parameters())
        unfiltered = GLCLoss(glc, gvm, 0.1, horizon_loss=horizon_loss, **kw)(ro)["loss_glc"]
        assert float(loss.detach()) != float(unfiltered.detach())
    with pytest.raises(ValueError, match="steer_filter_s"):
        GLCLoss(glc, gvm, 0.1, steer_filter_s=-0.1)


def test_curvature_feedforward_adds_the_kinematic_steer_of_the_curvature_ahead(stadium_track):
    """``feedforward_steps`` n: the command is 2 w + atan(l kappa(s + n v t_s)); with the network's
    output zeroed, the command is the kinematic steer of the track's curvature n steps ahead (the
    stadium's straight, its arc of radius 40 m, and the step between them, left out by 3 m)."""
    env = _env(stadium_track, "kinematic", 1, start_s_m=120.0)
    ro = env.rollout(60, compose(StanleySine(), make_pid()), break_when_any_done=False).reshape(-1)
    gvm, glc = _nets(out_init_scale=0.0)  # w = 0 everywhere
    n = 6.0
    off, _ = glc.command(ro, 0.1, "lookahead", 3.0)
    ff, _ = glc.command(ro, 0.1, "lookahead", 3.0, feedforward_steps=n)
    at_car, _ = glc.command(ro, 0.1, "lookahead", 3.0, feedforward_steps=0.0)
    assert torch.equal(off, torch.zeros_like(off))
    kappa_car = stadium_track.sample(ro["progress_s_m"])["curvature_1_m"]
    near = ((ro["progress_s_m"] - 150.0).abs() > 3.0)
    torch.testing.assert_close(at_car.double()[near], torch.atan(ro["params", "wheelbase_m"] * kappa_car)[near],
                               rtol=0, atol=1e-5)
    s_q = ro["progress_s_m"] + n * 0.1 * ro["speed_m_s"]
    kappa = stadium_track.sample(s_q)["curvature_1_m"]
    expect = torch.atan(ro["params", "wheelbase_m"] * kappa)
    away = (s_q - 150.0).abs() > 3.0
    assert away.sum() > 20 and (kappa[away] > 0).any() and (kappa[away] == 0).any()
    torch.testing.assert_close(ff.double()[away], expect[away], rtol=0, atol=1e-5)
    gvm, glc = _nets()
    kw = dict(error="lateral", desired="lookahead", lookahead_steps=3, horizon_steps=3)
    loss = GLCLoss(glc, gvm, 0.1, feedforward_steps=n, **kw)(ro)["loss_glc"]
    loss.backward()  # the rollout sees the whole command; the gradient reaches the network
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in glc.parameters())
    assert float(loss.detach()) != float(GLCLoss(glc, gvm, 0.1, **kw)(ro)["loss_glc"].detach())
    with pytest.raises(ValueError, match="feedforward_steps"):
        GLCLoss(glc, gvm, 0.1, feedforward_steps=-1.0)


def test_every_step_horizon_loss_averages_the_previewed_path(stadium_track):
    ro = _stream(stadium_track, 20)
    gvm, glc = _nets()
    kw = dict(error="lateral", desired="lookahead", lookahead_steps=6.0)
    one_end = GLCLoss(glc, gvm, 0.1, horizon_steps=1, **kw)(ro)["loss_glc"]
    one_every = GLCLoss(glc, gvm, 0.1, horizon_steps=1, horizon_loss="every_step", **kw)(ro)["loss_glc"]
    assert float(one_every) == float(one_end)  # H = 1: the same computation
    end = GLCLoss(glc, gvm, 0.1, horizon_steps=6, **kw)(ro)
    every = GLCLoss(glc, gvm, 0.1, horizon_steps=6, horizon_loss="every_step", **kw)(ro)
    # the path's errors to nearer points are smaller than the end's: the mean is below the end's loss
    assert 0.0 < float(every["loss_glc"]) < float(end["loss_glc"])
    assert_close_across_paths(every["position_error_m"], end["position_error_m"], steps=6, msg="end point")
    every["loss_glc"].backward()
    assert all(p.grad is None for p in gvm.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in glc.parameters())
    with pytest.raises(ValueError, match="needs desired='lookahead'"):
        GLCLoss(glc, gvm, 0.1, horizon_steps=3, horizon_loss="every_step")
    with pytest.raises(ValueError, match="horizon_loss"):
        GLCLoss(glc, gvm, 0.1, horizon_loss="middle")


def test_gvm_rollout_of_one_step_is_the_one_step_prediction(stadium_track):
    from glc_torchrl.models.graphs import gvm_inputs_from_td
    from glc_torchrl.objectives import state_from_td

    td = _stream(stadium_track, 5).reshape(-1)
    gvm, _ = _nets()
    X = state_from_td(td)
    x, ea = gvm_inputs_from_td(td, td["steer_cmd_rad"], td["throttle"], 0.1, dtype=torch.float32)
    one, _ = gvm(x, ea, X, td["steer_cmd_rad"], td["throttle"], td["brake"], td["params"], 0.1)
    two, _ = gvm(x, ea, X, td["steer_cmd_rad"], td["throttle"], td["brake"], td["params"], 0.1, steps=2)
    again, _ = gvm(x, ea, one, td["steer_cmd_rad"], td["throttle"], td["brake"], td["params"], 0.1)
    # an untrained GVM is the prior: rollout = iterate (two float64 prior steps, another code path)
    assert_close_across_paths(two, again, steps=2, msg="2-step rollout")


# ---------------------------------------------------------------------------------- checkpoints
def test_auto_checkpoint_is_per_setting_and_made_on_first_use(tmp_path, tracks_dir, monkeypatch):
    from envs.builders import glc_checkpoint_path
    from glc_torchrl.vehicles import make_params
    from launch.run import run

    monkeypatch.setenv("GLC_CACHE_DIR", str(tmp_path / "cache"))
    cfg = _glc_cfg(["controller.online=false"])
    nominal = make_params(get_vehicle("tesla_model3"), 1, dtype=torch.float64)
    p = glc_checkpoint_path(cfg.controller, nominal, "dynamic", 0.1, "tesla_model3")
    assert p.parent == tmp_path / "cache" / "checkpoints" and "improved_tesla_model3_dynamic" in p.name
    for change in (["controller.variant=paper"], ["controller.rate_weight=0.5"], ["controller.pretrain_steps=81"],
                   ["controller.steer_rate_limit_rad_s=0.2"], ["controller.feedforward=curvature"],
                   ["controller.steer_filter_s=0.2"]):
        assert glc_checkpoint_path(_glc_cfg(change).controller, nominal, "dynamic", 0.1, "tesla_model3") != p
    assert glc_checkpoint_path(_glc_cfg(["controller.lr_glc=1e-3"]).controller, nominal, "dynamic", 0.1,
                               "tesla_model3") == p  # online-only settings share the checkpoint
    # a setting added later, at its off value, keeps the files made before it existed
    assert glc_checkpoint_path(_glc_cfg(["controller.steer_rate_limit_rad_s=0"]).controller, nominal, "dynamic",
                               0.1, "tesla_model3") == p
    assert glc_checkpoint_path(_glc_cfg(["controller.feedforward=none", "controller.feedforward_steps=0"]).controller,
                               nominal, "dynamic", 0.1, "tesla_model3") == p
    assert glc_checkpoint_path(_glc_cfg(["controller.steer_filter_s=0"]).controller, nominal, "dynamic", 0.1,
                               "tesla_model3") == p
    assert glc_checkpoint_path(_glc_cfg(["controller.pretrain_plant_steps=0"]).controller, nominal, "dynamic", 0.1,
                               "tesla_model3") == p
    # the deployment loop on the plant (stage 4) learns at the online rates: then they are part of the key
    drive = glc_checkpoint_path(_glc_cfg(["controller.pretrain_plant_steps=50"]).controller, nominal, "dynamic",
                                0.1, "tesla_model3")
    assert drive != p and drive != glc_checkpoint_path(
        _glc_cfg(["controller.pretrain_plant_steps=50", "controller.lr_glc=1e-3"]).controller, nominal, "dynamic",
        0.1, "tesla_model3")
    with pytest.raises(ValueError, match="unknown feedforward 'preview'"):
        run(_glc_cfg(["controller.feedforward=preview"]), tmp_path / "ff")
    prius = make_params(get_vehicle("toyota_prius"), 1, dtype=torch.float64)
    assert glc_checkpoint_path(cfg.controller, prius, "dynamic", 0.1, "toyota_prius") != p
    assert glc_checkpoint_path(_glc_cfg(["controller.checkpoint=none"]).controller, nominal, "dynamic", 0.1) is None

    a = run(cfg, tmp_path / "a")
    files = list((tmp_path / "cache" / "checkpoints").glob("*.pt"))
    assert len(files) == 1 and a["glc"]["source"] == "pretrained" and a["glc"]["checkpoint"] == str(files[0])
    b = run(cfg, tmp_path / "b")
    assert b["glc"]["source"] == "loaded" and a["metrics"]["overall"] == b["metrics"]["overall"]
    files[0].write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot read checkpoint"):
        run(cfg, tmp_path / "c")


def test_rows_over_seeds_pretrain_the_missing_seeds_in_one_batch(tmp_path, tracks_dir, monkeypatch):
    """``run.rows.seed=[0, 1]``: the two seeds pre-train in one batched learner and write the two
    files that ``controller.seed=0`` / ``=1`` use; each row learns from its seed's networks; a
    single run of seed 1 then loads the file the batch wrote; a second batched run loads both."""
    import envs.pretraining as pre
    from envs.builders import glc_checkpoint_path, make_glc_learner
    from envs.plants import make_plant
    from glc_torchrl.vehicles import make_params
    from launch.run import run

    monkeypatch.setenv("GLC_CACHE_DIR", str(tmp_path / "cache"))
    calls = []
    real = pre.pretrain_learner
    monkeypatch.setattr(pre, "pretrain_learner", lambda learner, *a, **k: calls.append((learner.E, k.get("seeds")))
                        or real(learner, *a, **k))
    cfg = _glc_cfg(["controller.online=false", "run.rows.perturb=[none,D1]", "run.rows.seed=[1,0]"])
    res = run(cfg, tmp_path / "a")
    assert calls == [(2, [1, 0])]  # one batched pre-training of both seeds
    rows = sorted((tmp_path / "a" / "rows").iterdir())
    assert [r.name for r in rows] == ["0_kyalami_none_tesla_model3_s1", "1_kyalami_none_tesla_model3_s0",
                                      "2_kyalami_D1_tesla_model3_s1", "3_kyalami_D1_tesla_model3_s0"]
    cells = [__import__("json").loads((r / "results.json").read_text()) for r in rows]
    assert [c["controller_seed"] for c in cells] == [1, 0, 1, 0]
    assert [c["config"]["controller"]["seed"] for c in cells] == [1, 0, 1, 0]
    nominal = make_params(get_vehicle("tesla_model3"), 1, dtype=torch.float64)
    files = {sd: glc_checkpoint_path(_glc_cfg([f"controller.seed={sd}"]).controller, nominal, "dynamic", 0.1,
                                     "tesla_model3") for sd in (0, 1)}
    assert all(f.is_file() for f in files.values()) and files[0] != files[1]
    assert cells[0]["glc"]["checkpoints"] == [str(files[1]), str(files[0]), str(files[1]), str(files[0])]
    # the single run of seed 1 loads the batch's file: the same networks
    single, _, info = make_glc_learner(_glc_cfg(["controller.seed=1"]).controller, make_plant("dynamic"), nominal, 0.1,
                                       vehicle_name="tesla_model3")
    assert info["source"] == "loaded" and len(calls) == 1
    state = torch.load(files[1], weights_only=False)
    assert torch.equal(single.weights["glc"][0], state["weights"]["glc"][0])
    assert state["pretrain"]["seed"] == 1 and state["pretrain"]["batched_seeds"] == [1, 0]
    assert not torch.equal(state["weights"]["glc"][0], torch.load(files[0], weights_only=False)["weights"]["glc"][0])
    again = run(cfg, tmp_path / "b")
    assert len(calls) == 1 and again["rows"][0]["seed"] == 1  # both loaded
    b0 = __import__("json").loads((tmp_path / "b" / "rows" / rows[0].name / "results.json").read_text())
    assert b0["glc"]["source"] == "loaded" and b0["metrics"]["overall"] == cells[0]["metrics"]["overall"]


def test_rows_over_seeds_are_refused_for_deterministic_controllers():
    from envs.run_checks import check_run_config
    from glc_torchrl.validation import ConfigValueError

    from pathlib import Path

    from hydra import compose, initialize_config_dir

    conf = Path(__file__).resolve().parents[1] / "conf"
    for ctrl, seeds in (("mpc", "[0,1]"), ("glc", "[0,0]"), ("glc", "[-1]")):
        with initialize_config_dir(config_dir=str(conf), version_base=None):
            cfg = compose(config_name="config", overrides=[f"controller={ctrl}", f"run.rows.seed={seeds}"])
        with pytest.raises(ConfigValueError, match="run.rows.seed"):
            check_run_config(cfg)


@pytest.mark.slow  # 30 s: two CLI processes with pre-training
def test_pretrain_cli_writes_the_checkpoint_run_loads(tmp_path, tracks_dir):
    import subprocess
    import sys

    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    env = {**__import__("os").environ, "GLC_CACHE_DIR": str(tmp_path / "cache")}
    fast = ["controller.compile=false", "controller.pretrain_steps=80", "controller.pretrain_gvm_steps=3", "controller.pretrain_glc_steps=5",
            "controller.pretrain_dither_steps=60", "controller.pretrain_finetune_dither_steps=30",
            "controller.pretrain_finetune_gvm_steps=3", "controller.pretrain_closed_loop_steps=10"]
    out = subprocess.run([sys.executable, str(root / "launch" / "pretrain.py"), "vehicle=toyota_prius", *fast,
                          f"hydra.run.dir={tmp_path / 'pre'}"],
                         capture_output=True, text=True, env=env, cwd=root, timeout=240)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "pretrained" in out.stdout and "toyota_prius" in out.stdout
    ckpts = list((tmp_path / "cache" / "checkpoints").glob("glc_improved_toyota_prius_dynamic_*.pt"))
    assert len(ckpts) == 1
    assert (tmp_path / "pre" / "pretrain.json").is_file()
    # a run never shares its folder: each call its own
    again = subprocess.run([sys.executable, str(root / "launch" / "pretrain.py"), "vehicle=toyota_prius", *fast,
                            f"hydra.run.dir={tmp_path / 'pre2'}"],
                           capture_output=True, text=True, env=env, cwd=root, timeout=240)
    assert again.returncode == 0 and "loaded" in again.stdout
    bad = subprocess.run([sys.executable, str(root / "launch" / "pretrain.py"), "controller.checkpoint=none", *fast,
                          f"hydra.run.dir={tmp_path / 'pre3'}"],
                         capture_output=True, text=True, env=env, cwd=root, timeout=240)
    assert bad.returncode != 0 and "checkpoint=none" in bad.stderr and "Traceback" not in bad.stderr


def test_checkpoint_path_follows_the_resolved_variant(monkeypatch, tracks_dir):
    """Editing a preset in GLC_VARIANTS changes the auto checkpoint (a stale file is never loaded)."""
    from envs.builders import glc_checkpoint_path
    from glc_torchrl.controllers import glc as glc_mod
    from glc_torchrl.vehicles import make_params

    nominal = make_params(get_vehicle("tesla_model3"), 1, dtype=torch.float64)
    cfg = _glc_cfg([]).controller
    before = glc_checkpoint_path(cfg, nominal, "dynamic", 0.1, "tesla_model3")
    monkeypatch.setitem(glc_mod.GLC_VARIANTS, "improved", {**glc_mod.GLC_VARIANTS["improved"], "rate_weight": 0.5})
    assert glc_checkpoint_path(cfg, nominal, "dynamic", 0.1, "tesla_model3") != before
    explicit = _glc_cfg(["controller.rate_weight=0.5"]).controller  # the same resolved settings
    assert glc_checkpoint_path(explicit, nominal, "dynamic", 0.1, "tesla_model3") == \
        glc_checkpoint_path(cfg, nominal, "dynamic", 0.1, "tesla_model3")


def test_read_rows_passes_a_frame_through_and_group_rows_splits_it(stadium_track):
    """``read_rows`` of a [B] frame hands on the frame's own tensors (no copy, no view), of a
    [B, T] batch the rows flattened row-major; ``group_rows`` gives group g the batch's row g; a
    missing entry or a batch that does not split is refused by name."""
    from glc_torchrl.objectives import group_rows, read_rows

    ro = _stream(stadium_track, 6, batch=2)  # [2, 6]
    frame = ro[:, 3]
    rows = read_rows(frame)
    assert rows["pose"] is frame.get("pose") and rows["next"]["speed_m_s"] is frame.get(("next", "speed_m_s"))
    assert rows["params"]["wheelbase_m"] is frame.get(("params", "wheelbase_m"))
    assert rows["mask"].shape == (2,) and bool(rows["mask"].all())
    flat = read_rows(ro)
    assert flat["pose"].shape == (12, 3) and flat["ref_window"].shape[0] == 12
    grouped = group_rows(flat, 2)
    for k in ("pose", "desired", "steer_cmd_rad"):
        assert torch.equal(grouped[k][1], ro[1].get(k))  # the same entries, regrouped
    assert torch.equal(grouped["next"]["pose"][0], ro[0].get(("next", "pose")))
    with pytest.raises(ValueError, match="12 rows does not split into 5 learners"):
        group_rows(flat, 5)
    with pytest.raises(KeyError, match="lacks \\['desired'\\]"):
        read_rows(frame.exclude("desired"))
    with pytest.raises(KeyError, match="no 'next' entries"):
        read_rows(frame.exclude("next"))


def test_observation_on_window_reproduces_the_envs_observation(stadium_track):
    """A predicted state's observation (``observation_on_window``: the CW and the wheels projected on
    the reference window) equals the env's own (a search of the whole track) at the states the env
    visited, on the straight and in the turn of the stadium, to the window's first-order rounding."""
    from glc_torchrl.models.graphs import observation_on_window
    from glc_torchrl.objectives import read_rows, state_from_td

    ro = _stream(stadium_track, 200, batch=2)  # from s = 20 m: the straight, then the first half circle
    rows = read_rows(ro.reshape(-1), transitions=False)
    assert (rows["ref_window"][:, 0, 4].abs() > 0.02).sum() > 100  # many states in the turn (kappa 1/40 m)
    obs = observation_on_window(rows, state_from_td(rows), rows["prev_steer_cmd_rad"])
    # m / rad: the window's second-order rounding is O(kappa^2 a^3) (here about 1e-3 m); the wheels
    # reach 2 cm where the stadium's curvature steps from 0 to 1/40 m (the arc of the waypoint's
    # curvature is the wrong shape across it) and for the rear wheels, behind the window's first waypoint
    for k, tol in (("progress_s_m", 5e-3), ("lateral_error_m", 2e-3), ("heading_error_rad", 2e-3),
                   ("wheels_sd_m", 3e-2)):
        torch.testing.assert_close(obs[k], rows[k], atol=tol, rtol=0.0, msg=k)


def test_closed_loop_horizon_loss_reevaluates_the_glc_along_the_rollout(stadium_track):
    """``horizon_loss="closed_loop"``: the GLC is evaluated again at each predicted state, so a later
    step's command depends on the GLC's own earlier ones (its gradient reaches the GLC through the
    rollout), the rates of all H commands count, and the GVM gets no gradient."""
    ro = _stream(stadium_track, 20)
    gvm, glc = _nets()
    kw = dict(error="lateral", desired="lookahead", lookahead_steps=5.0)
    one = GLCLoss(glc, gvm, 0.1, horizon_steps=1, horizon_loss="closed_loop", **kw)(ro)
    five = GLCLoss(glc, gvm, 0.1, horizon_steps=5, horizon_loss="closed_loop", **kw)(ro)
    held = GLCLoss(glc, gvm, 0.1, horizon_steps=5, horizon_loss="every_step", **kw)(ro)
    assert torch.isfinite(five["loss_glc"]) and float(five["loss_glc"]) != float(one["loss_glc"])
    assert float(five["loss_glc"]) != float(held["loss_glc"])  # the held command's rollout is another one
    five["loss_glc"].backward()
    assert all(p.grad is None for p in gvm.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in glc.parameters())
    rated = GLCLoss(glc, gvm, 0.1, horizon_steps=5, horizon_loss="closed_loop", rate_weight=1.0, **kw)(ro)
    assert float(rated["loss_glc"]) > float(five["loss_glc"])
    with pytest.raises(ValueError, match="needs desired='lookahead'"):
        GLCLoss(glc, gvm, 0.1, horizon_steps=3, horizon_loss="closed_loop")


def test_rate_reduce_max_takes_each_rows_sharpest_command(stadium_track):
    """``rate_reduce="max"``: the rate term takes each row's largest |rate| of the rollout's H commands,
    which is at least their mean term (smooth L1 grows with |rate|); with one command the two agree."""
    ro = _stream(stadium_track, 20)
    gvm, glc = _nets()
    kw = dict(error="lateral", desired="lookahead", lookahead_steps=5.0, horizon_loss="closed_loop")

    def loss(**extra):
        return float(GLCLoss(glc, gvm, 0.1, **kw, **extra)(ro)["loss_glc"])

    base = loss(horizon_steps=5)
    mean, peak = loss(horizon_steps=5, rate_weight=1.0), loss(horizon_steps=5, rate_weight=1.0, rate_reduce="max")
    assert peak > mean > base
    one_mean = loss(horizon_steps=1, rate_weight=1.0)
    one_peak = loss(horizon_steps=1, rate_weight=1.0, rate_reduce="max")
    assert one_peak == pytest.approx(one_mean, rel=1e-6)
    with pytest.raises(ValueError, match="rate_reduce"):
        GLCLoss(glc, gvm, 0.1, rate_reduce="median", **kw)


def test_preview_nodes_see_the_reference_ahead_and_change_the_command(stadium_track):
    """``preview_steps``: one ``preview`` node of G_c per n, the reference n steps of ``v t_s`` ahead:
    its features are (s_p - s, the path's heading change to it, atan(l kappa_p)) (the stadium: its
    straight, then its arc of radius 40 m); the network's signature names them (an empty list
    keeps the paper's G_c and its signature); the command and both rollouts' gradients reach the
    preview weights; zero or negative steps are refused."""
    from glc_torchrl.models.graphs import GLC_PREVIEW_EDGE, preview_features

    env = _env(stadium_track, "kinematic", 1, start_s_m=120.0)
    ro = env.rollout(60, compose(StanleySine(), make_pid()), break_when_any_done=False).reshape(-1)
    steps = (5.0, 10.0, 20.0)
    x, edge = preview_features(ro, 0.1, steps)
    assert x.shape == (ro.shape[0], 3, 3) and edge.shape == (ro.shape[0], 12, 1)
    torch.testing.assert_close(edge[0, :, 0], torch.tensor([0.5] * 4 + [1.0] * 4 + [2.0] * 4, dtype=edge.dtype))
    s = ro["progress_s_m"]
    for k, n in enumerate(steps):
        s_q = s + n * 0.1 * ro["speed_m_s"]
        torch.testing.assert_close(x[:, k, 0], s_q - s)
        kappa = stadium_track.sample(s_q)["curvature_1_m"]
        away = (s_q - 150.0).abs() > 3.0  # the straight-to-arc step, where the window interpolates across it
        torch.testing.assert_close(x[away, k, 2], torch.atan(ro["params", "wheelbase_m"] * kappa)[away],
                                   rtol=0, atol=1e-5)
        heading = lambda q: stadium_track.sample(q)["heading_rad"]  # noqa: E731
        turn = torch.atan2(torch.sin(heading(s_q) - heading(s)), torch.cos(heading(s_q) - heading(s)))
        torch.testing.assert_close(x[:, k, 1], turn, rtol=0, atol=2e-3)
    assert (x[:, 2, 2] > 0).any() and (x[:, 0, 2].abs() < 1e-9).any()  # some rows see the arc, some only straight
    gvm, glc = _nets(preview_steps=list(steps))
    assert glc.spec.num_nodes("preview") == 3 and glc.spec.num_edges(GLC_PREVIEW_EDGE) == 12
    assert glc.config["preview_steps"] == list(steps) and "preview_steps" not in _nets()[1].config
    delta, _ = glc.command(ro, 0.1, "lookahead", 3.0)
    preview_weights = [p for n_, p in glc.named_parameters() if "preview" in n_]
    assert preview_weights
    ro_far = ro.clone()
    ro_far["ref_window"][..., 4] += 0.02  # another curvature ahead: another command
    assert not torch.equal(glc.command(ro_far, 0.1, "lookahead", 3.0)[0], delta)
    kw = dict(error="lateral", desired="lookahead", lookahead_steps=3, horizon_steps=3)
    for horizon_loss in ("end", "closed_loop"):
        glc.zero_grad()
        GLCLoss(glc, gvm, 0.1, horizon_loss=horizon_loss, **kw)(ro)["loss_glc"].backward()
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in preview_weights)
    for bad in ([0.0], [-2.0], [float("nan")]):
        with pytest.raises(ValueError, match="preview_steps"):
            GraphLateralController(preview_steps=bad)
