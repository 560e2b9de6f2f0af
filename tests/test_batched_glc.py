"""E independent online GLC learners in one process (glc_torchrl/controllers/batched.py) and the
fused engine behind OnlineGLCLearner.update and G2O.forward."""
import copy
import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import step_mdp

from envs.builders import make_perturbed_params
from envs.plants import make_plant
from envs.track_env import TrackEnv
from glc_torchrl.controllers import compose, make_pid
from glc_torchrl.controllers.batched import (
    BatchedOnlineGLCLearner,
    BatchedOnlineLearningPolicy,
    make_batched_glc_policy,
)
from glc_torchrl.controllers.glc import (
    GLC_IN_KEYS,
    GLC_VARIANTS,
    GraphLateralController,
    OnlineGLCLearner,
    make_glc_policy,
)
from glc_torchrl.models.g2o import G2O
from glc_torchrl.models.graphs import GLC_SPEC, GVM_SPEC, make_glc_spec
from glc_torchrl.models.gvm import GraphVehicleModel
from glc_torchrl.reference import build_reference
from glc_torchrl.vehicles import get_vehicle
from test_gvm import StanleySine

#: the three conditions of the E = 3 batch: a steering offset of 0, +0.04 and -0.04 rad
OFFSETS = (0.0, 0.04, -0.04)
STEPS = 30
#: learner settings per variant (everything GLC_VARIANTS sets besides the network constructors)
LEARNER_KEYS = ("error", "desired", "lookahead_steps", "rate_weight", "horizon_steps")


def _env(track, rows, plant="kinematic", **kw):
    params = make_perturbed_params(get_vehicle("tesla_model3"), "none", len(rows))
    params.set_("steer_offset_rad", torch.tensor([OFFSETS[r] for r in rows], dtype=torch.float64))
    return TrackEnv(track, build_reference(track), make_plant(plant), params, seed=0, start_s_m=20.0, **kw)


def _learner_kw(variant):
    v = GLC_VARIANTS[variant]
    kw = {("glc_error" if k == "error" else k): v[k] for k in LEARNER_KEYS if k in v}
    return v, kw


def _nets(variant, seed=0):
    v = GLC_VARIANTS[variant]
    torch.manual_seed(seed)
    gkw = {"bias": v["gvm_bias"]}
    if "gvm_frame" in v:
        gkw["frame"] = v["gvm_frame"]
    return GraphVehicleModel(**gkw), GraphLateralController()


@pytest.fixture(scope="module")
def pretrained(stadium_track):
    """A briefly pre-trained learner per variant (non-zero Adam state, as in a run)."""
    env = _env(stadium_track, [0])
    stream = env.rollout(60, compose(StanleySine(), make_pid()), break_when_any_done=False)
    out = {}
    for variant in ("paper", "improved"):
        _, kw = _learner_kw(variant)
        learner = OnlineGLCLearner(*_nets(variant), 0.1, lr_glc=1e-3, **kw)
        learner.pretrain(stream, gvm_steps=3, glc_steps=4)
        for g in learner.opt_glc.param_groups:
            g["lr"] = 1e-4  # the online rate (larger than a run's, so the weights move visibly)
        out[variant] = learner
    return out, stream


def _flat(module):
    return torch.cat([p.detach().reshape(-1) for p in module.parameters()])


def _adam(opt, module):
    st = [opt.state.get(p) for p in module.parameters()]
    return (torch.cat([s["exp_avg"].reshape(-1) for s in st]), torch.cat([s["exp_avg_sq"].reshape(-1) for s in st]),
            {float(s["step"]) for s in st})


# ------------------------------------------------------------------------------------------------
# the fused G2O and the engine against the per-edge-type reference and the LossModules


@pytest.mark.parametrize("spec", [GVM_SPEC, GLC_SPEC, make_glc_spec("same")], ids=["G_m", "G_c", "G_c_same"])
def test_fused_g2o_equals_per_edge_type_reference(spec):
    torch.manual_seed(0)
    m = G2O(spec, 8, 2, 2, 6).double()
    with torch.no_grad():
        for p in m.parameters():
            p.normal_()
    g = torch.Generator().manual_seed(1)
    x = {t: torch.randn(3, 2, n, f, generator=g, dtype=torch.float64, requires_grad=True)
         for t, (n, f) in spec.node_types.items()}
    e = {et: torch.randn(3, 2, spec.num_edges(et), spec.edge_dim(et), generator=g, dtype=torch.float64)
         for et in spec.edge_types if spec.edge_dim(et) > 0}
    a, b = m(x, e), m.forward_reference(x, e)
    la = sum((v * (i + 1)).sum() for i, v in enumerate(a.values()))
    lb = sum((v * (i + 1)).sum() for i, v in enumerate(b.values()))
    ga = torch.autograd.grad(la, [*x.values(), *m.parameters()])
    gb = torch.autograd.grad(lb, [*x.values(), *m.parameters()])
    for t in a:
        torch.testing.assert_close(a[t], b[t], atol=1e-12, rtol=0)
    for u, w in zip(ga, gb):
        torch.testing.assert_close(u, w, atol=1e-10, rtol=0)


@pytest.mark.parametrize("variant", list(GLC_VARIANTS))
def test_fast_update_equals_loss_modules(stadium_track, variant):
    """OnlineGLCLearner.update on the engine = the GVMLoss/GLCLoss path: losses, statistics,
    gradients (Adam's first moment after one step is 0.1 x the gradient), Adam state.

    Weights are compared to a few learning rates only: where a gradient cancels (the destination
    attention terms ``att_dst``/``lin_dst`` drop out of a softmax whose logits share a LeakyReLU
    slope) it is float rounding, which depends on the order autograd sums the contributions (the
    two paths build different graphs), and Adam's normalisation turns that into steps of up to
    ``lr``. (The E = 3 test below compares the same code path and is exact.)"""
    env = _env(stadium_track, [0, 0])
    ro = env.rollout(5, compose(StanleySine(), make_pid()), break_when_any_done=False)  # [2, 5]
    _, kw = _learner_kw(variant)
    gvm, glc = _nets(variant)
    with torch.no_grad():
        gvm.mlp[-1].weight.normal_(0, 0.1)  # a non-trivial GVM
    lr = 1e-3
    fast = OnlineGLCLearner(copy.deepcopy(gvm), copy.deepcopy(glc), 0.1, lr_gvm=lr, lr_glc=lr, **kw)
    slow = OnlineGLCLearner(copy.deepcopy(gvm), copy.deepcopy(glc), 0.1, lr_gvm=lr, lr_glc=lr, **kw)
    slow.fast = False
    for it in range(3):
        a, b = fast.update(ro), slow.update(ro)
        assert "_fast_state" in fast.__dict__ and "_fast_state" not in slow.__dict__
        for k in ("loss_gvm", "loss_glc", "gvm_position_rmse_m", "prior_position_rmse_m", "glc_position_error_m"):
            assert a[k] == pytest.approx(b[k], rel=1e-5, abs=1e-9), (it, k)
        assert a["gvm_updated"] == b["gvm_updated"]
        for net in ("gvm", "glc"):
            fm, fv, fs = _adam(getattr(fast, f"opt_{net}"), getattr(fast, net))
            sm, sv, ss = _adam(getattr(slow, f"opt_{net}"), getattr(slow, net))
            assert fs == ss == {float(it + 1)}
            if it == 0:  # m = 0.1 g, v = 0.001 g^2: the gradients agree
                torch.testing.assert_close(fm, sm, atol=1e-6 * float(sm.abs().max()), rtol=1e-5)
                torch.testing.assert_close(fv, sv, atol=1e-9 * float(sv.abs().max()), rtol=1e-4)
            torch.testing.assert_close(_flat(getattr(fast, net)), _flat(getattr(slow, net)),
                                       atol=2 * lr * (it + 1), rtol=0)
    # torch's optimiser keeps working on the aliased weights and state (pre-training after online steps)
    w0 = _flat(fast.glc)
    steps0 = _adam(fast.opt_glc, fast.glc)[2]
    fast.pretrain(ro, gvm_steps=1, glc_steps=1)
    assert not torch.equal(_flat(fast.glc), w0) and _adam(fast.opt_glc, fast.glc)[2] == {next(iter(steps0)) + 1}
    assert math.isfinite(fast.update(ro)["loss_glc"])
    assert _adam(fast.opt_glc, fast.glc)[2] == {next(iter(steps0)) + 2}


# ------------------------------------------------------------------------------------------------
# E = 3 learners = 3 separate runs


def _separate_run(learner, track, row, steps=STEPS):
    learner = copy.deepcopy(learner)
    v = learner.glc_loss
    env = _env(track, [row])
    policy = compose(make_glc_policy(learner.glc, 0.1, desired=v.desired, lookahead_steps=v.lookahead_steps),
                     make_pid())
    td = env.reset()
    steer, losses = [], []
    for _ in range(steps):
        td = env.step(policy(td))
        steer.append(float(td["steer_cmd_rad"][0]))
        info = learner.update(td)
        losses.append((info["loss_gvm"], info["loss_glc"]))
        td = step_mdp(td)
    return np.array(steer), np.array(losses), learner


def _batched_run(learner, track, steps=STEPS, record=False):
    b = BatchedOnlineGLCLearner.from_learner(learner, 3)
    b.record_policy_graph = record  # the update reuses the policy's GLC forward (as in runs)
    env = _env(track, [0, 1, 2])
    policy = compose(make_batched_glc_policy(b), make_pid())
    td = env.reset()
    steer, losses = [], []
    for _ in range(steps):
        td = env.step(policy(td))
        steer.append(td["steer_cmd_rad"].numpy().copy())
        out = b.update(td)
        assert out["reused_policy_forward"] == record
        losses.append(np.stack([out["loss_gvm"].numpy(), out["loss_glc"].numpy()], -1))
        td = step_mdp(td)
    return np.array(steer), np.array(losses), b


@pytest.mark.parametrize("variant", ["paper", "improved"])
def test_batched_learners_equal_separate_runs(stadium_track, pretrained, variant):
    base = pretrained[0][variant]
    steer, losses, b = _batched_run(base, stadium_track, record=True)
    steer0, losses0, b0 = _batched_run(base, stadium_track, record=False)
    np.testing.assert_array_equal(steer, steer0)  # reusing the policy's forward changes nothing
    np.testing.assert_array_equal(losses, losses0)
    assert torch.equal(b.glc_params, b0.glc_params) and torch.equal(b.gvm_params, b0.gvm_params)
    assert np.ptp(steer[-1]) > 1e-3  # the three conditions drive differently
    for e in range(3):
        s1, l1, single = _separate_run(base, stadium_track, e)
        np.testing.assert_allclose(steer[:, e], s1, atol=1e-6, rtol=0)
        np.testing.assert_allclose(losses[:, e], l1, atol=1e-6, rtol=1e-5)
        gvm, glc = b.learner_modules(e)
        torch.testing.assert_close(_flat(gvm), _flat(single.gvm), atol=1e-5, rtol=0)
        torch.testing.assert_close(_flat(glc), _flat(single.glc), atol=1e-5, rtol=0)
        assert not torch.equal(_flat(glc), _flat(base.glc))  # it learned
        for net in ("gvm", "glc"):
            m, v, steps = _adam(getattr(single, f"opt_{net}"), getattr(single, net))
            bm, bv, bsteps = b.adam_state(net)
            assert steps == {float(bsteps[e])}
            torch.testing.assert_close(bm[e], m, atol=1e-7, rtol=0)
            torch.testing.assert_close(bv[e], v, atol=1e-9, rtol=0)
        # the round trip to a single learner keeps weights and Adam state
        back = b.to_learner(e)
        torch.testing.assert_close(_flat(back.glc), _flat(single.glc), atol=1e-5, rtol=0)
        assert _adam(back.opt_gvm, back.gvm)[2] == _adam(single.opt_gvm, single.gvm)[2]


def _transition_rows(track, steps=4):
    env = _env(track, [0, 1, 2])
    return env.rollout(steps, compose(StanleySine(), make_pid()), break_when_any_done=False)  # [3, T]


def test_epsilon_gate_is_per_learner(stadium_track, pretrained):
    base = pretrained[0]["paper"]
    ro = _transition_rows(stadium_track)
    b = BatchedOnlineGLCLearner.from_learner(base, 3)
    b.gvm_epsilon = torch.tensor([0.0, 1e3, 0.0], dtype=torch.float64)
    before = b.gvm_params.clone(), b.gvm_adam.m.clone(), list(b.gvm_adam.steps)
    out = b.update(ro[:, 1])
    assert out["gvm_updated"].tolist() == [True, False, True]
    assert torch.equal(b.gvm_params[1], before[0][1]) and torch.equal(b.gvm_adam.m[1], before[1][1])
    assert b.gvm_adam.steps == [before[2][0] + 1, before[2][1], before[2][2] + 1]
    assert not torch.equal(b.gvm_params[0], before[0][0])
    assert b.glc_adam.steps[1] == b.glc_adam.steps[0]  # the GLC of the gated learner still learns
    # each learner equals a single learner with its own epsilon, on its own row
    for e, eps in enumerate((0.0, 1e3, 0.0)):
        single = copy.deepcopy(base)
        single.gvm_epsilon = eps
        info = single.update(ro[e:e + 1, 1])
        assert info["gvm_updated"] == bool(out["gvm_updated"][e])
        gvm, glc = b.learner_modules(e)
        torch.testing.assert_close(_flat(gvm), _flat(single.gvm), atol=1e-6, rtol=0)
        torch.testing.assert_close(_flat(glc), _flat(single.glc), atol=1e-6, rtol=0)


@pytest.mark.parametrize("where", ["pose", "next_speed", "mask"])
def test_nan_or_masked_row_leaves_only_that_learner_unchanged(stadium_track, pretrained, where):
    base = pretrained[0]["improved"]
    ro = _transition_rows(stadium_track)[:, 1].clone()  # [3]
    if where == "pose":
        ro["pose"][1, 0] = float("nan")  # both losses leave row 1 out
    elif where == "next_speed":
        ro["next", "speed_m_s"][1] = float("nan")  # only the GVM loss leaves it out
    else:
        ro.set(("collector", "mask"), torch.tensor([True, False, True]))
    b = BatchedOnlineGLCLearner.from_learner(base, 3)
    gvm0, glc0 = b.gvm_params.clone(), b.glc_params.clone()
    states0 = [(st.m.clone(), st.v.clone(), list(st.steps)) for st in (b.gvm_adam, b.glc_adam)]
    out = b.update(ro)
    assert torch.isfinite(b.gvm_params).all() and torch.isfinite(b.glc_params).all()
    assert torch.equal(b.gvm_params[1], gvm0[1]) and not out["gvm_updated"][1]
    for (m, v, steps), st in zip(states0, (b.gvm_adam, b.glc_adam)):
        if st is b.glc_adam and where == "next_speed":
            continue
        assert torch.equal(st.m[1], m[1]) and torch.equal(st.v[1], v[1]) and st.steps[1] == steps[1]
    if where == "next_speed":
        assert not torch.equal(b.glc_params[1], glc0[1]) and bool(out["glc_updated"][1])
        assert math.isnan(float(out["gvm_position_rmse_m"][1]))
    else:
        assert torch.equal(b.glc_params[1], glc0[1]) and not out["glc_updated"][1]
        assert float(out["loss_glc"][1]) == 0.0
    for e in (0, 2):  # the other learners step as if alone
        single = copy.deepcopy(base)
        single.update(ro[e:e + 1])
        gvm, glc = b.learner_modules(e)
        torch.testing.assert_close(_flat(gvm), _flat(single.gvm), atol=1e-6, rtol=0)
        torch.testing.assert_close(_flat(glc), _flat(single.glc), atol=1e-6, rtol=0)
    # the single learner skips such a row the same way (the LossModules' semantics)
    single = copy.deepcopy(base)
    info = single.update(ro[1:2])
    assert info["gvm_updated"] == bool(out["gvm_updated"][1])
    torch.testing.assert_close(_flat(single.glc), b.glc_params[1], atol=1e-6, rtol=0)


def test_batched_policy_keys_rows_and_run_stats(stadium_track, pretrained):
    base = pretrained[0]["improved"]
    b = BatchedOnlineGLCLearner.from_learner(base, 3)
    w = b.glc_params  # a copy in module order; assigning sets the weights
    w[1] += 0.05 * torch.randn(w.shape[1])
    b.glc_params = w
    pol = make_batched_glc_policy(b)
    ref = make_glc_policy(base.glc, 0.1, desired=base.glc_loss.desired, lookahead_steps=base.glc_loss.lookahead_steps)
    assert pol.in_keys == ref.in_keys and pol.out_keys == ref.out_keys == ["steer_cmd_rad"]
    env = _env(stadium_track, [0, 0, 0])
    td = env.reset()
    steer = pol(td.clone())["steer_cmd_rad"]
    assert steer.dtype == torch.float64 and steer.shape == (3,)
    single = ref(td[:1].clone())["steer_cmd_rad"]
    assert steer[0] == single[0] and steer[2] == single[0] and steer[1] != single[0]
    _, glc1 = b.learner_modules(1)
    ref1 = make_glc_policy(glc1, 0.1, desired=base.glc_loss.desired, lookahead_steps=base.glc_loss.lookahead_steps)
    assert ref1(td[:1].clone())["steer_cmd_rad"][0] == steer[1]
    # the run-loop wrapper: rows stop learning after their done; stats per row and overall
    wrapper = BatchedOnlineLearningPolicy(pol, b, settings={"variant": "improved"})
    full = compose(wrapper, make_pid())
    td = env.reset()
    for k in range(3):
        td = env.step(full(td))
        if k == 1:
            td["next", "done"][2] = True  # row 2's episode ends at step 1
        wrapper.online_update(td)
        td = step_mdp(td)
    stats = wrapper.run_stats()
    assert [r["updates"] for r in stats["gvm"]["rows"]] == [3, 3, 2]
    assert stats["gvm"]["updates"] == 3 and stats["glc"]["learners"] == 3
    assert stats["timing"]["glc_inference_ms_p50"] > 0 and stats["timing"]["gvm_update_ms_p50"] > 0
    assert stats["gvm"]["position_rmse_m"] > 0


# ------------------------------------------------------------------------------------------------
# launch/run.py with B = 3


def _stadium_csv(path):
    from conftest import stadium_arrays

    xy, heading, _, _ = stadium_arrays(ds_m=2.0)
    lines = ["# x_m,y_m,w_tr_right_m,w_tr_left_m"] + [f"{x:.6f},{y:.6f},6.0,6.0" for x, y in xy]
    path.write_text("\n".join(lines) + "\n")
    return path


def _run_cfg(csv, batch, overrides=()):
    from pathlib import Path

    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    import glc_torchrl.config  # noqa: F401

    conf = Path(__file__).resolve().parents[1] / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base=None):
        return hydra_compose(config_name="config", overrides=[
            "controller=glc", "track=file", f"track.path={csv}", "run=quick", f"run.batch_size={batch}",
            "run.max_steps=120", "logger=results_only", "controller.pretrain_steps=400",
            "controller.pretrain_gvm_steps=30", "controller.pretrain_glc_steps=100",
            "controller.pretrain_dither_steps=400", "controller.pretrain_finetune_dither_steps=30",
            "controller.pretrain_finetune_gvm_steps=3", "controller.pretrain_closed_loop_steps=20", *overrides])


def test_run_with_three_envs_equals_three_single_runs(tmp_path):
    """`run.batch_size=3`: three independent learners; every row's metrics are those of a B = 1 run
    with that row's condition (here all rows have the run's condition). The B = 1 run pre-trains and
    writes the checkpoint, the B = 3 run loads it (the same start, see make_glc_learner)."""
    from launch.run import run

    csv = _stadium_csv(tmp_path / "stadium.csv")
    ckpt = f"controller.checkpoint={tmp_path / 'glc.pt'}"
    one = run(_run_cfg(csv, 1, [ckpt]), tmp_path / "b1")
    three = run(_run_cfg(csv, 3, [ckpt]), tmp_path / "b3")
    assert one["steps"] == 120 and one["terminated_reason"] == "max_steps"  # it drives
    assert len(three["batch"]) == 3
    assert three["glc"]["learners"] == 3
    for e, row in enumerate(three["batch"]):
        assert row["steps"] == one["steps"] and row["terminated_reason"] == one["terminated_reason"]
        for seg in ("overall", "straight", "turn"):
            for k, val in one["metrics"][seg].items():
                got = row["metrics"][seg][k]
                assert (got is None and val is None) or got == pytest.approx(val, rel=1e-6, abs=1e-9), (e, seg, k)
        assert row["metrics"]["max_steer_rate_rad_s"] == pytest.approx(one["metrics"]["max_steer_rate_rad_s"],
                                                                       rel=1e-6)
        assert three["gvm"]["rows"][e]["position_rmse_m"] == pytest.approx(one["gvm"]["position_rmse_m"], rel=1e-6)
        assert three["gvm"]["rows"][e]["updates"] == one["gvm"]["updates"]
    assert three["metrics"]["overall"] == pytest.approx(one["metrics"]["overall"])


def test_many_learners_use_the_one_pass_kernels_and_agree(stadium_track, pretrained):
    """Above 8 learners the MLP is one baddbmm per layer and Adam torch's fused kernel: the same
    maths, float rounding (weights to a few learning rates, see test_fast_update_equals_loss_modules)."""
    base = pretrained[0]["improved"]
    params = make_perturbed_params(get_vehicle("tesla_model3"), "none", 10)
    params.set_("steer_offset_rad", torch.linspace(-0.04, 0.04, 10, dtype=torch.float64))
    env = TrackEnv(stadium_track, build_reference(stadium_track), make_plant("kinematic"), params, seed=0,
                   start_s_m=20.0)
    ro = env.rollout(3, compose(StanleySine(), make_pid()), break_when_any_done=False)  # [10, 3]
    b = BatchedOnlineGLCLearner.from_learner(base, 10)
    singles = [copy.deepcopy(base) for _ in range(10)]
    for k in range(3):
        out = b.update(ro[:, k])
        for e in (0, 4, 9):
            info = singles[e].update(ro[e:e + 1, k])
            assert float(out["loss_glc"][e]) == pytest.approx(info["loss_glc"], rel=1e-4, abs=1e-8)
            assert float(out["loss_gvm"][e]) == pytest.approx(info["loss_gvm"], rel=1e-4, abs=1e-8)
    assert b.adam_state("glc")[2] == [int(base.opt_glc.state[next(iter(base.glc.parameters()))]["step"]) + 3] * 10
    for e in (0, 4, 9):
        gvm, glc = b.learner_modules(e)
        torch.testing.assert_close(_flat(gvm), _flat(singles[e].gvm), atol=2e-3, rtol=0)  # 2 lr_gvm
        torch.testing.assert_close(_flat(glc), _flat(singles[e].glc), atol=2e-4, rtol=0)  # 2 lr_glc


# ------------------------------------------------------------------------------------------------
# the hand-written head and the compiled step (opt-in)


@pytest.mark.parametrize("variant", list(GLC_VARIANTS))
def test_hand_written_head_equals_autograd_head(stadium_track, pretrained, variant):
    """_Engine's by-hand backward of the head after the networks (bicycle prior, the GVM's frame,
    the Euler rollout, the losses) = autograd's through the same head: the same losses and, after
    one step, the same Adam moments to float rounding, also with a left-out row (masked forms)."""
    base = pretrained[0]["paper" if variant == "paper" else "improved"]
    ro = _transition_rows(stadium_track)[:, 1].clone()  # [3]
    ro["next", "speed_m_s"][1] = float("nan")  # row 1: out of the GVM loss only
    outs, states = [], []
    for hand in (True, False):
        _, kw = _learner_kw(variant)
        b = BatchedOnlineGLCLearner.from_learner(base, 3)
        b.glc_error, b.desired = kw["glc_error"], kw["desired"]
        b.lookahead_steps, b.rate_weight = kw["lookahead_steps"], kw["rate_weight"]
        b.horizon_steps = kw.get("horizon_steps", 1)
        assert b.engine.head.supported
        b.engine.head.supported = hand  # False: autograd differentiates the head
        outs.append(b.update(ro))
        states.append([t.clone() for st in (b.gvm_adam, b.glc_adam) for t in (st.m, st.v)] + [b.glc_params])
    for k in ("loss_gvm", "loss_glc", "gvm_position_rmse_m", "glc_position_error_m"):
        torch.testing.assert_close(outs[0][k], outs[1][k], rtol=1e-6, atol=1e-9, equal_nan=True)
    assert torch.equal(outs[0]["gvm_updated"], outs[1]["gvm_updated"])
    for a, b in zip(states[0], states[1]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7 * float(b.abs().max()))


def _compiled_vs_eager(learner, ro, steps, batched=None):
    """(steer, losses, learner-or-batched) of `steps` policy calls + updates on rollout `ro`."""
    from glc_torchrl.controllers.batched import compile_online_step

    out = []
    for comp in (False, True):
        if batched is None:
            lrn = copy.deepcopy(learner)
            if comp:
                compile_online_step(lrn)
            v = lrn.glc_loss
            pol = make_glc_policy(lrn.glc, 0.1, desired=v.desired, lookahead_steps=v.lookahead_steps)
        else:
            pol = make_batched_glc_policy(BatchedOnlineGLCLearner.from_learner(learner, batched, compile=comp))
            lrn = pol.module.learner
        steer, losses = [], []
        for k in range(steps):
            obs = ro[:, k].select(*GLC_IN_KEYS).clone()
            steer.append(pol(obs)["steer_cmd_rad"].clone())
            info = lrn.update(ro[:, k:k + 1]) if batched is None else lrn.update(
                ro[:, k], row_mask=torch.tensor([True, k < 1, True]))
            losses.append(torch.tensor([float(info["loss_gvm"][0]) if batched else info["loss_gvm"],
                                        float(info["loss_glc"][0]) if batched else info["loss_glc"]]))
        out.append((torch.stack(steer), torch.stack(losses), lrn))
    return out


@pytest.mark.slow
def test_compiled_step_equals_eager_to_float_rounding(stadium_track, pretrained):
    """compile_online_step (OnlineGLCLearner + make_glc_policy) and BatchedOnlineGLCLearner(compile=True)
    compute the eager engine's step: steer, losses, Adam state to float rounding (inductor fuses and
    reorders float ops), weights to a few learning rates (see test_fast_update_equals_loss_modules).
    Compiling takes tens of seconds (less with inductor's disk cache warm)."""
    base = pretrained[0]["improved"]
    ro = _transition_rows(stadium_track, steps=4)  # [3, 4]
    (s0, l0, eager), (s1, l1, comp) = _compiled_vs_eager(base, ro[:1], 3)
    assert comp._fast_state.compiled is not None and comp._fast_state.compiled.failed is None
    assert set(comp._fast_state.compiled.compile_s) == {"policy", "gvm_step", "glc_step"}
    torch.testing.assert_close(s1, s0, atol=1e-5, rtol=0)
    torch.testing.assert_close(l1, l0, rtol=1e-4, atol=1e-8)
    assert comp.num_gvm_steps == eager.num_gvm_steps and _adam(comp.opt_glc, comp.glc)[2] == _adam(eager.opt_glc,
                                                                                                 eager.glc)[2]
    lr = base.opt_glc.param_groups[0]["lr"]
    torch.testing.assert_close(_flat(comp.glc), _flat(eager.glc), atol=6 * lr, rtol=0)
    # E = 3 learners, learner 1 sitting out from step 1 on (row_mask): the same graph, its state kept
    (s0, l0, eager), (s1, l1, comp) = _compiled_vs_eager(base, ro, 3, batched=3)
    assert comp.compiled is not None and comp.compiled.failed is None
    torch.testing.assert_close(s1, s0, atol=1e-5, rtol=0)
    torch.testing.assert_close(l1, l0, rtol=1e-4, atol=1e-8)
    assert comp.glc_adam.steps == eager.glc_adam.steps and comp.gvm_adam.steps == eager.gvm_adam.steps
    torch.testing.assert_close(comp.glc_params, eager.glc_params, atol=6 * lr, rtol=0)


@pytest.mark.slow
def test_compiled_step_reuses_the_policy_forward_of_its_observation_only(stadium_track, pretrained):
    """The compiled GLC step takes the recording policy call's Y_d and GLC forward where the eager
    step reuses its _PolicyCache (the same observation, unchanged weights, every row valid) and
    computes them where not (step 1: the policy saw another observation; the gated graph changed
    nothing): the eager engine's numbers either way, to float rounding."""
    from glc_torchrl.controllers.batched import compile_online_step

    base = pretrained[0]["improved"]
    ro = _transition_rows(stadium_track, steps=5)[:1]
    runs = []
    for comp in (False, True):
        lrn = copy.deepcopy(base)
        if comp:
            compile_online_step(lrn)
        v = lrn.glc_loss
        pol = make_glc_policy(lrn.glc, 0.1, desired=v.desired, lookahead_steps=v.lookahead_steps)
        losses = []
        for k in range(4):
            pol(ro[:, k + (k == 1)].select(*GLC_IN_KEYS).clone())
            info = lrn.update(ro[:, k:k + 1])
            losses.append(torch.tensor([info["loss_gvm"], info["loss_glc"]]))
        runs.append((torch.stack(losses), lrn))
    (l0, eager), (l1, comp) = runs
    # step 0: the policy ran the module (no fast update yet), step 1: another observation
    assert comp._fast_state.compiled.reuses == 2
    torch.testing.assert_close(l1, l0, rtol=1e-4, atol=1e-8)
    assert _adam(comp.opt_glc, comp.glc)[2] == _adam(eager.opt_glc, eager.glc)[2]
    lr = base.opt_glc.param_groups[0]["lr"]
    torch.testing.assert_close(_flat(comp.glc), _flat(eager.glc), atol=8 * lr, rtol=0)


def test_compile_failure_falls_back_to_the_eager_engine(stadium_track, pretrained, monkeypatch):
    """Where inductor cannot compile (e.g. no C++ compiler), the opt-in warns once and the learner
    runs the eager engine: the same numbers as never asking for it, nothing half-applied."""
    import torch._inductor.compile_fx as cfx

    def fail(*a, **k):
        raise RuntimeError("no C++ compiler (test)")

    monkeypatch.setattr(cfx, "compile_fx", fail)
    base = pretrained[0]["improved"]
    ro = _transition_rows(stadium_track, steps=3)[:1]
    with pytest.warns(RuntimeWarning, match="running the eager engine"):
        (s0, l0, eager), (s1, l1, comp) = _compiled_vs_eager(base, ro, 3)
    assert isinstance(comp._fast_state.compiled.failed, RuntimeError)
    assert torch.equal(s0, s1) and torch.equal(l0, l1)
    assert torch.equal(_flat(comp.glc), _flat(eager.glc)) and torch.equal(_flat(comp.gvm), _flat(eager.gvm))


def test_single_learner_storage_layouts_agree(stadium_track, pretrained, monkeypatch):
    """OnlineGLCLearner's engine keeps the parameters in the fused layout (the module's parameters
    are strided views of it); where they could not be, the modules' order (gathered at every use):
    the same numbers bit for bit, and the module, torch's optimiser and the engine share memory."""
    from glc_torchrl.controllers.batched import _AliasedNet

    base = pretrained[0]["improved"]
    ro = _transition_rows(stadium_track, steps=3)[:1]
    runs = []
    for fused in (True, False):
        if not fused:
            monkeypatch.setattr(_AliasedNet, "fused_views", staticmethod(lambda plan, params: None))
        lrn = copy.deepcopy(base)
        v = lrn.glc_loss
        pol = make_glc_policy(lrn.glc, 0.1, desired=v.desired, lookahead_steps=v.lookahead_steps)
        steer = []
        for k in range(3):
            steer.append(pol(ro[:, k].select(*GLC_IN_KEYS).clone())["steer_cmd_rad"])
            lrn.update(ro[:, k:k + 1])
        st = lrn._fast_state
        assert st.glc.fused == fused and st.engine.fused_storage == fused
        p = next(iter(lrn.glc.parameters()))
        assert p.untyped_storage().data_ptr() == st.glc.flat.untyped_storage().data_ptr()
        assert lrn.opt_glc.state[p]["exp_avg"].untyped_storage().data_ptr() == st.glc.m.untyped_storage().data_ptr()
        runs.append((torch.cat(steer), _flat(lrn.glc), _flat(lrn.gvm), _adam(lrn.opt_glc, lrn.glc)[:2]))
    (s0, c0, g0, (m0, v0)), (s1, c1, g1, (m1, v1)) = runs
    assert torch.equal(s0, s1) and torch.equal(c0, c1) and torch.equal(g0, g1)
    assert torch.equal(m0, m1) and torch.equal(v0, v1)
