"""Pre-training (envs/pretraining.py): the predetermined excitation drive, the GVM as a plant, and
the GLC's pre-training in the GVM's closed loop (the paper's Sec. IV)."""
import copy

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from envs.builders import make_perturbed_params
from envs.plants import make_plant
from envs.plants.gvm import GVMPlant
from envs.pretraining import fit_gvm, pretrain_glc_closed_loop, pretrain_on_plant, record_dither, record_excitation
from envs.track_env import TrackEnv
from glc_torchrl.controllers.excitation import SHAPES, ExcitationDrive, excitation_schedule
from glc_torchrl.controllers.glc import GLC_VARIANTS, GraphLateralController, OnlineGLCLearner
from glc_torchrl.models.graphs import gvm_inputs_from_td
from glc_torchrl.models.gvm import GraphVehicleModel
from glc_torchrl.objectives import state_from_td
from glc_torchrl.reference import build_reference
from glc_torchrl.vehicles import get_vehicle

DT = 0.1


def _params(n=1):
    return make_perturbed_params(get_vehicle("tesla_model3"), "none", n)


def _learner(seed=0):
    v = GLC_VARIANTS["improved"]
    torch.manual_seed(seed)
    gvm = GraphVehicleModel(bias=True, frame="body")
    return OnlineGLCLearner(gvm, GraphLateralController(), DT, lr_glc=1e-3, glc_error="lateral",
                            desired=v["desired"], lookahead_steps=v["lookahead_steps"], rate_weight=v["rate_weight"],
                            horizon_steps=v["horizon_steps"])


def test_schedule_is_seeded_bounded_and_has_every_shape():
    a1, v1 = excitation_schedule(400, DT, seed=3, segment_s=8.0, accel_m_s2=(0.3, 2.0), speed_scale=(0.5, 1.0))
    a2, v2 = excitation_schedule(400, DT, seed=3, segment_s=8.0, accel_m_s2=(0.3, 2.0), speed_scale=(0.5, 1.0))
    a3, _ = excitation_schedule(400, DT, seed=4)
    assert np.array_equal(a1, a2) and np.array_equal(v1, v2) and not np.array_equal(a1, a3)
    assert a1.shape == v1.shape == (400,)
    assert np.abs(a1).max() <= 2.0 + 1e-12 and np.abs(a1).max() > 0.3
    assert v1.min() >= 0.5 and v1.max() <= 1.0
    seg = 80  # 8 s at 0.1 s: five segments, the four shapes then a step again
    assert len(SHAPES) == 4
    step = a1[:seg]  # +a for the first half, -a for the second (inside the ramps)
    assert step[10:35].min() > 0 and step[45:70].max() < 0
    # every segment starts and ends at rest
    assert all(abs(a1[i * seg]) < 1e-12 for i in range(5))
    # the chirp's zero crossings come faster at the end than at the start
    chirp = a1[2 * seg:3 * seg]
    zc = np.flatnonzero(np.diff(np.sign(chirp[1:-1])) != 0)
    assert len(zc) >= 4 and np.diff(zc)[-1] < np.diff(zc)[0]
    with pytest.raises(ValueError, match="excitation"):
        excitation_schedule(0, DT)


def test_excitation_drive_adds_the_schedule_to_stanley_and_scales_the_speed(stadium_track):
    env = TrackEnv(stadium_track, build_reference(stadium_track), make_plant("kinematic"), _params(2), seed=0,
                   start_s_m=20.0)
    drive = ExcitationDrive(100, DT, seed=0)
    ro = env.rollout(100, drive, break_when_any_done=True)
    assert set(drive.out_keys) <= set(ro.keys())
    # the observation keeps the env's reference speed (the scaled one only reaches the PID)
    ref = build_reference(stadium_track).speed(ro["frenet_s_m"])
    assert torch.allclose(ro["ref_speed_m_s"], ref)
    # the car stays on the stadium and the excitation moves the steer away from plain Stanley's
    assert not bool(ro["next", "terminated"].any())
    from glc_torchrl.controllers import make_stanley

    st = make_stanley()(ro[:, 10:60].clone())["steer_cmd_rad"]
    assert (ro["steer_cmd_rad"][:, 10:60] - st).abs().max() > 1e-3


def test_gvm_plant_env_passes_specs_and_steps_as_the_gvm_predicts(stadium_track):
    gvm = _learner().gvm
    with torch.no_grad():  # a non-trivial GVM (the zero-initialised last layer would make it the prior)
        for p in gvm.mlp[-1].parameters():
            p.normal_(0.0, 0.01)
    plant = GVMPlant(gvm)
    env = TrackEnv(stadium_track, build_reference(stadium_track), plant, _params(2), seed=0, start_s_m=20.0)
    check_env_specs(env, seed=0)
    td = env.reset()
    td.set("steer_cmd_rad", torch.tensor([0.02, -0.03], dtype=torch.float64))
    td.set("throttle", torch.tensor([0.3, 0.0], dtype=torch.float64))
    td.set("brake", torch.tensor([0.0, 0.1], dtype=torch.float64))
    out = env.step(td.clone())
    x, ea = gvm_inputs_from_td(td, td["steer_cmd_rad"], td["throttle"], DT, dtype=torch.float32)
    X_hat, _ = gvm(x, ea, state_from_td(td), td["steer_cmd_rad"], td["throttle"], td["brake"], td["params"],
                           DT)
    assert torch.allclose(state_from_td(out["next"]), X_hat, atol=1e-12)
    assert not torch.allclose(X_hat, GraphVehicleModel.prior(state_from_td(td), td["steer_cmd_rad"], td["throttle"],
                                                             td["brake"], td["params"], DT))
    with pytest.raises(ValueError, match="needs the observation"):
        plant.step(td["plant_state"], torch.zeros(2, 3, dtype=torch.float64), td["params"], DT)


def test_fit_gvm_lowers_its_loss_and_closed_loop_pretraining_moves_only_the_glc(stadium_track, monkeypatch):
    import envs.pretraining as pre

    monkeypatch.setattr(pre, "generate_procedural_track", lambda seed: stadium_track)
    plant = make_plant("kinematic")
    stream = torch.cat([record_excitation(plant, _params(), DT, 60, track_seed=1),
                        record_dither(plant, _params(), DT, 40, track_seed=1)])
    assert stream.shape == (100,)
    learner = _learner()
    before = float(learner.evaluate("gvm", stream)["loss_gvm"][0])
    (after,) = fit_gvm(learner, stream, steps=20, batch_size=32)
    assert after < before
    gvm0 = copy.deepcopy(learner.gvm.state_dict())
    glc0 = torch.cat([p.detach().reshape(-1).clone() for p in learner.glc.parameters()])
    (stats,) = pretrain_glc_closed_loop(learner, _params(), DT, 25, track_seed=2, lr_glc=1e-3)
    assert stats["steps"] == 25 and stats["resets"] + stats["laps"] >= 0 and np.isfinite(stats["rmse_m"])
    assert all(torch.equal(gvm0[k], v) for k, v in learner.gvm.state_dict().items())  # the GVM is frozen
    glc1 = torch.cat([p.detach().reshape(-1) for p in learner.glc.parameters()])
    assert not torch.equal(glc0, glc1)
    assert learner.train_gvm  # restored after the closed loop
    # same seed, same result
    again = _learner()
    fit_gvm(again, stream, steps=20, batch_size=32)
    pretrain_glc_closed_loop(again, _params(), DT, 25, track_seed=2, lr_glc=1e-3)
    assert torch.equal(glc1, torch.cat([p.detach().reshape(-1) for p in again.glc.parameters()]))


def test_finetune_gvm_fits_the_laps_with_its_own_optimiser_and_records_them(stadium_track, monkeypatch):
    """Stage 1b: a fresh Adam at pretrain_finetune_lr_gvm on the dither lap plus a second dithered
    drive (procedural circuit + 1); 0 steps: nothing."""
    from types import SimpleNamespace

    import envs.pretraining as pre

    circuits = []
    monkeypatch.setattr(pre, "generate_procedural_track", lambda seed: circuits.append(seed) or stadium_track)
    plant = make_plant("kinematic")
    dither = record_dither(plant, _params(), DT, 40, track_seed=1)
    cfg = SimpleNamespace(seed=0, pretrain_track_seed=1, pretrain_finetune_dither_steps=30,
                          pretrain_finetune_gvm_steps=15, pretrain_finetune_lr_gvm=1e-3, pretrain_gvm_batch=16)
    learner = _learner()
    gvm0 = copy.deepcopy(learner.gvm.state_dict())
    (out,) = pre.finetune_gvm(learner, cfg, plant, _params(), DT, [dither])
    assert circuits[-1] == 2 and out["finetune_transitions"] == 70
    opt = learner.optimizers["gvm"]  # a fresh Adam at the fine-tune rate, stepped 15 times
    assert opt.lr == 1e-3 and int(opt.steps[0]) == 15
    assert not all(torch.equal(gvm0[k], v) for k, v in learner.gvm.state_dict().items())
    assert np.isfinite(out["finetune_gvm_position_rmse_m"]) and np.isfinite(out["finetune_prior_position_rmse_m"])
    assert out["finetune_loss_gvm"] < float(_learner().evaluate("gvm", torch.cat([dither, record_dither(
        plant, _params(), DT, 30, track_seed=2, seed=1)]))["loss_gvm"][0])
    # same seed, same weights; zero steps: no change and no recording
    again = _learner()
    pre.finetune_gvm(again, cfg, plant, _params(), DT, [dither])
    assert all(torch.equal(learner.gvm.state_dict()[k], v) for k, v in again.gvm.state_dict().items())
    idle = _learner()
    n = len(circuits)
    assert pre.finetune_gvm(idle, SimpleNamespace(**{**vars(cfg), "pretrain_finetune_gvm_steps": 0}), plant,
                            _params(), DT, [dither]) == [{"finetune_transitions": 0}]
    assert len(circuits) == n and all(torch.equal(gvm0[k], v) for k, v in idle.gvm.state_dict().items())


def test_seeds_pretrained_in_one_batched_learner_are_the_single_seed_learners(stadium_track, monkeypatch):
    """``pretrain_learner(..., seeds=[3, 5])`` on two learners (initialised with seeds 3 and 5) is
    what two single pre-trainings of controller.seed = 3 and 5 give: per seed its own data and
    minibatch draws, every stage batched (to the outcome rule: many Adam steps amplify rounding)."""
    from types import SimpleNamespace

    import envs.pretraining as pre

    from numerics import assert_outcomes_close

    monkeypatch.setattr(pre, "generate_procedural_track", lambda seed: stadium_track)
    plant = make_plant("kinematic")
    cfg = SimpleNamespace(seed=0, pretrain_track_seed=1, pretrain_steps=40, pretrain_dither_steps=30,
                          pretrain_gvm_steps=3, pretrain_gvm_batch=16, pretrain_lr_gvm=1e-3,
                          pretrain_finetune_dither_steps=20, pretrain_finetune_gvm_steps=2,
                          pretrain_finetune_lr_gvm=3e-4, pretrain_glc_steps=2, pretrain_lr_glc=1e-3,
                          pretrain_closed_loop_steps=10, pretrain_closed_loop_lr_glc=1e-5)
    seeds = (3, 5)
    singles = {}
    for sd in seeds:
        learner = _learner(sd)
        singles[sd] = (learner, pre.pretrain_learner(learner, SimpleNamespace(**{**vars(cfg), "seed": sd}), plant,
                                                     _params(), DT))
    batched = OnlineGLCLearner.concat([_learner(sd) for sd in seeds])
    outs = pre.pretrain_learner(batched, cfg, plant, _params(), DT, seeds=list(seeds))
    assert [o["seed"] for o in outs] == list(seeds) and outs[0]["batched_seeds"] == list(seeds)
    counts = ("transitions", "finetune_transitions", "closed_loop_steps", "closed_loop_resets", "closed_loop_laps")
    figures = ("loss_gvm", "gvm_position_rmse_m", "prior_position_rmse_m", "finetune_loss_gvm",
               "finetune_gvm_position_rmse_m", "closed_loop_max_lateral_error_m", "closed_loop_rmse_m")
    for e, sd in enumerate(seeds):
        learner, single = singles[sd]
        assert {k: outs[e][k] for k in counts} == {k: single[k] for k in counts}
        assert_outcomes_close({k: outs[e][k] for k in figures}, {k: single[k] for k in figures}, msg=f"seed {sd}")
        for net in ("gvm", "glc"):
            assert_outcomes_close(batched.weights[net][e].numpy(), learner.weights[net][0].numpy(),
                                  msg=f"seed {sd} {net} weights")
    assert outs[0]["loss_gvm"] != outs[1]["loss_gvm"]  # two seeds: two data sets, two networks
    # one learner of a batched one is its checkpoint: rows([e]) keeps its weights and Adam state
    one = batched.rows([1])
    assert one.E == 1 and torch.equal(one.weights["glc"][0], batched.weights["glc"][1])
    assert torch.equal(one.optimizers["glc"].state["exp_avg"][0], batched.optimizers["glc"].state["exp_avg"][1])


def test_the_deployment_loop_on_the_plant_trains_both_networks_and_is_off_at_zero_steps(stadium_track, monkeypatch):
    """Stage 4 (``pretrain_on_plant``): the GLC drives the plant and both networks learn at the
    given rates, the learner's ``train_gvm`` restored after; 0 steps changes nothing. In
    ``pretrain_learner`` it runs only where ``pretrain_plant_steps`` > 0 (its figures
    ``plant_drive_*``)."""
    from types import SimpleNamespace

    import envs.pretraining as pre

    monkeypatch.setattr(pre, "generate_procedural_track", lambda seed: stadium_track)
    plant = make_plant("kinematic")
    learner = _learner(0)
    before = {n: learner.weights[n].clone() for n in ("gvm", "glc")}
    assert pretrain_on_plant(learner, plant, _params(), DT, 0, track_seed=3, lr_gvm=1e-3, lr_glc=1e-3)[0]["steps"] == 0
    assert all(torch.equal(learner.weights[n], before[n]) for n in before)
    learner.train_gvm = False  # the stage trains the GVM whatever the flag, and restores it
    stats = pretrain_on_plant(learner, plant, _params(), DT, 30, track_seed=3, lr_gvm=1e-3, lr_glc=1e-3)
    assert learner.train_gvm is False
    # an untrained GLC may leave the circuit: reset, and the learning goes on
    assert stats[0]["steps"] == 30 and stats[0]["resets"] >= 0 and np.isfinite(stats[0]["max_lateral_error_m"])
    assert all(not torch.equal(learner.weights[n], before[n]) for n in before)

    base = dict(seed=0, pretrain_track_seed=1, pretrain_steps=40, pretrain_dither_steps=30, pretrain_gvm_steps=2,
                pretrain_gvm_batch=16, pretrain_lr_gvm=1e-3, pretrain_finetune_dither_steps=20,
                pretrain_finetune_gvm_steps=1, pretrain_finetune_lr_gvm=3e-4, pretrain_glc_steps=1, pretrain_lr_glc=1e-3,
                pretrain_closed_loop_steps=5, pretrain_closed_loop_lr_glc=1e-5, lr_gvm=1e-5, lr_glc=1e-5)
    off = pre.pretrain_learner(_learner(0), SimpleNamespace(**base, pretrain_plant_steps=0), plant, _params(), DT)
    assert not any(k.startswith("plant_drive_") for k in off)
    on = pre.pretrain_learner(_learner(0), SimpleNamespace(**base, pretrain_plant_steps=12), plant, _params(), DT)
    assert on["plant_drive_steps"] == 12 and on["plant_drive_max_lateral_error_m"] is not None
