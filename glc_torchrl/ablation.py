"""The GLC ablation (issue 14 item 3): from the paper's variant to the best one, one setting at a time.

    python launch/run.py +experiment=ablation                 # the sweep, conf/experiment/ablation.yaml
    python launch/report.py outputs/experiments/ablation/<date> --study ablation

An ablation folder holds GLC runs of several settings (``results.json["glc"]``: the resolved
variant fields of ``controller=glc``) and, optionally, reference runs of other controllers (the
MPC). Each distinct setting is a step; steps are ordered as the sweep ran them (the job number that
prefixes a Hydra job folder) and each is labelled by what it changes against the step before.

Per step and perturbation: laps completed, and the median over tracks of each track's median over
seeds (a lost lap counting as the highest value, as in ``report.seed_cell``) of MLE, RMSE and max
steering rate; with a reference controller, on how many tracks the step's value is at most the
reference's. Written as ablation.md and ablation.csv.
"""
from __future__ import annotations

import math
import os
import re
import statistics
from pathlib import Path
from typing import Any, Mapping, Sequence

from glc_torchrl.controllers.glc import GLC_VARIANTS, LATER_SETTING_DEFAULTS
from glc_torchrl.report import PERTURBATIONS, _write_csv, collect_records, markdown_table, ranked_value

__all__ = ["SETTING_KEYS", "settings_of", "is_ablation_folder", "ablation_steps", "ablation_rows",
           "write_ablation_report"]

#: the GLC settings a step may change (the variant fields, as results.json["glc"] records them)
SETTING_KEYS = tuple(GLC_VARIANTS["paper"])
METRICS = (("mle_m", "MLE (m)"), ("rmse_m", "RMSE (m)"), ("max_steer_rate_rad_s", "max steer rate (rad/s)"))
REFERENCE_CONTROLLER = "mpc"


def settings_of(rec: Mapping) -> tuple | None:
    """The GLC settings of a record as a hashable tuple of (key, value); None for other controllers
    or a run that left no results."""
    res = rec.get("results") or {}
    glc = res.get("glc")
    if rec.get("controller") != "glc" or not isinstance(glc, Mapping):
        return None
    values = ((k, glc.get(k, LATER_SETTING_DEFAULTS.get(k))) for k in SETTING_KEYS)
    return tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in values)  # results.json: lists


def _job_number(rec: Mapping) -> int:
    """The sweep's job number of a record (its job folder ``<n>_...``; a row's job is two up)."""
    p = Path(rec.get("job_dir") or "")
    job = p.parent.parent if p.parent.name == "rows" else p
    m = re.match(r"(\d+)_", job.name)
    return int(m.group(1)) if m else 1 << 30


def is_ablation_folder(folder: str | os.PathLike) -> bool:
    """True when the folder's GLC runs have more than one setting."""
    return len({s for s in map(settings_of, collect_records(folder)) if s is not None}) > 1


def _label(prev: tuple | None, cur: tuple) -> str:
    if prev is None:
        return ", ".join(f"{k}={v}" for k, v in cur)
    changed = [f"{k}={v}" for (k, v), (_, w) in zip(cur, prev) if v != w]
    return ", ".join(changed) or "(same settings)"


def ablation_steps(records: Sequence[Mapping]) -> list[dict]:
    """``[{"settings", "label", "records"}]`` in sweep order, each label the change against the step before."""
    groups: dict[tuple, list] = {}
    for r in records:
        s = settings_of(r)
        if s is not None:
            groups.setdefault(s, []).append(r)
    ordered = sorted(groups.items(), key=lambda kv: min(_job_number(r) for r in kv[1]))
    steps, prev = [], None
    for s, recs in ordered:
        steps.append({"settings": s, "label": _label(prev, s), "records": recs})
        prev = s
    return steps


def _per_track(recs: Sequence[Mapping], metric: str) -> dict[str, float]:
    by_track: dict[str, list[float]] = {}
    for r in recs:
        by_track.setdefault(r["track"], []).append(ranked_value(r, metric))
    return {t: statistics.median(v) for t, v in by_track.items()}


def _summary(step: Any, change: str, perturbation: str, recs: Sequence[Mapping]) -> dict[str, Any]:
    """The row of ``recs`` (one step, one perturbation): laps, tracks, the medians of METRICS."""
    row: dict[str, Any] = {"step": step, "change": change, "perturbation": perturbation,
                           "laps": f"{sum(r.get('status') == 'ok' for r in recs)}/{len(recs)}",
                           "tracks": len({r["track"] for r in recs})}
    for metric, _ in METRICS:
        med = statistics.median(_per_track(recs, metric).values())
        row[metric] = med if math.isfinite(med) else None
    return row


def ablation_rows(records: Sequence[Mapping], reference: str = REFERENCE_CONTROLLER) -> list[dict]:
    """One row per (step, perturbation): laps, medians and, with ``reference`` runs, the counts;
    then the reference's own rows, for scale."""
    ref = [r for r in records if r.get("controller") == reference]
    rows = []
    for i, step in enumerate(ablation_steps(records)):
        for p in PERTURBATIONS:
            recs = [r for r in step["records"] if r.get("perturb") == p]
            if not recs:
                continue
            row = _summary(i, step["label"], p, recs)
            ref_p = [r for r in ref if r.get("perturb") == p]
            for metric, _ in METRICS if ref_p else ():
                per, ref_per = _per_track(recs, metric), _per_track(ref_p, metric)
                both = [t for t in per if t in ref_per]
                row[f"{metric}_le_{reference}"] = f"{sum(per[t] <= ref_per[t] for t in both)}/{len(both)}"
            rows.append(row)
    for p in PERTURBATIONS:
        recs = [r for r in ref if r.get("perturb") == p]
        if recs:
            rows.append(_summary(reference, f"controller={reference} (reference)", p, recs))
    return rows


def write_ablation_report(folder: str | os.PathLike, *, out: str | os.PathLike | None = None, note: str = "") -> Path:
    """ablation.md and ablation.csv of an ablation folder; returns the path of ablation.md."""
    records = collect_records(folder)
    steps = ablation_steps(records)
    if not steps:
        raise ValueError(f"{folder}: no GLC runs with settings (results.json 'glc') to ablate")
    rows = ablation_rows(records)
    out_dir = Path(out) if out is not None else Path(folder)
    out_dir.mkdir(parents=True, exist_ok=True)
    columns = ["step", "change", "perturbation", "laps", "tracks"]
    for metric, _ in METRICS:
        columns.append(metric)
        if any(f"{metric}_le_{REFERENCE_CONTROLLER}" in r for r in rows):
            columns.append(f"{metric}_le_{REFERENCE_CONTROLLER}")
    _write_csv(out_dir / "ablation.csv", rows, columns)
    seeds = sorted({r.get("seed") for s in steps for r in s["records"] if r.get("seed") is not None})
    lines = ["# GLC ablation", "", note or "", "",
             f"From {folder}: {len(steps)} settings of the GLC, tracks "
             f"{', '.join(sorted({r['track'] for s in steps for r in s['records']}))}, seeds {seeds}.",
             "Each value is the median over tracks of the track's median over seeds; a lost lap counts as "
             "the highest value (shown as n/a when the median itself is a lost lap). "
             f"`<= {REFERENCE_CONTROLLER}`: on how many tracks the step's median is at most the "
             f"{REFERENCE_CONTROLLER}'s.", "",
             "Step 0's settings: " + ", ".join(f"`{k}={v}`" for k, v in steps[0]["settings"]), ""]
    lines += markdown_table(rows, columns)
    path = out_dir / "ablation.md"
    path.write_text("\n".join(lines) + "\n")
    return path
