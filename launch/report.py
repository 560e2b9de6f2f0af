"""The paper's evaluation from a sweep folder: Tables II-VI (ours beside the paper's), a summary,
figures and a run index, written into the folder (or --out).

    python launch/report.py outputs/experiments/paper/2026-12-13_02-30-00
    python launch/report.py outputs/eval --out /tmp/report          # a folder of several sweeps
    python launch/report.py DIR --paper-csv shared/paper/paper_results.csv --no-figures
    python launch/report.py outputs/experiments/robustness/<date>   # robustness.md (auto-detected)
    python launch/report.py outputs/experiments/ablation/<date>     # ablation.md (auto-detected)

Writes report.md, table2.csv ... table6.csv (the paper's layout), cells.csv (one row per cell),
run_index.csv / run_index.md and figures/*.png. The logic is glc_torchrl.report. A robustness
study (+experiment=robustness; ``--study robustness``, or found by its conditions) writes
robustness.md, robustness_*.csv, breaking_points.csv and figures/robustness_*.png instead
(glc_torchrl.robustness).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

from glc_torchrl.report import PAPER_CSV, write_study_report  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", type=Path, help="a multirun folder (searched recursively for results.json)")
    ap.add_argument("--paper-csv", type=Path, default=PAPER_CSV, help=f"the paper's numbers (default {PAPER_CSV})")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: the folder itself)")
    ap.add_argument("--no-figures", action="store_true", help="tables, summary and run index only")
    ap.add_argument("--study", choices=("auto", "paper", "robustness", "ablation"), default="auto",
                    help="the paper's tables, a robustness study or a GLC ablation (auto: robustness when a "
                         "cell's perturbation is outside none / D1 / D2, else ablation when the GLC runs have "
                         "more than one setting)")
    ap.add_argument("--no-track-files", action="store_true",
                    help="draw curvature from the traces instead of loading the track files")
    args = ap.parse_args(argv)
    if not args.folder.is_dir():
        print(f"error: {args.folder} is not a folder", file=sys.stderr)
        return 2
    if not args.paper_csv.is_file():
        print(f"error: paper CSV {args.paper_csv} does not exist", file=sys.stderr)
        return 2
    try:
        report = write_study_report(args.folder, args.study, out=args.out, paper_csv=args.paper_csv,
                                    figures=not args.no_figures, load_tracks=not args.no_track_files)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"report: {report}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
