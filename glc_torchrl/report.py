"""The paper's evaluation as a report: results.json files of a sweep -> Tables II-VI beside the
paper's numbers, a generated summary, figures and a run index.

    from glc_torchrl.report import write_report
    write_report("outputs/experiments/paper/2026-12-13_02-30-00")   # report.md, *.csv, figures/

Layers, from pure to I/O:

- records: one dict per job (`record_from_results`, `failed_record`); `collect_records(folder)`
  reads every results.json under a folder (nested sweeps included) and every Hydra job folder
  without one (a failed job);
- tables and summary: `build_tables(records, paper_rows)` -> `Table`s in the paper's layout,
  `summary_lines(tables)`, `table_markdown`, `table_wide_rows`, `cell_rows`, `run_index_rows` —
  pure functions over records and the rows of `glc_torchrl/data/paper_results.csv`;
- `write_figures` (matplotlib, Agg) and `write_report` (everything into one folder);
- `ReportCallback`, a Hydra callback that writes the report when a multirun ends.

Cell statuses: ``ok`` (lap completed), the run's ``terminated_reason`` when the lap was not
completed (``off_track``, ``non_finite``, ``max_steps``, ``interrupted``), ``failed`` (a job folder
without results.json) and ``missing`` (no job for the cell). Only ``ok`` cells take part in "best".
"""

from __future__ import annotations

import csv
import datetime as _dt
import json
import math
import os
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from glc_torchrl.results import read_failure

#: The paper's numbers (a copy of shared/paper/paper_results.csv, packaged with the project).
PAPER_CSV = Path(__file__).resolve().parent / "data" / "paper_results.csv"

TRACKS = ("montreal", "sao_paulo", "barcelona", "kyalami", "yas_marina", "melbourne")
CONTROLLERS = ("glc", "mpc", "stanley")
#: controllers beyond the paper's, reported in tables of their own (EXTENSION_SPECS)
EXTRA_CONTROLLERS = ("mpc_offset_free",)
PERTURBATIONS = ("none", "D1", "D2")
VEHICLES = ("tesla_model3", "toyota_prius", "ford_mustang")
BASE_VEHICLE = "tesla_model3"  # the car of Tables II-V (the paper's baseline comparison)
SEGMENTS = ("straight", "turn", "overall")

LABELS = {
    "montreal": "Montreal", "sao_paulo": "Sao Paulo", "barcelona": "Barcelona", "kyalami": "Kyalami",
    "yas_marina": "Yas Marina", "melbourne": "Melbourne",
    "glc": "GLC", "mpc": "MPC", "stanley": "Stanley", "mpc_offset_free": "MPC offset-free",
    "tesla_model3": "Tesla Model 3", "toyota_prius": "Toyota Prius", "ford_mustang": "Ford Mustang",
    "straight": "Straight", "turn": "Turn", "overall": "Overall", "none": "none",
    "mle_m": "MLE (m)", "rmse_m": "RMSE (m)", "max_steer_rate_rad_s": "max steer rate (rad/s)",
    "gvm_position_rmse_m": "GVM position RMSE (m)",
}
COLORS = {"glc": "tab:green", "mpc": "tab:blue", "stanley": "tab:orange", "mpc_offset_free": "tab:purple"}
STRAIGHT_CURVATURE_1_M = 0.03  # the paper's straight / turn boundary (glc_torchrl.reference)


def label(key: str) -> str:
    return LABELS.get(key, key)


# ----------------------------------------------------------------------------------- records

def _get(d: Mapping | None, *path: str) -> Any:
    for k in path:
        if not isinstance(d, Mapping) or k not in d:
            return None
        d = d[k]
    return d


def _track_label(name: str | None, track_cfg: Mapping | None) -> str:
    """A named track keeps its name; ``track=file`` runs are labelled by the file's stem."""
    path = _get(track_cfg, "path")
    if path and (not name or name == "file" or name not in TRACKS):
        return Path(str(path)).stem
    return name or "?"


def record_from_results(results: Mapping[str, Any], *, job_dir: str | os.PathLike | None = None,
                        trace_csv: str | os.PathLike | None = None, overrides: Sequence[str] | None = None,
                        mtime: float = 0.0) -> dict:
    """One job's record from its results.json dict (the key contract of glc_torchrl.results)."""
    cfg = results.get("config") or {}
    status = "ok" if results.get("lap_completed") else str(results.get("terminated_reason") or "incomplete")
    return {
        "track": _track_label(results.get("track"), cfg.get("track")),
        "controller": results.get("controller"), "perturb": results.get("perturb"),
        "vehicle": results.get("vehicle"), "plant": results.get("plant"),
        "seed": controller_seed(results.get("controller"), cfg, results.get("controller_seed")),
        "status": status, "results": dict(results),
        "job_dir": str(job_dir) if job_dir is not None else None,
        "trace_csv": str(trace_csv) if trace_csv is not None else None,
        "overrides": list(overrides or []), "mtime": float(mtime), "used": True,
    }


def _perturb_label(perturb: Any) -> str:
    """A failed job's perturbation label from its raw config (the run writes the same in its
    results: preset entries joined by '+', or the kind at the top)."""
    if isinstance(perturb, str):
        return perturb
    if not isinstance(perturb, Mapping):
        return "none"
    if isinstance(perturb.get("name"), str):  # a config written before perturbations had kinds
        return perturb["name"]
    names = ([str(perturb["kind"])] if "kind" in perturb else []) + [
        str(k) for k, v in perturb.items() if isinstance(v, Mapping) and v]
    return "+".join(names) or "none"


def failed_record(config: Mapping[str, Any], *, job_dir: str | os.PathLike | None = None,
                  overrides: Sequence[str] | None = None, mtime: float = 0.0) -> dict:
    """A job that left its Hydra config but no results.json (it raised, or was killed); ``error``
    is the reason its failure.json gives (None: the process died without one)."""
    fail = read_failure(job_dir) if job_dir is not None else None
    error = None if fail is None else fail.get("error", "failure.json is unreadable")
    return {
        "error": error,
        "track": _track_label(_get(config, "track", "name"), config.get("track")),
        "controller": _get(config, "controller", "name"), "perturb": (fail or {}).get("perturb") or _perturb_label(config.get("perturb")),
        "vehicle": _get(config, "vehicle", "name"), "plant": _get(config, "plant", "name"),
        "seed": controller_seed(_get(config, "controller", "name"), config, None),
        "status": "failed", "results": None, "config": dict(config),
        "job_dir": str(job_dir) if job_dir is not None else None, "trace_csv": None,
        "overrides": list(overrides or []), "mtime": float(mtime), "used": True,
    }


#: controllers whose runs depend on ``controller.seed`` (their networks and pre-training); the
#: others are deterministic, one run per cell
SEEDED_CONTROLLERS = ("glc",)


def controller_seed(controller: str | None, config: Mapping | None, row_seed: int | None) -> int | None:
    """The controller seed of a run (a row's ``controller_seed``, else ``controller.seed``); None
    for a deterministic controller."""
    if controller not in SEEDED_CONTROLLERS:
        return None
    if row_seed is not None:
        return int(row_seed)
    seed = _get(config, "controller", "seed")
    return int(seed) if seed is not None else 0


def cell_key(rec: Mapping) -> tuple:
    return (rec["plant"], rec["track"], rec["perturb"], rec["vehicle"], rec["controller"])


def run_key(rec: Mapping) -> tuple:
    """A cell's run of one controller seed: the unit that reruns supersede."""
    return (*cell_key(rec), rec.get("seed"))


def dedupe(records: Iterable[dict]) -> list[dict]:
    """Several runs of one cell (plant, track, perturb, vehicle, controller) and controller seed:
    the newest with results.json is used (a failed job only when there is nothing else); the
    others stay in the list with ``used = False`` (the run index shows them as superseded). Runs of
    other seeds are all used: the cell is their median (``build_tables``)."""
    records = [dict(r) for r in records]
    best: dict[tuple, dict] = {}
    for r in records:
        k = run_key(r)
        cur = best.get(k)
        rank = (r["results"] is not None, r["mtime"])
        if cur is None or rank > (cur["results"] is not None, cur["mtime"]):
            best[k] = r
    for r in records:
        r["used"] = best[run_key(r)] is r
    return records


def metric_value(results: Mapping | None, metric: str, segment: str = "overall") -> float | None:
    """The number of one metric in a results.json dict (None where absent or not finite)."""
    if results is None:
        return None
    if metric in ("mle_m", "rmse_m"):
        v = _get(results, "metrics", segment, metric)
    elif metric == "max_steer_rate_rad_s":
        v = _get(results, "metrics", "max_steer_rate_rad_s")
    elif metric == "gvm_position_rmse_m":
        v = _get(results, "gvm", "position_rmse_m")
    elif metric == "lap_time_s":
        v = _get(results, "metrics", "lap_time_s")
    else:
        raise KeyError(f"unknown metric {metric!r}")
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


# ------------------------------------------------------------------------------- paper rows

def load_paper_rows(path: str | os.PathLike | None = None) -> list[dict]:
    """Rows of paper_results.csv: table, track, perturbation, vehicle, controller, segment,
    metric, value (float)."""
    p = Path(path) if path is not None else PAPER_CSV
    with open(p, newline="") as f:
        rows = list(csv.DictReader(f))
    need = {"table", "track", "perturbation", "vehicle", "controller", "segment", "metric", "value"}
    if rows and not need <= set(rows[0]):
        raise ValueError(f"{p}: expected columns {sorted(need)}, got {sorted(rows[0])}")
    for r in rows:
        r["value"] = float(r["value"])
    return rows


def paper_index(rows: Iterable[Mapping]) -> dict[tuple, float]:
    return {(r["table"], r["track"], r["perturbation"], r["vehicle"], r["controller"], r["segment"], r["metric"]):
            float(r["value"]) for r in rows}


# ----------------------------------------------------------------------------------- tables

@dataclass(frozen=True)
class Column:
    header: str  # flattened header, e.g. "Straight GLC"
    metric: str
    segment: str
    perturb: str
    vehicle: str
    controller: str
    group: str  # columns of one group compete for "best"; "" = no marking


@dataclass
class Cell:
    ours: float | None  # None unless status == "ok"
    paper: float | None
    status: str  # ok | off_track | non_finite | max_steps | interrupted | failed | missing
    incomplete: float | None = None  # the value of a run that did not complete the lap
    ours_mark: bool = False
    paper_mark: bool = False
    record: dict | None = None  # the run shown (over seeds: the median seed's)
    seeds: int = 1  # runs of the cell (controller seeds); ours is their median
    ours_min: float | None = None  # over the seeds that completed the lap
    ours_max: float | None = None
    worst_seed: int | None = None  # the highest value, a lap lost counting as the highest
    seeds_lost: int = 0  # seeds that did not complete the lap
    runs: list = field(default_factory=list)  # every run behind the cell (one per seed)

    def records(self) -> list:
        return self.runs or ([self.record] if self.record is not None else [])


@dataclass
class Block:
    title: str  # e.g. "MLE (m)"
    columns: list[Column]
    rows: list[str]  # track labels
    cells: dict[tuple[str, int], Cell] = field(default_factory=dict)


@dataclass
class Table:
    key: str  # table2 ... table6
    number: str  # II ... VI
    title: str
    plant: str
    paper_table: str  # the `table` column of paper_results.csv
    blocks: list[Block]
    mark: str  # "best" (lowest) or "worst" (highest, Table VI as in the paper) or ""
    note: str = ""
    decimals: int = 4

    @property
    def name(self) -> str:
        return f"Table {self.number}"


def _spec_table2() -> list[tuple[str, list[Column]]]:
    blocks = []
    for metric in ("mle_m", "rmse_m"):
        cols = [Column(f"{label(seg)} {label(c)}", metric, seg, "none", BASE_VEHICLE, c, f"{metric}/{seg}")
                for seg in SEGMENTS for c in CONTROLLERS]
        blocks.append((label(metric), cols))
    return blocks


def _spec_table3() -> list[tuple[str, list[Column]]]:
    m = "max_steer_rate_rad_s"
    cols = [Column(f"none {label(c)}", m, "overall", "none", BASE_VEHICLE, c, "none") for c in CONTROLLERS]
    cols += [Column(f"{p} {label(c)}", m, "overall", p, BASE_VEHICLE, c, p) for c in CONTROLLERS for p in ("D1", "D2")]
    return [(label(m), cols)]


def _spec_table4() -> list[tuple[str, list[Column]]]:
    return [("RMSE (m)", [Column("GLC", "gvm_position_rmse_m", "overall", "none", BASE_VEHICLE, "glc", "")])]


def _spec_table5() -> list[tuple[str, list[Column]]]:
    blocks = []
    for metric in ("mle_m", "rmse_m"):
        cols = [Column(f"{p} {label(seg)} {label(c)}", metric, seg, p, BASE_VEHICLE, c, f"{metric}/{p}/{seg}")
                for p in ("D1", "D2") for seg in ("turn", "overall") for c in CONTROLLERS]
        blocks.append((label(metric), cols))
    return blocks


def _spec_table6() -> list[tuple[str, list[Column]]]:
    return [(label(metric), [Column(label(v), metric, "overall", "none", v, "glc", metric) for v in VEHICLES])
            for metric in ("mle_m", "rmse_m")]


#: key, number, title, paper table, column spec, mark, note, decimals
TABLE_SPECS: tuple[tuple, ...] = (
    ("table2", "II", "Path tracking without perturbation (Tesla Model 3)", "comparison_no_perturbation",
     _spec_table2, "best", "", 4),
    ("table3", "III", "Maximum steering rate (rad/s)", "max_steering_rate", _spec_table3, "best",
     "one group per perturbation", 2),
    ("table4", "IV", "GVM one-step position RMSE (GLC, no perturbation)", "gvm_position_rmse",
     _spec_table4, "", "", 4),
    ("table5", "V", "Path tracking with perturbation D1 / D2 (Tesla Model 3)", "comparison_perturbed",
     _spec_table5, "best", "", 4),
    ("table6", "VI", "GLC on three cars, no perturbation (overall)", "vehicles", _spec_table6, "worst",
     "the worst car per track and metric is marked, as in the paper", 4),
)


def _spec_offset_free() -> list[tuple[str, list[Column]]]:
    """Ours, not the paper's: the offset-free MPC beside the paper's MPC and the GLC (issue 14)."""
    ctrls = ("glc", "mpc", "mpc_offset_free")
    blocks = []
    for metric in ("mle_m", "rmse_m", "max_steer_rate_rad_s"):
        cols = [Column(f"{p} {label(c)}", metric, "overall", p, BASE_VEHICLE, c, f"{metric}/{p}")
                for p in PERTURBATIONS for c in ctrls]
        blocks.append((label(metric), cols))
    return blocks


#: tables beyond the paper's (same fields as TABLE_SPECS, no paper column); each appears where the
#: controller of EXTENSION_REQUIRES ran on the plant
EXTENSION_SPECS: tuple[tuple, ...] = (
    ("offset_free", "VII", "Offset-free MPC beside the paper's MPC and the GLC (ours, Tesla Model 3, overall)", "",
     _spec_offset_free, "best", "one group per perturbation and metric; not in the paper", 4),
)
EXTENSION_REQUIRES = {"offset_free": "mpc_offset_free"}


def _rows_for(records: Sequence[Mapping]) -> list[str]:
    """The paper's six tracks, then any other track of the records (sorted)."""
    extra = sorted({r["track"] for r in records} - set(TRACKS))
    return list(TRACKS) + extra


def build_tables(records: Sequence[Mapping], paper_rows: Iterable[Mapping]) -> list[Table]:
    """Tables II-VI per plant, for each table that has at least one run among the records.

    ``records`` from `record_from_results` / `failed_record` (deduplicated or not: the ``used``
    flag is honoured when present); ``paper_rows`` from `load_paper_rows`.
    """
    paper = paper_index(paper_rows)
    used = [r for r in records if r.get("used", True)]
    by_key: dict[tuple, list[dict]] = {}
    for r in sorted(used, key=lambda r: (r.get("seed") is None, r.get("seed") or 0)):
        by_key.setdefault(cell_key(r), []).append(r)
    plants = sorted({r["plant"] for r in used if r.get("plant")}, key=lambda p: (p != "dynamic", p))
    tracks = _rows_for(used)
    tables = []
    for plant in plants:
        ran = {r.get("controller") for r in used if r.get("plant") == plant}
        for key, number, title, ptable, spec, mark, note, decimals in TABLE_SPECS + EXTENSION_SPECS:
            if key in EXTENSION_REQUIRES and EXTENSION_REQUIRES[key] not in ran:
                continue
            blocks = []
            any_run = False
            for btitle, cols in spec():
                block = Block(btitle, cols, list(tracks))
                for track in tracks:
                    for j, col in enumerate(cols):
                        recs = by_key.get((plant, track, col.perturb, col.vehicle, col.controller))
                        pv = paper.get((ptable, track, col.perturb, col.vehicle, col.controller, col.segment, col.metric))
                        if recs is None:
                            cell = Cell(None, pv, "missing")
                        else:
                            cell = seed_cell(recs, col, pv)
                            any_run = True
                        block.cells[(track, j)] = cell
                # drop extra tracks (not in the paper) that have no run in this block
                block.rows = [t for t in block.rows if t in TRACKS
                              or any(block.cells[(t, j)].status != "missing" for j in range(len(cols)))]
                _mark(block, mark)
                blocks.append(block)
            if any_run:
                tables.append(Table(key, number, title, plant, ptable, blocks, mark, note, decimals))
    return tables


def ranked_value(rec: Mapping, metric: str, segment: str = "overall") -> float:
    """A run's metric for ranking seeds: the value of a completed lap, +inf for a lost lap or a
    missing value (a lost lap counts as the highest value)."""
    v = metric_value(rec.get("results"), metric, segment)
    return v if rec.get("status") == "ok" and v is not None else math.inf


def seed_cell(recs: Sequence[Mapping], col: Column, paper: float | None) -> Cell:
    """The cell of ``col`` from its runs: one run as it is; several controller seeds as their median,
    a seed that did not complete the lap counting as the highest value (so the cell is a lap lost
    when more than half of the seeds lost it), with the range over the seeds that completed it, the
    worst seed and how many seeds lost the lap. The record shown is the median seed's."""
    def one(rec):
        v = metric_value(rec["results"], col.metric, col.segment)
        ok = rec["status"] == "ok"
        return v, ok

    if len(recs) == 1:
        rec = recs[0]
        v, ok = one(rec)
        cell = Cell(v if ok else None, paper, rec["status"], incomplete=None if ok else v, record=dict(rec))
        if ok and v is None:
            cell.status = "n/a"  # e.g. no turn on the track, no GVM in the run
        return cell
    vals = [one(r) for r in recs]
    if all(ok and v is None for v, ok in vals):
        return Cell(None, paper, "n/a", record=dict(recs[0]), seeds=len(recs), runs=[dict(r) for r in recs])
    key = [ranked_value(r, col.metric, col.segment) for r in recs]
    order = sorted(range(len(recs)), key=lambda i: key[i])
    n = len(order)
    lo_i, hi_i = order[(n - 1) // 2], order[n // 2]
    median = 0.5 * (key[lo_i] + key[hi_i])
    done = [k for k in key if math.isfinite(k)]
    worst = max(range(n), key=lambda i: key[i])
    shown = recs[lo_i]
    cell = Cell(median if math.isfinite(median) else None, paper, "ok", record=dict(shown), seeds=n,
                ours_min=min(done) if done else None, ours_max=max(done) if done else None,
                worst_seed=recs[worst].get("seed"), seeds_lost=n - len(done), runs=[dict(r) for r in recs])
    if not math.isfinite(median):  # more than half the seeds lost the lap: the cell did
        lost = [recs[i]["status"] for i in order if not math.isfinite(key[i])]
        cell.status = max(set(lost), key=lost.count)
        cell.record = dict(recs[order[-1]])
    return cell


def _mark(block: Block, mark: str) -> None:
    if not mark:
        return
    pick = min if mark == "best" else max
    groups: dict[str, list[int]] = {}
    for j, col in enumerate(block.columns):
        if col.group:
            groups.setdefault(col.group, []).append(j)
    for track in block.rows:
        for idx in groups.values():
            if len(idx) < 2:
                continue
            cells = [block.cells[(track, j)] for j in idx]
            for attr, flag in (("ours", "ours_mark"), ("paper", "paper_mark")):
                vals = [getattr(c, attr) for c in cells]
                finite = [v for v in vals if v is not None]
                if attr == "ours":
                    if mark == "worst" and any(c.status != "ok" for c in cells):
                        continue  # "worst" needs every car: a car that failed may be the worst
                    # best: among the completed laps, if at least two cells ran (a run that left
                    # the track competed and lost; a missing or failed job did not compete)
                    ran = sum(c.status not in ("missing", "failed") for c in cells)
                    if not finite or ran < 2:
                        continue
                elif len(finite) < 2:
                    continue
                target = pick(finite)
                for c, v in zip(cells, vals):
                    if v is not None and v == target:
                        setattr(c, flag, True)


def best_controller(block: Block, track: str, group: str, which: str = "ours") -> str | None:
    """The controller (or car, Table VI) marked in one column group of one row."""
    for j, col in enumerate(block.columns):
        if col.group == group:
            c = block.cells[(track, j)]
            if (c.ours_mark if which == "ours" else c.paper_mark):
                return col.controller if len({k.controller for k in block.columns if k.group == group}) > 1 \
                    else col.vehicle
    return None


# ----------------------------------------------------------------------------- formatting

def fmt(v: float | None, decimals: int = 4) -> str:
    return "–" if v is None else f"{v:.{decimals}f}"


def cell_text(cell: Cell, decimals: int = 4, markdown: bool = True, paper: bool = True) -> str:
    """"ours (paper)" (``paper=False``, a table beyond the paper's: ours alone); a run that did
    not produce a number shows its status instead of ours."""
    b = "**" if markdown else ""
    if cell.status == "ok":
        ours = fmt(cell.ours, decimals)
        ours = f"{b}{ours}{b}" if cell.ours_mark else ours
    else:
        ours = cell.status
    if cell.seeds > 1:  # median [range], seeds (and laps lost)
        rng = f"{fmt(cell.ours_min, decimals)}-{fmt(cell.ours_max, decimals)}" if cell.ours_min is not None else "-"
        ours += f" [{rng}, {cell.seeds} seeds" + (f", {cell.seeds_lost} lost" if cell.seeds_lost else "") + "]"
    if not paper:
        return ours
    p = fmt(cell.paper, decimals)
    p = f"{b}{p}{b}" if cell.paper_mark and cell.paper is not None else p
    return f"{ours} ({p})"


def table_markdown(table: Table) -> list[str]:
    mark_word = {"best": "bold = best (lowest) of its group, ours and the paper's marked separately",
                 "worst": "bold = worst (highest) of its group, ours and the paper's marked separately",
                 "": ""}[table.mark]
    lines = [f"### {table.name}: {table.title} — plant `{table.plant}`", ""]
    legend = "Each cell: ours (paper)." if table.paper_table else "Each cell: ours (no paper column: not in the paper)."
    if mark_word:
        legend += f" {mark_word[0].upper()}{mark_word[1:]}."
    if table.note:
        legend += f" {table.note[0].upper()}{table.note[1:]}."
    lines += [legend, ""]
    for block in table.blocks:
        lines.append(f"| {block.title} | " + " | ".join(c.header for c in block.columns) + " |")
        lines.append("|---|" + "---|" * len(block.columns))
        for track in block.rows:
            cells = [cell_text(block.cells[(track, j)], table.decimals, paper=bool(table.paper_table))
                     for j in range(len(block.columns))]
            lines.append(f"| {label(track)} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def table_wide_rows(table: Table) -> list[dict]:
    """The table in the paper's layout for CSV: one row per (block, track); per column
    ``<header> ours`` / ``<header> paper`` (ours: the number, or the status when there is none),
    and per column group the marked controller (or car) of ours and of the paper."""
    out = []
    for block in table.blocks:
        groups = list(dict.fromkeys(c.group for c in block.columns if c.group))
        names = {g: _group_name([c.header for c in block.columns if c.group == g]) for g in groups}
        for track in block.rows:
            row: dict[str, Any] = {"plant": table.plant, "metric": block.title, "track": track}
            for j, col in enumerate(block.columns):
                c = block.cells[(track, j)]
                row[f"{col.header} ours"] = c.ours if c.status == "ok" else c.status
                row[f"{col.header} paper"] = c.paper
            for g in groups:
                if table.mark:
                    row[f"{table.mark} {names[g]} ours"] = best_controller(block, track, g, "ours")
                    row[f"{table.mark} {names[g]} paper"] = best_controller(block, track, g, "paper")
            out.append(row)
    return out


def _group_name(headers: Sequence[str]) -> str:
    """The words the headers of a column group share ("Straight GLC", "Straight MPC" -> "Straight")."""
    words = [h.split() for h in headers]
    common = []
    for ws in zip(*words):
        if len(set(ws)) != 1:
            break
        common.append(ws[0])
    return " ".join(common) or "car"


CELL_COLUMNS = ("table", "plant", "track", "perturbation", "vehicle", "controller", "segment", "metric",
                "ours", "paper", "status", "ours_incomplete", "ours_marked", "paper_marked", "mark", "job_dir",
                "seeds", "ours_min", "ours_max", "worst_seed", "seeds_lost")


def cell_rows(tables: Sequence[Table]) -> list[dict]:
    """Every cell of every table, tidy (CELL_COLUMNS)."""
    out = []
    for t in tables:
        for block in t.blocks:
            for track in block.rows:
                for j, col in enumerate(block.columns):
                    c = block.cells[(track, j)]
                    out.append({
                        "table": t.number, "plant": t.plant, "track": track, "perturbation": col.perturb,
                        "vehicle": col.vehicle, "controller": col.controller, "segment": col.segment,
                        "metric": col.metric, "ours": c.ours, "paper": c.paper, "status": c.status,
                        "ours_incomplete": c.incomplete, "ours_marked": c.ours_mark, "paper_marked": c.paper_mark,
                        "mark": t.mark, "job_dir": (c.record or {}).get("job_dir"),
                        "seeds": c.seeds, "ours_min": c.ours_min, "ours_max": c.ours_max, "worst_seed": c.worst_seed,
                        "seeds_lost": c.seeds_lost,
                    })
    return out


# ----------------------------------------------------------------------------------- summary

def _find(tables: Sequence[Table], key: str, plant: str) -> Table | None:
    return next((t for t in tables if t.key == key and t.plant == plant), None)


def _col_index(block: Block, **want) -> dict[str, int]:
    """controller -> column index of the columns matching ``want`` (metric, segment, perturb...)."""
    return {c.controller: j for j, c in enumerate(block.columns)
            if all(getattr(c, k) == v for k, v in want.items())}


def _pct(a: float, b: float) -> str:
    return f"{100.0 * (a - b) / b:+.0f} %" if b else "n/a"


def _glc_beats_both(cells: Mapping[str, Any], attr: str) -> bool:
    """The GLC cell's ``attr`` ("ours" | "paper") is below both MPC's and Stanley's."""
    return getattr(cells["glc"], attr) < min(getattr(cells[c], attr) for c in ("mpc", "stanley"))


def summary_lines(tables: Sequence[Table]) -> list[str]:
    """Per plant and perturbation: on how many of the six tracks GLC beats both MPC and Stanley
    on overall MLE and RMSE (ours, and the paper's), where GLC loses and by how much; the steering
    rate, the GVM and the cars in a line each."""
    lines: list[str] = []
    for plant in dict.fromkeys(t.plant for t in tables):
        lines.append(f"**Plant `{plant}`**")
        lines.append("")
        for pert in PERTURBATIONS:
            table = _find(tables, "table2" if pert == "none" else "table5", plant)
            if table is None:
                continue
            parts = []
            losses = []
            for block, metric in zip(table.blocks, ("mle_m", "rmse_m")):
                idx = _col_index(block, metric=metric, segment="overall", perturb=pert)
                if set(idx) != set(CONTROLLERS):
                    continue
                ours_n = ours_of = paper_n = paper_of = 0
                for track in TRACKS:
                    cells = {c: block.cells[(track, idx[c])] for c in CONTROLLERS}
                    if all(cells[c].status == "ok" and cells[c].ours is not None for c in CONTROLLERS):
                        ours_of += 1
                        others = {c: cells[c].ours for c in ("mpc", "stanley")}
                        g = cells["glc"].ours
                        if g < min(others.values()):
                            ours_n += 1
                        else:
                            best_c = min(others, key=others.get)
                            losses.append(f"{label(track)} {label(metric).split()[0]} {fmt(g)} m vs "
                                          f"{label(best_c)} {fmt(others[best_c])} m "
                                          f"(+{fmt(g - others[best_c])} m, {_pct(g, others[best_c])})")
                    elif cells["glc"].status not in ("ok", "missing"):
                        losses.append(f"{label(track)}: GLC {cells['glc'].status}")
                    if all(cells[c].paper is not None for c in CONTROLLERS):
                        paper_of += 1
                        paper_n += _glc_beats_both(cells, "paper")
                name = label(metric).split()[0]
                parts.append(f"{name} on {ours_n} of {ours_of} tracks (paper: {paper_n} of {paper_of})" if ours_of else
                             f"{name}: no track where all three completed the lap (paper: {paper_n} of {paper_of})")
            if not parts:
                continue
            glc_cells = [table.blocks[0].cells[(t, j)] for t in TRACKS for j, c in enumerate(table.blocks[0].columns)
                         if c.controller == "glc" and c.perturb == pert]
            if all(c.status == "missing" for c in glc_cells):
                lines.append(f"- **{pert}**: no GLC run.")
                continue
            lines.append(f"- **{pert}**: GLC beats both MPC and Stanley on overall " + "; ".join(parts) + ".")
            seen = []
            for s in losses:  # "GLC off_track" appears once per metric: keep one
                if s not in seen:
                    seen.append(s)
            if seen:
                lines.append("  GLC loses: " + "; ".join(seen) + ".")
        t3 = _find(tables, "table3", plant)
        if t3 is not None:
            block = t3.blocks[0]
            parts = []
            for pert in PERTURBATIONS:
                idx = _col_index(block, perturb=pert)
                if set(idx) != set(CONTROLLERS):
                    continue
                n = of = pn = pof = 0
                for track in TRACKS:
                    cells = {c: block.cells[(track, idx[c])] for c in CONTROLLERS}
                    if all(cells[c].status == "ok" and cells[c].ours is not None for c in CONTROLLERS):
                        of += 1
                        n += _glc_beats_both(cells, "ours")
                    if all(cells[c].paper is not None for c in CONTROLLERS):
                        pof += 1
                        pn += _glc_beats_both(cells, "paper")
                if of:
                    parts.append(f"{pert} on {n} of {of} tracks (paper: {pn} of {pof})")
            if parts:
                lines.append("- **Steering rate**: GLC has the lowest maximum steering rate: " + "; ".join(parts) + ".")
        t4 = _find(tables, "table4", plant)
        if t4 is not None:
            cells = [t4.blocks[0].cells[(t, 0)] for t in TRACKS]
            ours = [c.ours for c in cells if c.status == "ok" and c.ours is not None]
            paper = [c.paper for c in cells if c.paper is not None]
            if ours:
                lines.append(f"- **GVM**: one-step position RMSE {min(ours):.4f}-{max(ours):.4f} m on {len(ours)} "
                             f"tracks, mean {sum(ours) / len(ours):.4f} m (paper: {min(paper):.3f}-{max(paper):.3f} m, "
                             f"mean {sum(paper) / len(paper):.3f} m).")
        tof = _find(tables, "offset_free", plant)
        if tof is not None:
            parts = []
            for pert in PERTURBATIONS:
                words = []
                for block, metric in zip(tof.blocks, ("mle_m", "rmse_m", "max_steer_rate_rad_s")):
                    idx = _col_index(block, perturb=pert)
                    pairs = [(block.cells[(t, idx["mpc_offset_free"])], block.cells[(t, idx["mpc"])]) for t in TRACKS]
                    pairs = [(a.ours, b.ours) for a, b in pairs if a.status == "ok" and b.status == "ok"
                             and a.ours is not None and b.ours is not None]
                    if pairs:
                        lower = sum(a < b for a, b in pairs)
                        ratio = statistics.median(a / b for a, b in pairs) if all(b for _, b in pairs) else None
                        words.append(f"{label(metric).split()[0] if metric != 'max_steer_rate_rad_s' else 'max steer rate'} "
                                     f"lower on {lower} of {len(pairs)}"
                                     + (f" (median ratio {ratio:.2f})" if ratio is not None else ""))
                if words:
                    parts.append(f"{pert}: " + ", ".join(words))
            if parts:
                lines.append("- **Offset-free MPC against the paper's MPC** (ours): " + "; ".join(parts) + ".")
        t6 = _find(tables, "table6", plant)
        if t6 is not None:
            parts = []
            for block, metric in zip(t6.blocks, ("mle_m", "rmse_m")):
                agree = of = 0
                worst = {}
                for track in TRACKS:
                    o, p = best_controller(block, track, metric, "ours"), best_controller(block, track, metric, "paper")
                    if o is not None:
                        of += 1
                        agree += o == p
                        worst[o] = worst.get(o, 0) + 1
                if of:
                    w = ", ".join(f"{label(v)} {n}" for v, n in sorted(worst.items(), key=lambda kv: -kv[1]))
                    parts.append(f"{label(metric).split()[0]}: worst car {w} of {of} tracks, same as the paper "
                                 f"on {agree}")
            if parts:
                lines.append("- **Cars (GLC)**: " + "; ".join(parts) + ".")
        lines.append("")
    return lines


# ------------------------------------------------------------------------------------ goals

#: issue 14's goals for the GLC against the paper's MPC, per plant: (metric, segment, at least this
#: many of the six tracks with GLC <= MPC, in each of none / D1 / D2); judged on the cells' values
#: (medians over seeds)
GOALS: dict[str, tuple[tuple[str, int], ...]] = {
    "dynamic": (("mle_m", 5), ("rmse_m", 6), ("max_steer_rate_rad_s", 5)),
    "commonroad_mb": (("mle_m", 4),),
}
#: the other cars: every lap completed and MLE within this factor of the Tesla's, per track
CAR_MLE_FACTOR = 1.5


def goal_lines(tables: Sequence[Table]) -> list[str]:
    """Met or not, per goal of ``GOALS`` (GLC at most the paper's MPC on enough of the six tracks,
    with the tracks where it is not) and the cars' goal (``CAR_MLE_FACTOR``); [] without GLC runs."""
    lines: list[str] = []
    for plant in dict.fromkeys(t.plant for t in tables):
        goals = GOALS.get(plant)
        if not goals:
            continue
        out = []
        for metric, need in goals:
            for pert in PERTURBATIONS:
                key = "table3" if metric == "max_steer_rate_rad_s" else ("table2" if pert == "none" else "table5")
                table = _find(tables, key, plant)
                if table is None:
                    continue
                block = next((b for b in table.blocks if b.columns and b.columns[0].metric == metric), None)
                if block is None:
                    continue
                idx = _col_index(block, metric=metric, segment="overall", perturb=pert)
                if not {"glc", "mpc"} <= set(idx):
                    continue
                ok_n, misses, ran = 0, [], 0
                for track in TRACKS:
                    g, m = block.cells[(track, idx["glc"])], block.cells[(track, idx["mpc"])]
                    if g.status == "missing" or m.status == "missing":
                        continue
                    ran += 1
                    if g.status == "ok" and m.status == "ok" and g.ours is not None and m.ours is not None \
                            and g.ours <= m.ours:
                        ok_n += 1
                    else:
                        misses.append(f"{label(track)} {fmt(g.ours) if g.status == 'ok' else g.status} vs "
                                      f"{fmt(m.ours) if m.status == 'ok' else m.status}")
                if ran == 0:
                    continue
                verdict = "met" if ok_n >= need and ran == len(TRACKS) else "**not met**"
                seeds = max((block.cells[(t, idx["glc"])].seeds for t in TRACKS), default=1)
                out.append(f"- {label(metric)}, {pert}: GLC <= MPC on {ok_n} of {ran} (goal: {need} of 6): {verdict}"
                           + (f" (medians over {seeds} seeds)" if seeds > 1 else "")
                           + (f"; not on: {'; '.join(misses)}" if misses else "") + ".")
        lost = [(t.key, b.title, tr) for t in tables if t.plant == plant and t.key in ("table2", "table5")
                for b in t.blocks[:1] for tr in TRACKS for j, c in enumerate(b.columns)
                if c.controller == "glc" and b.cells[(tr, j)].status not in ("ok", "missing", "n/a")]
        t6 = _find(tables, "table6", plant)
        if t6 is not None:
            block = t6.blocks[0]
            idx = {c.vehicle: j for j, c in enumerate(block.columns)}
            for v in VEHICLES:
                if v == BASE_VEHICLE or v not in idx:
                    continue
                bad = []
                ran = 0
                for track in TRACKS:
                    c, base = block.cells[(track, idx[v])], block.cells[(track, idx[BASE_VEHICLE])]
                    if c.status == "missing":
                        continue
                    ran += 1
                    if c.status != "ok":
                        bad.append(f"{label(track)} {c.status}")
                    elif base.status == "ok" and c.ours is not None and base.ours and c.ours > CAR_MLE_FACTOR * base.ours:
                        bad.append(f"{label(track)} {c.ours / base.ours:.2f}x")
                if ran:
                    out.append(f"- {label(v)}: every lap and MLE within {CAR_MLE_FACTOR}x of the Tesla's on "
                               f"{ran - len(bad)} of {ran}: {'met' if not bad and ran == len(TRACKS) else '**not met**'}"
                               + (f" (not on: {'; '.join(bad)})" if bad else "") + ".")
        if out:
            lines += [f"**Plant `{plant}`** (against the paper's MPC; no lap lost: "
                      f"{'met' if not lost else '**not met**, ' + str(len(lost)) + ' GLC laps lost'})", "", *out, ""]
    return lines


# --------------------------------------------------------------------------------- run index

INDEX_COLUMNS = ("job_dir", "plant", "track", "perturb", "vehicle", "controller", "controller_seed", "status",
                 "used", "tables", "seed", "steps", "lap_time_s", "wall_s", "overrides", "python", "torch", "torchrl",
                 "tensordict")


def run_index_rows(records: Sequence[Mapping], tables: Sequence[Table], root: str | os.PathLike | None = None) -> list[dict]:
    """Which job produced which cell: its folder, overrides, seed, versions and wall time."""
    feeds: dict[int, set[str]] = {}
    for t in tables:
        for block in t.blocks:
            for cell in block.cells.values():
                for rec in cell.records():
                    feeds.setdefault(_rid(rec), set()).add(t.number)
    order = {n: i for i, n in enumerate(("II", "III", "IV", "V", "VI", "VII"))}
    out = []
    def rank(value, known):
        return (known.index(value), "") if value in known else (len(known), str(value))

    for r in sorted(records, key=lambda r: (str(r.get("plant")), rank(r.get("controller"), CONTROLLERS),
                                            rank(r.get("perturb"), PERTURBATIONS), rank(r.get("vehicle"), VEHICLES),
                                            _track_order(r.get("track")), str(r.get("job_dir")))):
        res = r.get("results") or {}
        job = r.get("job_dir")
        if job and root is not None:
            try:
                job = os.path.relpath(job, root)
            except ValueError:
                pass
        out.append({
            "job_dir": job, "plant": r.get("plant"), "track": r.get("track"), "perturb": r.get("perturb"),
            "vehicle": r.get("vehicle"), "controller": r.get("controller"), "controller_seed": r.get("seed"),
            "status": r.get("status"),
            "used": "yes" if r.get("used", True) else "superseded",
            "tables": ",".join(sorted(feeds.get(_rid(r), ()), key=order.get)) if r.get("used", True) else "",
            "seed": res.get("seed", _get(r.get("config"), "run", "seed")), "steps": res.get("steps"),
            "lap_time_s": _get(res, "metrics", "lap_time_s"), "wall_s": _get(res, "timing", "wall_s"),
            "overrides": " ".join(r.get("overrides") or []),
            **{k: _get(res, "versions", k) for k in ("python", "torch", "torchrl", "tensordict")},
        })
    return out


def _rid(rec: Mapping) -> tuple:
    return (*cell_key(rec), rec.get("job_dir"), rec.get("mtime"))


def _track_order(track: str | None) -> tuple:
    return (TRACKS.index(track), "") if track in TRACKS else (len(TRACKS), str(track))


def _controller_order(controller: str | None) -> tuple:
    known = CONTROLLERS + EXTRA_CONTROLLERS
    return (known.index(controller), "") if controller in known else (len(known), str(controller))


def markdown_table(rows: Sequence[Mapping], columns: Sequence[str], floats: int = 4) -> list[str]:
    def f(v):
        if v is None:
            return ""
        if isinstance(v, float):
            return f"{v:.{floats}g}" if abs(v) < 1e-3 and v != 0 else f"{v:.{floats}f}".rstrip("0").rstrip(".")
        return str(v).replace("|", "\\|")
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(f(r.get(c)) for c in columns) + " |" for r in rows]
    return lines


# ---------------------------------------------------------------------------------------- I/O

def _read_yaml(path: Path) -> Any:
    from omegaconf import OmegaConf

    try:
        return OmegaConf.to_container(OmegaConf.load(path), resolve=False)
    except Exception:  # noqa: BLE001  (a broken file must not stop the report)
        return None


def collect_records(folder: str | os.PathLike, *, skip: Iterable[str | os.PathLike] = ()) -> list[dict]:
    """Every job under ``folder`` (searched recursively, so a folder of sweeps works): a record per
    results.json, and a ``failed`` record per Hydra job folder (.hydra/config.yaml) without one."""
    root = Path(folder)
    skip_dirs = [Path(s).resolve() for s in skip]
    records = []
    seen_dirs = set()

    def skipped(p: Path) -> bool:
        rp = p.resolve()
        return any(rp == s or s in rp.parents for s in skip_dirs)

    for path in sorted(root.rglob("results.json")):
        if skipped(path):
            continue
        job = path.parent
        try:
            res = json.loads(path.read_text())
        except (OSError, ValueError):
            res = None
        hydra_dir = job / ".hydra"
        if job.parent.name == "rows" and not hydra_dir.is_dir():  # a batched job's row: the job's overrides
            hydra_dir = job.parent.parent / ".hydra"
        overrides = _read_yaml(hydra_dir / "overrides.yaml") if (hydra_dir / "overrides.yaml").is_file() else None
        if not isinstance(res, dict) or "metrics" not in res:
            cfg = _read_yaml(job / ".hydra" / "config.yaml")
            if isinstance(cfg, dict):
                records.append(failed_record(cfg, job_dir=job, overrides=overrides, mtime=path.stat().st_mtime))
                seen_dirs.add(job.resolve())
            continue
        trace = job / "trace.csv"
        records.append(record_from_results(res, job_dir=job, trace_csv=trace if trace.is_file() else None,
                                           overrides=overrides if isinstance(overrides, list) else None,
                                           mtime=path.stat().st_mtime))
        seen_dirs.add(job.resolve())
        if job.parent.name == "rows":  # a cell of a batched job (run.rows): the job ran
            seen_dirs.add(job.parent.parent.resolve())
    for cfg_path in sorted(root.rglob(".hydra/config.yaml")):
        job = cfg_path.parent.parent
        if job.resolve() in seen_dirs or skipped(job):
            continue
        cfg = _read_yaml(cfg_path)
        if not isinstance(cfg, dict) or "controller" not in cfg:
            continue
        overrides = _read_yaml(job / ".hydra" / "overrides.yaml")
        records.append(failed_record(cfg, job_dir=job, overrides=overrides if isinstance(overrides, list) else None,
                                     mtime=cfg_path.stat().st_mtime))
    return records


def _write_csv(path: Path, rows: Sequence[Mapping], columns: Sequence[str] | None = None) -> None:
    if columns is None:
        columns = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in columns})


def _read_trace(path: str | None):
    if not path:
        return None
    import pandas as pd

    try:
        df = pd.read_csv(path)
    except Exception:  # noqa: BLE001
        return None
    need = {"t", "x", "y", "steer_cmd", "lateral_error_m"}
    return df if need <= set(df.columns) and len(df) else None


def _load_track(rec: Mapping):
    """The run's track (its config section), never downloading; None if not available here."""
    try:
        from glc_torchrl.tracks import load_track

        tcfg = _get(rec.get("results"), "config", "track") or {}
        # a named track: the record's (a batched row's config once named the job's first track)
        spec = tcfg.get("path") or rec.get("track") or tcfg.get("name")
        return load_track(spec, source=tcfg.get("source", "auto"), ds_m=float(tcfg.get("ds_m", 1.0)),
                          default_width_m=float(tcfg.get("default_width_m", 12.0)), allow_download=False)
    except Exception:  # noqa: BLE001  (figures fall back to the trace)
        return None


def median_run(runs: Sequence[Mapping]) -> Mapping:
    """Of a cell's runs over seeds, the one of the median overall MLE (a lap lost counts as the
    highest; the lower middle for an even count): the run ``build_tables`` shows for the cell."""
    if len(runs) == 1:
        return runs[0]
    def key(r):
        v = metric_value(r.get("results"), "mle_m") if r.get("status") == "ok" else None
        return math.inf if v is None else v

    order = sorted(runs, key=lambda r: (r.get("seed") is None, r.get("seed") or 0))
    return sorted(order, key=key)[(len(order) - 1) // 2]


def steer_rate(t_s, steer_rad):
    """(times, |steering rate| in rad/s) between consecutive samples: the quantity whose maximum is
    ``max_steer_rate_rad_s`` (glc_torchrl.metrics)."""
    import numpy as np

    t, d = np.asarray(t_s, dtype=float), np.asarray(steer_rad, dtype=float)
    if t.size < 2:
        return t[:0], d[:0]
    return t[1:], np.abs(np.diff(d)) / np.diff(t)


def write_figures(records: Sequence[Mapping], out_dir: str | os.PathLike, *, load_tracks: bool = True) -> list[Path]:
    """PNG figures from the trace.csv files of the records (runs of the base car):

    - ``errors_<plant>_<perturb>_<track>.png``: |lateral error|, steering command and steering rate
      |d delta / dt| (what Table III's maxima are taken from, each controller's peak marked) over time
      for the controllers (the paper's Figs. 7-9, plus the rate);
    - ``map_<plant>_<perturb>_<track>.png``: the path of each controller coloured by |lateral error|,
      the colour scale up to the true peak of all of them, each controller's peak marked and labelled;
    - ``curvature_<track>.png``: the track's curvature over s with the 0.03 1/m straight / turn
      threshold (from the track file when it is available here, else from a trace).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import numpy as np

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    used = [r for r in records if r.get("used", True) and r.get("trace_csv") and r.get("vehicle") == BASE_VEHICLE]
    groups: dict[tuple, dict[str, list[Mapping]]] = {}
    for r in used:
        groups.setdefault((r["plant"], r["perturb"], r["track"]), {}).setdefault(r["controller"], []).append(r)
    track_cache: dict[str, Any] = {}
    track_rec: dict[str, Mapping] = {}
    for r in records:
        if r.get("results") is not None:
            track_rec.setdefault(r["track"], r)

    def get_track(name: str):
        if name not in track_cache:
            track_cache[name] = _load_track(track_rec[name]) if load_tracks and name in track_rec else None
        return track_cache[name]

    trace_for_curvature: dict[str, Any] = {}
    for (plant, pert, track), seeded in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], _track_order(kv[0][2]))):
        runs = {c: median_run(rs) for c, rs in seeded.items()}  # over seeds: the median seed's run
        traces = {c: _read_trace(runs[c]["trace_csv"]) for c in sorted(runs, key=_controller_order)}
        traces = {c: df for c, df in traces.items() if df is not None}
        # over seeds: the range of every seed's trace, step by step (up to the shortest)
        bands = {c: [df for df in (_read_trace(r["trace_csv"]) for r in seeded[c]) if df is not None]
                 for c in traces if len(seeded[c]) > 1}
        if not traces:
            continue
        trace_for_curvature.setdefault(track, next(iter(traces.values())))
        fig, axes = plt.subplots(3, 1, figsize=(11, 7.5), sharex=True)
        for c, df in traces.items():
            st = runs[c]["status"]
            name = label(c) + ("" if st == "ok" else f" ({st})")
            t = df["t"].to_numpy()
            if c in bands and len(bands[c]) > 1:
                name += f" (median of {len(seeded[c])} seeds, band: their range)"
                L = min(len(b) for b in bands[c])
                errs = np.stack([b["lateral_error_m"].abs().to_numpy()[:L] for b in bands[c]])
                rates = np.stack([steer_rate(b["t"].to_numpy()[:L], b["steer_cmd"].to_numpy()[:L])[1] for b in bands[c]])
                tb = bands[c][0]["t"].to_numpy()[:L]
                axes[0].fill_between(tb, errs.min(0), errs.max(0), color=COLORS.get(c), alpha=0.2, lw=0)
                if rates.shape[1]:
                    axes[2].fill_between(tb[1:], rates.min(0), rates.max(0), color=COLORS.get(c), alpha=0.2, lw=0)
            axes[0].plot(t, df["lateral_error_m"].abs(), lw=0.8, color=COLORS.get(c), label=name)
            axes[1].plot(t, df["steer_cmd"], lw=0.8, color=COLORS.get(c), label=name)
            t_rate, rate = steer_rate(t, df["steer_cmd"].to_numpy())
            if rate.size:
                k = int(np.argmax(rate))
                axes[2].plot(t_rate, rate, lw=0.8, color=COLORS.get(c), label=f"{name}: max {rate[k]:.3f} rad/s")
                axes[2].plot(t_rate[k], rate[k], "v", color=COLORS.get(c), ms=6)
        axes[0].set_ylabel("|lateral error| (m)")
        axes[1].set_ylabel("steering command (rad)")
        axes[2].set_ylabel("|steering rate| (rad/s)")
        axes[2].set_xlabel("time (s)")
        axes[0].legend(loc="upper right", fontsize=8)
        axes[2].legend(loc="upper right", fontsize=8)
        axes[0].set_title(f"{label(track)}, perturbation {pert}, plant {plant}: (a) absolute lateral error, "
                          f"(b) steering command, (c) steering rate (peaks marked)", fontsize=10)
        for ax in axes:
            ax.grid(alpha=0.3)
        fig.tight_layout()
        p = out / f"errors_{plant}_{pert}_{track}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

        tr = get_track(track)
        n = len(traces)
        fig, axes = plt.subplots(1, n, figsize=(5.0 * n, 4.6), squeeze=False)
        # the true peak: a percentile cap would show a 0.57 m peak as a fraction of it
        vmax = max(float(np.nanmax(df["lateral_error_m"].abs())) for df in traces.values()) or 1e-3
        sc = None
        for ax, (c, df) in zip(axes[0], traces.items()):
            if tr is not None:
                xy = tr.xy_m.numpy()
                ax.plot(np.r_[xy[:, 0], xy[0, 0]], np.r_[xy[:, 1], xy[0, 1]], color="0.8", lw=3.0, zorder=1)
            sc = ax.scatter(df["x"], df["y"], c=df["lateral_error_m"].abs(), s=1.5, cmap="viridis", vmin=0.0,
                            vmax=vmax, zorder=2)
            ax.plot(df["x"].iloc[0], df["y"].iloc[0], "k>", ms=6, zorder=3)
            err = df["lateral_error_m"].abs().to_numpy()
            k = int(np.nanargmax(err))
            ax.plot(df["x"].iloc[k], df["y"].iloc[k], "x", color="tab:red", ms=9, mew=2, zorder=4)
            st = runs[c]["status"]
            ax.set_title(label(c) + ("" if st == "ok" else f" ({st})") + f": peak {err[k]:.3f} m (x)", fontsize=10)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
        fig.colorbar(sc, ax=axes[0].tolist(), shrink=0.8, label="|lateral error| (m)")
        fig.suptitle(f"{label(track)}, perturbation {pert}, plant {plant}", fontsize=11)
        p = out / f"map_{plant}_{pert}_{track}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

    for track in sorted({r["track"] for r in records if r.get("results") is not None} , key=_track_order):
        tr = get_track(track)
        if tr is not None:
            s, kappa, src = tr.s_m.numpy(), tr.curvature_1_m.numpy(), "track file"
        elif track in trace_for_curvature:
            df = trace_for_curvature[track]
            s, kappa, src = df["s"].to_numpy(), df["curvature"].to_numpy(), "trace"
        else:
            continue
        fig, ax = plt.subplots(figsize=(11, 3.2))
        ax.plot(s, kappa, lw=0.8, color="k")
        for th in (STRAIGHT_CURVATURE_1_M, -STRAIGHT_CURVATURE_1_M):
            ax.axhline(th, color="tab:red", ls="--", lw=0.8)
        turn = np.abs(kappa) >= STRAIGHT_CURVATURE_1_M
        ax.fill_between(s, 0, 1, where=turn, color="tab:red", alpha=0.12, transform=ax.get_xaxis_transform(),
                        label=f"turn (|kappa| >= {STRAIGHT_CURVATURE_1_M} 1/m): {100 * turn.mean():.0f} % of samples")
        ax.set_xlabel("s (m)")
        ax.set_ylabel("curvature (1/m)")
        ax.set_title(f"{label(track)}: curvature ({src})", fontsize=10)
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = out / f"curvature_{track}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    return written


def write_report(folder: str | os.PathLike, *, out: str | os.PathLike | None = None,
                 paper_csv: str | os.PathLike | None = None, figures: bool = True,
                 load_tracks: bool = True, note: str = "") -> Path:
    """Tables, summary, figures and run index of every run under ``folder``, written into ``out``
    (default: ``folder``). Returns the path of report.md. Never fails on a missing or broken run."""
    root = Path(folder)
    out_dir = Path(out) if out is not None else root
    out_dir.mkdir(parents=True, exist_ok=True)
    records = dedupe(collect_records(root, skip=[out_dir / "figures"]))
    paper_rows = load_paper_rows(paper_csv)
    tables = build_tables(records, paper_rows)

    for t in tables:
        suffix = "" if t.plant == "dynamic" else f"_{t.plant}"
        _write_csv(out_dir / f"{t.key}{suffix}.csv", table_wide_rows(t))
    _write_csv(out_dir / "cells.csv", cell_rows(tables), CELL_COLUMNS)
    index = run_index_rows(records, tables, root)
    _write_csv(out_dir / "run_index.csv", index, INDEX_COLUMNS)
    index_md = ["# Run index", "", f"Jobs under `{root}`: which job produced which cell (`tables`).", "",
                *markdown_table(index, INDEX_COLUMNS), ""]
    (out_dir / "run_index.md").write_text("\n".join(index_md))

    figs = write_figures(records, out_dir / "figures", load_tracks=load_tracks) if figures else []

    n_ok = sum(r["status"] == "ok" for r in records if r["used"])
    n_failed = sum(r["status"] == "failed" for r in records if r["used"])
    n_incomplete = sum(1 for r in records if r["used"] and r["status"] not in ("ok", "failed"))
    n_super = sum(not r["used"] for r in records)
    per_cell: dict[tuple, int] = {}
    for r in records:
        if r["used"]:
            per_cell[cell_key(r)] = per_cell.get(cell_key(r), 0) + 1
    max_seeds = max(per_cell.values(), default=1)
    lines = [
        "# Evaluation report", "",
        f"Runs under `{root}` ({_dt.datetime.now().strftime('%Y-%m-%d %H:%M')}): {len(records) - n_super} runs "
        f"of {len({cell_key(r) for r in records if r['used']})} cells"
        + (f" (GLC cells over up to {max_seeds} controller seeds: median [range])" if max_seeds > 1 else "") + ", "
        f"{n_ok} laps completed, {n_incomplete} not completed (off track / non-finite / max steps), "
        f"{n_failed} failed jobs" + (f", {n_super} older duplicates superseded" if n_super else "") + ".",
        "Paper: Samiuddin, Boulet, Wu, Tables II-VI (CARLA). Ours: this project's simulator; see "
        "ARCHITECTURE.md for where the set-up differs.",
    ]
    if note:
        lines += ["", note]
    failed = [r for r in records if r["used"] and r["status"] == "failed"]
    if failed:
        lines += ["", "Failed jobs:", ""]
        lines += [f"- `{Path(r['job_dir']).name if r.get('job_dir') else '?'}` ({' '.join(r.get('overrides') or [])}): "
                  f"{r.get('error') or 'no results.json and no failure.json (the process died)'}" for r in failed]
    lines += ["", "## Summary", ""]
    lines += summary_lines(tables) if tables else ["No run of a paper table was found.", ""]
    goals = goal_lines(tables)
    if goals:
        lines += ["## The GLC's goals (issue 14)", "", *goals]
    lines += ["## Tables", "",
              "Cells: ours (paper). `missing`: no job for the cell; `failed`: the job left no results.json; "
              "`off_track`, `non_finite`, `max_steps`, `interrupted`: the lap was not completed (its partial "
              "numbers are in cells.csv, `ours_incomplete`). CSV: `table<N>.csv` in the paper's layout, "
              "`cells.csv` one row per cell.", ""]
    for t in tables:
        lines += table_markdown(t)
    present = {t.key for t in tables}
    absent = [f"Table {num}" for key, num, *_ in TABLE_SPECS if key not in present]
    if absent:
        lines += [f"Not in these runs: {', '.join(absent)}.", ""]
    extra = sorted({(r["controller"], r["perturb"], r["vehicle"]) for r in records if r["used"]
                    and not any(rec.get("job_dir") == r["job_dir"]
                                for t in tables for b in t.blocks for cell in b.cells.values() for rec in cell.records())},
                   key=str)
    if extra:
        lines += ["Runs outside the paper's tables (in the run index): "
                  + ", ".join(f"{c}/{p}/{v}" for c, p, v in extra) + ".", ""]
    if figs:
        lines += ["## Figures", ""]
        for p in figs:
            rel = p.relative_to(out_dir).as_posix()
            lines += [f"![{p.stem}]({rel})", ""]
    lines += ["## Run index", "", "See [run_index.md](run_index.md) / run_index.csv: job folder, overrides, seed, "
              "steps, wall time and package versions of every job.", ""]
    report = out_dir / "report.md"
    report.write_text("\n".join(lines))
    return report


# --------------------------------------------------------------------------------- callback

try:  # Hydra is a dependency of the launchers, not of the library's core
    from hydra.experimental.callback import Callback as _HydraCallback
except ImportError:  # pragma: no cover
    _HydraCallback = object


#: what a report is of: the paper's tables (write_report) or a robustness study
#: (glc_torchrl.robustness.write_robustness_report); ``auto`` tells them apart by the conditions
STUDIES = ("paper", "robustness", "ablation")


def write_study_report(folder: str | os.PathLike, study: str = "auto", *, out: str | os.PathLike | None = None,
                       paper_csv: str | os.PathLike | None = None, figures: bool = True, load_tracks: bool = True,
                       note: str = "") -> Path:
    """``write_report``, ``write_robustness_report`` or ``write_ablation_report`` of ``folder``, as
    ``study`` says (``auto``: a robustness study when a cell's perturbation is outside the paper's
    none / D1 / D2, else an ablation when the GLC runs have more than one setting)."""
    from glc_torchrl.ablation import is_ablation_folder, write_ablation_report
    from glc_torchrl.robustness import is_robustness_folder, write_robustness_report

    if study not in (*STUDIES, "auto"):
        raise ValueError(f"study = {study!r}; studies: auto, {', '.join(STUDIES)}")
    if study == "auto":
        study = ("robustness" if is_robustness_folder(folder)
                 else "ablation" if is_ablation_folder(folder) else "paper")
    if study == "robustness":
        return write_robustness_report(folder, out=out, figures=figures, note=note)
    if study == "ablation":
        return write_ablation_report(folder, out=out, note=note)
    return write_report(folder, out=out, paper_csv=paper_csv, figures=figures, load_tracks=load_tracks, note=note)


class ReportCallback(_HydraCallback):
    """Hydra callback: write the report into the sweep folder when a multirun ends.

    In the experiments (conf/experiment/*.yaml) as ``hydra.callbacks.report``; off with
    ``hydra.callbacks.report.enabled=false``; on for any sweep with
    ``+hydra.callbacks.report._target_=glc_torchrl.report.ReportCallback``; ``study: robustness``
    writes the robustness study's report instead of the paper's tables.

    A failed job never ends the sweep (``launch/run.py: run_job`` records it in failure.json), so
    ``on_multirun_end`` writes the report with the failed cells marked and their reasons; a sweep
    that did not end normally (interrupted, a launcher error) gets it at exit (atexit) of the
    launching process. Forked job processes leave with ``os._exit`` and never write it.
    """

    def __init__(self, enabled: bool = True, figures: bool = True, out: str | None = None,
                 paper_csv: str | None = None, study: str = "paper") -> None:
        if study not in STUDIES:
            raise ValueError(f"ReportCallback: study = {study!r}; studies: {', '.join(STUDIES)}")
        self.study = study
        self.enabled = bool(enabled)
        self.figures = bool(figures)
        self.out = out
        self.paper_csv = paper_csv
        self._sweep_dir: str | None = None
        self._done = False

    def _write(self, note: str = "") -> None:
        import sys

        if self._done or not self.enabled or self._sweep_dir is None:
            return
        self._done = True
        try:
            path = write_study_report(self._sweep_dir, self.study, out=self.out, paper_csv=self.paper_csv,
                                      figures=self.figures, note=note)
            print(f"report: {path}")
        except Exception as e:  # noqa: BLE001  (the sweep's results are on disk whatever happens here)
            print(f"error: the report of {self._sweep_dir} failed: {type(e).__name__}: {e} "
                  f"(python launch/report.py {self._sweep_dir})", file=sys.stderr)

    def on_multirun_start(self, config, **kwargs) -> None:
        if not self.enabled:
            return
        import atexit

        self._sweep_dir = str(config.hydra.sweep.dir)
        atexit.register(self._write, "The sweep did not end normally (a job failed or it was interrupted).")

    def on_multirun_end(self, config, **kwargs) -> None:
        if self._sweep_dir is None and self.enabled:
            self._sweep_dir = str(config.hydra.sweep.dir)
        self._write()
