"""End to end: launch/run.py as a function and as the user's command line."""

import gc
import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from hydra import compose, initialize_config_dir

import glc_torchrl.config  # noqa: F401
from glc_torchrl.results import TRACE_COLUMNS

ROOT = Path(__file__).resolve().parents[1]
RESULT_KEYS = {"track", "controller", "perturb", "vehicle", "plant", "seed", "steps", "lap_completed",
               "terminated_reason", "metrics", "timing"}


def _cfg(overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        return compose(config_name="config", overrides=overrides)


def test_run_writes_results_trace_and_mcap(tmp_path, tracks_dir):
    from mcap.reader import make_reader

    from launch.run import run

    cfg = _cfg(["track=kyalami", "perturb=D1", "run.max_steps=120", "run.progress=false"])
    res = run(cfg, tmp_path)
    assert gc.get_freeze_count() == 0  # the lap's frozen heap (glc_torchrl/allocator.py) given back
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert RESULT_KEYS <= set(on_disk)
    assert on_disk["steps"] == 120 and on_disk["terminated_reason"] == "max_steps"
    m = on_disk["metrics"]
    for seg in ("overall", "straight", "turn"):
        assert {"mle_m", "rmse_m"} <= set(m[seg])
    assert {"max_steer_rate_rad_s", "lap_time_s"} <= set(m)
    assert {"policy_ms_p50", "policy_ms_p99"} <= set(on_disk["timing"])
    assert res["metrics"]["overall"]["rmse_m"] == pytest.approx(m["overall"]["rmse_m"])

    trace = pd.read_csv(tmp_path / "trace.csv")
    assert tuple(trace.columns) == (*TRACE_COLUMNS, "perturb_steer_offset") and len(trace) == 120
    assert set(trace["perturb_steer_offset"]) == {1.0}  # D1 acts from the start
    assert on_disk["perturb"] == "D1" and on_disk["perturbations"] == [
        {"kind": "steer_offset", "channel": "action", "offset_deg": 2.5, "onset_s": 0.0, "ramp_s": 0.0, "end_s": None}]
    assert set(trace["segment"]) <= {"straight", "turn"}
    assert trace["lateral_error_m"].abs().max() == pytest.approx(m["overall"]["mle_m"], rel=1e-4)

    with open(tmp_path / "run.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {ch.topic: ch.id for ch in summary.channels.values()}
        assert {"/track", "/ego/pose", "/reference/pose", "/controls", "/errors"} <= set(topics)
        counts = summary.statistics.channel_message_counts
        assert counts[topics["/ego/pose"]] == 120


def test_same_seed_same_results(tmp_path, tracks_dir):
    from launch.run import run

    cfg = _cfg(["track=montreal", "run.max_steps=60", "run.progress=false", "logger=results_only"])
    a = run(cfg, tmp_path / "a")["metrics"]
    b = run(cfg, tmp_path / "b")["metrics"]
    assert a["overall"] == b["overall"] and a["max_steer_rate_rad_s"] == b["max_steer_rate_rad_s"]


def _cli(args, tmp_path, tracks_dir):
    env = dict(os.environ, GLC_TRACKS_DIR=str(tracks_dir))
    return subprocess.run([sys.executable, str(ROOT / "launch" / "run.py"), *args], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)


def test_cli_as_the_user_types_it(tmp_path, tracks_dir):
    p = _cli(["controller=stanley", "track=kyalami", "perturb=D2", "run=quick", "run.max_steps=30",
              f"hydra.run.dir={tmp_path / 'out'}"], tmp_path, tracks_dir)
    assert p.returncode == 0, p.stderr
    assert "stanley on kyalami" in p.stdout
    assert json.loads((tmp_path / "out" / "results.json").read_text())["perturb"] == "D2"


@pytest.mark.parametrize("args,needle", [
    (["track=monza"], "Could not find 'track/monza'"),
    (["track.name=monza"], "unknown track 'monza'"),
    (["vehicle.name=batmobile"], "batmobile"),
    (["plant.name=carla"], "carla"),
    (["perturb=D9"], "perturb/D9"),
    (["controller=pid_only"], "Could not find 'controller/pid_only'"),
    (["controller.name=pid_only"], "unknown controller 'pid_only'"),
    (["track=file", "track.path=/nonexistent/circuit.geojson"], "/nonexistent/circuit.geojson"),
])
def test_cli_bad_names_are_clear(tmp_path, tracks_dir, args, needle):
    p = _cli([*args, "run=quick", f"hydra.run.dir={tmp_path / 'out'}"], tmp_path, tracks_dir)
    assert p.returncode != 0
    assert needle in p.stderr
    assert "Traceback" not in p.stderr


def test_unwritable_output_refused_before_run(tmp_path, tracks_dir):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    p = _cli(["run=quick", f"hydra.run.dir={blocker / 'out'}"], tmp_path, tracks_dir)
    assert p.returncode != 0
    assert str(blocker / "out") in p.stderr
    assert "Traceback" not in p.stderr


@pytest.mark.parametrize("launcher", ["basic", pytest.param("joblib", marks=pytest.mark.slow)])  # joblib: 18 s
def test_multirun(tmp_path, tracks_dir, launcher):
    sweep = tmp_path / "sweep"
    p = _cli(["-m", "track=kyalami", "perturb=none,D1", "run=quick", "run.max_steps=20", "logger=results_only",
              f"hydra/launcher={launcher}", f"hydra.sweep.dir={sweep}"], tmp_path, tracks_dir)
    assert p.returncode == 0, p.stderr
    results = sorted(sweep.glob("*/results.json"))
    assert len(results) == 2
    assert {json.loads(r.read_text())["perturb"] for r in results} == {"none", "D1"}


def test_non_finite_state_ends_run_with_reason_and_keeps_outputs(tmp_path, tracks_dir):
    from dataclasses import dataclass

    from envs.perturbations import KINDS, Perturbation, register
    from launch.run import run

    @register
    @dataclass(frozen=True)
    class NanMass(Perturbation):  # a broken plant: its state turns NaN on the first step
        kind = "test_nan_mass"
        channel = "dynamics"
        plant_keys = ("mass_kg",)

        @staticmethod
        def apply(plant_params, p, w):
            plant_params.set_("mass_kg", plant_params.get("mass_kg").masked_fill(w > 0, float("nan")))

    try:
        cfg = _cfg(["track=kyalami", "run.max_steps=50", "run.progress=false", "+perturb.kind=test_nan_mass"])
        res = run(cfg, tmp_path)
    finally:
        KINDS.pop("test_nan_mass")
    assert res["terminated_reason"] == "non_finite" and not res["lap_completed"]
    assert json.loads((tmp_path / "results.json").read_text())["terminated_reason"] == "non_finite"
    assert (tmp_path / "trace.csv").exists() and (tmp_path / "run.mcap").exists()


def test_nan_vehicle_override_refused():
    from glc_torchrl.vehicles import with_overrides

    with pytest.raises(ValueError, match="mass_kg.*finite"):
        with_overrides("tesla_model3", mass_kg=float("nan"))


def test_interrupted_run_keeps_what_was_driven(tmp_path, tracks_dir):
    """Ctrl-C mid-lap: results.json says "interrupted", trace.csv and a finalized run.mcap remain."""
    import signal
    import time

    from mcap.reader import make_reader

    out = tmp_path / "out"
    env = dict(os.environ, GLC_TRACKS_DIR=str(tracks_dir))
    # commonroad_mb: a lap takes over a minute, so the interrupt lands mid-lap on a fast machine too
    proc = subprocess.Popen([sys.executable, str(ROOT / "launch" / "run.py"), "track=kyalami", "run.progress=false",
                             "plant=commonroad_mb", f"hydra.run.dir={out}"], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            # an earlier test (a joblib sweep) may leave SIGINT ignored in this process,
                            # and an ignored signal is inherited: give the child the default disposition
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while not (out / "run.mcap").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(2.0)  # let it drive a little
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=120)
    res = json.loads((out / "results.json").read_text())
    assert res["terminated_reason"] == "interrupted" and res["steps"] > 0
    assert len(pd.read_csv(out / "trace.csv")) == res["steps"]
    with open(out / "run.mcap", "rb") as f:
        assert make_reader(f).get_summary() is not None


@pytest.mark.parametrize("controller", ["stanley", "glc"])
def test_batched_mode_rows_equal_one_job_per_cell(tmp_path, tracks_dir, controller):
    """run.rows: two tracks x {none, D1}, four cells in one process (one env, rows on their own
    tracks), each equal to its own run; the report reads the rows as cells.

    A row of a batch of 3 is not the same computation as a job of batch 1 (tests/numerics.py):
    Stanley (no learning, 60 steps) to the rounding rule, one stage a step; the GLC (60 steps of
    online learning: Adam amplifies the rounding, rmse 2.1134811 against 2.1134748 on one CPU, 3e-6
    relative) as outcomes, to OUTCOME_RTOL (1e-3)."""
    from mcap.reader import make_reader

    from glc_torchrl.report import collect_records
    from launch.run import run
    from numerics import assert_close_across_paths, assert_outcomes_close

    fast = ["controller.pretrain_steps=80", "controller.pretrain_gvm_steps=3",
            "controller.pretrain_glc_steps=5", "controller.pretrain_dither_steps=60",
            "controller.pretrain_finetune_dither_steps=30", "controller.pretrain_finetune_gvm_steps=3",
            "controller.pretrain_closed_loop_steps=10"] if controller == "glc" else []
    base = [f"controller={controller}", "run.max_steps=60", "run.progress=false", *fast]
    res = run(_cfg([*base, "run.rows.track=[kyalami,montreal]", "run.rows.perturb=[none,D1]"]), tmp_path / "batched")
    cells = [("kyalami", "none"), ("kyalami", "D1"), ("montreal", "none"), ("montreal", "D1")]
    assert [(r["track"], r["perturb"]) for r in res["rows"]] == cells
    assert not (tmp_path / "batched" / "results.json").exists()
    for i, (t, p) in enumerate(cells):
        row_dir = tmp_path / "batched" / "rows" / f"{i}_{t}_{p}_tesla_model3"
        cell = json.loads((row_dir / "results.json").read_text())
        with open(row_dir / "run.mcap", "rb") as f:  # each row writes what a single run writes
            reader = make_reader(f)
            assert reader.get_header() is not None and reader.get_summary().statistics.message_count > 0
            assert {m.metadata["track"] for m in reader.iter_metadata() if m.name == "run"} == {t}
        assert len(pd.read_csv(row_dir / "trace.csv")) == cell["steps"]
        single = run(_cfg([*base, f"track={t}", f"perturb={p}", "logger=results_only"]), tmp_path / f"{t}_{p}")
        assert (cell["track"], cell["perturb"], cell["vehicle"]) == (t, p, "tesla_model3")
        assert cell["config"]["track"]["name"] == single["config"]["track"]["name"] == t  # the row's own track
        assert cell["steps"] == single["steps"]
        assert cell["metrics"]["reference_lap_time_s"] == single["metrics"]["reference_lap_time_s"]
        got = {k: cell["metrics"][k] for k in ("overall", "max_steer_rate_rad_s")}
        want = {k: single["metrics"][k] for k in ("overall", "max_steer_rate_rad_s")}
        if controller == "glc":
            got["gvm_position_rmse_m"] = cell["gvm"]["position_rmse_m"]
            want["gvm_position_rmse_m"] = single["gvm"]["position_rmse_m"]
            assert_outcomes_close(got, want, msg=p)
        else:
            assert_close_across_paths(got, want, steps=single["steps"], msg=p)
    recs = [r for r in collect_records(tmp_path / "batched")]
    assert sorted((r["track"], r["perturb"]) for r in recs) == sorted(cells)
    assert all(r["status"] != "failed" for r in recs)
    with pytest.raises(ValueError, match="run.rows makes 2 cells but run.batch_size is 3"):
        run(_cfg([*base, "run.rows.perturb=[none,D1]", "run.batch_size=3"]), tmp_path / "bad")


@pytest.mark.parametrize("max_steps, stop_after, length", [(47, None, [47, 47]), (100, 53, [-1, -1])])
def test_recorder_holding_one_frame_batches_writes_what_it_writes_per_frame(tmp_path, tracks_dir, max_steps,
                                                                           stop_after, length):
    """Online learners' one-frame batches are held and converted 20 at a time (``frames_per_flush``):
    the trace and the MCAP equal those of a recorder that converts every frame, for rows that end
    (max_steps) and for a loop stopped between two flushes (an interrupt; run() flushes then)."""
    import numpy as np
    from mcap.reader import make_reader

    from envs.builders import make_perturbed_params
    from envs.plants import make_plant
    from envs.track_env import TrackEnv
    from glc_torchrl.controllers import compose, make_pid, make_stanley
    from glc_torchrl.logging import McapRunLogger
    from glc_torchrl.reference import build_reference
    from glc_torchrl.tracks import load_track
    from glc_torchrl.vehicles import get_vehicle
    from launch.run import OneFrameDriver, _Recorder

    track = load_track("procedural_f1_11")
    env = TrackEnv(track, build_reference(track), make_plant("kinematic"),
                   make_perturbed_params(get_vehicle("tesla_model3"), "none", 2), max_steps=max_steps)
    driver = OneFrameDriver(env, compose(make_stanley(), make_pid()))
    each, held = _Recorder(2, frames_per_flush=1), _Recorder(2, frames_per_flush=20)
    logs = [McapRunLogger(tmp_path / f"{name}.mcap", track_xy_m=track.xy_m.numpy()) for name in ("each", "held")]
    for n, batch in enumerate(driver):
        each.add(batch, logs[0])
        held.add(batch, logs[1])
        if each.all_done or n + 1 == stop_after:
            break
    held.flush(logs[1])
    for log in logs:
        log.close()
    assert each.steps_seen == held.steps_seen == (stop_after or max_steps) and held.length.tolist() == length
    for row in (0, 1):
        a, b = each.trace(row), held.trace(row)
        assert a.keys() == b.keys()
        for k in a:
            assert np.array_equal(a[k], b[k]), k  # the same numbers, converted in another grouping

    def messages(path):
        with open(path, "rb") as f:
            return [(channel.topic, message.log_time, message.data)
                    for _, channel, message in make_reader(f).iter_messages()]

    each_msgs, held_msgs = messages(tmp_path / "each.mcap"), messages(tmp_path / "held.mcap")
    assert len(each_msgs) > 47 and each_msgs == held_msgs
