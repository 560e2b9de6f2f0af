"""Writers of a run's outputs: trace.csv (one row per step) and results.json (the run summary).

The results.json keys are a contract (issue 2): later features add keys, never rename these.
"""

from __future__ import annotations

import csv
import json
import math
import os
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


def check_writable_dir(path: str | os.PathLike) -> Path:
    """Create ``path`` if needed and prove it writable; OutputPathError naming it otherwise."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / ".write_probe"
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        raise OutputPathError(f"output folder {str(p)!r} is not writable: {e.strerror or e}") from None
    return p


def write_trace_csv(path: str | os.PathLike, columns: Mapping[str, np.ndarray]) -> None:
    """Columns of equal length -> CSV with TRACE_COLUMNS order; ``segment`` is 'straight'/'turn'."""
    n = len(columns["t"])
    arrays = [np.asarray(columns[c]) for c in TRACE_COLUMNS]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TRACE_COLUMNS)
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
        # The nearest existing ancestor must be a writable folder.
        probe = p
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        if not probe.is_dir() or not os.access(probe, os.W_OK):
            why = "is not a folder" if probe.exists() and not probe.is_dir() else "is not writable"
            print(f"error: output folder {str(p)!r} cannot be created: {str(probe)!r} {why}", file=sys.stderr)
            raise SystemExit(2)

    def on_run_start(self, config, **kwargs) -> None:
        self._check(config.hydra.run.dir)

    def on_multirun_start(self, config, **kwargs) -> None:
        self._check(config.hydra.sweep.dir)
