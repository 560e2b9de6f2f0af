"""Graph-based Lateral Controller, GLCLoss and the online learner (glc_torchrl/controllers/glc.py)."""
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
from glc_torchrl.models.graphs import glc_inputs_from_td
from glc_torchrl.models.gvm import GraphVehicleModel
from glc_torchrl.objectives import GLCLoss
from glc_torchrl.reference import build_reference
from glc_torchrl.vehicles import get_vehicle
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
    policy = make_glc_policy(glc, 0.1)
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
    # unblocked: the same loss reaches the GVM too
    GLCLoss(glc, gvm, 0.1, error=error, block_gvm_grads=False)(ro)["loss_glc"].backward()
    assert gvm.mlp[-1].weight.grad.abs().sum() > 0


def test_learner_update_on_collector_batch(stadium_track):
    ro = _stream(stadium_track, 5, batch=2)  # [B=2, T=5] with "next"
    gvm, glc = _nets()
    learner = OnlineGLCLearner(gvm, glc, 0.1, gvm_epsilon=0.0)
    before = [p.detach().clone() for p in glc.parameters()]
    info = learner.update(ro)
    for k in ("loss_gvm", "loss_glc", "gvm_position_rmse_m", "gvm_update_ms", "glc_update_ms"):
        assert math.isfinite(info[k]), k
    assert info["gvm_updated"] and info["gvm_update_ms"] > 0 and info["glc_update_ms"] > 0
    assert any(not torch.equal(a, b) for a, b in zip(before, glc.parameters()))
    # the gate: a huge epsilon freezes the GVM
    gated = OnlineGLCLearner(*_nets(), 0.1, gvm_epsilon=1e3)
    w0 = gated.gvm.mlp[-1].weight.detach().clone()
    assert not gated.update(ro)["gvm_updated"] and torch.equal(w0, gated.gvm.mlp[-1].weight)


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
    assert x["loss_glc"] == y["loss_glc"] and x["loss_gvm"] == y["loss_gvm"]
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
    learner = OnlineGLCLearner(gvm, glc, 0.1, lr_glc=1e-4, glc_error="lateral")
    learner.opt_glc.param_groups[0]["lr"] = 1e-3
    learner.pretrain(stream, gvm_steps=50, glc_steps=200)
    learner.opt_glc.param_groups[0]["lr"] = 1e-4
    env = _env(stadium_track, start_s_m=20.0)
    policy = compose(make_glc_policy(glc, 0.1), make_pid())
    td = env.reset()
    errs, reason = [], 0
    for _ in range(700):
        td = env.step(policy(td))
        info = learner.update(td)
        assert math.isfinite(info["loss_glc"])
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
            "controller=glc", "track=kyalami", "run.max_steps=40", "run.progress=false", "logger=results_only",
            "controller.pretrain_steps=80", "controller.pretrain_gvm_steps=3", "controller.pretrain_glc_steps=5",
            *overrides])


def test_controller_glc_runs_in_the_collector_and_learns_online(tmp_path, tracks_dir):
    """`controller=glc`: pre-trained on a procedural circuit, then updated after every transition;
    results.json carries the GVM one-step error and the GLC/GVM timings."""
    from launch.run import run

    on = run(_glc_cfg([]), tmp_path / "on")
    off = run(_glc_cfg(["controller.online=false"]), tmp_path / "off")
    assert on["steps"] > 0 and on["gvm"]["updates"] == on["steps"] and off["gvm"]["updates"] == 0
    assert on["gvm"]["position_rmse_m"] > 0
    for key in ("glc_inference_ms_p50", "glc_update_ms_p50", "gvm_update_ms_p50"):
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
