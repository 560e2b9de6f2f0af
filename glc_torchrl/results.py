"""Writers of a run's outputs: trace.csv (one row per step) and results.json (the run summary).

The results.json keys are a contract (issue 2): later features add keys, never rename these.
"""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

#: trace.csv columns, in order.
TRACE_COLUMNS = (
    "t", "s", "x", "y", "heading", "v", "steer_cmd", "steer_applied", "throttle", "brake",
    "lateral_error_m", "curvature", "segment",
)


class OutputPathError(OSError):
    """The output folder cannot be written; raised before a run starts."""


def nearest_existing(path: str | os.PathLike) -> Path:
    """``path`` itself or its nearest ancestor that exists (what decides whether it can be made)."""
    p = Path(path)
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_writable_dir(path: str | os.PathLike, what: str = "output folder", hint: str = "") -> Path:
    """Create ``path`` if needed and prove it writable; OutputPathError naming it (as ``what``) otherwise."""
    p = Path(path)
    existing = nearest_existing(p)
    if existing.exists() and not existing.is_dir():
        raise OutputPathError(f"{what} {str(p)!r} cannot be created: {str(existing)!r} is a file, not a folder{hint}")
    try:
        p.mkdir(parents=True, exist_ok=True)
        # a probe of its own: the jobs of a sweep check one folder at the same time
        fd, probe = tempfile.mkstemp(prefix=".write_probe_", dir=p)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OutputPathError(f"{what} {str(p)!r} is not writable: {e.strerror or e}{hint}") from None
    return p


#: What a run writes into its folder (besides Hydra's ``.hydra/``); a folder holding any of them
#: belongs to another run.
RUN_OUTPUTS = ("results.json", "trace.csv", "run.mcap", "batch_index.json", "rows", "failure.json")


class OutputInUseError(OSError):
    """The output folder already holds another run's outputs; raised before anything is written."""


def check_fresh_dir(path: str | os.PathLike, *, hydra_dir_counts: bool = False) -> None:
    """OutputInUseError if ``path`` holds another run's outputs (``RUN_OUTPUTS``; with
    ``hydra_dir_counts`` also a ``.hydra`` folder, i.e. a run that was set up there)."""
    p = Path(path)
    if not p.is_dir():
        return
    names = RUN_OUTPUTS + ((".hydra",) if hydra_dir_counts else ())
    found = [n for n in names if (p / n).exists()]
    if found:
        raise OutputInUseError(f"output folder {str(p)!r} already holds a run ({', '.join(found)}); "
                               "a run never shares its folder: choose another hydra.run.dir or remove it")


def write_trace_csv(path: str | os.PathLike, columns: Mapping[str, np.ndarray]) -> None:
    """Columns of equal length -> CSV with TRACE_COLUMNS order, then the perturbations' weights
    ``perturb_<kind>`` (0 inactive .. 1 fully on) where the run has any; ``segment`` is 'straight'/'turn'."""
    n = len(columns["t"])
    names = [*TRACE_COLUMNS, *sorted(c for c in columns if c.startswith("perturb_"))]
    arrays = [np.asarray(columns[c]) for c in names]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        for i in range(n):
            w.writerow([_fmt(a[i]) for a in arrays])


def _fmt(v: Any) -> Any:
    if isinstance(v, (np.floating, float)):
        return "" if not math.isfinite(float(v)) else f"{float(v):.6g}"
    if isinstance(v, np.bool_):
        return int(v)
    if isinstance(v, np.generic):
        return v.item()
    return v


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_results_json(path: str | os.PathLike, results: Mapping[str, Any]) -> None:
    tmp = Path(str(path) + ".tmp")
    tmp.write_text(json.dumps(_json_safe(results), indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)


try:  # Hydra is a dependency of the launchers, not of the library's core
    from hydra.experimental.callback import Callback as _HydraCallback
except ImportError:  # pragma: no cover
    _HydraCallback = object


class OutputDirCheck(_HydraCallback):
    """Hydra callback: refuse an unwritable run / sweep folder before Hydra creates it.

    Hydra makes its output folder before the task starts and would fail there with a traceback;
    this prints one line naming the folder and exits with status 2 instead.
    """

    def _check(self, path: str) -> None:
        import sys

        p = Path(path)
        probe = nearest_existing(p)  # it must be a writable folder
        if not probe.is_dir() or not os.access(probe, os.W_OK):
            why = "is not a folder" if probe.exists() and not probe.is_dir() else "is not writable"
            print(f"error: output folder {str(p)!r} cannot be created: {str(probe)!r} {why}", file=sys.stderr)
            raise SystemExit(2)

    def on_run_start(self, config, **kwargs) -> None:
        self._check(config.hydra.run.dir)
        self._refuse_used(config.hydra.run.dir, sweep=False)

    def on_multirun_start(self, config, **kwargs) -> None:
        self._check(config.hydra.sweep.dir)
        self._refuse_used(config.hydra.sweep.dir, sweep=True)

    @staticmethod
    def _refuse_used(path: str, *, sweep: bool) -> None:
        """A folder that holds another run (or sweep) is refused before Hydra writes into it."""
        import sys

        p = Path(path)
        try:
            if not sweep:
                check_fresh_dir(p, hydra_dir_counts=True)
                return
            if not p.is_dir():
                return
            used = [c.name for c in sorted(p.iterdir())
                    if c.name == "multirun.yaml" or (c.is_dir() and any((c / n).exists() for n in RUN_OUTPUTS + (".hydra",)))]
            if used:
                raise OutputInUseError(f"sweep folder {str(p)!r} already holds a sweep ({', '.join(used[:3])}"
                                       f"{', ...' if len(used) > 3 else ''}); choose another hydra.sweep.dir or remove it")
        except OutputInUseError as e:
            print(f"error: {e}", file=sys.stderr)
            raise SystemExit(2) from None


def write_failure_json(out_dir: str | os.PathLike, record: Mapping[str, Any]) -> Path | None:
    """``failure.json`` in a job folder that ended without results (an error, or a signal before
    anything was driven): what the sweep summary and the report read. None if it cannot be written."""
    path = Path(out_dir) / "failure.json"
    try:
        if path.parent.is_dir():
            write_results_json(path, record)
            return path
    except OSError:
        pass
    return None


def job_status(job_dir: str | os.PathLike) -> dict:
    """What became of one job folder: ``completed`` / ``interrupted`` (results.json or
    batch_index.json), ``failed`` (failure.json, with its error) or ``failed`` without a trace of why
    (the process died: killed, out of memory)."""
    job = Path(job_dir)
    overrides = _read_overrides(job / ".hydra" / "overrides.yaml")
    rec: dict[str, Any] = {"job": job.name, "dir": str(job), "overrides": overrides}
    for name in ("results.json", "batch_index.json", "pretrain.json"):
        if (job / name).is_file():
            try:
                res = json.loads((job / name).read_text())
            except (OSError, ValueError) as e:
                return {**rec, "status": "failed", "error": f"{name} is unreadable: {e}"}
            reason = res.get("terminated_reason") if isinstance(res, dict) else None
            return {**rec, "status": "interrupted" if reason == "interrupted" else "completed",
                    "terminated_reason": reason}
    fail = read_failure(job)
    if fail is not None:
        return {**rec, "status": fail.get("status", "failed"), "error": fail.get("error", "failure.json unreadable")}
    return {**rec, "status": "failed", "error": "no results.json and no failure.json: the job process died"}


def read_failure(job_dir: str | os.PathLike) -> dict | None:
    """The job folder's failure.json (``{}`` if unreadable), None where there is none."""
    path = Path(job_dir) / "failure.json"
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _read_overrides(path: Path) -> list[str]:
    try:
        import yaml

        data = yaml.safe_load(path.read_text())
        return [str(x) for x in data] if isinstance(data, list) else []
    except Exception:  # noqa: BLE001  (a summary never fails on one unreadable file)
        return []


class SweepSummary(_HydraCallback):
    """Hydra callback: at the end of a sweep, ``sweep_summary.json`` in the sweep folder lists every
    job with its status; failed jobs are printed with the reason, and the sweep exits with status 1
    if any job failed or was interrupted (jobs never end the sweep themselves, see launch/run.py)."""

    def on_multirun_end(self, config, **kwargs) -> None:
        import sys

        sweep = Path(str(config.hydra.sweep.dir))
        if not sweep.is_dir():
            return
        jobs = [job_status(d) for d in sorted(sweep.iterdir(), key=_job_order) if (d / ".hydra").is_dir()]
        bad = [j for j in jobs if j["status"] != "completed"]
        summary = {"sweep_dir": str(sweep), "jobs": jobs, "completed": len(jobs) - len(bad), "failed": len(bad)}
        try:
            write_results_json(sweep / "sweep_summary.json", summary)
        except OSError as e:
            print(f"warning: cannot write {sweep / 'sweep_summary.json'}: {e}", file=sys.stderr)
        print(f"sweep: {len(jobs) - len(bad)} of {len(jobs)} jobs completed; summary: {sweep / 'sweep_summary.json'}",
              file=sys.stderr)
        for j in bad:
            print(f"  {j['status']}: job {j['job']} ({' '.join(j['overrides']) or 'no overrides'}): "
                  f"{j.get('error') or j.get('terminated_reason')}", file=sys.stderr)
        if bad:
            raise SystemExit(1)


def _job_order(p: Path) -> tuple:
    head = p.name.split("_", 1)[0]
    return (0, int(head), p.name) if head.isdigit() else (1, 0, p.name)
