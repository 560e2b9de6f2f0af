"""Closed polyline -> smooth closed centre line, resampled uniformly by arc length.

Why: the GeoJSON circuits are 86-171 point polylines (corners drawn by a few vertices 5-25 m
apart, straights by one segment up to 660 m long), so their raw curvature is a train of spikes;
the TUMFTM lines are 5 m chords with small kinks at every vertex.

Method:
1. Segments longer than `MAX_SEGMENT_M` (30 m) get collinear points; then a periodic
   interpolating cubic spline (chord-length parameter u) through all points is sampled every
   `DENSE_STEP_M` (0.25 m). The spline turns a corner's vertex train into a smooth arc; the
   collinear points keep the long straights straight (no bulge between distant vertices).
2. x(u), y(u) (and the widths) are convolved with a periodic Gaussian of standard deviation
   `sigma` metres (FFT), which removes the digitisation noise that an interpolant of the vertices
   turns into curvature. Heading and curvature are spectral derivatives of the smoothed curve
   itself (C-infinity, in particular C2), not finite differences. Cost: a corner's apex moves
   inward by about sigma^2 / (2 R), and the lap gets a little shorter.
3. `sigma` is chosen per track: it starts at `sigma0_m` (GeoJSON 4 m, TUMFTM 3 m) and grows by
   x1.25 until the minimum radius is at least `R_MIN_M` = 10 m (max |kappa| = 0.1 1/m): F1
   hairpins are ~10-15 m on the centre line; a few sharp street corners of the data come out at
   4-9 m otherwise. The chosen sigma (4-8 m) is in `Track.meta["smoothing_sigma_m"]`.
4. N = round(L / ds_m) samples at uniform arc length of the smoothed curve are taken with periodic
   cubic splines of the dense samples, so ds = L / N is within a hair of the requested spacing and
   s_m[0] = 0 is the file's first point (driving direction kept).

Measured on the six GeoJSON and five TUMFTM files (tests/test_tracks.py checks these): lengths
within 0.8 % of the official ones (TUMFTM Yas Marina against its pre-2021 5554 m layout), min
radius >= 10 m, heading change between 1 m samples <= 0.1 rad, |dkappa/ds| <= 0.014 1/m^2, and
93-98 % of each lap "straight" by the paper's |kappa| < 0.03 1/m label (the same on the TUMFTM
lines: real circuits have few metres of radius < 33 m).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import CubicSpline

from .track import Track, TrackError

__all__ = [
    "R_MIN_M",
    "DENSE_STEP_M",
    "STRAIGHT_KAPPA_1_M",
    "smooth_closed_polyline",
    "curvature_stats",
]

R_MIN_M = 10.0  # guaranteed minimum centre-line radius of a smoothed track (max |kappa| = 0.1 1/m)
DENSE_STEP_M = 0.25  # densification step of the polyline before the Gaussian
SIGMA_GROWTH = 1.25
SIGMA_MAX_M = 40.0  # give up beyond this kernel width
SIGMA0_M = 4.0  # first Gaussian width tried (GeoJSON; TUMFTM passes 3 m)
MAX_SEGMENT_M = 30.0  # longer polyline segments get collinear points before the spline
STRAIGHT_KAPPA_1_M = 0.03  # the paper's straight/turn threshold (Sec. V)


def _densify_closed(xy: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Uniform samples (M, 2) of a C2 interpolant of the closed polyline, their u, and the vertex u.

    Segments longer than `MAX_SEGMENT_M` first get collinear points, so that the interpolating
    periodic cubic spline (chord-length parameter) stays on the long straights instead of bulging
    between a corner's dense vertices; the spline makes the vertex train of a corner a smooth
    curve (linear densification would leave a comb of curvature spikes at the vertices).
    """
    closed = np.vstack([xy, xy[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    u_vertex = np.concatenate([[0.0], np.cumsum(seg)])
    pieces, u_pieces = [], []
    for i in range(xy.shape[0]):
        n_sub = max(1, int(math.ceil(seg[i] / MAX_SEGMENT_M)))
        t = np.arange(n_sub) / n_sub
        pieces.append(closed[i] + t[:, None] * (closed[i + 1] - closed[i]))
        u_pieces.append(u_vertex[i] + t * seg[i])
    pts = np.vstack(pieces + [closed[:1]])
    u_pts = np.concatenate(u_pieces + [u_vertex[-1:]])
    length0 = float(u_vertex[-1])
    m = max(64, int(math.ceil(length0 / step_m)))
    u = np.arange(m) * (length0 / m)
    dense = CubicSpline(u_pts, pts, bc_type="periodic")(u)
    return u, dense, u_vertex


def _gaussian_spectral(values: np.ndarray, period: float, sigma_m: float, orders=(0,)) -> list[np.ndarray]:
    """Periodic Gaussian smoothing of uniformly sampled `values` (M,) and its derivatives."""
    m = values.shape[0]
    freq = np.fft.fftfreq(m, d=period / m)
    spectrum = np.fft.fft(values) * np.exp(-0.5 * (2.0 * np.pi * freq * sigma_m) ** 2)
    out = []
    for k in orders:
        out.append(np.real(np.fft.ifft(spectrum * (2j * np.pi * freq) ** k)))
    return out


def _smooth_once(data: np.ndarray, period: float, sigma_m: float) -> dict[str, np.ndarray]:
    """Gaussian-smoothed curve (columns x, y, extra...) with spectral first/second derivatives."""
    x, x1, x2 = _gaussian_spectral(data[:, 0], period, sigma_m, (0, 1, 2))
    y, y1, y2 = _gaussian_spectral(data[:, 1], period, sigma_m, (0, 1, 2))
    speed = np.hypot(x1, y1)
    if speed.min() < 1e-6:
        raise TrackError("smoothing collapsed a section of the polyline (points doubling back?)")
    kappa = (x1 * y2 - y1 * x2) / speed**3
    heading = np.unwrap(np.arctan2(y1, x1))
    extra = np.stack([_gaussian_spectral(c, period, sigma_m)[0] for c in data[:, 2:].T], axis=1)
    return {"x": x, "y": y, "speed": speed, "kappa": kappa, "heading": heading, "extra": extra}


def smooth_closed_polyline(
    xy_m: np.ndarray,
    *,
    name: str,
    source: str,
    ds_m: float = 1.0,
    width_left_m: np.ndarray | None = None,
    width_right_m: np.ndarray | None = None,
    default_width_m: float = 12.0,
    sigma_m: float | None = None,
    sigma0_m: float = SIGMA0_M,
    min_radius_m: float = R_MIN_M,
    meta: dict | None = None,
) -> Track:
    """Smooth a closed polyline (P, 2) (last point != first; the closing segment is implied).

    `sigma_m=None`: Gaussian width starts at `sigma0_m` and grows until the radius bound holds
    (module docstring). A given `sigma_m` is used as is (the bound is then not enforced).
    Widths are per vertex (linear in between) and smoothed with the same Gaussian.
    """
    xy = np.asarray(xy_m, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 4:
        raise TrackError(f"{source}: need a closed polyline of at least 4 points, got shape {xy.shape}")
    if ds_m <= 0:
        raise TrackError(f"{source}: ds_m must be positive, got {ds_m}")
    u, dense, u_vertex = _densify_closed(xy, DENSE_STEP_M)
    period = float(u_vertex[-1])
    half_w = 0.5 * default_width_m
    columns = [dense]
    for w in (width_left_m, width_right_m):
        w = np.full(xy.shape[0], half_w) if w is None else np.asarray(w, dtype=np.float64)
        columns.append(np.interp(u, u_vertex, np.concatenate([w, w[:1]]))[:, None])
    data = np.concatenate(columns, axis=1)  # (M, 4): x, y, width left, width right

    sigma = float(sigma0_m if sigma_m is None else sigma_m)
    while True:
        sm = _smooth_once(data, period, sigma)
        max_kappa = float(np.abs(sm["kappa"]).max())
        if sigma_m is not None or max_kappa <= 1.0 / min_radius_m:
            break
        sigma *= SIGMA_GROWTH
        if sigma > SIGMA_MAX_M:
            raise TrackError(
                f"{source}: cannot smooth to a minimum radius of {min_radius_m} m "
                f"(still {1.0 / max_kappa:.1f} m at sigma {sigma / SIGMA_GROWTH:.1f} m)"
            )

    # arc length of the smoothed curve at each dense node (periodic trapezoid rule)
    du = period / u.shape[0]
    cell = 0.5 * (sm["speed"] + np.roll(sm["speed"], -1)) * du  # node i -> node i+1 (wrapping)
    s_nodes = np.concatenate([[0.0], np.cumsum(cell[:-1])])
    length = float(cell.sum())
    n = max(4, int(round(length / ds_m)))
    s_grid = np.arange(n) * (length / n)
    knots = np.concatenate([s_nodes, [length]])

    def periodic_spline(values: np.ndarray, lap_offset: float = 0.0) -> np.ndarray:
        # unwrapped heading: remove the linear lap turn so that the remainder is periodic
        ramp = lap_offset * knots / length
        vals = np.concatenate([values, values[:1] + lap_offset]) - ramp
        return CubicSpline(knots, vals, bc_type="periodic")(s_grid) + lap_offset * s_grid / length

    turn = float(sm["heading"][-1] - sm["heading"][0]) + math.remainder(
        float(sm["heading"][0] - sm["heading"][-1]), 2 * math.pi
    )
    widths = [np.interp(s_grid, knots, np.concatenate([c, c[:1]])) for c in sm["extra"].T]
    info = {
        "smoothing": "cubic_spline+gaussian",
        "smoothing_sigma_m": sigma,
        "polyline_points": int(xy.shape[0]),
    }
    info.update(meta or {})
    return Track.from_arrays(
        name,
        np.stack([periodic_spline(sm["x"]), periodic_spline(sm["y"])], axis=1),
        periodic_spline(sm["heading"], lap_offset=turn),
        periodic_spline(sm["kappa"]),
        widths[0],
        widths[1],
        length_m=length,
        source=source,
        meta=info,
    )


def curvature_stats(track: Track, straight_kappa_1_m: float = STRAIGHT_KAPPA_1_M) -> dict[str, float]:
    """Summary used by tests and reports: min radius, straight fraction, max jumps between samples."""
    k = track.curvature_1_m.double()
    h = track.heading_rad.double()
    dk = torch_roll_diff(k)
    dh = torch_roll_diff(h, wrap=track.heading_turn_rad)
    abs_k = k.abs()
    straight = abs_k < straight_kappa_1_m
    # runs of "turn" samples: count their starts (periodic)
    turn = ~straight
    turn_starts = int((turn & ~turn.roll(1)).sum())
    return {
        "length_m": track.length_m,
        "min_radius_m": float(1.0 / abs_k.max().clamp_min(1e-12)),
        "straight_fraction": float(straight.double().mean()),
        "turn_sections": turn_starts,
        "max_dkappa_per_m": float(dk.abs().max()) / track.ds_m,
        "max_dheading_rad": float(dh.abs().max()),
        "heading_turn_rad": track.heading_turn_rad,
    }


def torch_roll_diff(t, wrap: float = 0.0):
    """Periodic forward difference t[i+1] - t[i], with `wrap` added to the last (lap-closing) one."""
    nxt = t.roll(-1).clone()
    nxt[-1] = nxt[-1] + wrap
    return nxt - t
