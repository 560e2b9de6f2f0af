"""OpenDRIVE (.xodr) reference line -> `Track`.

The reference line of the first <road> is followed through its `link/successor` roads
(elementType="road", contactPoint="start") until the chain returns to the first road or ends.
planView geometries supported: line, arc, spiral (clothoid, curvature linear in s), poly3 and
paramPoly3 (pRange "arcLength" or "normalized"). The chain must close: the end point within
`XODR_CLOSURE_TOL_M` of the start and the end heading within `XODR_HEADING_TOL_RAD`.

The geometries are analytic, so they are not smoothed: each uniform-s sample is evaluated on its
geometry (heading and curvature in closed form; spiral, poly3 and paramPoly3 positions by fine
numerical integration, error < 1e-6 m). Widths: sum of the lane <width> polynomials on each side
(lane types none/border/curb/sidewalk/median excluded) of the lane section in force; laneOffset
is ignored. A road without lane widths gets `default_width_m / 2` per side.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from .track import Track, TrackError

__all__ = ["read_xodr", "XODR_CLOSURE_TOL_M", "XODR_HEADING_TOL_RAD"]

XODR_CLOSURE_TOL_M = 1.0
XODR_HEADING_TOL_RAD = 0.05
_FINE_STEP_M = 0.02  # integration step of non-closed-form geometries
_NOT_DRIVEN = {"none", "border", "curb", "sidewalk", "median"}


def _f(el: ET.Element, key: str, where: str, default: float | None = None) -> float:
    value = el.get(key)
    if value is None:
        if default is not None:
            return default
        raise TrackError(f"{where}: <{el.tag}> lacks attribute {key!r}")
    try:
        out = float(value)
    except ValueError as exc:
        raise TrackError(f"{where}: <{el.tag}> attribute {key}={value!r} is not a number") from exc
    if not math.isfinite(out):
        raise TrackError(f"{where}: <{el.tag}> attribute {key}={value!r} is not finite")
    return out


class _Geometry:
    """One planView <geometry>; `eval(t)` at local arc length t -> x, y, heading, curvature."""

    def __init__(self, el: ET.Element, where: str):
        self.where = where
        self.s0 = _f(el, "s", where)
        self.x0 = _f(el, "x", where)
        self.y0 = _f(el, "y", where)
        self.h0 = _f(el, "hdg", where)
        self.length = _f(el, "length", where)
        if self.length <= 0:
            raise TrackError(f"{where}: geometry at s={self.s0} has non-positive length {self.length}")
        kinds = [c for c in el if c.tag in ("line", "arc", "spiral", "poly3", "paramPoly3")]
        if len(kinds) != 1:
            raise TrackError(f"{where}: geometry at s={self.s0} has no supported type (line, arc, spiral, poly3, paramPoly3)")
        self.kind = kinds[0].tag
        k = kinds[0]
        if self.kind == "arc":
            self.k0 = _f(k, "curvature", where)
        elif self.kind == "spiral":
            self.k0 = _f(k, "curvStart", where)
            self.k1 = _f(k, "curvEnd", where)
        elif self.kind == "poly3":
            self.coef_v = [_f(k, c, where) for c in "abcd"]
            self.coef_u = [0.0, 1.0, 0.0, 0.0]  # u = p, v = poly(u)
            self._build_param_table(p_max=None)
        elif self.kind == "paramPoly3":
            self.coef_u = [_f(k, f"{c}U", where) for c in "abcd"]
            self.coef_v = [_f(k, f"{c}V", where) for c in "abcd"]
            prange = k.get("pRange", "normalized")
            if prange not in ("normalized", "arcLength"):
                raise TrackError(f"{where}: paramPoly3 pRange {prange!r} unsupported")
            self._build_param_table(p_max=1.0 if prange == "normalized" else self.length)

    # --- polynomial geometries: table p -> arc length, inverted by interpolation
    def _build_param_table(self, p_max: float | None) -> None:
        if p_max is None:  # poly3: u runs from 0 until the arc length reaches `length` (u <= s)
            p_max = self.length
        n = max(200, int(math.ceil(self.length / _FINE_STEP_M)))
        p = np.linspace(0.0, p_max, n + 1)
        du, dv = self._d1(p)
        speed = np.hypot(du, dv)
        s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(p))])
        if self.kind == "poly3" and s[-1] < self.length - 1e-9:
            raise TrackError(f"{self.where}: poly3 at s={self.s0} cannot reach its length")
        # paramPoly3 arc length may differ slightly from the declared length: scale to it
        self._p_table, self._s_table = p, s * (self.length / s[-1] if self.kind == "paramPoly3" else 1.0)

    @staticmethod
    def _poly(c, p):
        return c[0] + p * (c[1] + p * (c[2] + p * c[3]))

    def _d1(self, p):
        cu, cv = self.coef_u, self.coef_v
        return cu[1] + p * (2 * cu[2] + 3 * cu[3] * p), cv[1] + p * (2 * cv[2] + 3 * cv[3] * p)

    def _d2(self, p):
        cu, cv = self.coef_u, self.coef_v
        return 2 * cu[2] + 6 * cu[3] * p, 2 * cv[2] + 6 * cv[3] * p

    def eval(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        t = np.clip(t, 0.0, self.length)
        c, s = math.cos(self.h0), math.sin(self.h0)
        if self.kind == "line":
            return self.x0 + t * c, self.y0 + t * s, np.full_like(t, self.h0), np.zeros_like(t)
        if self.kind == "arc":
            k = self.k0
            h = self.h0 + k * t
            if abs(k) < 1e-12:
                return self.x0 + t * c, self.y0 + t * s, h, np.zeros_like(t)
            return self.x0 + (np.sin(h) - s) / k, self.y0 - (np.cos(h) - c) / k, h, np.full_like(t, k)
        if self.kind == "spiral":
            rate = (self.k1 - self.k0) / self.length
            fine = np.linspace(0.0, self.length, max(200, int(math.ceil(self.length / _FINE_STEP_M))) + 1)
            hf = self.h0 + self.k0 * fine + 0.5 * rate * fine**2
            # Simpson-accurate cumulative integral: trapezoid plus midpoint correction
            mid = 0.5 * (fine[1:] + fine[:-1])
            hm = self.h0 + self.k0 * mid + 0.5 * rate * mid**2
            dt = np.diff(fine)
            xf = np.concatenate([[0.0], np.cumsum(dt * (np.cos(hf[:-1]) + 4 * np.cos(hm) + np.cos(hf[1:])) / 6)])
            yf = np.concatenate([[0.0], np.cumsum(dt * (np.sin(hf[:-1]) + 4 * np.sin(hm) + np.sin(hf[1:])) / 6)])
            # t off the fine grid: integrate the short remainder from the grid point below
            idx = np.clip(np.searchsorted(fine, t, side="right") - 1, 0, len(fine) - 1)
            tau = t - fine[idx]
            h_a = hf[idx]
            h_m = self.h0 + self.k0 * (fine[idx] + 0.5 * tau) + 0.5 * rate * (fine[idx] + 0.5 * tau) ** 2
            h_b = self.h0 + self.k0 * t + 0.5 * rate * t**2
            x = self.x0 + xf[idx] + tau * (np.cos(h_a) + 4 * np.cos(h_m) + np.cos(h_b)) / 6
            y = self.y0 + yf[idx] + tau * (np.sin(h_a) + 4 * np.sin(h_m) + np.sin(h_b)) / 6
            return x, y, h_b, self.k0 + rate * t
        # poly3 / paramPoly3
        p = np.interp(t, self._s_table, self._p_table)
        u, v = self._poly(self.coef_u, p), self._poly(self.coef_v, p)
        du, dv = self._d1(p)
        ddu, ddv = self._d2(p)
        x = self.x0 + u * c - v * s
        y = self.y0 + u * s + v * c
        h = self.h0 + np.arctan2(dv, du)
        k = (du * ddv - dv * ddu) / np.maximum(np.hypot(du, dv), 1e-12) ** 3
        return x, y, h, k


class _Road:
    def __init__(self, el: ET.Element, where: str):
        self.id = el.get("id", "?")
        self.where = f"{where} road {self.id}"
        pv = el.find("planView")
        if pv is None:
            raise TrackError(f"{self.where}: no <planView>")
        self.geoms = sorted((_Geometry(g, self.where) for g in pv.findall("geometry")), key=lambda g: g.s0)
        if not self.geoms:
            raise TrackError(f"{self.where}: <planView> has no <geometry>")
        self.length = self.geoms[-1].s0 + self.geoms[-1].length
        succ = el.find("link/successor")
        self.successor = None
        if succ is not None and succ.get("elementType", "road") == "road":
            contact = succ.get("contactPoint", "start")
            if contact != "start":
                raise TrackError(f"{self.where}: successor road {succ.get('elementId')} joined at its {contact!r}; only 'start' is supported")
            self.successor = succ.get("elementId")
        self._sections = self._read_lanes(el)

    def _read_lanes(self, el: ET.Element):
        sections = []
        for sec in el.findall("lanes/laneSection"):
            s_sec = _f(sec, "s", self.where, 0.0)
            sides = {}
            for side in ("left", "right"):
                lanes = []
                for lane in sec.findall(f"{side}/lane"):
                    if lane.get("type", "driving") in _NOT_DRIVEN:
                        continue
                    widths = sorted(
                        ((_f(w, "sOffset", self.where, 0.0), [_f(w, c, self.where, 0.0) for c in "abcd"]) for w in lane.findall("width")),
                        key=lambda r: r[0],
                    )
                    if widths:
                        lanes.append(widths)
                sides[side] = lanes
            sections.append((s_sec, sides))
        sections.sort(key=lambda r: r[0])
        return sections

    def has_widths(self) -> bool:
        return any(sides["left"] or sides["right"] for _, sides in self._sections)

    def widths(self, s_local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = {"left": np.zeros_like(s_local), "right": np.zeros_like(s_local)}
        starts = np.array([r[0] for r in self._sections])
        which = np.clip(np.searchsorted(starts, s_local, side="right") - 1, 0, len(starts) - 1)
        for k, (s_sec, sides) in enumerate(self._sections):
            mask = which == k
            if not mask.any():
                continue
            ds_sec = s_local[mask] - s_sec
            for side, lanes in sides.items():
                for records in lanes:
                    offs = np.array([r[0] for r in records])
                    r_idx = np.clip(np.searchsorted(offs, ds_sec, side="right") - 1, 0, len(offs) - 1)
                    coef = np.array([r[1] for r in records])[r_idx]
                    x = ds_sec - offs[r_idx]
                    out[side][mask] += coef[:, 0] + x * (coef[:, 1] + x * (coef[:, 2] + x * coef[:, 3]))
        return out["left"], out["right"]

    def eval(self, s_local: np.ndarray):
        starts = np.array([g.s0 for g in self.geoms])
        which = np.clip(np.searchsorted(starts, s_local, side="right") - 1, 0, len(self.geoms) - 1)
        x, y, h, k = (np.empty_like(s_local) for _ in range(4))
        for i, g in enumerate(self.geoms):
            mask = which == i
            if mask.any():
                x[mask], y[mask], h[mask], k[mask] = g.eval(s_local[mask] - g.s0)
        return x, y, h, k

    def end_pose(self) -> tuple[float, float, float]:
        g = self.geoms[-1]
        x, y, h, _ = g.eval(np.array([g.length]))
        return float(x[0]), float(y[0]), float(h[0])


def read_xodr(path: str | os.PathLike, *, name: str | None = None, ds_m: float = 1.0, default_width_m: float = 12.0) -> Track:
    path = Path(path)
    where = str(path)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise TrackError(f"{where}: malformed OpenDRIVE XML: {exc}") from exc
    except OSError as exc:
        raise TrackError(f"{where}: cannot read: {exc}") from exc
    road_els = root.findall("road")
    if not road_els:
        raise TrackError(f"{where}: no <road> element")
    by_id = {el.get("id"): el for el in road_els}
    chain = [_Road(road_els[0], where)]
    seen = {chain[0].id}
    while chain[-1].successor is not None and chain[-1].successor not in seen:
        el = by_id.get(chain[-1].successor)
        if el is None:
            break
        chain.append(_Road(el, where))
        seen.add(chain[-1].id)

    # closure: chain end pose vs start pose of the first road
    g0 = chain[0].geoms[0]
    x_end, y_end, h_end = chain[-1].end_pose()
    gap = math.hypot(x_end - g0.x0, y_end - g0.y0)
    dh = abs(math.remainder(h_end - g0.h0, 2 * math.pi))
    roads = ", ".join(r.id for r in chain)
    if gap > XODR_CLOSURE_TOL_M or dh > XODR_HEADING_TOL_RAD:
        raise TrackError(
            f"{where}: open reference line (roads {roads}): its end is {gap:.2f} m and {dh:.3f} rad from its "
            f"start (a closed circuit needs at most {XODR_CLOSURE_TOL_M} m and {XODR_HEADING_TOL_RAD} rad)"
        )

    offsets = np.cumsum([0.0] + [r.length for r in chain])
    length = float(offsets[-1])
    n = max(4, int(round(length / ds_m)))
    s_grid = np.arange(n) * (length / n)
    road_idx = np.clip(np.searchsorted(offsets, s_grid, side="right") - 1, 0, len(chain) - 1)
    x, y, h, k, wl, wr = (np.empty(n) for _ in range(6))
    for i, road in enumerate(chain):
        mask = road_idx == i
        s_loc = s_grid[mask] - offsets[i]
        x[mask], y[mask], h[mask], k[mask] = road.eval(s_loc)
        if road.has_widths():
            wl[mask], wr[mask] = road.widths(s_loc)
        else:
            wl[mask] = wr[mask] = 0.5 * default_width_m
    h = np.unwrap(h)
    return Track.from_arrays(
        name or path.stem,
        np.stack([x, y], axis=1),
        h,
        k,
        wl,
        wr,
        length_m=length,
        source=where,
        meta={"format": "xodr", "roads": [r.id for r in chain], "closure_gap_m": gap},
    )
