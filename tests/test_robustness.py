"""glc_torchrl.robustness: conditions, the recovery statistic, breaking points, and the report of a
real (short) batched run."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import pytest

from envs.perturbations import from_config, label_of, parse_spec
from envs.perturbations.base import PerturbationError
from glc_torchrl.robustness import (
    breaking_points, condition_of, condition_table, recovery_time_s, study_rows,
)

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ text specs of perturbations

def test_text_specs_read_back_into_the_perturbations_their_labels_name():
    for text in ("friction(scale=0.6,onset_s=200,ramp_s=2)", "steer_offset(offset_deg=-3)", "D1+D2",
                 "D2+actuator_delay(delay_s=0.1)", "mass(scale=1.3)"):
        qs = from_config(text)
        assert label_of(text) == text
        assert from_config(label_of(text)) == qs
    (q,) = from_config("friction(scale=0.6, onset_s=150)")
    assert (q.kind, q.scale, q.onset_s, q.ramp_s) == ("friction", 0.6, 150.0, 0.0)
    assert [q.kind for q in from_config("D1+friction(scale=0.7)")] == ["steer_offset", "friction"]
    assert from_config("none") == [] and parse_spec("none") == []


@pytest.mark.parametrize("text, words", [
    ("friction(scael=0.6)", ["unknown setting", "scael"]),
    ("friction(scale=3)", ["scale", "out of range"]),
    ("D1(offset_deg=1)", ["unknown kind", "D1"]),
    ("friction(scale=0.6", ["unbalanced"]),
    ("friction(scale)", ["setting=value"]),
    ("D1+steer_offset(offset_deg=1)", ["steer_offset", "more than once"]),
    ("D1+", ["empty term"]),
    ("friction(scale=abc)", ["not a number"]),
])
def test_bad_text_specs_are_refused_by_name(text, words):
    with pytest.raises(PerturbationError) as e:
        from_config(text)
    for w in words:
        assert w in str(e.value)


# ------------------------------------------------------------------ conditions and statistics

def _results(perturb: str) -> dict:
    return {"perturb": label_of(perturb), "perturbations": [q.describe() for q in from_config(perturb)]}


def test_condition_of_names_family_level_and_onset():
    cases = {
        "none": ("none", None, 0.0),
        "steer_offset(offset_deg=-1.5)": ("steer_offset", -1.5, 0.0),
        "friction(scale=0.6)": ("friction", 0.6, 0.0),
        "friction(scale=0.4,onset_s=220,ramp_s=2)": ("friction_mid_lap", 0.4, 220.0),
        "actuator_delay(delay_s=0.2)": ("actuator_delay", 0.2, 0.0),
        "mass(scale=1.3)": ("mass", 1.3, 0.0),
        "pose_noise": ("pose_noise", 0.05, 0.0),
        "D1+D2": ("other", None, 0.0),
    }
    for text, (family, level, onset) in cases.items():
        c = condition_of(_results(text))
        assert (c.family, c.level, c.onset_s) == (family, level, onset), text
        assert c.label == label_of(text)


def test_recovery_time_is_from_the_onset_until_the_error_stays_under_the_threshold():
    t = [0.1 * (k + 1) for k in range(100)]  # 0.1 ... 10.0 s
    e = [0.01] * 100
    assert recovery_time_s(t, e, onset_s=3.0) == 0.0  # never over the threshold after the onset
    e2 = list(e)
    e2[10] = 0.2  # before the onset: ignored
    assert recovery_time_s(t, e2, onset_s=3.0) == 0.0
    for k in (40, 41, 55):
        e2[k] = 0.06  # over at 4.1, 4.2 and 5.6 s; back under at 5.7 s for good
    assert recovery_time_s(t, e2, onset_s=3.0) == pytest.approx(5.7 - 3.0)
    e2[99] = 0.05  # at the threshold at the finish: not recovered
    assert math.isinf(recovery_time_s(t, e2, onset_s=3.0))
    e3 = list(e)
    e3[60] = float("nan")  # a NaN counts as over
    assert recovery_time_s(t, e3, onset_s=3.0) == pytest.approx(6.2 - 3.0)


def _row(ctrl, track, text, completed=True, mle=0.1):
    c = condition_of(_results(text))
    return {"controller": ctrl, "track": track, "family": c.family, "level": c.level, "onset_s": c.onset_s,
            "condition": c.label, "status": "ok" if completed else "off_track", "completed": completed,
            "mle_m": mle, "rmse_m": mle / 3, "max_steer_rate_rad_s": 0.2, "_order": c.order,
            "recovery_s": None, "recovery_s_unperturbed": None}


def test_breaking_point_is_the_most_severe_level_with_every_milder_one_completed():
    rows = []
    for track in ("montreal", "kyalami"):
        for s in (0.8, 0.6, 0.5, 0.4):
            # kyalami is lost at 0.5 and, again, at 0.4; montreal only at 0.4
            lost = (track == "kyalami" and s <= 0.5) or (track == "montreal" and s == 0.4)
            rows.append(_row("stanley", track, f"friction(scale={s})", completed=not lost))
        for d in (0.05, 0.1, 0.2):
            rows.append(_row("stanley", track, f"actuator_delay(delay_s={d})"))
        for o in (-3, -1.5, 1.5, 3):
            rows.append(_row("stanley", track, f"steer_offset(offset_deg={o})", completed=not (o == -3 and track == "montreal")))
    bp = {b["family"]: b for b in breaking_points(rows)}
    assert bp["friction"]["holds_at"] == 0.6 and bp["friction"]["breaks_at"] == 0.5
    assert bp["friction"]["tracks_lost_there"] == "kyalami"
    assert bp["actuator_delay"]["holds_at"] == 0.2 and bp["actuator_delay"]["breaks_at"] is None
    # the offset: |1.5| held with both signs; at |3| the -3 lap on montreal is lost
    assert bp["steer_offset"]["holds_at"] == 1.5 and bp["steer_offset"]["breaks_at"] == 3.0
    assert "friction_mid_lap" not in bp
    table = {e["condition"]: e for e in condition_table(rows)}
    assert table["friction(scale=0.5)"]["completed"] == "1/2"
    assert table["friction(scale=0.8)"]["mle_m_median"] == pytest.approx(0.1)


# ------------------------------------------------------------------ a real run and its report

def test_report_of_a_real_batched_run(tmp_path, tracks_dir):
    """A short batched Stanley run over a mid-lap friction drop, an offset and none, then the
    report through launch/report.py (the study found from the conditions)."""
    import os

    env = dict(os.environ, GLC_TRACKS_DIR=str(tracks_dir))
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, str(ROOT / "launch" / "run.py"), "-m", "controller=stanley", "run.max_steps=120",
           "run.rows.track=[kyalami]",
           "run.rows.perturb=[none,'steer_offset(offset_deg=3)','friction(scale=0.5,onset_s=5)']",
           "logger.mcap=false", "run.progress=false", f"hydra.sweep.dir={sweep}"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    rep = subprocess.run([sys.executable, str(ROOT / "launch" / "report.py"), str(sweep), "--out", str(tmp_path / "r")],
                         capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert rep.returncode == 0, rep.stderr[-3000:]
    text = (tmp_path / "r" / "robustness.md").read_text()
    assert "## Breaking points" in text and "## Mid-lap onsets: recovery" in text
    with open(tmp_path / "r" / "robustness_cells.csv") as f:
        cells = {r["condition"]: r for r in csv.DictReader(f)}
    assert set(cells) == {"none", "steer_offset(offset_deg=3)", "friction(scale=0.5,onset_s=5)"}
    assert all(r["status"] == "max_steps" for r in cells.values())  # 120 steps: no lap completed
    # the offset moves the car: its peak error is larger than without a perturbation
    assert float(cells["steer_offset(offset_deg=3)"]["mle_m"]) > float(cells["none"]["mle_m"])
    assert {p.name for p in (tmp_path / "r" / "figures").iterdir()} == {
        f"robustness_{m}.png" for m in ("mle_m", "rmse_m", "max_steer_rate_rad_s", "completed")}
    assert study_rows([]) == []
