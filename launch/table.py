"""Print the results.json files under a folder (a Hydra multirun dir) as one Markdown table.

    python launch/table.py outputs/multirun/2026-12-13_02-30-00
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

COLUMNS = ("plant", "track", "perturb", "controller", "variant", "lap", "steps", "MLE m", "RMSE m", "RMSE straight m",
           "RMSE turn m", "mean d 2nd half m", "max steer rate rad/s", "lap time s", "policy p50 ms",
           "GVM RMSE m", "prior RMSE m")


def _f(v, nd=4):
    return "n/a" if v is None else f"{v:.{nd}f}"


def rows(folder: Path) -> list[list[str]]:
    out = []
    for path in sorted(folder.rglob("results.json")):
        r = json.loads(path.read_text())
        if "metrics" not in r:
            continue
        m = r["metrics"]
        out.append([
            r["plant"], r["track"], r["perturb"], r["controller"], (r.get("glc") or {}).get("variant", "-"),
            "yes" if r["lap_completed"] else r["terminated_reason"], str(r["steps"]),
            _f(m["overall"]["mle_m"]), _f(m["overall"]["rmse_m"]), _f(m["straight"]["rmse_m"]),
            _f(m["turn"]["rmse_m"]), _f(m.get("mean_signed_lateral_error_second_half_m")),
            _f(m["max_steer_rate_rad_s"]), _f(m["lap_time_s"], 1), _f(r["timing"]["policy_ms_p50"], 3),
            _f((r.get("gvm") or {}).get("position_rmse_m"), 5), _f((r.get("gvm") or {}).get("prior_position_rmse_m"), 5),
        ])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", type=Path)
    args = ap.parse_args(argv)
    if not args.folder.is_dir():
        print(f"error: {args.folder} is not a folder", file=sys.stderr)
        return 2
    body = rows(args.folder)
    if not body:
        print(f"error: no results.json under {args.folder}", file=sys.stderr)
        return 2
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for r in body:
        print("| " + " | ".join(r) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
