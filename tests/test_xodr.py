"""OpenDRIVE reading: circuits written by the third-party `scenariogeneration` writer, and a
hand-written file with paramPoly3 and poly3 geometries."""

from __future__ import annotations

import math

import pytest
import torch
from scipy.integrate import quad

from glc_torchrl.tracks import TrackError, load_track, project

xodr = pytest.importorskip("scenariogeneration.xodr")

F64 = torch.float64
KAPPA = 1.0 / 50.0
STRAIGHT_M = 200.0
SPIRAL_M = 40.0
ARC_M = (math.pi - KAPPA * SPIRAL_M) / KAPPA  # each half turns by pi


def half_loop():
    return [
        xodr.Line(STRAIGHT_M),
        xodr.Spiral(0.0, KAPPA, length=SPIRAL_M),
        xodr.Arc(KAPPA, angle=math.pi - KAPPA * SPIRAL_M),
        xodr.Spiral(KAPPA, 0.0, length=SPIRAL_M),
    ]


def write(odr, path):
    odr.adjust_roads_and_lanes()
    odr.write_xml(str(path))
    return path


HALF_M = STRAIGHT_M + 2 * SPIRAL_M + ARC_M


def expected_kappa(s: torch.Tensor) -> torch.Tensor:
    """Analytic curvature of the line-spiral-arc-spiral stadium at arc length s."""
    u = torch.remainder(s, HALF_M)
    k = torch.zeros_like(u)
    a = STRAIGHT_M
    b = a + SPIRAL_M
    c = b + ARC_M
    k = torch.where((u >= a) & (u < b), KAPPA * (u - a) / SPIRAL_M, k)
    k = torch.where((u >= b) & (u < c), torch.full_like(u, KAPPA), k)
    k = torch.where(u >= c, KAPPA * (1 - (u - c) / SPIRAL_M), k)
    return k


def test_single_road_circuit(tmp_path):
    road = xodr.create_road(half_loop() + half_loop(), id=1, left_lanes=1, right_lanes=1, lane_width=4.0)
    odr = xodr.OpenDrive("stadium")
    odr.add_road(road)
    path = write(odr, tmp_path / "stadium.xodr")
    track = load_track(path, ds_m=0.5)
    assert track.name == "stadium"
    assert abs(track.length_m - 2 * HALF_M) < 1e-6
    assert abs(track.heading_turn_rad - 2 * math.pi) < 1e-9
    # line: zero, arc: 1/50, spiral: linear in s (away from the piece boundaries)
    assert torch.allclose(track.curvature_1_m, expected_kappa(track.s_m), atol=1e-9)
    s_line = torch.tensor([50.0, 150.0, HALF_M + 100.0], dtype=F64)
    assert torch.allclose(track.sample(s_line)["curvature_1_m"], torch.zeros(3, dtype=F64), atol=1e-12)
    s_sp = torch.tensor([STRAIGHT_M + 10.0, STRAIGHT_M + 30.0], dtype=F64)
    assert torch.allclose(track.sample(s_sp)["curvature_1_m"], KAPPA * (s_sp - STRAIGHT_M) / SPIRAL_M, atol=1e-4)
    assert torch.allclose(track.width_left_m, torch.full_like(track.width_left_m, 4.0))
    assert torch.allclose(track.width_right_m, torch.full_like(track.width_right_m, 4.0))
    # the first straight runs along +x from the origin; half-way the line is back at x = 0
    smp = track.sample(torch.tensor([100.0, HALF_M + STRAIGHT_M], dtype=F64))
    assert abs(float(smp["x_m"][0]) - 100.0) < 1e-9 and abs(float(smp["y_m"][0])) < 1e-9
    assert abs(float(smp["x_m"][1])) < 1e-6
    # the loop closes: projection near the start wraps cleanly
    s, d, _ = project(track, torch.tensor([[-0.5, 1.0]], dtype=F64), torch.tensor([2 * HALF_M - 3.0], dtype=F64))
    assert abs(float(s) - (2 * HALF_M - 0.5)) < 1e-3 and abs(float(d) - 1.0) < 1e-4


def test_chain_of_roads(tmp_path):
    r1 = xodr.create_road(half_loop(), id=1, left_lanes=2, right_lanes=1, lane_width=3.5)
    r2 = xodr.create_road(half_loop(), id=2, left_lanes=2, right_lanes=1, lane_width=4.0)
    r1.add_successor(xodr.ElementType.road, 2, xodr.ContactPoint.start)
    r2.add_predecessor(xodr.ElementType.road, 1, xodr.ContactPoint.end)
    r2.add_successor(xodr.ElementType.road, 1, xodr.ContactPoint.start)
    r1.add_predecessor(xodr.ElementType.road, 2, xodr.ContactPoint.end)
    odr = xodr.OpenDrive("chain")
    odr.add_road(r1)
    odr.add_road(r2)
    track = load_track(write(odr, tmp_path / "chain.xodr"))
    assert track.meta["roads"] == ["1", "2"]
    assert abs(track.length_m - 2 * HALF_M) < 1e-6
    assert torch.allclose(track.curvature_1_m, expected_kappa(track.s_m), atol=1e-9)
    first = track.s_m < HALF_M - 1
    second = track.s_m >= HALF_M
    assert torch.allclose(track.width_left_m[first], torch.tensor(7.0, dtype=F64))  # two 3.5 m lanes
    assert torch.allclose(track.width_left_m[second], torch.tensor(8.0, dtype=F64))
    assert torch.allclose(track.width_right_m[second], torch.tensor(4.0, dtype=F64))


def test_open_reference_line_rejected(tmp_path):
    road = xodr.create_road([xodr.Line(100.0), xodr.Arc(KAPPA, angle=math.pi / 2), xodr.Line(50.0)], id=1)
    odr = xodr.OpenDrive("open")
    odr.add_road(road)
    with pytest.raises(TrackError, match=r"open\.xodr: open reference line \(roads 1\): its end is \d+\.\d+ m"):
        load_track(write(odr, tmp_path / "open.xodr"))


def test_malformed_xodr(tmp_path):
    path = tmp_path / "broken.xodr"
    path.write_text("<OpenDRIVE><road id='1'><planView>")
    with pytest.raises(TrackError, match="malformed OpenDRIVE"):
        load_track(path)
    path.write_text("<OpenDRIVE></OpenDRIVE>")
    with pytest.raises(TrackError, match="no <road>"):
        load_track(path)


# --- paramPoly3 / poly3, written by hand ---------------------------------------------------

S_LEN_M = 100.0  # u-extent of each S-bend
S_OFFSET_M = 4.0  # lateral shift of each S-bend (to the left of travel)
R_M = 30.0


def _s_bend_length() -> float:
    # v(p) = h (3 p^2 - 2 p^3), u(p) = L p  ->  |r'(p)| = sqrt(L^2 + (6 h p (1 - p))^2)
    return quad(lambda p: math.hypot(S_LEN_M, 6 * S_OFFSET_M * p * (1 - p)), 0.0, 1.0, epsabs=1e-12)[0]


def _paramp_poly_file(path):
    """Stadium: top straight = paramPoly3 S-bend (+h), arc, bottom straight = poly3 S-bend (+h), arc."""
    h, L, R = S_OFFSET_M, S_LEN_M, R_M
    ls = _s_bend_length()
    arc = math.pi * R
    geoms = [
        # s, x, y, hdg, length, body
        (0.0, 0.0, 0.0, 0.0, ls, f'<paramPoly3 aU="0" bU="{L}" cU="0" dU="0" aV="0" bV="0" cV="{3 * h}" dV="{-2 * h}" pRange="normalized"/>'),
        (ls, L, h, 0.0, arc, f'<arc curvature="{1 / R}"/>'),
        (ls + arc, L, h + 2 * R, math.pi, ls, f'<poly3 a="0" b="0" c="{3 * h / L**2}" d="{-2 * h / L**3}"/>'),
        (2 * ls + arc, 0.0, 2 * R, math.pi, arc, f'<arc curvature="{1 / R}"/>'),
    ]
    body = "\n".join(
        f'<geometry s="{s!r}" x="{x!r}" y="{y!r}" hdg="{hd!r}" length="{ln!r}">{g}</geometry>' for s, x, y, hd, ln, g in geoms
    )
    total = 2 * ls + 2 * arc
    path.write_text(
        f"""<?xml version="1.0"?>
<OpenDRIVE><header revMajor="1" revMinor="6"/>
<road id="7" length="{total!r}" junction="-1"><planView>
{body}
</planView></road></OpenDRIVE>"""
    )
    return total, ls, arc


def test_parampoly3_and_poly3(tmp_path):
    total, ls, arc = _paramp_poly_file(tmp_path / "poly.xodr")
    track = load_track(tmp_path / "poly.xodr", ds_m=0.25, default_width_m=10.0)
    assert abs(track.length_m - total) < 1e-9
    assert abs(track.heading_turn_rad - 2 * math.pi) < 1e-9
    h, L = S_OFFSET_M, S_LEN_M
    k_start = 6 * h / L**2  # kappa = L v'' / (L^2 + v'^2)^1.5 at p = 0
    # (0.3 m into the poly3: sample() interpolates linearly across the arc -> poly3 curvature step;
    # there dkappa/ds = -12 h / L^3, so kappa is 1.4e-5 below k_start)
    got = track.sample(torch.tensor([0.0, ls / 2, ls + arc / 2, ls + arc + 0.3, ls + arc + ls / 2], dtype=F64))
    expected = torch.tensor([k_start, 0.0, 1 / R_M, k_start, 0.0], dtype=F64)
    assert torch.allclose(got["curvature_1_m"], expected, atol=3e-5)
    # end of the paramPoly3 S-bend: shifted left by h, heading back to 0
    end = track.sample(torch.tensor([ls - 1e-9], dtype=F64))
    assert abs(float(end["x_m"]) - L) < 1e-3 and abs(float(end["y_m"]) - h) < 1e-3
    assert abs(float(end["heading_rad"])) < 0.25 / R_M  # linear between samples across the arc start
    # poly3 S-bend midpoint: half the shift, heading pi - atan(1.5 h / L) (the bend goes to -y)
    mid = track.sample(torch.tensor([ls + arc + ls / 2], dtype=F64))
    assert abs(float(mid["y_m"]) - (h + 2 * R_M - h / 2)) < 1e-3
    assert abs(float(mid["heading_rad"]) - (math.pi + math.atan(1.5 * h / L))) < 1e-3
    assert torch.allclose(track.width_left_m, torch.tensor(5.0, dtype=F64))  # no lanes: default / 2


def test_parampoly3_arclength_range(tmp_path):
    """pRange="arcLength": p runs over [0, length]; a straight written that way."""
    length = 300.0
    r = 50.0
    arc = math.pi * r
    geoms = [
        (0.0, 0.0, 0.0, 0.0, length, '<paramPoly3 aU="0" bU="1" cU="0" dU="0" aV="0" bV="0" cV="0" dV="0" pRange="arcLength"/>'),
        (length, length, 0.0, 0.0, arc, f'<arc curvature="{1 / r}"/>'),
        (length + arc, length, 2 * r, math.pi, length, "<line/>"),
        (2 * length + arc, 0.0, 2 * r, math.pi, arc, f'<arc curvature="{1 / r}"/>'),
    ]
    body = "\n".join(f'<geometry s="{s!r}" x="{x!r}" y="{y!r}" hdg="{hd!r}" length="{ln!r}">{g}</geometry>' for s, x, y, hd, ln, g in geoms)
    path = tmp_path / "arclen.xodr"
    path.write_text(f'<OpenDRIVE><road id="1"><planView>{body}</planView></road></OpenDRIVE>')
    track = load_track(path)
    assert abs(track.length_m - (2 * length + 2 * arc)) < 1e-9
    smp = track.sample(torch.tensor([120.0], dtype=F64))
    assert abs(float(smp["x_m"]) - 120.0) < 1e-9 and float(smp["curvature_1_m"]) == 0.0
