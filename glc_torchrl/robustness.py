"""The robustness study (``+experiment=robustness``) as a report: per controller and condition
MLE / RMSE / max steering rate / completion as heat maps and a table, each controller's breaking
points, and for mid-lap onsets the time until the lateral error is back under a threshold for good.

    from glc_torchrl.robustness import write_robustness_report
    write_robustness_report("outputs/experiments/robustness/2026-12-17_12-40-00")

Layers, from pure to I/O (as ``glc_torchrl.report``, whose records it reads):

- ``condition_of(results)``: a cell's condition (family, level, onset) from the ``perturbations``
  its results.json lists;
- ``recovery_time_s(t, e, onset_s, threshold_m)``: the mid-lap statistic on one trace;
- ``study_rows(records)``: one row per cell; ``condition_table``, ``breaking_points``: pure
  functions over those rows;
- ``write_heatmaps`` (matplotlib, Agg) and ``write_robustness_report`` (everything into one folder).
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from glc_torchrl.report import (
    PERTURBATIONS, TRACKS, _controller_order, _read_trace, _track_order, _write_csv, collect_records, dedupe, label,
    markdown_table, metric_value,
)

#: |lateral error| under which a mid-lap perturbation counts as recovered (m; the issue's 0.05 m)
RECOVERY_THRESHOLD_M = 0.05


@dataclass(frozen=True)
class Family:
    """A perturbation family of the study: which kind, which setting is its level, and which way
    is more severe (``sign``: +1 a larger level, -1 a smaller one; ``magnitude``: |level|)."""

    key: str
    title: str
    kind: str | None
    level: str | None
    sign: float = 1.0
    magnitude: bool = False
    mid_lap: bool = False

    def severity(self, level: float) -> float:
        return abs(level) if self.magnitude else self.sign * level


#: the study's families, in the report's order (a condition outside them is ``other``)
FAMILIES = (
    Family("none", "none", None, None),
    Family("steer_offset", "steer offset (deg)", "steer_offset", "offset_deg", magnitude=True),
    Family("friction", "friction scale, from the start", "friction", "scale", sign=-1.0),
    Family("friction_mid_lap", "friction scale, from mid-lap", "friction", "scale", sign=-1.0, mid_lap=True),
    Family("actuator_delay", "actuator delay (s)", "actuator_delay", "delay_s"),
    Family("mass", "mass and yaw inertia scale", "mass", "scale"),
    Family("pose_noise", "pose noise (m, 1 std)", "sensor_noise", "pose_std_m"),
    Family("other", "other", None, None),
)
FAMILY = {f.key: f for f in FAMILIES}
#: the families whose breaking point the report gives (the issue's: friction, delay, offset)
BREAKING_FAMILIES = ("friction", "friction_mid_lap", "actuator_delay", "steer_offset")


@dataclass(frozen=True)
class Condition:
    family: str
    level: float | None
    onset_s: float
    label: str

    @property
    def order(self) -> tuple:
        fam = FAMILY[self.family]
        sev = fam.severity(self.level) if self.level is not None else 0.0
        # offsets: by magnitude, then the negative one first
        return ([f.key for f in FAMILIES].index(self.family), sev, self.level if self.level is not None else 0.0,
                self.label)


def condition_of(results: Mapping[str, Any]) -> Condition:
    """A cell's condition from its results.json: the family of its one perturbation (``none``
    without any; ``other`` for a combination or a kind the study does not vary)."""
    perturbs = list(results.get("perturbations") or [])
    text = str(results.get("perturb") or "none")
    if not perturbs:
        return Condition("none", None, 0.0, "none")
    if len(perturbs) > 1:
        return Condition("other", None, 0.0, text)
    q = perturbs[0]
    onset = float(q.get("onset_s") or 0.0)
    for fam in FAMILIES:
        if fam.kind is not None and fam.kind == q.get("kind") and fam.mid_lap == (onset > 0):
            return Condition(fam.key, float(q[fam.level]), onset, text)
    return Condition("other", None, onset, text)


def recovery_time_s(t_s: Sequence[float], abs_error_m: Sequence[float], onset_s: float,
                    threshold_m: float = RECOVERY_THRESHOLD_M) -> float:
    """Time from ``onset_s`` until |lateral error| is under ``threshold_m`` and stays there to the
    end of the trace: 0 if it never reaches the threshold after the onset, ``inf`` if it is at or
    over the threshold at the last step (not recovered within the lap)."""
    last_bad = None
    for i, (t, e) in enumerate(zip(t_s, abs_error_m)):
        if t >= onset_s and not (abs(e) < threshold_m):  # NaN counts as over
            last_bad = i
    if last_bad is None:
        return 0.0
    if last_bad == len(t_s) - 1:
        return math.inf
    return float(t_s[last_bad + 1]) - float(onset_s)


#: columns of robustness_cells.csv
CELL_COLUMNS = ("controller", "track", "family", "level", "onset_s", "condition", "status", "completed",
                "mle_m", "rmse_m", "max_steer_rate_rad_s", "recovery_s", "recovery_s_unperturbed",
                "steps", "job_dir")


def study_rows(records: Sequence[Mapping], threshold_m: float = RECOVERY_THRESHOLD_M) -> list[dict]:
    """One row per used cell (``report.dedupe``): condition, status, metrics and, for mid-lap
    onsets, the recovery time and the same statistic of the unperturbed run of that controller
    and track from the same onset (what the road alone does to the error then)."""
    rows = []
    for r in records:
        if not r.get("used", True):
            continue
        res = r.get("results")
        cond = condition_of(res) if res is not None else Condition("other", None, 0.0, str(r.get("perturb")))
        rows.append({
            "controller": r.get("controller"), "track": r.get("track"), "family": cond.family, "level": cond.level,
            "onset_s": cond.onset_s, "condition": cond.label, "status": r["status"], "completed": r["status"] == "ok",
            "mle_m": metric_value(res, "mle_m"), "rmse_m": metric_value(res, "rmse_m"),
            "max_steer_rate_rad_s": metric_value(res, "max_steer_rate_rad_s"),
            "steps": (res or {}).get("steps"), "job_dir": r.get("job_dir"), "_trace": r.get("trace_csv"),
            "_order": cond.order, "recovery_s": None, "recovery_s_unperturbed": None,
        })
    traces: dict[str, Any] = {}

    def recovery(path, onset):
        if path not in traces:
            traces[path] = _read_trace(path)
        df = traces[path]
        if df is None:
            return None
        return recovery_time_s(df["t"].tolist(), df["lateral_error_m"].abs().tolist(), onset, threshold_m)

    baseline = {(r["controller"], r["track"]): r for r in rows if r["family"] == "none"}
    for r in rows:
        if not FAMILY[r["family"]].mid_lap:
            continue
        if r["completed"] and r["_trace"]:
            r["recovery_s"] = recovery(r["_trace"], r["onset_s"])
        base = baseline.get((r["controller"], r["track"]))
        if base is not None and base["completed"] and base["_trace"]:
            r["recovery_s_unperturbed"] = recovery(base["_trace"], r["onset_s"])
    rows.sort(key=lambda r: (_controller_order(r["controller"]), r["_order"], _track_order(r["track"])))
    return rows


def conditions(rows: Sequence[Mapping]) -> list[str]:
    """The study's conditions in the report's order (family, then severity)."""
    first: dict[str, tuple] = {}
    for r in rows:
        first.setdefault(r["condition"], r["_order"])
    return sorted(first, key=first.get)


def _median(values: Iterable[float | None]) -> float | None:
    vals = [v for v in values if v is not None and not math.isnan(v)]
    return statistics.median(vals) if vals else None


def condition_table(rows: Sequence[Mapping]) -> list[dict]:
    """Per controller and condition, over the tracks: completion k/n, the median and the worst of
    MLE / RMSE / max steering rate over the completed laps, and the median recovery time."""
    out = []
    for ctrl in sorted({r["controller"] for r in rows}, key=_controller_order):
        mine = [r for r in rows if r["controller"] == ctrl]
        for cond in conditions(mine):
            cells = [r for r in mine if r["condition"] == cond]
            done = [r for r in cells if r["completed"]]
            entry = {"controller": ctrl, "condition": cond, "completed": f"{len(done)}/{len(cells)}"}
            for m in ("mle_m", "rmse_m", "max_steer_rate_rad_s"):
                vals = [r[m] for r in done if r[m] is not None]
                entry[f"{m}_median"] = _median(vals)
                entry[f"{m}_worst"] = max(vals) if vals else None
            if FAMILY[cells[0]["family"]].mid_lap:
                rec = [r["recovery_s"] for r in cells if r["recovery_s"] is not None]
                entry["recovery_s_median"] = _median(rec)
                entry["not_recovered"] = sum(1 for v in rec if math.isinf(v))
                entry["recovery_s_unperturbed_median"] = _median(
                    [r["recovery_s_unperturbed"] for r in cells if r["recovery_s_unperturbed"] is not None])
            out.append(entry)
    return out


def breaking_points(rows: Sequence[Mapping]) -> list[dict]:
    """Per controller and family of ``BREAKING_FAMILIES``: the most severe level tested at which it
    still completes every lap, that level and every milder one included (for the steer offset: both
    signs of a magnitude), and the first level at which a lap is lost (None: none within the range)."""
    out = []
    for ctrl in sorted({r["controller"] for r in rows}, key=_controller_order):
        for key in BREAKING_FAMILIES:
            fam = FAMILY[key]
            cells = [r for r in rows if r["controller"] == ctrl and r["family"] == key and r["level"] is not None]
            if not cells:
                continue
            by_sev: dict[float, list] = {}
            for r in cells:
                by_sev.setdefault(fam.severity(r["level"]), []).append(r)
            held, broke = None, None
            for sev in sorted(by_sev):
                group = by_sev[sev]
                if all(r["completed"] for r in group):
                    held = group
                    continue
                broke = group
                break
            def level(group):
                if group is None:
                    return None
                lv = sorted({r["level"] for r in group})
                return max(abs(v) for v in lv) if fam.magnitude else lv[0]
            failed = [] if broke is None else sorted({r["track"] for r in broke if not r["completed"]}, key=_track_order)
            out.append({"controller": ctrl, "family": key, "title": fam.title, "holds_at": level(held),
                        "breaks_at": level(broke), "tracks_lost_there": ", ".join(failed),
                        "tested": ", ".join(f"{v:g}" for v in sorted({r["level"] for r in cells}, key=fam.severity))})
    return out


# ----------------------------------------------------------------------------------- figures

HEATMAP_METRICS = (("mle_m", "MLE (m)", True), ("rmse_m", "RMSE (m)", True),
                   ("max_steer_rate_rad_s", "max steering rate (rad/s)", True), ("completed", "lap completed", False))


def write_heatmaps(rows: Sequence[Mapping], out_dir: str | Path) -> list[Path]:
    """One PNG per metric: a panel per controller, conditions x tracks, one colour scale shared by
    the panels (log scale for the errors and rates); a lap not completed is a grey cell marked with
    its status, its partial numbers left out."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.colors import LogNorm, Normalize

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ctrls = sorted({r["controller"] for r in rows}, key=_controller_order)
    conds = conditions(rows)
    tracks = sorted({r["track"] for r in rows}, key=_track_order)
    cell = {(r["controller"], r["condition"], r["track"]): r for r in rows}
    written = []
    short = {"ok": "", "off_track": "off", "non_finite": "nan", "max_steps": "max", "failed": "fail"}
    for metric, title, log in HEATMAP_METRICS:
        grids = {}
        for c in ctrls:
            g = np.full((len(conds), len(tracks)), np.nan)
            for i, cond in enumerate(conds):
                for j, tr in enumerate(tracks):
                    r = cell.get((c, cond, tr))
                    if r is None:
                        continue
                    if metric == "completed":
                        g[i, j] = 1.0 if r["completed"] else 0.0
                    elif r["completed"] and r[metric] is not None and r[metric] > 0:
                        g[i, j] = r[metric]
            grids[c] = g
        finite = np.concatenate([g[np.isfinite(g)] for g in grids.values()]) if grids else np.array([])
        if metric == "completed" or not finite.size:
            norm, cmap = Normalize(0.0, 1.0), "RdYlGn"
        else:
            norm, cmap = (LogNorm(finite.min(), finite.max()) if log and finite.min() < finite.max()
                          else Normalize(finite.min(), finite.max())), "viridis"
        fig, axes = plt.subplots(1, len(ctrls), figsize=(3.2 + 2.3 * len(ctrls), 0.36 * len(conds) + 2.2),
                                 squeeze=False, sharey=True)
        im = None
        for ax, c in zip(axes[0], ctrls):
            cm = plt.get_cmap(cmap).copy()
            cm.set_bad("0.85")
            im = ax.imshow(np.ma.masked_invalid(grids[c]), norm=norm, cmap=cm, aspect="auto")
            ax.set_xticks(range(len(tracks)), [label(t) for t in tracks], rotation=45, ha="right", fontsize=7)
            ax.set_yticks(range(len(conds)), conds, fontsize=7)
            ax.set_title(label(c), fontsize=10)
            for i, cond in enumerate(conds):
                for j, tr in enumerate(tracks):
                    r = cell.get((c, cond, tr))
                    if r is None:
                        text = "-"
                    elif metric != "completed" and r["completed"] and r[metric] is not None:
                        v = r[metric]
                        text = f"{v:.2f}" if v >= 0.1 else f"{v:.3f}"
                    else:
                        text = short.get(r["status"], r["status"][:4])
                    ax.text(j, i, text, ha="center", va="center", fontsize=5.5, color="k" if metric == "completed" else "w")
        fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label=title)
        fig.suptitle(f"Robustness: {title} per condition and track", fontsize=11)
        p = out / f"robustness_{metric}.png"
        fig.savefig(p, dpi=120, bbox_inches="tight")
        plt.close(fig)
        written.append(p)
    return written


# ---------------------------------------------------------------------------------------- I/O

TABLE_COLUMNS = ("controller", "condition", "completed", "mle_m_median", "mle_m_worst", "rmse_m_median",
                 "rmse_m_worst", "max_steer_rate_rad_s_median", "max_steer_rate_rad_s_worst")
RECOVERY_COLUMNS = ("controller", "condition", "completed", "recovery_s_median", "not_recovered",
                    "recovery_s_unperturbed_median")
BREAKING_COLUMNS = ("controller", "title", "tested", "holds_at", "breaks_at", "tracks_lost_there")


def _wall_lines(root: Path) -> list[str]:
    """The jobs' wall times (``batch_index.json`` of each batched job)."""
    import json

    walls = []
    for p in sorted(root.rglob("batch_index.json")):
        try:
            walls.append((p.parent.name, float(json.loads(p.read_text())["wall_s"])))
        except (OSError, ValueError, KeyError, TypeError):
            continue
    if not walls:
        return []
    lines = ["Job wall times (s, the env loop of each job): "
             + ", ".join(f"{name} {w:.0f}" for name, w in walls) + f"; sum {sum(w for _, w in walls):.0f} s."]
    return lines


def write_robustness_report(folder: str | Path, *, out: str | Path | None = None, figures: bool = True,
                            threshold_m: float = RECOVERY_THRESHOLD_M, note: str = "") -> Path:
    """robustness.md, robustness_cells.csv, robustness_table.csv, breaking_points.csv and
    figures/robustness_*.png of every run under ``folder``, written into ``out`` (default:
    ``folder``). Returns the path of robustness.md."""
    root = Path(folder)
    out_dir = Path(out) if out is not None else root
    out_dir.mkdir(parents=True, exist_ok=True)
    records = dedupe(collect_records(root, skip=[out_dir / "figures"]))
    rows = study_rows(records, threshold_m)
    for r in rows:  # job folders relative to the sweep folder (the report may be copied elsewhere)
        if r["job_dir"]:
            try:
                r["job_dir"] = os.path.relpath(r["job_dir"], root)
            except ValueError:
                pass
    table = condition_table(rows)
    breaks = breaking_points(rows)
    _write_csv(out_dir / "robustness_cells.csv", rows, CELL_COLUMNS)
    _write_csv(out_dir / "robustness_table.csv", table)
    _write_csv(out_dir / "breaking_points.csv", breaks, BREAKING_COLUMNS)
    figs = write_heatmaps(rows, out_dir / "figures") if figures and rows else []

    n_ok = sum(r["completed"] for r in rows)
    failed = [r for r in records if r.get("used", True) and r["status"] == "failed"]
    lines = ["# Robustness study", "",
             f"Runs under `{root}` ({_dt.datetime.now().strftime('%Y-%m-%d %H:%M')}): {len(rows)} cells "
             f"({len({r['controller'] for r in rows})} controllers, {len({r['track'] for r in rows})} tracks, "
             f"{len(conditions(rows))} conditions), {n_ok} laps completed, {len(rows) - n_ok} not.", ""]
    if note:
        lines += [note, ""]
    lines += _wall_lines(root)
    if failed:
        lines += ["", "Failed jobs:", ""] + [f"- `{r.get('job_dir')}`: {r.get('error') or 'no results.json'}" for r in failed]
    lines += ["", "## Breaking points", "",
              "The most severe level tested at which the controller still completes every lap (that level and "
              "every milder one; for the steer offset both signs), and the first level at which a lap is lost.", ""]
    lines += markdown_table([{**b, "breaks_at": "none in the tested range" if b["breaks_at"] is None else b["breaks_at"],
                              "holds_at": "none" if b["holds_at"] is None else b["holds_at"]} for b in breaks],
                            BREAKING_COLUMNS)
    mid = [e for e in table if "recovery_s_median" in e]
    if mid:
        lines += ["", "## Mid-lap onsets: recovery", "",
                  f"Time from the onset until |lateral error| is under {threshold_m:g} m and stays there to the end "
                  "of the lap, median over the tracks whose lap was completed (`not_recovered`: tracks where it is "
                  "over the threshold at the finish). `recovery_s_unperturbed_median`: the same statistic, from "
                  "the same onset, of the unperturbed run of that controller and track, i.e. what the road alone "
                  "does to the error from then on.", ""]
        lines += markdown_table(mid, RECOVERY_COLUMNS, floats=1)
    lines += ["", "## Per controller and condition", "",
              "Over the tracks: laps completed, then median and worst over the completed laps (m, rad/s). "
              "Every cell: robustness_cells.csv.", ""]
    lines += markdown_table(table, TABLE_COLUMNS)
    if figs:
        lines += ["", "## Heat maps", ""]
        for p in figs:
            lines += [f"![{p.stem}]({p.relative_to(out_dir).as_posix()})", ""]
    report = out_dir / "robustness.md"
    report.write_text("\n".join(lines) + "\n")
    return report


def is_robustness_folder(folder: str | Path) -> bool:
    """Whether a sweep folder holds a robustness study: a cell whose condition is outside the
    paper's (none, D1, D2)."""
    records = collect_records(folder)
    return any(r.get("results") is not None and str(r.get("perturb")) not in (*PERTURBATIONS, "D1neg")
               for r in records)


__all__ = ["FAMILIES", "Condition", "condition_of", "recovery_time_s", "study_rows", "condition_table",
           "breaking_points", "write_heatmaps", "write_robustness_report", "is_robustness_folder",
           "RECOVERY_THRESHOLD_M", "TRACKS"]
