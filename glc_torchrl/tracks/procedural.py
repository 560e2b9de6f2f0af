"""Seeded procedural F1-like circuits.

Construction (one `numpy.random.Generator(PCG64(seed))`, so a seed always gives the same track):

1. A convex-ish polygon of 7-12 control points: angles evenly spread around a centre with
   jitter, radii perturbed (some vertices pushed inwards give right-hand bends), an aspect ratio.
2. Each vertex gets a fillet arc tangent to both legs, radius exp(log 16 + u^2 (log R_hi - log 16)),
   u uniform (skewed towards tight corners), within [CORNER_R_MIN_M, CORNER_R_MAX_M] = [16, 300] m
   and with R_hi small enough that every straight left between
   two corners is at least STRAIGHT_MIN_M = 100 m; a straight longer than STRAIGHT_MAX_M = 800 m,
   a polygon angle sharper than 150 degrees, or no room for a 16 m corner rejects the draw.
3. The polygon is scaled (twice: design, then exact) so the lap has the requested length
   (default: uniform in [3500, 5500] m; allowed 3000-6000 m).
4. The line-arc path (G1) goes through the same Gaussian smoothing as the real circuits
   (`smoothing.py`, fixed sigma 3 m), which turns the curvature steps into short ramps (C2).
5. Accept if the smoothed radius is >= PROC_R_MIN_M = 15 m everywhere and the circuit keeps at least
   CLEARANCE_M = 30 m from itself between points more than 200 m apart along the lap (so it does
   not self-intersect and Frenet projection is unambiguous); otherwise draw again.

The lap starts at the middle of the longest straight; the direction (CW/CCW) is drawn too.
`Track.meta` records the design corner radii, straight lengths and turn angles.
"""

from __future__ import annotations

import math

import numpy as np

from .smoothing import smooth_closed_polyline
from .track import Track, TrackError

__all__ = ["generate_procedural_track", "min_clearance_m", "drivable"]

CORNER_R_MIN_M = 16.0  # design radius; smoothing shrinks tight arcs a little, bound checked at 15 m
CORNER_R_MAX_M = 300.0
PROC_R_MIN_M = 15.0
STRAIGHT_MIN_M = 100.0
STRAIGHT_MAX_M = 800.0
LENGTH_RANGE_M = (3000.0, 6000.0)
CLEARANCE_M = 30.0
CLEARANCE_SEPARATION_M = 200.0
SMOOTH_SIGMA_M = 3.0
MAX_TURN_RAD = math.radians(150.0)
MAX_ATTEMPTS = 500


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _design(rng: np.random.Generator):
    """Draw a polygon and unit random numbers for its corner radii."""
    k = int(rng.integers(7, 13))
    base = 2 * np.pi * np.arange(k) / k
    ang = base + rng.uniform(-0.35, 0.35, k) * (2 * np.pi / k)
    rad = rng.uniform(0.75, 1.25, k)
    dent = rng.random(k) < 0.25  # inward pushes make S-bends and right-hand corners
    rad[dent] *= rng.uniform(0.45, 0.75, int(dent.sum()))
    aspect = rng.uniform(0.5, 1.0)
    rot = rng.uniform(0, 2 * np.pi)
    pts = np.stack([rad * np.cos(ang), aspect * rad * np.sin(ang)], 1)
    c, s = math.cos(rot), math.sin(rot)
    pts = pts @ np.array([[c, s], [-s, c]])
    u_radius = rng.random(k) ** 2  # skewed to tight corners (log-uniform would give mostly sweepers)
    return pts, u_radius


def _fillet_path(pts: np.ndarray, u_radius: np.ndarray, step_m: float = 0.5):
    """Line-arc path around the polygon; None if the corners do not fit the straight bounds."""
    k = pts.shape[0]
    nxt = np.roll(pts, -1, 0)
    seg = nxt - pts
    seg_len = np.linalg.norm(seg, axis=1)
    dirs = seg / seg_len[:, None]
    dir_in = np.roll(dirs, 1, 0)  # direction of the leg arriving at vertex i
    turn = _wrap(np.arctan2(dirs[:, 1], dirs[:, 0]) - np.arctan2(dir_in[:, 1], dir_in[:, 0]))
    if np.any(np.abs(turn) > MAX_TURN_RAD) or np.any(np.abs(turn) < 1e-3):
        return None
    tan_half = np.tan(np.abs(turn) / 2)
    room = (np.minimum(seg_len, np.roll(seg_len, 1)) - STRAIGHT_MIN_M) / 2  # tangent length available
    r_hi = np.minimum(CORNER_R_MAX_M, room / tan_half)
    if np.any(r_hi < CORNER_R_MIN_M):
        return None
    radius = np.exp(np.log(CORNER_R_MIN_M) + u_radius * (np.log(r_hi) - np.log(CORNER_R_MIN_M)))
    t_len = radius * tan_half
    straights = seg_len - t_len - np.roll(t_len, -1)  # straight after vertex i
    if np.any(straights > STRAIGHT_MAX_M) or np.any(straights < STRAIGHT_MIN_M - 1e-6):
        return None
    pieces = []
    for i in range(k):  # arc at vertex i, then the straight to vertex i+1
        t_in = pts[i] - t_len[i] * dir_in[i]
        sign = np.sign(turn[i])
        normal = np.array([-dir_in[i, 1], dir_in[i, 0]]) * sign  # towards the arc centre
        centre = t_in + radius[i] * normal
        h0 = math.atan2(dir_in[i, 1], dir_in[i, 0])
        n_arc = max(2, int(math.ceil(radius[i] * abs(turn[i]) / step_m)))
        phi = h0 + turn[i] * np.arange(n_arc) / n_arc
        # point on the arc at tangent heading phi
        pieces.append(centre + radius[i] * np.stack([np.sin(phi) * sign, -np.cos(phi) * sign], 1))
        t_out = pts[i] + t_len[i] * dirs[i]
        t_next = nxt[i] - t_len[(i + 1) % k] * dirs[i]
        n_str = max(2, int(math.ceil(straights[i] / step_m)))
        pieces.append(t_out + (t_next - t_out) * (np.arange(n_str) / n_str)[:, None])
    # start in the middle of the longest straight (as a start/finish straight)
    j = int(np.argmax(straights))
    order = pieces[2 * j + 1 :] + pieces[: 2 * j + 1]
    first = order[0]
    half = first.shape[0] // 2
    path = np.vstack([first[half:]] + order[1:] + [first[:half]])
    length = float(np.linalg.norm(np.diff(np.vstack([path, path[:1]]), axis=0), axis=1).sum())
    return path, length, radius, straights, turn


def min_clearance_m(xy: np.ndarray, ds_m: float, separation_m: float = CLEARANCE_SEPARATION_M, step_m: float = 5.0) -> float:
    """Smallest distance between two points of the closed line more than `separation_m` apart along it."""
    stride = max(1, int(round(step_m / ds_m)))
    p = xy[::stride]
    n_all = xy.shape[0]
    s = np.arange(0, n_all, stride) * ds_m
    lap = n_all * ds_m
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    sep = np.abs(s[:, None] - s[None, :])
    sep = np.minimum(sep, lap - sep)
    d[sep <= separation_m] = np.inf
    return float(d.min())


def generate_procedural_track(
    seed: int,
    *,
    length_m: float | None = None,
    ds_m: float = 1.0,
    width_m: float = 12.0,
    max_attempts: int = MAX_ATTEMPTS,
) -> Track:
    """A closed, non-self-intersecting F1-like circuit, identical for identical arguments."""
    rng = np.random.default_rng(np.random.PCG64(int(seed)))
    if length_m is None:
        target = float(rng.uniform(3500.0, 5500.0))
    else:
        target = float(length_m)
        if not (LENGTH_RANGE_M[0] <= target <= LENGTH_RANGE_M[1]):
            raise TrackError(f"procedural track length {target} m outside {LENGTH_RANGE_M[0]:.0f}-{LENGTH_RANGE_M[1]:.0f} m")
    for attempt in range(max_attempts):
        pts, u_radius = _design(rng)
        clockwise = bool(rng.random() < 0.5)
        perimeter = np.linalg.norm(np.roll(pts, -1, 0) - pts, axis=1).sum()
        pts = pts * (target / perimeter)
        built = _fillet_path(pts, u_radius)
        if built is None:
            continue
        pts = pts * (target / built[1])  # corners shorten the lap: rescale once more
        built = _fillet_path(pts, u_radius)
        if built is None:
            continue
        path, length, radius, straights, turn = built
        scale = target / length  # ~1: final exact length
        path, radius, straights = path * scale, radius * scale, straights * scale
        if radius.min() < PROC_R_MIN_M or straights.min() < STRAIGHT_MIN_M * 0.99 or straights.max() > STRAIGHT_MAX_M:
            continue
        if clockwise:
            path = np.vstack([path[:1], path[:0:-1]])  # reverse, keeping the start point
            turn = -turn[::-1]
            radius, straights = radius[::-1], straights[::-1]
        track = smooth_closed_polyline(
            path,
            name=f"procedural_{seed}",
            source="procedural",
            ds_m=ds_m,
            default_width_m=width_m,
            sigma_m=SMOOTH_SIGMA_M,
            meta={
                "seed": int(seed),
                "attempt": attempt,
                "corner_radii_m": radius.tolist(),
                "straight_lengths_m": straights.tolist(),
                "turn_angles_rad": turn.tolist(),
                "clockwise": clockwise,
            },
        )
        if drivable(track):
            return track
    raise TrackError(f"procedural track: no valid circuit for seed {seed} in {max_attempts} attempts")


def drivable(track: Track, min_radius_m: float = PROC_R_MIN_M) -> bool:
    """A generated circuit is kept when its smoothed radius is at least ``min_radius_m`` and it keeps
    CLEARANCE_M from itself (no self-intersection, unambiguous Frenet projection)."""
    return (1.0 / float(track.curvature_1_m.abs().max()) >= min_radius_m
            and min_clearance_m(track.xy_m.numpy(), track.ds_m) >= CLEARANCE_M)
