"""Perturbations: schema, timeline and mechanism of every kind; each acts where it should and nowhere
else (before its onset, on what the controller believes); presets D1 / D2 equal the plain edits
they replace; CLI composition of kinds, presets and lists."""
from __future__ import annotations

import math

import pytest
import torch
from torchrl.envs.utils import step_mdp
from hydra import compose, initialize_config_dir

import glc_torchrl.config  # noqa: F401
from envs.builders import make_perturbed_params
from envs.perturbations import (
    KINDS, PerturbationError, from_config, label_of, preset_names, resolve_name, rows_from_spec, weight,
)
from envs.perturbations.actuator_delay import ActuatorDelay
from envs.perturbations.friction import Friction
from envs.perturbations.mass import Mass
from envs.perturbations.sensor_bias import SensorBias
from envs.perturbations.sensor_noise import SensorNoise
from envs.perturbations.steer_offset import SteerOffset
from envs.perturbations.steer_rate_limit import SteerRateLimit
from envs.plants import make_plant
from envs.run_checks import check_run_config
from envs.track_env import TRUTH_KEYS, TrackEnv, true_values
from glc_torchrl.reference import build_reference
from glc_torchrl.validation import ConfigValueError, field_range, numeric_fields
from glc_torchrl.vehicles import get_vehicle, make_params
from conftest import ROOT
from test_run_safety import _outside

F64 = torch.float64
DT = 0.1


def _compose(overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        return compose(config_name="config", overrides=overrides)


def _env(track, rows, plant="kinematic", params=None, **kw):
    params = params if params is not None else make_perturbed_params(get_vehicle("tesla_model3"), rows, len(rows))
    return TrackEnv(track, build_reference(track), make_plant(plant), params, seed=0, start_s_m=20.0, **kw)


def _open_loop(env, steer, steps, throttle=0.3):
    """Rows driven by fixed commands (``steer(k) -> [B]``); the stacked next-observations [B, steps]."""
    B = env.batch_size[0]
    td = env.reset()
    out = []
    for k in range(steps):
        td.update({"steer_cmd_rad": steer(k).to(F64).expand(B).clone(), "throttle": torch.full((B,), throttle, dtype=F64),
                   "brake": torch.zeros(B, dtype=F64)})
        td = step_mdp(env.step(td))  # the next observation, with the params it carries
        out.append(td.clone())
    return torch.stack(out, dim=1)


# ---------------------------------------------------------------------- schema, presets, timeline
def test_presets_are_kinds_with_settings():
    assert {"none", "D1", "D1neg", "D2", "pose_noise"} <= set(preset_names())
    assert resolve_name("none") == []
    assert resolve_name("D1") == [SteerOffset(offset_deg=2.5)] and SteerOffset.channel == "action"
    assert resolve_name("D1neg") == [SteerOffset(offset_deg=-2.5)]
    assert resolve_name("D2") == [Friction(scale=0.5)] and Friction.channel == "dynamics"
    assert resolve_name("pose_noise") == [SensorNoise(pose_std_m=0.05, heading_std_rad=0.005)]
    assert SensorNoise.channel == SensorBias.channel == "observation"
    assert {"steer_offset", "friction", "mass", "actuator_delay", "steer_rate_limit", "sensor_noise",
            "sensor_bias"} <= set(KINDS)
    with pytest.raises(PerturbationError, match="unknown perturbation 'D3'.*presets: .*D1.*kinds: .*friction"):
        resolve_name("D3")


@pytest.mark.parametrize("kind,settings,needle", [
    ("friction", {"scale": 0.0}, "scale = 0.0 is out of range: must be in [0.05, 2]"),
    ("friction", {"scael": 0.6}, "unknown setting(s) 'scael'; its settings: onset_s, ramp_s, end_s, scale"),
    ("steer_offset", {"offset_deg": 45}, "offset_deg = 45.0 is out of range"),
    ("actuator_delay", {"delay_s": -0.1}, "delay_s = -0.1"),
    ("mass", {"scale": float("nan")}, "scale"),
    ("friction", {"onset_s": 10, "end_s": 5}, "end_s = 5.0 must be after onset_s = 10.0"),
    ("friction", {"ramp_s": -1}, "ramp_s = -1.0 is out of range"),
    ("friction", {"scale": "half"}, "scale = 'half' is not a number"),
])
def test_bad_settings_are_refused_by_name(kind, settings, needle):
    with pytest.raises(PerturbationError, match=f"perturbation {kind}.*") as e:
        KINDS[kind].from_settings(settings)
    assert needle in str(e.value)


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_every_setting_of_every_kind_declares_a_range_and_refuses_values_outside(kind):
    cls = KINDS[kind]
    for name, f, _tp in numeric_fields(cls):
        rng = field_range(f)
        assert rng is not None, f"{kind}.{name} has no declared range"
        assert f.default is None or rng.contains(f.default), f"{kind}.{name}: default out of range"
        for bad in _outside(rng, is_int=False):
            with pytest.raises(PerturbationError, match=f"perturbation {kind}: {name} = "):
                cls.from_settings({name: bad})


def test_timeline_weight():
    q = Friction(scale=0.6, onset_s=10.0, ramp_s=2.0, end_s=20.0)
    p = make_perturbed_params(get_vehicle("tesla_model3"), q, 1).get(("perturb", "friction"))
    t = torch.tensor([0.0, 9.9, 10.0, 11.0, 12.0, 15.0, 19.9, 20.0, 30.0], dtype=F64)
    w = weight(p.expand(len(t)), t)
    assert w.tolist() == pytest.approx([0, 0, 0, 0.5, 1, 1, 1, 0, 0])
    step = make_perturbed_params(get_vehicle("tesla_model3"), SteerOffset(onset_s=5.0), 1).get(("perturb", "steer_offset"))
    assert weight(step.expand(3), torch.tensor([4.9, 5.0, 100.0], dtype=F64)).tolist() == [0, 1, 1]


def test_mixed_rows_store_neutral_values_where_a_kind_is_absent():
    params = make_perturbed_params(get_vehicle("tesla_model3"), ["none", "D1", "D2"], 3)
    store = params.get("perturb")
    assert set(store.keys()) == {"steer_offset", "friction"}
    assert store["steer_offset", "offset_rad"][1] == math.radians(2.5)
    assert store["steer_offset", "onset_s"].tolist() == [math.inf, 0.0, math.inf]
    assert store["friction", "scale"][2] == 0.5 and store["friction", "onset_s"].tolist() == [math.inf, math.inf, 0.0]
    both = rows_from_spec([resolve_name("D1") + resolve_name("D2")], 1)
    assert [q.kind for q in both[0]] == ["steer_offset", "friction"]
    with pytest.raises(PerturbationError, match="row 0: perturbation kind.*friction.*more than once"):
        make_perturbed_params(get_vehicle("tesla_model3"), [[Friction(), Friction(scale=0.8)]], 1)


# ---------------------------------------------------------------------- CLI composition
def test_cli_forms_compose_to_the_right_perturbations():
    cfg = _compose(["perturb=friction", "perturb.scale=0.6", "perturb.onset_s=150", "perturb.ramp_s=2"])
    assert from_config(cfg.perturb) == [Friction(scale=0.6, onset_s=150.0, ramp_s=2.0)]
    assert label_of(cfg.perturb) == "friction(scale=0.6,onset_s=150,ramp_s=2)"
    assert from_config(_compose(["perturb=steer_offset", "perturb.offset_deg=-3"]).perturb) == [SteerOffset(offset_deg=-3.0)]
    assert from_config(_compose(["perturb=actuator_delay", "perturb.delay_s=0.1"]).perturb) == [ActuatorDelay(delay_s=0.1)]
    assert from_config(_compose(["perturb=mass", "perturb.scale=1.3"]).perturb) == [Mass(scale=1.3)]
    both = _compose(["perturb=[D1,D2]"]).perturb
    assert from_config(both) == [SteerOffset(offset_deg=2.5), Friction(scale=0.5)] and label_of(both) == "D1+D2"
    mixed = _compose(["perturb=[friction,D1]", "perturb.onset_s=30"]).perturb
    assert from_config(mixed) == [Friction(onset_s=30.0), SteerOffset(offset_deg=2.5)]
    edited = _compose(["perturb=D1", "perturb.D1.offset_deg=3"]).perturb
    assert label_of(edited) == "D1:steer_offset(offset_deg=3)"  # an edited preset does not pass for the preset
    assert label_of(_compose([]).perturb) == "none" and from_config(_compose([]).perturb) == []


def test_run_checks_refuse_bad_perturbations_before_any_work():
    with pytest.raises(ConfigValueError, match="perturbation friction: scale = 3.0 is out of range"):
        check_run_config(_compose(["perturb=friction", "perturb.scale=3"]))
    with pytest.raises(ConfigValueError, match="perturb friction.*plant=kinematic") as e:
        check_run_config(_compose(["perturb=friction", "plant=kinematic"]))
    assert "friction" in str(e.value)
    check_run_config(_compose(["perturb=mass", "plant=kinematic"]))  # the kinematic plant reads the mass
    with pytest.raises(ConfigValueError, match=r"unknown setting\(s\) 'scael'; its settings: onset_s"):
        check_run_config(_compose(["perturb=friction", "+perturb.scael=0.6"]))
    with pytest.raises(ConfigValueError, match="perturb.D1: perturbation steer_offset: offset_deg = 99.0 is out"):
        check_run_config(_compose(["perturb=[D1,D2]", "perturb.D1.offset_deg=99"]))
    with pytest.raises(ConfigValueError, match="controller=glc takes rows of one vehicle"):
        check_run_config(_compose(["controller=glc", "run.rows.vehicle=[tesla_model3,toyota_prius]"]))
    check_run_config(_compose(["controller=mpc", "run.rows.vehicle=[tesla_model3,toyota_prius]"]))
    with pytest.raises(ConfigValueError, match="unknown perturbation 'D9'"):
        check_run_config(_compose(["run.rows.perturb=[none,D9]"]))


# ---------------------------------------------------------------------- each kind acts where it should
def test_steer_offset_acts_from_its_onset_only(stadium_track):
    zero = lambda k: torch.zeros(1)  # noqa: E731
    ro = _open_loop(_env(stadium_track, ["none", [SteerOffset(offset_deg=2.5, onset_s=1.0)]]), zero, 20)
    applied = ro["steer_applied_rad"]
    assert torch.equal(applied[0], torch.zeros(20, dtype=F64))
    assert torch.equal(applied[1, :10], torch.zeros(10, dtype=F64))  # the step from t = 0.9 s acts at t < 1 s
    assert float(applied[1, -1]) == pytest.approx(math.radians(2.5), abs=1e-3)
    assert torch.equal(ro["prev_steer_cmd_rad"][1], ro["prev_steer_cmd_rad"][0])  # the controller's command
    assert ro["perturb_weight", "steer_offset"][1].tolist() == [0.0] * 9 + [1.0] * 11


def test_d1_and_d2_equal_the_plain_edits_they_replace(stadium_track):
    """D1 = the command plus 2.5 deg, D2 = the plant's mu halved, exactly (the presets' results equal
    the mechanism they replaced: an edit of the plant's command / parameter)."""
    offset = math.radians(2.5)
    steer = lambda k: torch.tensor([0.05 * math.sin(0.2 * k)], dtype=F64)  # noqa: E731
    d1 = _open_loop(_env(stadium_track, ["D1"], "dynamic"), steer, 60)
    plain = _open_loop(_env(stadium_track, ["none"], "dynamic"), lambda k: steer(k) + offset, 60)
    assert torch.equal(d1["plant_state"], plain["plant_state"])
    d2 = _open_loop(_env(stadium_track, ["D2"], "dynamic"), steer, 60)
    halved = make_params(get_vehicle("tesla_model3"), 1)
    halved.set_("mu", halved["mu"] * 0.5)
    edit = _open_loop(_env(stadium_track, None, "dynamic", params=halved), steer, 60)
    assert torch.equal(d2["plant_state"], edit["plant_state"])
    assert d2["params", "mu"][0, 0] == get_vehicle("tesla_model3").mu  # what the controller believes: nominal


@pytest.mark.parametrize("q,keys", [(Friction(scale=0.5, onset_s=2.0), ("mu",)),
                                    (Mass(scale=1.3, onset_s=2.0), ("mass_kg", "yaw_inertia_kg_m2"))])
def test_plant_perturbations_reach_only_the_plant_and_only_after_onset(stadium_track, q, keys):
    env = _env(stadium_track, ["none", [q]], "dynamic")
    nominal = env.default_params
    before = env._plant_params(nominal, torch.full((2,), 1.9, dtype=F64))
    after = env._plant_params(nominal, torch.full((2,), 2.0, dtype=F64))
    for k in keys:
        assert torch.equal(before[k], nominal[k])
        assert after[k][0] == nominal[k][0] and after[k][1] == pytest.approx(float(nominal[k][1]) * q.scale)
    steer = lambda k: torch.tensor([0.08])  # noqa: E731  (a steady turn: friction and mass matter)
    ro = _open_loop(env, steer, 40, throttle=0.6)
    assert torch.equal(ro["plant_state"][0, :20], ro["plant_state"][1, :20])  # until t = 2 s the rows agree
    assert not torch.equal(ro["plant_state"][0, 25:], ro["plant_state"][1, 25:])
    for k in keys:  # the observation (what a controller reads) keeps the nominal values throughout
        assert torch.equal(ro["params", k][1], nominal[k][1].expand(40))


def test_actuator_delay_passes_the_late_command(stadium_track):
    ramp = lambda k: torch.tensor([0.01 * k], dtype=F64)  # noqa: E731
    for delay_s, lag in ((0.1, 1.0), (0.2, 2.0), (0.05, 0.5)):
        env = _env(stadium_track, ["none", [ActuatorDelay(delay_s=delay_s)]])
        td = env.reset()
        passed = []
        for k in range(8):
            steer, memory = env._act(ramp(k).to(F64).expand(2).clone(), td["params"], td["t_s"], td["perturb_memory"])
            td.set("perturb_memory", memory)
            passed.append(steer)
        passed = torch.stack(passed, dim=1)
        assert torch.equal(passed[0], torch.stack([ramp(k)[0].to(F64) for k in range(8)]))
        expect = [max(0.0, 0.01 * (k - lag)) for k in range(8)]  # commands before the start are 0
        assert passed[1].tolist() == pytest.approx(expect, abs=1e-12)
    ro = _open_loop(_env(stadium_track, ["none", [ActuatorDelay(delay_s=0.3)]]), ramp, 10)  # through a rollout
    assert ro["perturb_memory", "actuator_delay", "past_steer_rad"].shape == (2, 10, 4)
    assert float(ro["steer_applied_rad"][1, 5]) < float(ro["steer_applied_rad"][0, 5])


def test_steer_rate_limit_bounds_the_change_of_the_passed_command(stadium_track):
    env = _env(stadium_track, ["none", [SteerRateLimit(rate_rad_s=0.3)]])
    step = lambda k: torch.tensor([0.2], dtype=F64)  # noqa: E731
    td = env.reset()
    passed = []
    for _ in range(10):
        steer, memory = env._act(step(0).to(F64).expand(2).clone(), td["params"], td["t_s"], td["perturb_memory"])
        td.set("perturb_memory", memory)
        passed.append(steer)
    passed = torch.stack(passed, dim=1)
    assert passed[0].tolist() == [0.2] * 10
    assert passed[1].tolist() == pytest.approx([0.03 * (k + 1) for k in range(6)] + [0.2] * 4)


def test_only_an_env_with_an_observation_kind_holds_the_truth_apart(stadium_track):
    """Without an observation kind the observation is the truth: no ``truth`` entry in the spec or
    the frames, and ``true_values`` reads the observation itself; with one, ``truth`` is there."""
    plain = _env(stadium_track, ["none", "D1", "D2"], "dynamic")
    assert "truth" not in plain.observation_spec.keys()
    ro = _open_loop(plain, lambda k: torch.full((1,), 0.05), 5)
    assert "truth" not in ro.keys() and true_values(ro) is ro
    sensed = _env(stadium_track, ["none", [SensorBias(lateral_m=0.2)]], "dynamic")
    assert set(sensed.observation_spec["truth"].keys()) == set(TRUTH_KEYS)
    ro = _open_loop(sensed, lambda k: torch.zeros(1), 5)  # straight ahead on the straight
    assert true_values(ro) is ro["truth"]
    assert torch.allclose(ro["truth", "lateral_error_m"][1] + 0.2, ro["lateral_error_m"][1], atol=1e-6)


def test_sensor_perturbations_change_what_the_controller_sees_not_the_truth(stadium_track):
    env = _env(stadium_track, ["none", [SensorBias(lateral_m=0.2, onset_s=0.5)], [SensorNoise(pose_std_m=0.0, heading_std_rad=0.0, speed_std_m_s=0.1)]],
               "dynamic")
    ro = _open_loop(env, lambda k: torch.zeros(1), 10)
    truth, seen = ro["truth"], ro
    for k in ("pose", "lateral_error_m", "frenet_s_m"):
        assert torch.equal(seen[k][0], truth[k][0])  # an unperturbed row sees the truth
    assert torch.equal(seen["lateral_error_m"][1, :4], truth["lateral_error_m"][1, :4])  # before the onset
    # on the straight: the pose 0.2 m to the car's left is 0.2 m further left of the centre line,
    # and so are the wheels the GLC reads
    assert (seen["lateral_error_m"][1, 5:] - truth["lateral_error_m"][1, 5:]).tolist() == pytest.approx([0.2] * 5, abs=1e-6)
    assert torch.allclose(seen["wheels_sd_m"][1, 5:, :, 1], ro["wheels_sd_m"][0, 5:, :, 1], atol=1e-3)
    noisy = seen["speed_m_s"][2] - truth["speed_m_s"][2]
    assert noisy.abs().max() > 0.01 and torch.equal(seen["pose"][2], truth["pose"][2])
    assert torch.equal(truth["pose"][0], truth["pose"][1])  # same commands, same plant: the truth is unmoved
    again = _open_loop(_env(stadium_track, ["none", [SensorBias(lateral_m=0.2, onset_s=0.5)],
                                            [SensorNoise(pose_std_m=0.0, heading_std_rad=0.0, speed_std_m_s=0.1)]], "dynamic"), lambda k: torch.zeros(1), 10)
    assert torch.equal(again["speed_m_s"], ro["speed_m_s"])  # same seed, same noise


def test_reset_with_other_perturbation_kinds_is_refused(stadium_track):
    env = _env(stadium_track, ["D1"])
    other = make_perturbed_params(get_vehicle("tesla_model3"), "D2", 1)
    with pytest.raises(PerturbationError, match="kinds.*friction.*steer_offset"):
        env.reset(env.reset().set("params", other))


def test_a_trace_and_the_mcap_show_when_a_perturbation_acts(tmp_path, tracks_dir):
    import csv
    import json

    from mcap.reader import make_reader

    from launch.run import run

    cfg = _compose(["track=kyalami", "run.max_steps=40", "run.progress=false", "perturb=[friction,D1]",
                    "perturb.onset_s=2", "perturb.ramp_s=1"])
    res = run(cfg, tmp_path)
    assert res["perturb"] == "friction(scale=0.5,onset_s=2,ramp_s=1)+D1"
    assert [q["kind"] for q in res["perturbations"]] == ["friction", "steer_offset"]
    rows = list(csv.DictReader(open(tmp_path / "trace.csv")))
    fr = [float(r["perturb_friction"]) for r in rows]
    assert fr[:20] == [0.0] * 20 and fr[29:] == pytest.approx([1.0] * 11) and 0 < fr[20] < 1  # t = 0.1 .. 4 s
    assert {float(r["perturb_steer_offset"]) for r in rows} == {1.0}
    with open(tmp_path / "run.mcap", "rb") as f:
        metrics = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/metrics"]
    assert [m["perturb_friction"] for m in metrics] == pytest.approx(fr)


#: each kind with settings that act visibly within a second or two on the stadium's straight
VISIBLE = {"steer_offset": {}, "actuator_delay": {"delay_s": 0.3}, "steer_rate_limit": {"rate_rad_s": 0.05},
           "friction": {"scale": 0.3}, "mass": {"scale": 2.0}, "sensor_noise": {}, "sensor_bias": {}}


@pytest.mark.parametrize("kind", sorted(VISIBLE))
def test_every_kind_acts_from_its_onset_and_not_before(stadium_track, kind):
    assert set(VISIBLE) == set(KINDS), "a new kind needs its row here"
    q = KINDS[kind].from_settings({**VISIBLE[kind], "onset_s": 1.0})
    env = _env(stadium_track, ["none", [q]], "dynamic")
    steer = lambda k: torch.tensor([0.1 * math.sin(0.5 * k)], dtype=F64)  # noqa: E731
    ro = _open_loop(env, steer, 30, throttle=0.8)
    seen = ("plant_state", "pose", "lateral_error_m", "wheels_sd_m", "speed_m_s")
    # the step from t = 0.9 s is the last before the onset; a sensor measures from t = 1 s on
    before = 9 if q.channel == "observation" else 10
    for key in seen:
        assert torch.equal(ro[key][0, :before], ro[key][1, :before]), key
    after = "plant_state" if q.channel != "observation" else "lateral_error_m"
    assert not torch.equal(ro[after][0, 12:], ro[after][1, 12:])
    assert ro["perturb_weight", kind][1].tolist() == [0.0] * 9 + [1.0] * 21
