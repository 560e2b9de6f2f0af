"""conf/experiment/*: the paper's evaluation matrices; the launcher options; a real sweep + report."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf

import glc_torchrl.config  # noqa: F401  (registers the structured configs)
from envs.builders import row_cells
from envs.perturbations import label_of
from conftest import stadium_arrays

ROOT = Path(__file__).resolve().parents[1]
CONF = str((ROOT / "conf").resolve())
TRACKS = ("montreal", "sao_paulo", "barcelona", "kyalami", "yas_marina", "melbourne")

# experiment -> set of (controller, perturb, vehicle) it must run on each of the six tracks
EXPECTED = {
    "table2": {(c, "none", "tesla_model3") for c in ("glc", "mpc", "stanley")},
    "table4": {("glc", "none", "tesla_model3")},
    "table5": {(c, p, "tesla_model3") for c in ("glc", "mpc", "stanley") for p in ("D1", "D2")},
    "table6": {("glc", "none", v) for v in ("tesla_model3", "toyota_prius", "ford_mustang")},
    "paper": {(c, p, "tesla_model3") for c in ("glc", "mpc", "stanley") for p in ("none", "D1", "D2")}
    | {("glc", "none", "toyota_prius"), ("glc", "none", "ford_mustang")},
}


def _jobs(cfg) -> list[list[str]]:
    """The job overrides the basic sweeper makes of hydra.sweeper.params."""
    params = cfg.hydra.sweeper.params
    overrides = OverridesParser.create().parse_overrides([f"{k}={v}" for k, v in params.items()])
    (batch,) = BasicSweeper.split_arguments(overrides, None)
    return batch


# paper (66 jobs, 20 s) is slow; its tables compose in the fast suite, and paper_batched covers its cells
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n == "paper" else n for n in sorted(EXPECTED)])
def test_experiment_composes_and_expands(name):
    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose("config", overrides=[f"+experiment={name}"], return_hydra_config=True)
        assert cfg.hydra.mode.name == "MULTIRUN"
        assert cfg.run.progress is False
        assert cfg.logger.results_json and cfg.logger.trace_csv and not cfg.logger.mcap
        assert cfg.hydra.callbacks.report._target_ == "glc_torchrl.report.ReportCallback"
        assert cfg.hydra.launcher._target_.endswith("JoblibLauncher")
        assert "${hydra.job.num}" in OmegaConf.to_container(cfg.hydra.sweep, resolve=False)["subdir"]
        jobs = _jobs(cfg)
        assert len(jobs) == 6 * len(EXPECTED[name])
        cells = set()
        for job in jobs:  # each job composes, and together they are exactly the matrix
            c = compose("config", overrides=[f"+experiment={name}", *job])
            cells.add((c.controller.name, label_of(c.perturb), c.vehicle.name, c.track.name))
    assert cells == {(*k, t) for k in EXPECTED[name] for t in TRACKS}


def test_paper_uses_n_jobs_from_env(monkeypatch):
    monkeypatch.setenv("GLC_N_JOBS", "3")
    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose("config", overrides=["+experiment=paper"], return_hydra_config=True)
        assert cfg.hydra.launcher.n_jobs == 3


def test_subdir_names_vehicle():
    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose("config", overrides=["vehicle=toyota_prius"], return_hydra_config=True)
    subdir = OmegaConf.to_container(cfg.hydra.sweep, resolve=False)["subdir"]
    assert "${vehicle.name}" in subdir and "${controller.name}" in subdir and "${perturb_dirname:${perturb}}" in subdir


@pytest.mark.parametrize("launcher,module,target", [
    ("parallel", "hydra_plugins.hydra_joblib_launcher", "JoblibLauncher"),
    ("slurm", "hydra_plugins.hydra_submitit_launcher", "SlurmLauncher"),
    ("ray_local", "hydra_plugins.hydra_ray_launcher", "RayLauncher"),
])
def test_launcher_configs_compose(launcher, module, target):
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not installed (pip install -e '.[cluster]')")
    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose("config", overrides=["+experiment=paper", f"hydra/launcher={launcher}"], return_hydra_config=True)
        launch = OmegaConf.to_container(cfg.hydra.launcher, resolve=True)
    assert launch["_target_"].endswith(target)
    if launcher == "slurm":
        assert launch["cpus_per_task"] == 1 and launch["submitit_folder"].endswith(".submitit/%j")
    if launcher == "ray_local":
        assert launch["ray"]["init"]["_node_ip_address"] == "127.0.0.1" and launch["ray"]["remote"]["num_cpus"] == 1


@pytest.fixture
def stadium_csv(tmp_path) -> Path:
    """A 226 m stadium as a TUMFTM CSV: a Stanley lap is about 230 steps."""
    xy, *_ = stadium_arrays(straight_m=40.0, radius_m=23.0, ds_m=2.0)
    path = tmp_path / "stadium.csv"
    path.write_text("# x_m,y_m,w_tr_right_m,w_tr_left_m\n" + "".join(f"{x:.4f},{y:.4f},5.0,5.0\n" for x, y in xy))
    return path


def _sweep(tmp_path, stadium_csv, launcher_args, extra=()):
    sweep = tmp_path / "sweep"
    env = {k: v for k, v in os.environ.items() if k != "GLC_N_JOBS"}
    args = ["-m", *launcher_args, "controller=stanley", "track=file", f"track.path={stadium_csv}", "perturb=none,D1",
            "run=quick", "run.max_steps=400", "logger.mcap=false", f"hydra.sweep.dir={sweep}", *extra]
    p = subprocess.run([sys.executable, str(ROOT / "launch" / "run.py"), *args], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    return sweep, p


@pytest.mark.slow  # 20 s; the report of a sweep folder is tested in tests/test_report.py
def test_joblib_multirun_then_report(tmp_path, stadium_csv):
    sweep, p = _sweep(tmp_path, stadium_csv, ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"],
                      ["+hydra.callbacks.report._target_=glc_torchrl.report.ReportCallback",
                       "+hydra.callbacks.report.figures=false"])
    results = sorted(sweep.glob("*/results.json"))
    assert len(results) == 2
    assert {json.loads(r.read_text())["perturb"] for r in results} == {"none", "D1"}
    assert all("_tesla_model3_dynamic" in r.parent.name for r in results)  # the vehicle is in the subdir
    assert f"report: {sweep / 'report.md'}" in p.stdout  # written by the callback at the end of the sweep

    # launch/report.py over the same folder, with figures (in this process: no second interpreter start)
    from launch.report import main as report_main

    assert report_main([str(sweep), "--no-track-files"]) == 0
    md = (sweep / "report.md").read_text()
    by_perturb = {json.loads(r.read_text())["perturb"]: json.loads(r.read_text()) for r in results}
    mle_none = by_perturb["none"]["metrics"]["overall"]["mle_m"]
    mle_d1 = by_perturb["D1"]["metrics"]["overall"]["mle_m"]
    t2 = md.split("### Table II:")[1].split("### ")[0]
    row = next(line for line in t2.split("| RMSE (m) |")[0].splitlines() if line.startswith("| stadium |"))
    assert f"{mle_none:.4f} (–)" in row  # ours; the paper has no stadium
    assert "missing (0.2444)" in t2  # GLC Montreal: not in this sweep, the paper's number beside it
    t5 = md.split("### Table V:")[1].split("### ")[0]
    assert f"{mle_d1:.4f}" in t5
    with open(sweep / "run_index.csv", newline="") as f:
        index = list(csv.DictReader(f))
    assert len(index) == 2 and {r["status"] for r in index} == {"ok"}
    assert all("controller=stanley" in r["overrides"] for r in index)
    pngs = sorted((sweep / "figures").glob("*.png"))
    assert {"errors_dynamic_none_stadium.png", "map_dynamic_D1_stadium.png", "curvature_stadium.png"} <= {
        p.name for p in pngs}
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


@pytest.mark.slow
def test_ray_multirun(tmp_path, stadium_csv):
    """Two jobs through the Ray launcher on a local Ray at 127.0.0.1 (~30 s: Ray starts)."""
    if importlib.util.find_spec("ray") is None or importlib.util.find_spec("hydra_plugins.hydra_ray_launcher") is None:
        pytest.skip("ray / hydra-ray-launcher not installed (pip install -e '.[cluster]')")
    sweep, _ = _sweep(tmp_path, stadium_csv, ["hydra/launcher=ray_local", "hydra.launcher.ray.init.num_cpus=2"])
    results = sorted(sweep.glob("*/results.json"))
    assert len(results) == 2
    assert all(json.loads(r.read_text())["lap_completed"] for r in results)


def test_paper_batched_covers_the_same_cells_as_paper():
    """experiment=paper_batched: 5 jobs whose rows (run.rows) are the 66 cells of paper."""
    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose("config", overrides=["+experiment=paper_batched"], return_hydra_config=True)
        assert cfg.hydra.mode.name == "MULTIRUN"
        jobs = _jobs(cfg)
        assert len(jobs) == 5
        cells = set()
        for job in jobs:
            c = compose("config", overrides=["+experiment=paper_batched", *job])
            rows = row_cells(c)
            assert rows, job
            cells |= {(c.controller.name, r.perturb_label, r.vehicle, r.track) for r in rows}
    assert cells == {(*k, t) for k in EXPECTED["paper"] for t in TRACKS}


@pytest.mark.parametrize("name, seeds", [("paper_offset_free", [None]), ("paper_seeds", [0, 1, 2, 3, 4])])
def test_paper_with_offset_free_mpc_and_with_seeds_covers_the_papers_cells_and_more(name, seeds):
    """paper_offset_free: paper_batched's 66 cells plus the offset-free MPC's 18 (6 jobs);
    paper_seeds: the same with every GLC cell over seeds 0-4 (one row per cell and seed)."""
    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose("config", overrides=[f"+experiment={name}"], return_hydra_config=True)
        jobs = _jobs(cfg)
        assert len(jobs) == 6
        cells = set()
        for job in jobs:
            c = compose("config", overrides=[f"+experiment={name}", *job])
            rows = row_cells(c)
            want = seeds if c.controller.name == "glc" else [None]
            assert sorted({r.seed for r in rows}, key=str) == sorted(want, key=str), job
            cells |= {(c.controller.name, r.perturb_label, r.vehicle, r.track) for r in rows}
    extra = {("mpc_offset_free", p, "tesla_model3", t) for p in ("none", "D1", "D2") for t in TRACKS}
    assert cells == {(*k, t) for k in EXPECTED["paper"] for t in TRACKS} | extra


def test_robustness_covers_the_issue_conditions_on_six_tracks_for_three_controllers():
    """experiment=robustness: 6 jobs (controller x half of the tracks) whose rows are the tracks x
    18 conditions; each condition parses into the perturbation it names."""
    from envs.perturbations import from_config

    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose("config", overrides=["+experiment=robustness"], return_hydra_config=True)
        assert cfg.hydra.mode.name == "MULTIRUN"
        assert cfg.hydra.callbacks.report.study == "robustness"
        assert cfg.logger.trace_csv  # the mid-lap recovery reads the traces
        jobs = _jobs(cfg)
        assert len(jobs) == 6
        cells = set()
        for job in jobs:
            c = compose("config", overrides=["+experiment=robustness", *job])
            cells |= {(c.controller.name, r.perturb_label, r.track) for r in row_cells(c)}
    conditions = {p for _, p, _ in cells}
    assert len(cells) == 3 * 6 * 18 and len(conditions) == 18
    found = {}
    for p in conditions:
        qs = from_config(p)
        assert len(qs) <= 1, p
        if qs:
            q = qs[0]
            level = {"steer_offset": "offset_deg", "friction": "scale", "actuator_delay": "delay_s", "mass": "scale",
                     "sensor_noise": "pose_std_m"}[q.kind]
            found.setdefault((q.kind, q.onset_s > 0), set()).add(getattr(q, level))
    assert found[("steer_offset", False)] == {-3.0, -1.5, 1.5, 3.0}
    assert found[("friction", False)] == found[("friction", True)] == {0.8, 0.6, 0.5, 0.4}
    assert found[("actuator_delay", False)] == {0.05, 0.1, 0.2}
    assert found[("mass", False)] == {1.3}
    assert ("sensor_noise", False) in found
