"""The evaluation report (glc_torchrl.report, launch/report.py) on synthetic sweep folders."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from glc_torchrl.report import (
    PAPER_CSV, ReportCallback, build_tables, cell_rows, collect_records, dedupe, load_paper_rows,
    record_from_results, summary_lines, table_markdown, write_report,
)
from glc_torchrl.results import write_results_json, write_trace_csv

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

# ours: GLC best on montreal (none), MPC best on kyalami (none); glc kyalami D1 off track;
# stanley kyalami D1 failed (no results.json); mpc montreal D1 missing (no job).
OURS = {  # (track, perturb, controller) -> overall MLE; RMSE = MLE / 4
    ("montreal", "none", "glc"): 0.0300, ("montreal", "none", "mpc"): 0.0500, ("montreal", "none", "stanley"): 0.0800,
    ("kyalami", "none", "glc"): 0.0600, ("kyalami", "none", "mpc"): 0.0400, ("kyalami", "none", "stanley"): 0.0700,
    ("montreal", "D1", "glc"): 0.0900, ("montreal", "D1", "stanley"): 0.5000,
    ("kyalami", "D1", "glc"): 0.9000, ("kyalami", "D1", "mpc"): 0.1100,
}


def _results(track, perturb, controller, mle, *, vehicle="tesla_model3", lap=True, reason="lap_completed"):
    m = {"mle_m": mle, "rmse_m": mle / 4, "steps": 100}
    res = {
        "track": track, "controller": controller, "perturb": perturb, "vehicle": vehicle, "plant": "dynamic",
        "seed": 0, "steps": 100, "lap_completed": lap, "terminated_reason": reason,
        "metrics": {"overall": m, "straight": {**m, "mle_m": mle * 0.9}, "turn": m,
                    "max_steer_rate_rad_s": 0.5 if controller == "glc" else 1.0,
                    "lap_time_s": 10.0 if lap else None, "off_track": reason == "off_track"},
        "timing": {"policy_ms_p50": 1.0, "policy_ms_p99": 2.0, "wall_s": 3.25, "steps_per_s": 30.0},
        "config": {"track": {"name": track, "path": None, "source": "auto", "ds_m": 1.0, "default_width_m": 12.0}},
        "versions": {"python": "3.11.7", "torch": "2.13.0+cpu", "torchrl": "0.15.0", "tensordict": "0.15.7"},
    }
    if controller == "glc":
        res["gvm"] = {"position_rmse_m": 0.0123}
    return res


def _trace(n=100, amp=0.05):
    t = np.arange(1, n + 1) * 0.1
    s = np.linspace(0, 500, n)
    kappa = np.where((s > 200) & (s < 300), 0.05, 0.001)
    return {"t": t, "s": s, "x": 100 * np.cos(s / 80), "y": 100 * np.sin(s / 80), "heading": s / 80, "v": np.full(n, 10.0),
            "steer_cmd": 0.1 * np.sin(t), "steer_applied": 0.1 * np.sin(t), "throttle": np.full(n, 0.2),
            "brake": np.zeros(n), "lateral_error_m": amp * np.sin(3 * t), "curvature": kappa,
            "segment": np.where(np.abs(kappa) >= 0.03, "turn", "straight")}


def _job(root: Path, num: int, track, perturb, controller, *, results=None, vehicle="tesla_model3"):
    d = root / f"{num}_{controller}_{track}_{perturb}_{vehicle}_dynamic"
    (d / ".hydra").mkdir(parents=True)
    cfg = {"controller": {"name": controller}, "track": {"name": track, "path": None}, "perturb": {"name": perturb},
           "vehicle": {"name": vehicle}, "plant": {"name": "dynamic"}, "run": {"seed": 0}}
    (d / ".hydra" / "config.yaml").write_text(yaml.safe_dump(cfg))
    (d / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(
        [f"controller={controller}", f"track={track}", f"perturb={perturb}"]))
    if results is not None:
        write_results_json(d / "results.json", results)
        write_trace_csv(d / "trace.csv", _trace(amp=results["metrics"]["overall"]["mle_m"]))
    return d


@pytest.fixture
def sweep(tmp_path) -> Path:
    root = tmp_path / "multirun" / "2026-12-13_00-00-00"  # nested: the report searches recursively
    num = 0
    for (track, perturb, controller), mle in OURS.items():
        off = (track, perturb, controller) == ("kyalami", "D1", "glc")
        res = _results(track, perturb, controller, mle, lap=not off, reason="off_track" if off else "lap_completed")
        _job(root, num, track, perturb, controller, results=res)
        num += 1
    _job(root, num, "kyalami", "D1", "stanley")  # failed: Hydra config, no results.json
    return tmp_path / "multirun"


def _row(md: str, table: str, block: str, track: str) -> str:
    """The Markdown row of ``track`` in the block whose header starts with ``block`` of ``table``."""
    part = md.split(f"### {table}:")[1].split("### ")[0]
    part = part.split(f"| {block} |")[1]
    return next(line for line in part.splitlines() if line.startswith(f"| {track} |"))


def test_paper_csv_is_packaged_data():
    rows = load_paper_rows()
    assert PAPER_CSV.is_file() and len(rows) == 348
    assert {r["table"] for r in rows} == {"comparison_no_perturbation", "comparison_perturbed", "gvm_position_rmse",
                                          "max_steering_rate", "vehicles"}
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert 'glc_torchrl = ["data/*.csv"]' in pyproject
    from importlib.resources import files

    assert files("glc_torchrl").joinpath("data/paper_results.csv").is_file()


def test_tables_mark_best_missing_and_off_track():
    records = [record_from_results(_results(t, p, c, v, lap=(t, p, c) != ("kyalami", "D1", "glc"),
                                            reason="off_track" if (t, p, c) == ("kyalami", "D1", "glc") else "lap_completed"),
                                   job_dir=f"/x/{i}")
               for i, ((t, p, c), v) in enumerate(OURS.items())]
    tables = build_tables(records, load_paper_rows())
    keys = {t.key for t in tables}
    assert keys == {"table2", "table3", "table4", "table5", "table6"}  # table6: the Tesla GLC runs
    t2 = next(t for t in tables if t.key == "table2")
    md = "\n".join(table_markdown(t2))
    montreal = _row(md, "Table II", "MLE (m)", "Montreal")
    # Overall GLC is ours-best (bold); the paper's overall best on Montreal is MPC 0.2382
    assert "**0.0300** (0.2444)" in montreal and "0.0500 (**0.2382**)" in montreal
    kyalami = _row(md, "Table II", "RMSE (m)", "Kyalami")
    assert "**0.0100** (**0.0134**)" in kyalami  # MPC best, ours and the paper's
    assert "missing (0.2206)" in _row(md, "Table II", "MLE (m)", "Sao Paulo")

    t5 = next(t for t in tables if t.key == "table5")
    md5 = "\n".join(table_markdown(t5))
    k5 = _row(md5, "Table V", "MLE (m)", "Kyalami")
    assert "off_track (**0.2385**)" in k5  # the off-track GLC run: no number, the paper's still shown
    assert "**0.1100**" in k5  # MPC the best of the completed ones
    assert "missing (0.2354)" in _row(md5, "Table V", "MLE (m)", "Montreal")  # mpc montreal D1: no job

    cells = cell_rows(tables)
    off = [c for c in cells if c["status"] == "off_track" and c["table"] == "V" and c["metric"] == "mle_m"
           and c["segment"] == "overall"]
    assert off and off[0]["ours"] is None and off[0]["ours_incomplete"] == pytest.approx(0.9)

    text = "\n".join(summary_lines(tables))
    assert "**none**: GLC beats both MPC and Stanley on overall MLE on 1 of 2 tracks (paper: 1 of 6)" in text
    assert "Kyalami MLE 0.0600 m vs MPC 0.0400 m (+0.0200 m, +50 %)" in text
    assert "Kyalami: GLC off_track" in text


def test_dedupe_keeps_newest_run_of_a_cell():
    a = record_from_results(_results("montreal", "none", "glc", 0.5), job_dir="/old", mtime=1.0)
    b = record_from_results(_results("montreal", "none", "glc", 0.1), job_dir="/new", mtime=2.0)
    recs = dedupe([a, b])
    assert [r["used"] for r in recs] == [False, True]
    t2 = next(t for t in build_tables(recs, load_paper_rows()) if t.key == "table2")
    assert "0.1000 (0.2444)" in "\n".join(table_markdown(t2))


def test_write_report_on_a_sweep_folder(sweep):
    records = collect_records(sweep)
    assert len(records) == len(OURS) + 1
    assert {r["status"] for r in records} == {"ok", "off_track", "failed"}

    report = write_report(sweep, load_tracks=False)
    assert report == sweep / "report.md"
    md = report.read_text()
    assert "## Summary" in md and "Table II" in md and "Table V" in md
    assert "failed (0.5895)" in _row(md, "Table V", "MLE (m)", "Kyalami")  # stanley kyalami D1 overall
    for name in ("table2.csv", "table3.csv", "table4.csv", "table5.csv", "table6.csv", "cells.csv",
                 "run_index.csv", "run_index.md"):
        assert (sweep / name).is_file(), name
    with open(sweep / "table2.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    mont = next(r for r in rows if r["track"] == "montreal" and r["metric"] == "MLE (m)")
    assert float(mont["Overall GLC ours"]) == pytest.approx(0.03) and float(mont["Overall GLC paper"]) == 0.2444
    assert mont["best Overall ours"] == "glc" and mont["best Overall paper"] == "mpc"
    sao = next(r for r in rows if r["track"] == "sao_paulo" and r["metric"] == "MLE (m)")
    assert sao["Overall GLC ours"] == "missing"

    with open(sweep / "run_index.csv", newline="") as f:
        index = list(csv.DictReader(f))
    failed = next(r for r in index if r["status"] == "failed")
    assert failed["controller"] == "stanley" and failed["track"] == "kyalami" and "perturb=D1" in failed["overrides"]
    ok = next(r for r in index if r["controller"] == "glc" and r["track"] == "montreal" and r["perturb"] == "none")
    assert ok["tables"] == "II,III,IV,VI" and ok["wall_s"] == "3.25" and ok["torch"] == "2.13.0+cpu"
    assert ok["job_dir"].startswith("2026-12-13_00-00-00/")

    figs = sorted((sweep / "figures").glob("*.png"))
    names = {p.name for p in figs}
    assert {"errors_dynamic_none_montreal.png", "map_dynamic_none_montreal.png", "errors_dynamic_D1_kyalami.png",
            "curvature_montreal.png", "curvature_kyalami.png"} <= names
    for p in figs:
        assert p.read_bytes()[:8] == PNG_MAGIC and p.stat().st_size > 2000, p
    import matplotlib.image

    assert matplotlib.image.imread(sweep / "figures" / "errors_dynamic_none_montreal.png").ndim == 3
    assert "![errors_dynamic_none_montreal](figures/errors_dynamic_none_montreal.png)" in md


def test_cli_and_out_folder(sweep, tmp_path):
    out = tmp_path / "rep"
    p = subprocess.run([sys.executable, str(ROOT / "launch" / "report.py"), str(sweep), "--out", str(out),
                        "--no-figures", "--paper-csv", str(PAPER_CSV)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert (out / "report.md").is_file() and not (sweep / "report.md").exists()
    bad = subprocess.run([sys.executable, str(ROOT / "launch" / "report.py"), str(tmp_path / "nope")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "is not a folder" in bad.stderr and "Traceback" not in bad.stderr


def test_empty_or_broken_folder_does_not_crash(tmp_path):
    (tmp_path / "0_x").mkdir()
    (tmp_path / "0_x" / "results.json").write_text("{not json")
    report = write_report(tmp_path, figures=False)
    assert "No run of a paper table was found." in report.read_text()


def test_callback_writes_report_at_multirun_end(sweep):
    from omegaconf import OmegaConf

    cb = ReportCallback(figures=False)
    cfg = OmegaConf.create({"hydra": {"sweep": {"dir": str(sweep)}}})
    cb.on_multirun_end(cfg)
    assert (sweep / "report.md").is_file()
    (sweep / "report.md").unlink()
    ReportCallback(enabled=False).on_multirun_end(cfg)
    assert not (sweep / "report.md").exists()


def test_callback_writes_report_at_exit_when_the_sweep_failed(sweep):
    """A failed job makes Hydra skip on_multirun_end: the report is then written at exit."""
    import atexit

    from omegaconf import OmegaConf

    cb = ReportCallback(figures=False)
    cb.on_multirun_start(OmegaConf.create({"hydra": {"sweep": {"dir": str(sweep)}}}))
    try:
        cb._write("The sweep did not end normally (a job failed or it was interrupted).")  # what atexit runs
    finally:
        atexit.unregister(cb._write)
    md = (sweep / "report.md").read_text()
    assert "did not end normally" in md and "1 failed jobs" in md


def test_a_failed_jobs_perturbation_label_from_its_raw_config():
    from glc_torchrl.report import _perturb_label

    assert _perturb_label({}) == "none" and _perturb_label({"none": {}}) == "none"
    assert _perturb_label({"D1": {"kind": "steer_offset", "offset_deg": 2.5}, "D2": {"kind": "friction"}}) == "D1+D2"
    assert _perturb_label({"kind": "friction", "scale": 0.6, "D1": {"kind": "steer_offset"}}) == "friction+D1"
    assert _perturb_label({"name": "D2"}) == "D2"  # a sweep folder written before perturbation kinds


def test_steering_rate_panel_is_the_metric_of_table_iii():
    """The figures' steering-rate trace has the maximum the tables report (run_metrics)."""
    from glc_torchrl.metrics import run_metrics
    from glc_torchrl.report import steer_rate

    rng = np.random.default_rng(0)
    dt = 0.1
    t = np.arange(500) * dt
    steer = np.cumsum(rng.normal(0.0, 0.01, size=t.size))
    t_rate, rate = steer_rate(t, steer)
    m = run_metrics(np.zeros(t.size), np.zeros(t.size, dtype=bool), steer, dt)
    assert t_rate.shape == rate.shape == (t.size - 1,)
    assert rate.max() == pytest.approx(m["max_steer_rate_rad_s"], rel=1e-9)
    assert steer_rate(t[:1], steer[:1])[1].size == 0


def test_offset_free_mpc_gets_its_own_table_beside_the_papers_mpc(sweep):
    """Table VII (ours) appears only when the offset-free MPC ran; it puts it beside MPC and GLC,
    marks the best of the three, and the summary counts where it beats the paper's MPC."""
    md = (write_report(sweep, figures=False)).read_text()
    assert "Table VII" not in md
    root = sweep / "2026-12-13_00-00-00"
    for num, (track, mle) in enumerate((("montreal", 0.0200), ("kyalami", 0.0450)), start=100):
        _job(root, num, track, "none", "mpc_offset_free", results=_results(track, "none", "mpc_offset_free", mle))
    md = (write_report(sweep, figures=True)).read_text()
    row = _row(md, "Table VII", "MLE (m)", "Montreal")
    # none: GLC 0.03, MPC 0.05, offset-free 0.02 (best); D1 / D2 cells missing
    assert "| Montreal | 0.0300 | 0.0500 | **0.0200** |" in row
    assert "| 0.0450 |" in _row(md, "Table VII", "MLE (m)", "Kyalami")
    assert "| **0.0400** |" in _row(md, "Table VII", "MLE (m)", "Kyalami")  # MPC best there
    summary = md.split("## Summary")[1].split("## Tables")[0]
    assert "Offset-free MPC against the paper's MPC" in summary and "none: MLE lower on 1 of 2" in summary
    assert (sweep / "offset_free.csv").is_file()
    assert "Table II" in md  # the paper's tables unchanged beside it
    # the offset-free runs join the figures of their cell
    assert (sweep / "figures" / "errors_dynamic_none_montreal.png").is_file()


def test_glc_cells_over_seeds_are_medians_with_their_range_and_worst_seed(tmp_path):
    """Three GLC seeds per cell: the table shows the median (a lost lap counts as the highest),
    the range over the seeds that completed, how many lost the lap; cells.csv names the worst
    seed; the counts and marks use the median; the figures draw the median seed with a band."""
    root = tmp_path / "sweep"
    num = 0

    def job(track, controller, mle, seed=None, lap=True):
        nonlocal num
        res = _results(track, "none", controller, mle, lap=lap, reason="lap_completed" if lap else "off_track")
        if seed is not None:
            res["controller_seed"] = seed
        _job(root, num, track, "none", controller if seed is None else f"{controller}", results=res)
        num += 1

    for sd, mle, lap in ((0, 0.020, True), (1, 0.050, True), (2, 0.300, False)):  # montreal: median 0.05
        job("montreal", "glc", mle, sd, lap)
    for sd, mle, lap in ((0, 0.020, True), (1, 0.900, False), (2, 0.900, False)):  # kyalami: 2 of 3 lost
        job("kyalami", "glc", mle, sd, lap)
    for track in ("montreal", "kyalami"):
        job(track, "mpc", 0.040)
        job(track, "stanley", 0.060)
    md = write_report(root, figures=True).read_text()
    row = _row(md, "Table II", "MLE (m)", "Montreal")
    assert "0.0500 [0.0200-0.0500, 3 seeds, 1 lost]" in row
    assert "**0.0400** (" in row  # MPC's 0.04 beats the GLC median 0.05 (not its best seed 0.02)
    krow = _row(md, "Table II", "MLE (m)", "Kyalami")
    assert "off_track [0.0200-0.0200, 3 seeds, 2 lost]" in krow
    cells = list(csv.DictReader(open(root / "cells.csv")))
    mont = next(c for c in cells if c["table"] == "II" and c["track"] == "montreal" and c["controller"] == "glc"
                and c["metric"] == "mle_m" and c["segment"] == "overall")
    assert (mont["seeds"], mont["worst_seed"], mont["seeds_lost"]) == ("3", "2", "1")
    assert float(mont["ours"]) == 0.05 and mont["job_dir"].endswith("1_glc_montreal_none_tesla_model3_dynamic")
    index = list(csv.DictReader(open(root / "run_index.csv")))
    glc_rows = [r for r in index if r["controller"] == "glc"]
    assert sorted(r["controller_seed"] for r in glc_rows) == ["0", "0", "1", "1", "2", "2"]
    assert all(r["used"] == "yes" and "II" in r["tables"] for r in glc_rows)  # every seed feeds its cell
    assert (root / "figures" / "errors_dynamic_none_montreal.png").is_file()


def test_goal_lines_judge_the_glc_against_the_papers_mpc(tmp_path):
    """Issue 14's goals on `dynamic`: GLC <= MPC on enough of the six tracks per metric and
    perturbation; a goal with a missing track or too few wins is not met, naming the tracks."""
    from glc_torchrl.report import TRACKS as SIX

    root = tmp_path / "sweep"
    for num, track in enumerate(SIX):
        glc = 0.05 if track != "kyalami" else 0.09  # loses on Kyalami only
        _job(root, 2 * num, track, "none", "glc", results=_results(track, "none", "glc", glc))
        _job(root, 2 * num + 1, track, "none", "mpc", results=_results(track, "none", "mpc", 0.06))
    md = write_report(root, figures=False).read_text()
    goals = md.split("## The GLC's goals (issue 14)")[1].split("## Tables")[0]
    assert "no lap lost: met" in goals
    assert "- MLE (m), none: GLC <= MPC on 5 of 6 (goal: 5 of 6): met; not on: Kyalami 0.0900 vs 0.0600." in goals
    assert "- RMSE (m), none: GLC <= MPC on 5 of 6 (goal: 6 of 6): **not met**" in goals
    assert "- max steer rate (rad/s), none: GLC <= MPC on 6 of 6 (goal: 5 of 6): met." in goals
    assert "D1" not in goals  # no D1 runs: no verdict
