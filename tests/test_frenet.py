"""Frenet projection against analytic shapes: circles (CCW, CW), a clothoid stadium, a paperclip
whose legs run close to each other, the lap-end wrap, batch shapes and speed."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from glc_torchrl.tracks import Track, project, wrap_angle
from numerics import assert_close_across_paths

F64 = torch.float64


def circle_track(radius_m: float, n: int, clockwise: bool = False) -> Track:
    theta = np.arange(n) * 2 * np.pi / n
    sign = -1.0 if clockwise else 1.0
    xy = radius_m * np.stack([np.cos(sign * theta), np.sin(sign * theta)], 1)
    heading = sign * (theta + np.pi / 2)
    kappa = np.full(n, sign / radius_m)
    w = np.full(n, 6.0)
    return Track.from_arrays("circle", xy, heading, kappa, w, w, length_m=2 * np.pi * radius_m, source="analytic")


def curvature_track(pieces: list[tuple[float, float, float]], ds_m: float = 0.5, name: str = "analytic") -> Track:
    """Track from a curvature profile: pieces (length_m, kappa_start, kappa_end), linear in between.

    Heading is integrated in closed form per piece, positions with Simpson's rule on a fine grid.
    """
    fine_step = 0.01
    s_edges = np.cumsum([0.0] + [p[0] for p in pieces])
    length = float(s_edges[-1])
    s_fine = np.linspace(0.0, length, int(round(length / fine_step)) + 1)
    kappa = np.zeros_like(s_fine)
    heading = np.zeros_like(s_fine)
    h0 = 0.0
    for (plen, k0, k1), s0 in zip(pieces, s_edges[:-1]):
        m = (s_fine >= s0) & (s_fine <= s0 + plen)
        t = s_fine[m] - s0
        kappa[m] = k0 + (k1 - k0) * t / plen
        heading[m] = h0 + k0 * t + 0.5 * (k1 - k0) / plen * t**2
        h0 += 0.5 * (k0 + k1) * plen
    dx = np.cos(heading)
    dy = np.sin(heading)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (dx[1:] + dx[:-1]) * fine_step)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (dy[1:] + dy[:-1]) * fine_step)])
    n = int(round(length / ds_m))
    s = np.arange(n) * length / n
    take = lambda v: np.interp(s, s_fine, v)  # noqa: E731
    w = np.full(n, 5.0)
    return Track.from_arrays(name, np.stack([take(x), take(y)], 1), take(heading), take(kappa), w, w, length_m=length, source="analytic")


def clothoid_stadium(straight_m=300.0, clothoid_m=60.0, radius_m=40.0) -> Track:
    k = 1.0 / radius_m
    arc = (math.pi - k * clothoid_m) / k  # each half turns by pi
    half = [(straight_m, 0.0, 0.0), (clothoid_m, 0.0, k), (arc, k, k), (clothoid_m, k, 0.0)]
    return curvature_track(half + half, name="clothoid_stadium")


def normal_offset(track: Track, s: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Analytic point at arc length s and lateral offset d (left positive) of a `curvature_track`."""
    smp = track.sample(s)
    h = smp["heading_rad"]
    return torch.stack([smp["x_m"] - d * torch.sin(h), smp["y_m"] + d * torch.cos(h)], -1)


def circ_diff(a: torch.Tensor, b: torch.Tensor, period: float) -> torch.Tensor:
    return torch.remainder(a - b + period / 2, period) - period / 2


@pytest.mark.parametrize("clockwise", [False, True])
@pytest.mark.parametrize("with_guess", [False, True])
def test_circle(clockwise, with_guess):
    radius = 100.0
    track = circle_track(radius, n=1257, clockwise=clockwise)  # ds = 0.5 m
    g = torch.Generator().manual_seed(1)
    angle = torch.rand(2000, generator=g, dtype=F64) * 2 * math.pi
    r = radius + (torch.rand(2000, generator=g, dtype=F64) - 0.5) * 20.0
    sign = -1.0 if clockwise else 1.0
    xy = torch.stack([r * torch.cos(sign * angle), r * torch.sin(sign * angle)], -1)
    s_true = radius * angle
    d_true = (radius - r) if not clockwise else (r - radius)  # left of a CCW circle is inwards
    s_guess = (s_true + 7.0) if with_guess else None
    s, d, h = project(track, xy, s_guess)
    sag = track.ds_m**2 / (8 * radius)  # chord vs arc
    # s is linear along the chord: off by up to ~ ds |d| kappa / 2 (1 cm per 10 m of |d| here)
    s_err = circ_diff(s, s_true, track.length_m).abs()
    assert bool((s_err <= 0.5 * track.ds_m * (d_true.abs() + 1.0) / radius).all())
    assert float((d - d_true).abs().max()) < 2 * sag + 1e-9
    assert float(s.min()) >= 0.0 and float(s.max()) < track.length_m
    h_true = sign * (angle + math.pi / 2)
    assert float(wrap_angle(h - h_true).abs().max()) < 1e-3


@pytest.mark.parametrize("with_guess", [False, True])
def test_clothoid_stadium(with_guess):
    track = clothoid_stadium()
    assert float(torch.linalg.norm(track.xy_m[-1] - track.xy_m[0])) < 0.6  # closed by symmetry
    g = torch.Generator().manual_seed(2)
    s_true = torch.rand(3000, generator=g, dtype=F64) * track.length_m
    d_true = (torch.rand(3000, generator=g, dtype=F64) - 0.5) * 16.0
    xy = normal_offset(track, s_true, d_true)
    s, d, h = project(track, xy, s_true - 4.0 if with_guess else None)
    # the offset is along the interpolated normal: consistent with the chord to ~ds^2 kappa
    assert float(circ_diff(s, s_true, track.length_m).abs().max()) < 0.15
    assert float((d - d_true).abs().max()) < 0.01
    assert float(wrap_angle(h - track.sample(s_true)["heading_rad"]).abs().max()) < 0.01
    # curvature of the clothoid is linear: sample() reproduces it
    k = track.sample(torch.tensor([300.0 + 30.0], dtype=F64))["curvature_1_m"]
    assert abs(float(k) - 0.5 / 40.0) < 1e-3


def test_close_legs_need_the_guess():
    """Paperclip: two 400 m legs 12 m apart. A point 8 m left of leg 1 is 4 m from leg 2."""
    radius = 6.0
    track = curvature_track([(400.0, 0.0, 0.0), (math.pi * radius, 1 / radius, 1 / radius)] * 2, ds_m=0.5)
    s1 = torch.tensor([100.0, 200.0, 300.0], dtype=F64)  # on leg 1
    xy = normal_offset(track, s1, torch.full((3,), 8.0, dtype=F64))
    s, d, _ = project(track, xy, s_guess=s1 + 2.0)
    assert torch.allclose(s, s1, atol=0.05) and torch.allclose(d, torch.full((3,), 8.0, dtype=F64), atol=0.01)
    s_glob, d_glob, _ = project(track, xy)  # global: the nearer leg 2
    assert float((s_glob - s1).abs().min()) > 100.0
    assert torch.allclose(d_glob, torch.full((3,), 4.0, dtype=F64), atol=0.01)


def test_wrap_at_lap_end():
    track = clothoid_stadium()
    length = track.length_m
    s_true = torch.tensor([length - 0.3, 0.2, length - 2.0, 1.0], dtype=F64)
    xy = normal_offset(track, s_true, torch.tensor([1.0, -2.0, 0.5, 3.0], dtype=F64))
    for guess in (torch.tensor([1.0, length - 1.0, 2.0, length - 3.0], dtype=F64), s_true + 5 * length, s_true - 3 * length):
        s, d, h = project(track, xy, guess)
        assert float(s.min()) >= 0.0 and float(s.max()) < length
        assert float(circ_diff(s, s_true, length).abs().max()) < 0.05
    # heading stays within the lap's unwrapped range: continuous through s = 0 only up to the lap turn
    h_end = track.sample(torch.tensor([length - 1e-3], dtype=F64))["heading_rad"]
    h_start = track.sample(torch.tensor([0.0], dtype=F64))["heading_rad"]
    assert abs(float(wrap_angle(h_end - h_start))) < 1e-3


def test_batched_shapes():
    track = circle_track(50.0, 629)
    xy = torch.randn(3, 5, 2, dtype=F64) + torch.tensor([50.0, 0.0], dtype=F64)
    for guess in (None, torch.zeros(3, 5, dtype=F64), torch.tensor(0.0, dtype=F64)):
        s, d, h = project(track, xy, guess)
        assert s.shape == d.shape == h.shape == (3, 5)
    s, d, h = project(track, torch.zeros(0, 2, dtype=F64))
    assert s.shape == (0,)
    s, d, h = project(track, torch.tensor([50.0, 0.0]), torch.tensor(1.0))  # one point, float32 in
    assert s.shape == () and s.dtype == F64 and abs(float(s)) < 1e-9


def test_wrap_angle():
    a = torch.tensor([0.0, math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 0.5, 2 * math.pi + 0.5, -0.5 - 4 * math.pi], dtype=F64)
    w = wrap_angle(a)
    expected = torch.tensor([0.0, math.pi, math.pi, math.pi, math.pi, 0.5, 0.5, -0.5], dtype=F64)
    assert torch.allclose(w, expected, atol=1e-12)
    assert bool((w > -math.pi).all()) and bool((w <= math.pi).all())


def test_project_near_equals_windowed_projection(stadium_track):
    from glc_torchrl.tracks import project_near

    g = torch.Generator().manual_seed(0)
    s_true = torch.rand(500, generator=g, dtype=torch.float64) * stadium_track.length_m
    ref = stadium_track.sample(s_true)
    d_true = (torch.rand(500, generator=g, dtype=torch.float64) - 0.5) * 4.0
    xy = torch.stack([ref["x_m"] - d_true * torch.sin(ref["heading_rad"]),
                      ref["y_m"] + d_true * torch.cos(ref["heading_rad"])], dim=-1)
    guess = s_true + (torch.rand(500, generator=g, dtype=torch.float64) - 0.5) * 1.0  # within 0.5 m
    s_a, d_a, h_a = project(stadium_track, xy, guess, window_m=15.0)
    s_b, d_b, h_b = project_near(stadium_track, xy, guess)
    # two code paths to one projection: float64 rounding at the track's coordinate scale (its length),
    # a few stages (segment search, projection, interpolation; tests/numerics.py)
    for name, a, b in (("s", s_a, s_b), ("d", d_a, d_b), ("heading", h_a, h_b)):
        assert_close_across_paths(a, b, steps=4, scale=stadium_track.length_m, msg=name)
