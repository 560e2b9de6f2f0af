"""The online learner (glc_torchrl/learning): E learners over stacked weights, one code path.

Every learner's losses are the LossModules of glc_torchrl.objectives; E learners are the same
functions under vmap, E = 1 included; the optimiser is torch.optim.Adam over the stacked weights.
Comparisons across batch sizes and eager/compiled follow tests/numerics.py's rule.
"""
import copy
import math
import shutil
import warnings

import numpy as np
import pytest
import torch
from torchrl.envs.utils import step_mdp

from envs.builders import make_perturbed_params
from envs.perturbations.steer_offset import SteerOffset
from envs.plants import make_plant
from envs.track_env import TrackEnv
from glc_torchrl.controllers import compose, make_pid
from glc_torchrl.controllers.glc import GLC_VARIANTS, GraphLateralController, OnlineGLCLearner, make_glc_policy
from glc_torchrl.controllers.online import OnlineLearningPolicy
from glc_torchrl.learning import NETS, StackedAdam
from glc_torchrl.learning.stacked_adam import BETAS
from glc_torchrl.compiling import MaybeCompiled, cxx_on_path
from glc_torchrl.models.gvm import GraphVehicleModel
from glc_torchrl.objectives import GLCLoss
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

#: the three conditions of an E = 3 batch: a steering offset of 0, +0.04 and -0.04 rad
OFFSETS = (0.0, 0.04, -0.04)
STEPS = 30
F32 = torch.float32  # the networks compute in float32 (their outputs / the losses may be float64)
#: one forward of a GVM or GLC network: 2 G2O layers + 3 MLP layers
FORWARD_STAGES = 5
#: a loss: the GLC, the GVM and the head after them
LOSS_STAGES = 2 * FORWARD_STAGES + 1
#: a gradient (and Adam's moments of it): the loss forward and backward (twice the forward)
GRAD_STAGES = 3 * LOSS_STAGES


def _env(track, rows, plant="kinematic", **kw):
    offsets = [[SteerOffset(offset_deg=math.degrees(OFFSETS[r]))] if OFFSETS[r] else [] for r in rows]
    params = make_perturbed_params(get_vehicle("tesla_model3"), offsets, len(rows))
    return TrackEnv(track, build_reference(track), make_plant(plant), params, seed=0, start_s_m=20.0, **kw)


def _learner(variant, E=1, seed=0, loss=GLCLoss, compile=False, **settings):
    """A fresh learner of ``variant``'s settings, any of them replaced by ``settings``."""
    v = {**GLC_VARIANTS[variant], **settings}
    torch.manual_seed(seed)
    gvm = GraphVehicleModel(bias=v["gvm_bias"], frame=v["gvm_frame"])
    glc = GraphLateralController(preview_steps=v["preview_steps"])
    return OnlineGLCLearner(gvm, glc, 0.1, num_learners=E, lr_glc=1e-3, glc_error=v["error"], desired=v["desired"],
                            lookahead_steps=v["lookahead_steps"], rate_weight=v["rate_weight"],
                            horizon_steps=v["horizon_steps"], horizon_loss=v["horizon_loss"],
                            rate_reduce=v["rate_reduce"], glc_loss=loss, compile=compile)


@pytest.fixture(scope="module")
def pretrained(stadium_track):
    """A briefly pre-trained learner per variant (non-zero Adam state, as in a run)."""
    env = _env(stadium_track, [0])
    stream = env.rollout(60, compose(StanleySine(), make_pid()), break_when_any_done=False)
    out = {}
    for variant in ("paper", "improved"):
        learner = _learner(variant)
        for _ in range(3):
            learner.train_step("gvm", stream)
        for _ in range(4):
            learner.train_step("glc", stream)
        learner.reset_optimizer("glc", 1e-4)  # the online rate (larger than a run's: the weights move visibly)
        out[variant] = learner
    return out


def _replicate(learner, E):
    """E copies of ``learner`` (its weights and Adam state)."""
    return learner.replicated(E)


def _drive(learner, track, rows, steps=STEPS, snapshot_at=ROUNDING_REGIME_UPDATES):
    """The learner (E = len(rows), or 1) drives env rows ``rows`` with online updates: its steering
    [steps, E], GLC losses [steps, E] and (weights, exp_avg, exp_avg_sq) per net after
    ``snapshot_at`` updates."""
    env = _env(track, rows)
    policy = compose(make_glc_policy(learner), make_pid())
    td = env.reset()
    steer, losses, snap = [], [], None
    for k in range(steps):
        td = env.step(policy(td))
        steer.append(td["steer_cmd_rad"].clone().numpy())
        losses.append(learner.update(td)["loss_glc"].numpy())
        if k + 1 == snapshot_at:
            snap = {net: (learner.weights[net].clone(), *(m.clone() for m in learner.optimizers[net].moments()))
                    for net in ("gvm", "glc")}
        td = step_mdp(td)
    return np.stack(steer), np.stack(losses), snap


@pytest.mark.parametrize("variant", ["paper", "improved"])
def test_batched_learners_equal_separate_runs(stadium_track, pretrained, variant):
    """Each row of an E = 3 learner drives and learns as a single learner on its condition.

    Two regimes (tests/numerics.py): short -- the weights and Adam state after
    ROUNDING_REGIME_UPDATES (3) updates under the rounding rule; outcomes -- the 30-step drive
    (steering, losses) against OUTCOME_RTOL (1e-3), while the three conditions' steering differs by
    > 1e-3 rad: a row mixed up with another, or one that does not learn, is still caught."""
    base = pretrained[variant]
    steer, losses, snap = _drive(_replicate(base, 3), stadium_track, [0, 1, 2])
    again = _drive(_replicate(base, 3), stadium_track, [0, 1, 2])
    np.testing.assert_array_equal(steer, again[0])  # the same computation repeated: exact
    assert np.ptp(steer[-1]) > 1e-3  # the three conditions drive differently
    k = ROUNDING_REGIME_UPDATES
    for e in range(3):
        s1, l1, snap1 = _drive(_replicate(base, 1), stadium_track, [e])
        assert_outcomes_close(steer[:, e], s1[:, 0], msg=f"row {e} steer")
        assert_outcomes_close(losses[:, e], l1[:, 0], msg=f"row {e} losses")
        for net in ("gvm", "glc"):
            (w, m, v), (w1, m1, v1) = (tuple(t[e] for t in snap[net]), tuple(t[0] for t in snap1[net]))
            assert_weights_close_across_paths(w, w1, exp_avg=m1, updates=k, grad_steps=GRAD_STAGES,
                                              lr=base.optimizers[net].lr, dtype=F32, msg=f"row {e} {net} weights")
            assert_close_across_paths(m, m1, steps=GRAD_STAGES + k, dtype=F32, msg=f"row {e} {net} exp_avg")
            assert_close_across_paths(v, v1, steps=2 * GRAD_STAGES + k, dtype=F32, msg=f"row {e} {net} exp_avg_sq")
        assert differs_across_paths(snap1["glc"][0][0], base.weights["glc"][0], steps=k, dtype=F32)  # it learned


@pytest.mark.parametrize("compiled", [False, pytest.param(True, marks=pytest.mark.skipif(
    not cxx_on_path(), reason="the compiled form needs a C++ compiler for torch.compile"))])
def test_stacked_adam_is_torch_optims_adam_per_learner(compiled):
    """StackedAdam's rows step as E torch.optim.Adam optimisers would, a learner that skips keeping
    its weights, moments and step count; both forms of the step (eager: the active rows only;
    compiled, as in the online step: every row, then the inactive put back, with the online step's
    inductor options; ~10 s to compile)."""
    from glc_torchrl.learning.stacked_adam import ADAM_GRAPH_OPTIONS, adam_step_

    step = torch.compile(adam_step_, dynamic=False, options=ADAM_GRAPH_OPTIONS) if compiled else adam_step_
    torch.manual_seed(0)
    E, P = 3, 50
    w = torch.randn(E, P)
    stacked = StackedAdam(w, 1e-2)
    refs = [torch.nn.Parameter(w[e].clone()) for e in range(E)]
    opts = [torch.optim.Adam([r], lr=1e-2) for r in refs]
    pattern = [[True, True, False], [False, True, False], [True, True, True], [True, False, True]]
    for active in pattern:
        g = torch.randn(E, P)
        step(w, g, stacked.state, torch.tensor(active))
        for e in range(E):
            if active[e]:
                refs[e].grad = g[e].clone()
                opts[e].step()
    assert stacked.steps.tolist() == [3, 3, 2]
    m, v = stacked.moments()
    for e in range(E):
        assert_close_across_paths(w[e], refs[e].detach(), steps=4, dtype=F32, scale=3.0, msg=f"row {e}")
        assert_close_across_paths(m[e], opts[e].state[refs[e]]["exp_avg"], steps=4, dtype=F32, scale=3.0)
        assert_close_across_paths(v[e], opts[e].state[refs[e]]["exp_avg_sq"], steps=4, dtype=F32, scale=9.0)
    # its state_dict is torch.optim.Adam's layout (a row that never stepped has no entry) and loads back
    fresh = StackedAdam(w.clone(), 1.0)
    fresh.load_state_dict(stacked.state_dict())
    assert fresh.lr == 1e-2 and torch.equal(fresh.steps, stacked.steps)
    assert torch.equal(fresh.moments()[1], stacked.moments()[1])


def _transition_rows(track, steps=4):
    env = _env(track, [0, 1, 2])
    return env.rollout(steps, compose(StanleySine(), make_pid()), break_when_any_done=False)  # [3, T]


def test_epsilon_gate_is_per_learner_and_a_gated_learner_keeps_its_adam_state(stadium_track, pretrained):
    base = pretrained["paper"]
    ro = _transition_rows(stadium_track)
    b = _replicate(base, 3)
    b.gvm_epsilon = torch.tensor([0.0, 1e3, 0.0], dtype=torch.float64)
    w0 = b.weights["gvm"].clone()
    m0, v0 = (t.clone() for t in b.optimizers["gvm"].moments())
    steps0 = b.optimizers["gvm"].steps.clone()
    out = b.update(ro[:, 1])
    assert out["gvm_updated"].tolist() == [True, False, True]
    m1, v1 = b.optimizers["gvm"].moments()
    assert torch.equal(b.weights["gvm"][1], w0[1]) and torch.equal(m1[1], m0[1]) and torch.equal(v1[1], v0[1])
    assert b.optimizers["gvm"].steps.tolist() == [int(steps0[0]) + 1, int(steps0[1]), int(steps0[2]) + 1]
    assert not torch.equal(b.weights["gvm"][0], w0[0])
    assert bool(out["glc_updated"][1])  # the GLC of the gated learner still learns
    # next update, no gate: learner 1 is one Adam step behind (its own bias correction) and equals
    # a single learner that skipped the first update
    b.gvm_epsilon.zero_()
    b.update(ro[:, 2])
    single = _replicate(base, 1)
    single.gvm_epsilon.fill_(1e3)
    single.update(ro[1:2, 1])
    single.gvm_epsilon.zero_()
    single.update(ro[1:2, 2])
    assert int(single.optimizers["gvm"].steps[0]) == int(b.optimizers["gvm"].steps[1])
    for net in ("gvm", "glc"):
        assert_weights_close_across_paths(b.weights[net][1], single.weights[net][0],
                                          exp_avg=single.optimizers[net].moments()[0][0], updates=2,
                                          grad_steps=GRAD_STAGES, lr=single.optimizers[net].lr, dtype=F32,
                                          msg=f"gated row {net}")


@pytest.mark.parametrize("where", ["pose", "next_speed", "mask"])
def test_nan_or_masked_row_leaves_only_that_learner_unchanged(stadium_track, pretrained, where):
    base = pretrained["improved"]
    ro = _transition_rows(stadium_track)[:, 1].clone()  # [3]
    if where == "pose":
        ro["pose"][1, 0] = float("nan")  # both losses leave row 1 out
    elif where == "next_speed":
        ro["next", "speed_m_s"][1] = float("nan")  # only the GVM loss leaves it out
    else:
        ro.set(("collector", "mask"), torch.tensor([True, False, True]))
    b = _replicate(base, 3)
    w0 = {net: b.weights[net].clone() for net in ("gvm", "glc")}
    st0 = {net: (b.optimizers[net].steps.clone(), *(t.clone() for t in b.optimizers[net].moments()))
           for net in ("gvm", "glc")}
    out = b.update(ro)
    for net in ("gvm", "glc"):
        assert torch.isfinite(b.weights[net]).all()
    skipped = ("gvm",) if where == "next_speed" else ("gvm", "glc")
    for net in skipped:
        steps, m, v = st0[net]
        assert torch.equal(b.weights[net][1], w0[net][1]) and not bool(out[f"{net}_updated"][1])
        assert int(b.optimizers[net].steps[1]) == int(steps[1])
        assert torch.equal(b.optimizers[net].moments()[0][1], m[1])
    if where == "next_speed":
        assert not torch.equal(b.weights["glc"][1], w0["glc"][1]) and bool(out["glc_updated"][1])
        assert math.isnan(float(out["gvm_position_rmse_m"][1]))
    else:
        assert float(out["loss_glc"][1]) == 0.0
    for e in (0, 2):  # the other learners step as if alone
        single = _replicate(base, 1)
        single.update(ro[e:e + 1])
        for net in ("gvm", "glc"):
            assert_weights_close_across_paths(b.weights[net][e], single.weights[net][0],
                                              exp_avg=single.optimizers[net].moments()[0][0], updates=1,
                                              grad_steps=GRAD_STAGES, lr=single.optimizers[net].lr, dtype=F32,
                                              msg=f"row {e} {net}")


def test_policy_rows_and_run_stats(stadium_track, pretrained):
    base = pretrained["improved"]
    b = _replicate(base, 3)
    with torch.no_grad():
        b.weights["glc"][1] += 0.05 * torch.randn(b.weights["glc"].shape[1])
    pol, ref = make_glc_policy(b), make_glc_policy(base)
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
    one = OnlineGLCLearner(b.network("gvm", 1), b.network("glc", 1), 0.1, **base.settings)
    assert_close_across_paths(make_glc_policy(one)(td[:1].clone())["steer_cmd_rad"][0], steer[1],
                              steps=FORWARD_STAGES, dtype=F32, msg="row 1")
    # the run-loop wrapper: rows stop learning after their done; stats per row and overall
    wrapper = OnlineLearningPolicy(pol, b, settings={"variant": "improved"})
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
    assert stats["timing"]["glc_inference_ms_p50"] > 0 and stats["timing"]["online_update_ms_p50"] > 0
    assert stats["gvm"]["position_rmse_m"] > 0


def test_checkpoint_of_e_learners_round_trips_and_loads_into_one(stadium_track, pretrained, tmp_path):
    b = _replicate(pretrained["improved"], 3)
    b.update(_transition_rows(stadium_track)[:, 1])
    torch.save(b.state_dict(), tmp_path / "b.pt")
    c = _replicate(pretrained["improved"], 3)
    c.load_state_dict(torch.load(tmp_path / "b.pt"))
    for net in ("gvm", "glc"):
        assert torch.equal(c.weights[net], b.weights[net])
        assert torch.equal(c.optimizers[net].moments()[1], b.optimizers[net].moments()[1])
        assert torch.equal(c.optimizers[net].steps, b.optimizers[net].steps)
    one = _learner("improved")
    one.load_state_dict(torch.load(tmp_path / "b.pt"), load_optimizers=False)  # learner 0's networks
    assert torch.equal(one.weights["glc"][0], b.weights["glc"][0])


# ------------------------------------------------------------------------------------------------
# a new loss: written once, in a subclass of the LossModule, and the same on every path

class ToyLoss(GLCLoss):
    """A toy GLC error (this file only): e_c along the car's heading at the desired point, halved."""

    def position_error(self, desired, X_hat):
        e = desired[..., :2] - X_hat[..., :2]
        psi = desired[..., 2]
        return (0.5 * (torch.cos(psi) * e[..., 0] + torch.sin(psi) * e[..., 1])).unsqueeze(-1)


def _toy_runs(track, compile_):
    """(E = 1, E = 4 on four copies of the same rows, ``compile_``-d E = 1): weights after 3 updates."""
    ro = _env(track, [0]).rollout(4, compose(StanleySine(), make_pid()), break_when_any_done=False)
    runs = []
    for E, comp in ((1, False), (4, False), (1, compile_)):
        learner = _learner("improved", E=E, loss=ToyLoss, compile=comp)
        for k in range(3):
            learner.update(ro[:, k].expand(E) if E > 1 else ro[:, k])
        runs.append(learner)
    return runs


def _assert_toy_runs_agree(runs, msg):
    one, four, other = runs
    assert differs_across_paths(one.weights["glc"][0], _learner("improved").weights["glc"][0], steps=3,
                                dtype=F32)  # it learned
    for net in ("gvm", "glc"):
        m = one.optimizers[net].moments()[0][0]
        lr = one.optimizers[net].lr
        for e in range(4):
            assert_weights_close_across_paths(four.weights[net][e], one.weights[net][0], exp_avg=m, updates=3,
                                              grad_steps=GRAD_STAGES, lr=lr, dtype=F32, msg=f"E=4 row {e} {net}")
        assert_weights_close_across_paths(other.weights[net][0], one.weights[net][0], exp_avg=m, updates=3,
                                          grad_steps=GRAD_STAGES, lr=lr, dtype=F32, msg=f"{msg} {net}")


def test_a_toy_glc_error_runs_alike_for_one_and_four_learners(stadium_track):
    """A new error function is one method of a GLCLoss subclass; E = 1 and E = 4 learners (and the
    eager fallback of a failed compile) run it alike, and it differs from the built-in errors."""
    runs = _toy_runs(stadium_track, False)
    _assert_toy_runs_agree(runs, "E=1 again")
    plain = _learner("improved")
    ro = _env(stadium_track, [0]).rollout(2, compose(StanleySine(), make_pid()), break_when_any_done=False)
    assert not torch.equal(plain.update(ro[:, 0])["loss_glc"], runs[0].evaluate("glc", ro[:, 0])["loss_glc"])


@pytest.mark.slow
def test_a_toy_glc_error_compiled_equals_eager(stadium_track):
    """The same through torch.compile (the online step's default where a C++ compiler exists)."""
    runs = _toy_runs(stadium_track, True)
    assert all(c.failed is None for c in runs[2].compiled.values()), {k: c.failed for k, c in runs[2].compiled.items()}
    _assert_toy_runs_agree(runs, "compiled")


#: the closed-loop rollout (the GLC re-evaluated at each predicted state) with its peak rate term,
#: at a short horizon to keep the compile short
CLOSED_LOOP = dict(horizon_loss="closed_loop", horizon_steps=2, lookahead_steps=2.0, rate_reduce="max")


@pytest.mark.slow
@pytest.mark.parametrize("E,settings", [(1, {}), (3, {}), pytest.param(1, CLOSED_LOOP, id="1-closed_loop"),
                                        pytest.param(3, {**CLOSED_LOOP, "preview_steps": (3.0, 6.0)}, id="3-preview")])
def test_compiled_gradients_equal_eager_gradients(stadium_track, E, settings):
    """One call of the compiled online step against the eager one, gradients element by element,
    for one learner and for three (a toy error: the GLC loss of a subclass), and for the closed-loop
    rollout. Weights after Adam cannot show a wrong gradient (Adam's first steps are about lr x
    sign(g)); the first moment after a first step can: it is (1 - beta1) g. One network steps at a
    time (``trained``), so both paths take the GLC gradient through the same GVM."""
    ro = _env(stadium_track, list(range(E)) if E > 1 else [0]).rollout(
        3, compose(StanleySine(), make_pid()), break_when_any_done=False)
    eager = _learner("improved", E=E, loss=ToyLoss, **settings)
    comp = _learner("improved", E=E, loss=ToyLoss, compile=True, **settings)
    batch = ro[:, 2:3] if E > 1 else ro[:, 2]
    rows = eager._rows(batch, None)
    for net, trained in (("gvm", [True, False]), ("glc", [False, True])):
        outs, grads = [], []
        for learner in (eager, comp):
            w = {n: eager.weights[n].clone() for n in NETS}
            adam = {n: {k: v.clone() if k == "lr" else torch.zeros_like(v) for k, v in eager.optimizers[n].state.items()}
                    for n in NETS}  # fresh moments: exp_avg after the step is (1 - beta1) g
            outs.append(learner._fns["update"](w["gvm"], w["glc"], adam["gvm"], adam["glc"], rows, eager.gvm_epsilon,
                                               torch.tensor(trained)))
            grads.append(adam[net]["exp_avg"] / (1 - BETAS[0]))
        assert comp.compiled["update"].failed is None, comp.compiled["update"].failed
        (out_e, out_c), (g_e, g_c) = outs, grads
        assert bool(out_e[f"{net}_updated"].all()) and torch.equal(out_c[f"{net}_updated"], out_e[f"{net}_updated"])
        # the closed loop evaluates the GLC and the GVM once per rollout step
        h = settings.get("horizon_steps", 1) if net == "glc" else 1
        for e in range(E):
            assert_close_across_paths(g_c[e], g_e[e], steps=h * GRAD_STAGES + 1, dtype=F32,
                                      scale=float(g_e[e].abs().max()), msg=f"{net} gradient of learner {e}")
        assert_close_across_paths(out_c[net][f"loss_{net}"], out_e[net][f"loss_{net}"], steps=h * LOSS_STAGES,
                                  dtype=F32)


class _Scaled:
    """A stand-in for a learner: a compiled method that reads a setting of its object."""

    def __init__(self, k):
        self.k = k

    def f(self, x):
        return torch.sin(x) * self.k


@pytest.mark.skipif(not any(shutil.which(c) for c in ("g++", "c++", "clang++")), reason="no C++ compiler")
def test_compiled_functions_of_two_learners_never_share_graphs():
    """The compiled functions keep only their input guards (tensor shapes, grad mode), so they are
    each object's own: two objects with other settings and equal input shapes get their own
    graphs, and a new shape compiles anew."""
    a, b = _Scaled(2.0), _Scaled(3.0)
    ca, cb = MaybeCompiled(a.f, a.f, "a"), MaybeCompiled(b.f, b.f, "b")
    x = torch.linspace(-1.0, 1.0, 5)
    assert_close_across_paths(ca(x), 2.0 * torch.sin(x), steps=2)
    assert_close_across_paths(cb(x), 3.0 * torch.sin(x), steps=2)
    y = torch.linspace(-1.0, 1.0, 7, dtype=torch.float64)
    assert cb(y).shape == (7,) and cb(y).dtype == torch.float64
    assert_close_across_paths(cb(y), 3.0 * torch.sin(y), steps=2)
    assert ca.failed is None and cb.failed is None


def test_a_function_s_inductor_options_are_part_of_its_key_and_the_update_carries_adam_s(tmp_path, monkeypatch):
    """Options over INDUCTOR_OPTIONS name another file (a graph compiled with other options is never
    loaded for it); the learner's update is compiled with ADAM_GRAPH_OPTIONS, its policy without."""
    from glc_torchrl.learning.stacked_adam import ADAM_GRAPH_OPTIONS

    monkeypatch.setenv("GLC_COMPILE_CACHE", str(tmp_path))
    a = _Scaled(2.0)
    plain = MaybeCompiled(a.f, a.f, "toy", cache_key="k=2")
    tuned = MaybeCompiled(a.f, a.f, "toy", cache_key="k=2", options=ADAM_GRAPH_OPTIONS)
    assert plain._path("sig") != tuned._path("sig")
    assert tuned._path("sig") == MaybeCompiled(a.f, a.f, "toy", cache_key="k=2", options=dict(ADAM_GRAPH_OPTIONS))._path("sig")
    learner = OnlineGLCLearner(GraphVehicleModel(), GraphLateralController(), 0.1, compile=True)
    assert learner.compiled["update"].options == ADAM_GRAPH_OPTIONS and learner.compiled["steer"].options == {}


@pytest.mark.slow  # four small compiles, ~40 s
@pytest.mark.skipif(not cxx_on_path(), reason="no C++ compiler")
def test_compiled_functions_on_disk_load_in_a_new_object_and_miss_on_another_key(tmp_path, monkeypatch):
    """MaybeCompiled(cache_key=...) compiles ahead of time and saves the function; another object
    with the same key loads it (no compiling); another key, another shape or a broken file compile
    anew; GLC_COMPILE_CACHE=off writes nothing."""
    monkeypatch.setenv("GLC_COMPILE_CACHE", str(tmp_path))
    x = torch.linspace(-1.0, 1.0, 5)
    a = _Scaled(2.0)
    ca = MaybeCompiled(a.f, a.f, "toy", cache_key="k=2")
    assert_close_across_paths(ca(x), 2.0 * torch.sin(x), steps=2)
    files = sorted(tmp_path.glob("toy-*.pt"))
    assert len(files) == 1 and ca.loaded == 0 and ca.failed is None
    b = _Scaled(2.0)
    cb = MaybeCompiled(b.f, b.f, "toy", cache_key="k=2")
    assert_close_across_paths(cb(x), 2.0 * torch.sin(x), steps=2)
    assert cb.loaded == 1 and sorted(tmp_path.glob("toy-*.pt")) == files
    y = torch.linspace(-1.0, 1.0, 7, dtype=torch.float64)  # another shape and dtype: a file of its own
    assert_close_across_paths(cb(y), 2.0 * torch.sin(y), steps=2)
    assert_close_across_paths(cb(x), 2.0 * torch.sin(x), steps=2)  # back to the first, kept in memory
    assert len(list(tmp_path.glob("toy-*.pt"))) == 2
    c = _Scaled(3.0)  # another setting is another key: never the k=2 graph
    cc = MaybeCompiled(c.f, c.f, "toy", cache_key="k=3")
    assert_close_across_paths(cc(x), 3.0 * torch.sin(x), steps=2)
    assert cc.loaded == 0 and len(list(tmp_path.glob("toy-*.pt"))) == 3
    for f in files:
        f.write_bytes(b"not a compiled function")
    d = _Scaled(2.0)
    cd = MaybeCompiled(d.f, d.f, "toy", cache_key="k=2")
    with pytest.warns(RuntimeWarning, match="did not load"):
        assert_close_across_paths(cd(x), 2.0 * torch.sin(x), steps=2)
    assert cd.loaded == 0 and cd.failed is None
    off = tmp_path / "off"
    monkeypatch.setenv("GLC_COMPILE_CACHE", "off")
    monkeypatch.setenv("GLC_CACHE_DIR", str(off))
    e = _Scaled(2.0)
    ce = MaybeCompiled(e.f, e.f, "toy", cache_key="k=2")
    assert_close_across_paths(ce(x), 2.0 * torch.sin(x), steps=2)
    assert ce.loaded == 0 and not off.exists()


def test_compile_failure_falls_back_to_eager_with_one_warning(stadium_track, monkeypatch):
    ro = _env(stadium_track, [0]).rollout(3, compose(StanleySine(), make_pid()), break_when_any_done=False)
    eager, comp = _learner("improved"), _learner("improved", compile=True)

    def fail(*_, **__):
        raise RuntimeError("no C++ compiler (test)")

    for c in comp.compiled.values():
        c.compiled = fail
    monkeypatch.setattr(torch, "compile", fail)  # compiling ahead of time (the disk cache's) fails too
    with pytest.warns(RuntimeWarning, match="compiling the online update failed"):  # (and "ahead of time")
        for k in range(2):
            a, b = eager.update(ro[:, k]), comp.update(ro[:, k])
    assert isinstance(comp.compiled["update"].failed, RuntimeError)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        comp.update(ro[:, 2])  # warned once
    assert torch.equal(a["loss_glc"], b["loss_glc"])  # the eager fallback is the eager path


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
            "controller=glc", "controller.compile=false", "track=file", f"track.path={csv}", "run=quick", f"run.batch_size={batch}",
            "run.max_steps=120", "logger=results_only", "controller.pretrain_steps=400",
            "controller.pretrain_gvm_steps=30", "controller.pretrain_glc_steps=100",
            "controller.pretrain_dither_steps=400", "controller.pretrain_finetune_dither_steps=30",
            "controller.pretrain_finetune_gvm_steps=3", "controller.pretrain_closed_loop_steps=20", *overrides])


@pytest.mark.slow  # 30 s; tests/test_run.py's batched-rows test covers rows against single runs at 60 steps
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


