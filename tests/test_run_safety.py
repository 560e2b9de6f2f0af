"""Runs that lose nothing: declared value ranges checked at composition, refused combinations,
SIGINT / SIGTERM, a failing job in a sweep, a reused output folder (issue 11, part 2)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from hydra import compose, initialize_config_dir

import glc_torchrl.config as config
from envs.run_checks import check_run_config
from glc_torchrl.reference import SpeedProfileConfig
from glc_torchrl.validation import ConfigValueError, Range, field_range, numeric_fields
from glc_torchrl.vehicles import PARAM_KEYS, PARAM_RANGES

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"

#: config section -> (schema, overrides that select it)
SECTIONS = {
    "track": (config.TrackConfig, []), "vehicle": (config.VehicleConfig, []), "plant": (config.PlantConfig, []),
    "run": (config.RunConfig, []), "logger": (config.LoggerConfig, []),  # perturb: tests/test_perturbations.py
    "reference": (SpeedProfileConfig, []), "env": (config.EnvConfig, []),
    **{f"controller[{name}]": (schema, [f"controller={name}"]) for name, schema in config.CONTROLLER_SCHEMAS.items()},
}


def _compose(overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        return compose(config_name="config", overrides=overrides)


def _outside(rng: Range, is_int: bool) -> list:
    """Values just outside ``rng`` (the open bound itself, below / above a bound), and nan for floats."""
    lo, hi, lo_closed, hi_closed = rng.bounds
    out = []
    if math.isfinite(lo):
        out.append(lo - 1 if lo_closed or is_int else lo)
    if math.isfinite(hi):
        out.append(hi + 1 if hi_closed or is_int else hi)
    if not is_int:
        out.append(float("nan"))
    return [int(v) if is_int else v for v in out]


def _fmt(v) -> str:
    return "nan" if isinstance(v, float) and math.isnan(v) else repr(v)


def test_every_numeric_field_declares_a_range():
    for section, (schema, _) in SECTIONS.items():
        fields = list(numeric_fields(schema))
        for name, f, _tp in fields:
            assert field_range(f) is not None, f"{section}.{name} has no declared range"
            assert f.default is None or field_range(f).contains(f.default), f"{section}.{name}: default out of range"
    assert set(PARAM_RANGES) == set(PARAM_KEYS), "every VehicleParams field has a range"


@pytest.mark.parametrize("section", sorted(SECTIONS))
def test_out_of_range_value_of_every_numeric_field_is_refused_at_composition(section):
    schema, select = SECTIONS[section]
    prefix = section.split("[")[0]
    fields = list(numeric_fields(schema))
    checked = 0
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        check_run_config(compose(config_name="config", overrides=select))  # the defaults are valid
        for name, f, tp in fields:
            is_int = tp is int or (tp is not float and int in getattr(tp, "__args__", ()))
            for bad in _outside(field_range(f), is_int):
                cfg = compose(config_name="config", overrides=[*select, f"{prefix}.{name}={_fmt(bad)}"])
                with pytest.raises(ConfigValueError) as e:
                    check_run_config(cfg)
                msg = str(e.value)
                assert f"{prefix}.{name} = " in msg and field_range(f).text in msg, msg
                assert "\n" not in msg
                checked += 1
    assert checked > 0 or not fields


def test_vehicle_overrides_are_range_checked_and_the_documented_syntax_works():
    from envs import builders

    cfg = _compose(["+vehicle.overrides.mass_kg=1500"])  # the syntax in glc_torchrl/config.py
    check_run_config(cfg)
    assert builders.make_vehicle(cfg.vehicle).mass_kg == 1500
    for key, text in PARAM_RANGES.items():
        bad = _outside(Range(text), key == "commonroad_id")[0]
        with pytest.raises(ConfigValueError, match=f"vehicle.overrides.{key} = "):
            check_run_config(_compose([f"+vehicle.overrides.{key}={_fmt(bad)}"]))
        with pytest.raises(ValueError, match=key):
            builders.make_vehicle(_compose([f"+vehicle.overrides.{key}={_fmt(bad)}"]).vehicle)


def test_perturbation_the_plant_cannot_feel_is_refused():
    from envs.perturbations import PerturbationError, check_applies, resolve_name
    from envs.plants import PLANTS, plant_class

    with pytest.raises(ConfigValueError, match="perturb friction.* plant=kinematic"):
        check_run_config(_compose(["perturb=D2", "plant=kinematic"]))
    with pytest.raises(ConfigValueError, match="plant=kinematic"):
        check_run_config(_compose(["run.rows.perturb=[none,D1,D2]", "plant=kinematic"]))
    def named(*names):
        return [q for n in names for q in resolve_name(n)]

    for plant in PLANTS:  # action and observation channels act in the env: every plant
        check_applies(named("none", "D1", "D1neg", "pose_noise", "actuator_delay", "steer_rate_limit",
                            "sensor_bias", "mass"), plant, plant_class(plant).param_keys)
    for plant in ("dynamic", "commonroad_mb"):
        check_applies(named("D2", "friction", "mass"), plant, plant_class(plant).param_keys)
    with pytest.raises(PerturbationError, match="friction"):
        check_applies(named("D2"), "kinematic", plant_class("kinematic").param_keys)


def test_a_list_for_a_one_option_group_is_refused_but_a_sweep_is_not():
    from envs.run_checks import group_list_errors

    assert group_list_errors(["perturb=D1,D2", "track=kyalami", "run.rows.perturb=[none,D1]", "+experiment=paper",
                              "perturb=[D1,D2]", "perturb=[friction,D1]"]) == []
    errors = group_list_errors(["perturb=[friction,mass]", "vehicle=[tesla_model3,toyota_prius]"])
    assert len(errors) == 2 and "friction and mass" in errors[0] and "vehicle group" in errors[1]


def test_reference_refuses_a_lap_too_slow_to_allocate(stadium_track):
    from glc_torchrl.reference import build_reference

    with pytest.raises(ValueError, match="v_max_m_s"):
        build_reference(stadium_track, SpeedProfileConfig(v_max_m_s=0.0))
    with pytest.raises(ValueError, match="waypoints"):  # in range per field, but 10^7 waypoints a lap
        build_reference(stadium_track, SpeedProfileConfig(v_max_m_s=0.5), dt_s=1e-4)


def _cli(args, cwd, tracks_dir, **kw):
    env = dict(os.environ, GLC_TRACKS_DIR=str(tracks_dir))
    env.pop("GLC_DEBUG", None)
    return subprocess.run([sys.executable, str(ROOT / "launch" / "run.py"), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300, **kw)


@pytest.mark.parametrize("args,needle", [
    (["reference.v_max_m_s=0"], "reference.v_max_m_s = 0.0 is out of range: must be in [0.5, 150] m/s"),
    (["env.dt_s=0"], "env.dt_s = 0.0 is out of range: must be in (0, 1] s"),
    (["env.dt_s=-0.1"], "env.dt_s = -0.1 is out of range"),
    (["run.batch_size=0"], "run.batch_size = 0 is out of range: must be in [1, 65536]"),
    (["run.max_steps=-5"], "run.max_steps = -5 is out of range"),
    (["track=file"], "track=file needs a file: add track.path="),
    (["track=file", "track.path={folder}"], "is a folder"),
    (["+vehicle.overrides.mass_kg=-1"], "vehicle.overrides.mass_kg = -1.0 is out of range: must be in [100, 50000]"),
    (["perturb=D2", "plant=kinematic"], "has no effect on plant=kinematic"),
    (["perturb=[friction,mass]"], "friction and mass are perturbation kinds"),  # they would share perturb.*
])
def test_cli_refuses_bad_values_in_one_line_before_writing_anything(tmp_path, tracks_dir, args, needle):
    out = tmp_path / "out"
    p = _cli([a.format(folder=tracks_dir) for a in args] + [f"hydra.run.dir={out}"], tmp_path, tracks_dir)
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert lines and lines[0].startswith("error: ") and needle in lines[0], p.stderr
    assert "Traceback" not in p.stderr
    assert not out.exists()  # refused at composition: Hydra made no folder


@pytest.mark.slow  # 40 s: several CLI runs and sweeps into used folders
def test_reused_output_folder_is_refused_before_anything_is_written(tmp_path, tracks_dir):
    out = tmp_path / "out"
    base = ["track=kyalami", "run=quick", "run.max_steps=20", f"hydra.run.dir={out}"]
    first = _cli([*base, "logger.mcap=false"], tmp_path, tracks_dir)
    assert first.returncode == 0, first.stderr
    before = {p.name: p.read_bytes() for p in [out / "results.json", out / "trace.csv", out / ".hydra" / "config.yaml"]}
    for extra in (["logger.mcap=false", "perturb=D1"], ["perturb=D1"]):  # MCAP off and on
        again = _cli([*base, *extra], tmp_path, tracks_dir)
        assert again.returncode == 2
        assert f"output folder '{out}' already holds a run" in again.stderr and "Traceback" not in again.stderr
        after = {p.name: p.read_bytes() for p in [out / "results.json", out / "trace.csv", out / ".hydra" / "config.yaml"]}
        assert after == before and not (out / "run.mcap").exists()

    from glc_torchrl.results import OutputInUseError
    from launch.run import run

    with pytest.raises(OutputInUseError, match="already holds a run"):  # the function refuses too
        run(_compose(["track=kyalami", "run=quick", "run.max_steps=20"]), out)

    sweep = tmp_path / "sweep"
    args = ["-m", "track=kyalami", "run=quick", "run.max_steps=10", "logger=results_only", f"hydra.sweep.dir={sweep}"]
    assert _cli(args, tmp_path, tracks_dir).returncode == 0
    again = _cli(args, tmp_path, tracks_dir)
    assert again.returncode == 2 and "already holds a sweep" in again.stderr


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_ends_run_cleanly_with_outputs_and_nonzero_exit(tmp_path, tracks_dir, sig, code):
    """What a scheduler (SLURM, Ray) sends, and Ctrl-C: results.json with the reason and the signal,
    trace.csv of every step recorded, a finalized MCAP, exit status 128 + signum."""
    from mcap.reader import make_reader

    out = tmp_path / "out"
    env = dict(os.environ, GLC_TRACKS_DIR=str(tracks_dir))
    # commonroad_mb: a lap takes over a minute, so the signal lands mid-lap on a fast machine too
    proc = subprocess.Popen([sys.executable, str(ROOT / "launch" / "run.py"), "track=kyalami", "run.progress=false",
                             "plant=commonroad_mb", f"hydra.run.dir={out}"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            # an ignored signal is inherited (a joblib sweep may leave SIGINT ignored)
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while not (out / "run.mcap").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(2.0)  # let it drive a little
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err
    assert f"interrupted by {sig.name}" in err
    res = json.loads((out / "results.json").read_text())
    assert res["terminated_reason"] == "interrupted" and res["interrupt_signal"] == sig.name and res["steps"] > 0
    assert len(pd.read_csv(out / "trace.csv")) == res["steps"]
    with open(out / "run.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > res["steps"]


@pytest.mark.parametrize("launcher", [pytest.param("joblib", marks=pytest.mark.slow), "basic"])  # joblib: 19 s
def test_sweep_with_a_failing_job_keeps_the_others_and_names_it(tmp_path, tracks_dir, launcher):
    """Job 0 is refused (D2 on the kinematic plant), job 1 is healthy: job 1 runs and keeps its
    results.json, trace.csv and MCAP; the summary names job 0 and why; the sweep exits 1."""
    from mcap.reader import make_reader

    sweep = tmp_path / "sweep"
    p = _cli(["-m", f"hydra/launcher={launcher}", "track=kyalami", "perturb=D2", "plant=kinematic,dynamic",
              "run=quick", "run.max_steps=30", f"hydra.sweep.dir={sweep}"], tmp_path, tracks_dir)
    assert p.returncode == 1, p.stderr
    good = next(sweep.glob("1_*_dynamic"))
    bad = next(sweep.glob("0_*_kinematic"))
    res = json.loads((good / "results.json").read_text())
    assert res["steps"] == 30 and res["perturb"] == "D2"
    assert len(pd.read_csv(good / "trace.csv")) == 30
    with open(good / "run.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count > 0
    failure = json.loads((bad / "failure.json").read_text())
    assert failure["status"] == "failed" and "plant=kinematic" in failure["error"]
    summary = json.loads((sweep / "sweep_summary.json").read_text())
    assert (summary["completed"], summary["failed"]) == (1, 1)
    failed_line = [ln for ln in p.stderr.splitlines() if ln.strip().startswith("failed: job 0_")]
    assert failed_line and "plant=kinematic" in failed_line[0] and "has no effect" in failed_line[0], p.stderr


def test_error_during_the_lap_writes_what_was_driven_then_raises(tmp_path, tracks_dir, monkeypatch):
    from mcap.reader import make_reader

    import launch.run as run_mod

    calls = {"n": 0}
    real_add = run_mod._Recorder.add

    def add_then_fail(self, batch, mcap):
        calls["n"] += 1
        if calls["n"] == 3:  # a failure in the third Collector batch (a solver, a learner, a bug)
            raise RuntimeError("boom in batch 3")
        return real_add(self, batch, mcap)

    monkeypatch.setattr(run_mod._Recorder, "add", add_then_fail)
    cfg = _compose(["track=kyalami", "run.max_steps=100", "run.steps_per_batch=5", "run.progress=false"])
    with pytest.raises(RuntimeError, match="boom in batch 3"):
        run_mod.run(cfg, tmp_path)
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["terminated_reason"] == "error" and "boom in batch 3" in res["error"] and res["steps"] == 10
    assert len(pd.read_csv(tmp_path / "trace.csv")) == 10
    with open(tmp_path / "run.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count > 0


@pytest.mark.slow  # 45 s: a sweep of real laps, one killed mid-lap
def test_sweep_job_killed_from_outside_costs_only_itself(tmp_path, tracks_dir):
    """A job that dies (SIGKILL: what the kernel's out-of-memory killer sends) in a joblib sweep:
    each job runs in its own forked process, so the worker survives, the job beside it completes
    with its outputs, the dead one has failure.json naming the signal, and the sweep exits 1."""
    psutil = pytest.importorskip("psutil")

    sweep = tmp_path / "sweep"
    env = dict(os.environ, GLC_TRACKS_DIR=str(tracks_dir))
    # commonroad_mb laps of 600 steps: long enough to be killed mid-lap on a fast machine too
    proc = subprocess.Popen([sys.executable, str(ROOT / "launch" / "run.py"), "-m", "hydra/launcher=joblib",
                             "hydra.launcher.n_jobs=2", "track=kyalami", "perturb=none,D1", "plant=commonroad_mb",
                             "run.progress=false", "run.max_steps=600", f"hydra.sweep.dir={sweep}"],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 180
    while len(list(sweep.glob("*/run.mcap"))) < 2 and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)
    jobs = []  # the job processes: children of the joblib workers, grandchildren of the sweep
    while not jobs and time.time() < deadline:
        jobs = [g for w in psutil.Process(proc.pid).children() for g in w.children()]
        time.sleep(0.1)
    victim = jobs[0]
    victim.kill()
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 1, err
    dead = [d for d in sweep.iterdir() if (d / "failure.json").is_file()]
    alive = [d for d in sweep.iterdir() if (d / "results.json").is_file()]
    assert len(dead) == 1 and len(alive) == 1, err
    assert "died of SIGKILL" in json.loads((dead[0] / "failure.json").read_text())["error"]
    res = json.loads((alive[0] / "results.json").read_text())
    assert res["steps"] == 600 and len(pd.read_csv(alive[0] / "trace.csv")) == 600
    assert "died of SIGKILL" in err and "1 of 2 jobs completed" in err


def test_progress_off_a_terminal_is_a_line_every_ten_percent(capsys):
    from types import SimpleNamespace

    from launch.run import _progress

    cfg = SimpleNamespace(run=SimpleNamespace(progress=True), controller=SimpleNamespace(name="stanley"),
                          track=SimpleNamespace(name="kyalami"), perturb={})
    with _progress(cfg, total=4526) as bar:  # pytest's captured stderr is not a terminal
        for _ in range(227):
            bar.update(20)
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert "\r" not in err and len(lines) == 10, err
    assert lines[0] == "stanley kyalami none: 10% of a lap (460/4526 steps)"
    assert lines[-1] == "stanley kyalami none: 100% of a lap (4526/4526 steps)"


def test_unwritable_checkpoint_is_refused_before_pretraining(tmp_path, tracks_dir, monkeypatch):
    import envs.pretraining
    from glc_torchrl.results import OutputPathError
    from launch.run import run

    def must_not_run(*a, **k):
        raise AssertionError("pre-training started although its checkpoint cannot be written")

    monkeypatch.setattr(envs.pretraining, "pretrain_learner", must_not_run)
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    cfg = _compose(["controller=glc", "track=kyalami", "run.max_steps=5", "run.progress=false",
                    f"controller.checkpoint={blocker / 'glc.pt'}"])
    with pytest.raises(OutputPathError, match="checkpoint folder .* is a file, not a folder"):
        run(cfg, tmp_path / "out")


@pytest.mark.parametrize("n_jobs", ["0", "abc"])
def test_bad_worker_count_is_refused_before_the_sweep(tmp_path, tracks_dir, n_jobs):
    sweep = tmp_path / "sweep"
    env = dict(os.environ, GLC_TRACKS_DIR=str(tracks_dir), GLC_N_JOBS=n_jobs)
    p = subprocess.run([sys.executable, str(ROOT / "launch" / "run.py"), "-m", "hydra/launcher=parallel", "run=quick",
                        f"hydra.sweep.dir={sweep}"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert f"error: hydra.launcher.n_jobs = {n_jobs if n_jobs == '0' else repr(n_jobs)} (GLC_N_JOBS='{n_jobs}') must be" \
        in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not sweep.exists()


def test_sigterm_during_pretraining_ends_the_run_with_a_record(tmp_path, tracks_dir):
    """Before the lap (GLC pre-training takes about a minute): exit 143 within seconds and a
    failure.json saying so, not a process killed without a trace."""
    out = tmp_path / "out"
    env = dict(os.environ, GLC_TRACKS_DIR=str(tracks_dir), GLC_CACHE_DIR=str(tmp_path / "cache"))
    proc = subprocess.Popen([sys.executable, str(ROOT / "launch" / "run.py"), "controller=glc", "controller.checkpoint=none",
                             "track=kyalami", "run.progress=false", f"hydra.run.dir={out}"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / ".hydra").is_dir() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(3.0)  # into the pre-training
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "interrupted by SIGTERM before the lap started" in err
    failure = json.loads((out / "failure.json").read_text())
    assert failure["status"] == "interrupted" and "SIGTERM" in failure["error"]
    assert not (out / "results.json").exists()
