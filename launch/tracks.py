"""Print how demanding circuits are: length, tightest radius and the steering rate an exact follower
needs (``glc_torchrl.reference.steer_rate_demand``), as one Markdown table. For choosing tuning
circuits whose corners span those of the circuits a controller will meet.

    python launch/tracks.py procedural_f1_11 procedural_f1v2_5
    python launch/tracks.py --family procedural_f1v2 --seeds 1-40 --vehicle tesla_model3
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def track_row(name: str, wheelbase_m: float) -> dict:
    from glc_torchrl.reference import build_reference, steer_rate_demand
    from glc_torchrl.tracks import load_track

    track = load_track(name)
    demand = steer_rate_demand(track, build_reference(track), wheelbase_m)
    return {"track": name, "length_m": track.length_m, "min_radius_m": 1.0 / float(track.curvature_1_m.abs().max()),
            "demand_max_rad_s": float(demand.max()), "demand_p99_rad_s": float(demand.quantile(0.99))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("tracks", nargs="*", help="track names (as track.name takes them)")
    ap.add_argument("--family", help="a generated family, e.g. procedural_f1v2 (with --seeds)")
    ap.add_argument("--seeds", default="1-10", help="seeds of --family: '1-40' or '1,3,5-7'")
    ap.add_argument("--vehicle", default="tesla_model3", help="the car whose wheelbase the demand uses")
    ap.add_argument("--sort", action="store_true", help="sort by the demand")
    args = ap.parse_args(argv)
    from glc_torchrl.vehicles import get_vehicle

    names = list(args.tracks) + ([f"{args.family}_{s}" for s in _seeds(args.seeds)] if args.family else [])
    if not names:
        ap.error("name tracks, or a --family with --seeds")
    wheelbase = get_vehicle(args.vehicle).wheelbase_m
    rows = [track_row(n, wheelbase) for n in names]
    if args.sort:
        rows.sort(key=lambda r: r["demand_max_rad_s"])
    print(f"steering-rate demand for {args.vehicle} (wheelbase {wheelbase:.3f} m) at the reference speed\n")
    print("| track | length m | tightest radius m | demand max rad/s | demand p99 rad/s |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['track']} | {r['length_m']:.0f} | {r['min_radius_m']:.1f} | {r['demand_max_rad_s']:.3f} | "
              f"{r['demand_p99_rad_s']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
