"""The GLC ablation: experiment=ablation's steps (one setting at a time) and its report (glc_torchrl/ablation.py)."""
from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import glc_torchrl.config  # noqa: F401  (registers the structured configs)
from envs.builders import VARIANT_FIELDS
from glc_torchrl.ablation import ablation_rows, ablation_steps, is_ablation_folder
from glc_torchrl.controllers.glc import resolve_variant
from glc_torchrl.report import collect_records, write_study_report
from test_experiments import _jobs
from test_report import _job, _results

ROOT = Path(__file__).resolve().parents[1]
CONF = str((ROOT / "conf").resolve())
TRACKS = ["montreal", "sao_paulo", "barcelona", "kyalami", "yas_marina", "melbourne"]


def test_ablation_goes_from_the_paper_to_improved_one_setting_at_a_time():
    with initialize_config_dir(config_dir=CONF, version_base=None):
        cfg = compose("config", overrides=["+experiment=ablation"], return_hydra_config=True)
        assert cfg.hydra.mode.name == "MULTIRUN" and cfg.hydra.callbacks.report.study == "ablation"
        assert "${hydra.job.num}" in OmegaConf.to_container(cfg.hydra.sweep, resolve=False)["subdir"]
        resolved, controllers = [], []
        for job in _jobs(cfg):
            c = compose("config", overrides=["+experiment=ablation", *job])
            controllers.append(c.controller.name)
            assert list(c.run.rows.track) == TRACKS and list(c.run.rows.perturb) == ["none", "D1", "D2"]
            if c.controller.name == "glc":
                assert list(c.run.rows.seed) == [0, 1, 2, 3, 4] and c.vehicle.name == "tesla_model3"
                resolved.append(resolve_variant(c.controller.variant, **{k: c.controller[k] for k in VARIANT_FIELDS}))
    assert controllers[-1] == "mpc" and controllers.count("glc") == len(controllers) - 1
    assert resolved[0] == resolve_variant("paper") and resolved[-1] == resolve_variant("improved")
    for a, b in zip(resolved, resolved[1:]):  # each step the one before plus one change
        changed = [k for k in a if a[k] != b[k]]
        assert len(changed) == 1 or set(changed) == {"desired", "lookahead_steps"}, changed


def _glc_results(track, perturb, mle, seed, settings, lap=True):
    res = _results(track, perturb, "glc", mle, lap=lap, reason="lap_completed" if lap else "off_track")
    res["controller_seed"] = seed
    res["glc"] = {**settings, "variant": "paper"}
    return res


def test_ablation_report_orders_steps_labels_changes_and_counts_against_the_mpc(tmp_path):
    root = tmp_path / "ablation"
    paper = resolve_variant("paper")
    lateral = {**paper, "error": "lateral"}
    # step 0 (job 0): loses kyalami on every seed; step 1 (job 1): completes, beats the MPC on montreal
    for track in ("montreal", "kyalami"):
        for sd in (0, 1, 2):
            _job(root / "0_paper" / "rows", 3 * sd, track, "none", "glc",
                 results=_glc_results(track, "none", 0.2 + sd * 0.01, sd, paper, lap=track == "montreal"))
            _job(root / "1_lateral" / "rows", 3 * sd + (track == "kyalami"), track, "none", "glc",
                 results=_glc_results(track, "none", (0.03 if track == "montreal" else 0.09) + 0.01 * sd, sd, lateral))
        _job(root / "2_mpc" / "rows", int(track == "kyalami"), track, "none", "mpc",
             results=_results(track, "none", "mpc", 0.05))
    records = collect_records(root)
    assert is_ablation_folder(root)
    steps = ablation_steps(records)
    assert [s["label"] for s in steps][1] == "error=lateral" and "error=xy" in steps[0]["label"]
    rows = {(r["step"], r["perturbation"]): r for r in ablation_rows(records)}
    assert rows[(0, "none")]["laps"] == "3/6" and rows[(0, "none")]["mle_m"] is None  # median of a lost track
    assert rows[(1, "none")]["laps"] == "6/6"
    # medians over seeds: montreal 0.04, kyalami 0.10; over the two tracks: 0.07
    assert abs(rows[(1, "none")]["mle_m"] - 0.07) < 1e-12 and rows[(1, "none")]["mle_m_le_mpc"] == "1/2"
    assert rows[("mpc", "none")]["laps"] == "2/2"
    md = write_study_report(root).read_text()  # auto: an ablation (two GLC settings)
    assert "# GLC ablation" in md and "| 1 | error=lateral | none | 6/6 |" in md
    table = list(csv.DictReader(open(root / "ablation.csv")))
    assert [r["step"] for r in table] == ["0", "1", "mpc"]
    cli = subprocess.run([sys.executable, str(ROOT / "launch" / "report.py"), str(root), "--study", "ablation",
                          "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0, cli.stderr
    assert (tmp_path / "out" / "ablation.md").is_file()
