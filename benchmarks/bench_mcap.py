"""Cost of one McapRunLogger.log_step (what the run loop pays per step for run.mcap).

    python benchmarks/bench_mcap.py --steps 5000
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # this checkout's code, not the installed one (a worktree of an old commit)
    sys.path.insert(0, str(ROOT))

from glc_torchrl.logging import McapRunLogger  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=5000)
    args = ap.parse_args()
    phi = np.linspace(0.0, 2 * math.pi, 3000, endpoint=False)
    track = np.stack([500 * np.cos(phi), 500 * np.sin(phi)], -1)
    controls = {"steer_cmd_rad": 0.1, "steer_applied_rad": 0.09, "throttle": 0.3, "brake": 0.0}
    errors = {"lateral_error_m": 0.1, "heading_error_rad": 0.01}
    with tempfile.TemporaryDirectory() as d:
        times = []
        with McapRunLogger(Path(d) / "bench.mcap", track_xy_m=track, track_width_left_m=5.0,
                           track_width_right_m=5.0) as log:
            for k in range(args.steps):
                a = k * 1e-3
                t0 = time.perf_counter()
                log.log_step(0.1 * k, ego_x_m=500 * math.cos(a), ego_y_m=500 * math.sin(a), ego_heading_rad=a,
                             ref_x_m=500 * math.cos(a), ref_y_m=500 * math.sin(a), ref_heading_rad=a,
                             controls=controls, errors=errors, extra={"speed_m_s": 10.0})
                times.append(time.perf_counter() - t0)
        size = (Path(d) / "bench.mcap").stat().st_size
    us = np.asarray(times) * 1e6
    print(f"log_step over {args.steps} steps: median {statistics.median(us):.1f} us, mean {us.mean():.1f} us, "
          f"p99 {np.percentile(us, 99):.1f} us; file {size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
