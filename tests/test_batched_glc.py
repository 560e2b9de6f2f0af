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
from numerics import (
    ROUNDING_REGIME_UPDATES,
    assert_close_across_paths,
    assert_outcomes_close,
    assert_weights_close_across_paths,
    differs_across_paths,
)
from test_gvm import StanleySine

#: the three conditions of the E = 3 batch: a steering offset of 0, +0.04 and -0.04 rad
OFFSETS = (0.0, 0.04, -0.04)
STEPS = 30
#: learner settings per variant (everything GLC_VARIANTS sets besides the network constructors)
LEARNER_KEYS = ("error", "desired", "lookahead_steps", "rate_weight", "horizon_steps")
F32 = torch.float32  # the networks compute in float32 (their outputs / the losses may be float64)

# Lengths of the computations, for the cross-path rule of tests/numerics.py (`steps`):
#: one forward of a GVM or GLC network: 2 G2O layers + 3 MLP layers
FORWARD_STAGES = 5
#: a loss: the GLC, the GVM and the head after them
LOSS_STAGES = 2 * FORWARD_STAGES + 1
#: a gradient (and Adam's moments of it): the loss forward and backward (twice the forward)
GRAD_STAGES = 3 * LOSS_STAGES
# Weights after k updates: steps = k (the gradient's own rounding reaches a weight only x lr).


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


def _lr(learner, net):
    return float(getattr(learner, f"opt_{net}").param_groups[0]["lr"])


def _assert_learner_close(w, w_ref, m_ref, *, updates, lr, msg):
    """Weights after `updates` updates on two paths: tests/numerics.py's rule where the gradient is
    real, Adam's step bound where it is rounding noise (assert_weights_close_across_paths)."""
    assert_weights_close_across_paths(w, w_ref, exp_avg=m_ref, updates=updates, grad_steps=GRAD_STAGES, lr=lr,
                                      dtype=F32, msg=msg)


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
    for t in a:  # 2 G2O layers forward; the gradients: forward and backward (3 x 2 stages)
        assert_close_across_paths(a[t], b[t], steps=2, msg=f"phi[{t}]")
    g_scale = max(float(g.abs().max()) for g in gb)  # the backward pass's size (cancelling gradients)
    for i, (u, w) in enumerate(zip(ga, gb)):
        assert_close_across_paths(u, w, steps=6, scale=g_scale, msg=f"grad {i}")


@pytest.mark.parametrize("variant", list(GLC_VARIANTS))
def test_fast_update_equals_loss_modules(stadium_track, variant):
    """OnlineGLCLearner.update on the engine = the GVMLoss/GLCLoss path: losses, statistics,
    gradients (Adam's first moment after one step is 0.1 x the gradient), Adam state.

    Weights: under the rounding rule where the gradient is real; where a gradient cancels (the
    destination attention terms ``att_dst``/``lin_dst`` drop out of a softmax whose logits share a
    LeakyReLU slope) it is float rounding, which depends on the order autograd sums the
    contributions (the two paths build different graphs), and Adam's normalisation turns that into
    steps of up to ``lr``: those elements to Adam's step bound (assert_weights_close_across_paths)."""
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
        # short (3 updates = ROUNDING_REGIME_UPDATES): losses and statistics under the rounding rule
        for k in ("loss_gvm", "loss_glc", "gvm_position_rmse_m", "prior_position_rmse_m", "glc_position_error_m"):
            assert_close_across_paths(a[k], b[k], steps=LOSS_STAGES + it, dtype=F32, msg=f"{it} {k}")
        assert a["gvm_updated"] == b["gvm_updated"]
        for net in ("gvm", "glc"):
            fm, fv, fs = _adam(getattr(fast, f"opt_{net}"), getattr(fast, net))
            sm, sv, ss = _adam(getattr(slow, f"opt_{net}"), getattr(slow, net))
            assert fs == ss == {float(it + 1)}
            if it == 0:  # m = 0.1 g, v = 0.001 g^2: the gradients agree
                assert_close_across_paths(fm, sm, steps=GRAD_STAGES, msg=f"{net} exp_avg")
                assert_close_across_paths(fv, sv, steps=2 * GRAD_STAGES, msg=f"{net} exp_avg_sq")  # g^2
            _assert_learner_close(_flat(getattr(fast, net)), _flat(getattr(slow, net)), sm, updates=it + 1, lr=lr,
                                  msg=f"{it} {net} weights")
    # torch's optimiser keeps working on the aliased weights and state (pre-training after online steps)
    w0 = _flat(fast.glc)
    steps0 = _adam(fast.opt_glc, fast.glc)[2]
    fast.pretrain(ro, gvm_steps=1, glc_steps=1)
    assert not torch.equal(_flat(fast.glc), w0) and _adam(fast.opt_glc, fast.glc)[2] == {next(iter(steps0)) + 1}
    assert math.isfinite(fast.update(ro)["loss_glc"])
    assert _adam(fast.opt_glc, fast.glc)[2] == {next(iter(steps0)) + 2}


# ------------------------------------------------------------------------------------------------
# E = 3 learners = 3 separate runs


def _single_state(learner):
    """Weights and Adam moments of a single learner: {net: (weights, exp_avg, exp_avg_sq)}."""
    return {net: (_flat(getattr(learner, net)).clone(), *(t.clone() for t in _adam(getattr(learner, f"opt_{net}"),
                                                                                       getattr(learner, net))[:2]))
            for net in ("gvm", "glc")}


def _batched_state(b, e):
    gvm, glc = b.learner_modules(e)
    return {net: (_flat(mod).clone(), b.adam_state(net)[0][e].clone(), b.adam_state(net)[1][e].clone())
            for net, mod in (("gvm", gvm), ("glc", glc))}


def _separate_run(learner, track, row, steps=STEPS, snapshot_at=ROUNDING_REGIME_UPDATES):
    """(steer, losses, learner, state after `snapshot_at` updates) of one learner driving row `row`."""
    learner = copy.deepcopy(learner)
    v = learner.glc_loss
    env = _env(track, [row])
    policy = compose(make_glc_policy(learner.glc, 0.1, desired=v.desired, lookahead_steps=v.lookahead_steps),
                     make_pid())
    td = env.reset()
    steer, losses, snap = [], [], None
    for k in range(steps):
        td = env.step(policy(td))
        steer.append(float(td["steer_cmd_rad"][0]))
        info = learner.update(td)
        losses.append((info["loss_gvm"], info["loss_glc"]))
        if k + 1 == snapshot_at:
            snap = _single_state(learner)
        td = step_mdp(td)
    return np.array(steer), np.array(losses), learner, snap


def _batched_run(learner, track, steps=STEPS, record=False, snapshot_at=ROUNDING_REGIME_UPDATES):
    b = BatchedOnlineGLCLearner.from_learner(learner, 3)
    b.record_policy_graph = record  # the update reuses the policy's GLC forward (as in runs)
    env = _env(track, [0, 1, 2])
    policy = compose(make_batched_glc_policy(b), make_pid())
    td = env.reset()
    steer, losses, snap = [], [], None
    for k in range(steps):
        td = env.step(policy(td))
        steer.append(td["steer_cmd_rad"].numpy().copy())
        out = b.update(td)
        assert out["reused_policy_forward"] == record
        losses.append(np.stack([out["loss_gvm"].numpy(), out["loss_glc"].numpy()], -1))
        if k + 1 == snapshot_at:
            snap = [_batched_state(b, e) for e in range(3)]
        td = step_mdp(td)
    return np.array(steer), np.array(losses), b, snap


@pytest.mark.parametrize("variant", ["paper", "improved"])
def test_batched_learners_equal_separate_runs(stadium_track, pretrained, variant):
    """Each row of an E = 3 batched learner drives and learns as a single learner on its condition.

    Two regimes (tests/numerics.py): short -- the weights and Adam state after
    ROUNDING_REGIME_UPDATES (3) updates under the rounding rule (weights with a real gradient differ
    by <= 6e-8 there; after 30 updates by 2e-4: Adam amplifies the ulp, on this CPU or another);
    outcomes -- the 30-step drive (steering, losses), whose amplified rounding stays below 1e-5
    relative, against OUTCOME_RTOL (1e-3), while the three conditions' steering differs by > 1e-3
    rad: a row mixed up with another, or one that does not learn, is still caught."""
    base = pretrained[0][variant]
    steer, losses, b, snap = _batched_run(base, stadium_track, record=True)
    steer0, losses0, b0, _ = _batched_run(base, stadium_track, record=False)
    # the same computation repeated (the policy's forward reused instead of recomputed): exact
    np.testing.assert_array_equal(steer, steer0)
    np.testing.assert_array_equal(losses, losses0)
    assert torch.equal(b.glc_params, b0.glc_params) and torch.equal(b.gvm_params, b0.gvm_params)
    assert np.ptp(steer[-1]) > 1e-3  # the three conditions drive differently
    k = ROUNDING_REGIME_UPDATES
    for e in range(3):
        s1, l1, single, snap1 = _separate_run(base, stadium_track, e)
        # outcome: 30 steps of steering and losses
        assert_outcomes_close(steer[:, e], s1, msg=f"row {e} steer")
        assert_outcomes_close(losses[:, e], l1, msg=f"row {e} losses")
        # rounding regime: weights and Adam moments after k updates (and it learned beyond the rule)
        for net in ("gvm", "glc"):
            (w, m, v), (w1, m1, v1) = snap[e][net], snap1[net]
            _assert_learner_close(w, w1, m1, updates=k, lr=_lr(base, net), msg=f"row {e} {net} weights")
            assert_close_across_paths(m, m1, steps=GRAD_STAGES + k, dtype=F32, msg=f"row {e} {net} exp_avg")
            assert_close_across_paths(v, v1, steps=2 * GRAD_STAGES + k, dtype=F32, msg=f"row {e} {net} exp_avg_sq")
        assert differs_across_paths(snap1["glc"][0], _flat(base.glc), steps=k, dtype=F32)  # it learned
        gvm, glc = b.learner_modules(e)
        for net in ("gvm", "glc"):
            steps = _adam(getattr(single, f"opt_{net}"), getattr(single, net))[2]
            assert steps == {float(b.adam_state(net)[2][e])}
        # the round trip to a single learner copies weights and Adam state: exact
        back = b.to_learner(e)
        assert torch.equal(_flat(back.glc), _flat(glc)) and torch.equal(_flat(back.gvm), _flat(gvm))
        bm, bv, _ = b.adam_state("glc")
        m, v, _ = _adam(back.opt_glc, back.glc)
        assert torch.equal(m, bm[e]) and torch.equal(v, bv[e])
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
        gvm, glc = b.learner_modules(e)  # one update: the rounding rule (short)
        for net, mod in (("gvm", gvm), ("glc", glc)):
            _assert_learner_close(_flat(mod), _flat(getattr(single, net)),
                                  _adam(getattr(single, f"opt_{net}"), getattr(single, net))[0], updates=1,
                                  lr=_lr(single, net), msg=f"row {e} {net}")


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
        gvm, glc = b.learner_modules(e)  # one update: the rounding rule (short)
        for net, mod in (("gvm", gvm), ("glc", glc)):
            _assert_learner_close(_flat(mod), _flat(getattr(single, net)),
                                  _adam(getattr(single, f"opt_{net}"), getattr(single, net))[0], updates=1,
                                  lr=_lr(single, net), msg=f"row {e} {net}")
    # the single learner skips such a row the same way (the LossModules' semantics)
    single = copy.deepcopy(base)
    info = single.update(ro[1:2])
    assert info["gvm_updated"] == bool(out["gvm_updated"][1])
    _assert_learner_close(b.glc_params[1], _flat(single.glc), _adam(single.opt_glc, single.glc)[0], updates=1,
                          lr=_lr(single, "glc"), msg="row 1 glc")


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
    # a batch of 3 against a batch of 1 (one GLC forward each): the rounding rule, not ==
    assert_close_across_paths(steer[0], single[0], steps=FORWARD_STAGES, dtype=F32, msg="row 0")
    assert_close_across_paths(steer[2], single[0], steps=FORWARD_STAGES, dtype=F32, msg="row 2")
    assert differs_across_paths(steer[1], single[0], steps=FORWARD_STAGES, dtype=F32)  # its own weights
    _, glc1 = b.learner_modules(1)
    ref1 = make_glc_policy(glc1, 0.1, desired=base.glc_loss.desired, lookahead_steps=base.glc_loss.lookahead_steps)
    assert_close_across_paths(ref1(td[:1].clone())["steer_cmd_rad"][0], steer[1], steps=FORWARD_STAGES, dtype=F32,
                              msg="row 1")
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
    # 120 steps of online learning: outcomes (tests/numerics.py), not the rounding rule -- a batch
    # of 3 rounds otherwise than a batch of 1 and Adam amplifies it (MLE 0.03539066 against
    # 0.03539083 on one CPU: 5e-6 relative); OUTCOME_RTOL (1e-3) holds that with a wide margin
    for e, row in enumerate(three["batch"]):
        assert row["steps"] == one["steps"] and row["terminated_reason"] == one["terminated_reason"]
        for seg in ("overall", "straight", "turn"):
            assert_outcomes_close(row["metrics"][seg], one["metrics"][seg], msg=f"row {e} {seg}")
        assert_outcomes_close(row["metrics"]["max_steer_rate_rad_s"], one["metrics"]["max_steer_rate_rad_s"],
                              msg=f"row {e} max_steer_rate_rad_s")
        assert_outcomes_close(three["gvm"]["rows"][e]["position_rmse_m"], one["gvm"]["position_rmse_m"],
                              msg=f"row {e} gvm position_rmse_m")
        assert three["gvm"]["rows"][e]["updates"] == one["gvm"]["updates"]
    assert_outcomes_close(three["metrics"]["overall"], one["metrics"]["overall"], msg="overall")


def test_many_learners_use_the_one_pass_kernels_and_agree(stadium_track, pretrained):
    """Above 8 learners the MLP is one baddbmm per layer and Adam torch's fused kernel: the same
    maths, float rounding (tests/numerics.py; weights as in test_fast_update_equals_loss_modules)."""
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
        for e in (0, 4, 9):  # 3 updates: the rounding rule for the losses
            info = singles[e].update(ro[e:e + 1, k])
            assert_close_across_paths(float(out["loss_glc"][e]), info["loss_glc"], steps=LOSS_STAGES + k, dtype=F32,
                                      msg=f"{k} row {e} loss_glc")
            assert_close_across_paths(float(out["loss_gvm"][e]), info["loss_gvm"], steps=LOSS_STAGES + k, dtype=F32,
                                      msg=f"{k} row {e} loss_gvm")
    assert b.adam_state("glc")[2] == [int(base.opt_glc.state[next(iter(base.glc.parameters()))]["step"]) + 3] * 10
    for e in (0, 4, 9):  # 3 updates: short (the rule; cancelled gradients to Adam's step bound)
        gvm, glc = b.learner_modules(e)
        for net, mod in (("gvm", gvm), ("glc", glc)):
            single = singles[e]
            _assert_learner_close(_flat(mod), _flat(getattr(single, net)),
                                  _adam(getattr(single, f"opt_{net}"), getattr(single, net))[0], updates=3,
                                  lr=_lr(single, net), msg=f"row {e} {net}")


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
        assert_close_across_paths(outs[0][k], outs[1][k], steps=LOSS_STAGES, dtype=F32, msg=k)
    assert torch.equal(outs[0]["gvm_updated"], outs[1]["gvm_updated"])
    for i, (a, b) in enumerate(zip(states[0], states[1])):  # m, v (g^2) of both nets, then the GLC weights
        steps = (GRAD_STAGES, 2 * GRAD_STAGES, GRAD_STAGES, 2 * GRAD_STAGES, 1)[i]
        assert_close_across_paths(a, b, steps=steps, dtype=F32, msg=f"state {i}")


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
    reorders float ops; tests/numerics.py), weights as in test_fast_update_equals_loss_modules.
    Compiling takes tens of seconds (less with inductor's disk cache warm)."""
    base = pretrained[0]["improved"]
    ro = _transition_rows(stadium_track, steps=4)  # [3, 4]
    (s0, l0, eager), (s1, l1, comp) = _compiled_vs_eager(base, ro[:1], 3)
    assert comp._fast_state.compiled is not None and comp._fast_state.compiled.failed is None
    assert set(comp._fast_state.compiled.compile_s) == {"policy", "gvm_step", "glc_step"}
    # 3 steps: the rounding rule for steering and losses; weights: Adam's step bound
    assert_close_across_paths(s1, s0, steps=FORWARD_STAGES + 3, dtype=F32, msg="steer")
    assert_close_across_paths(l1, l0, steps=LOSS_STAGES + 3, dtype=F32, msg="losses")
    assert comp.num_gvm_steps == eager.num_gvm_steps and _adam(comp.opt_glc, comp.glc)[2] == _adam(eager.opt_glc,
                                                                                                 eager.glc)[2]
    _assert_learner_close(_flat(comp.glc), _flat(eager.glc), _adam(eager.opt_glc, eager.glc)[0], updates=3,
                          lr=_lr(base, "glc"), msg="glc weights")
    # E = 3 learners, learner 1 sitting out from step 1 on (row_mask): the same graph, its state kept
    (s0, l0, eager), (s1, l1, comp) = _compiled_vs_eager(base, ro, 3, batched=3)
    assert comp.compiled is not None and comp.compiled.failed is None
    assert_close_across_paths(s1, s0, steps=FORWARD_STAGES + 3, dtype=F32, msg="steer E=3")
    assert_close_across_paths(l1, l0, steps=LOSS_STAGES + 3, dtype=F32, msg="losses E=3")
    assert comp.glc_adam.steps == eager.glc_adam.steps and comp.gvm_adam.steps == eager.gvm_adam.steps
    for e in range(3):
        _assert_learner_close(comp.glc_params[e], eager.glc_params[e], eager.adam_state("glc")[0][e], updates=3,
                              lr=_lr(base, "glc"), msg=f"E=3 row {e} glc weights")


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
    assert_close_across_paths(l1, l0, steps=LOSS_STAGES + 4, dtype=F32, msg="losses")
    assert _adam(comp.opt_glc, comp.glc)[2] == _adam(eager.opt_glc, eager.glc)[2]
    _assert_learner_close(_flat(comp.glc), _flat(eager.glc), _adam(eager.opt_glc, eager.glc)[0], updates=4,
                          lr=_lr(base, "glc"), msg="glc weights")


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
