"""Seeded procedural circuits built from F1 corner sequences: the tuning circuits of issue 14.

``procedural.py``'s circuits are a polygon with a fillet at each vertex and at least 100 m of
straight between corners: no chicane, no esses, no hairpin sharper than 150 degrees. The six scored
F1 tracks are made of exactly such sequences, so settings chosen on those circuits do not meet them
before they are scored. Here a lap is a sequence of *motifs*, each a fixed list of arcs and short
links, drawn with one ``numpy.random.Generator(PCG64(seed))``:

- ``hairpin``: one arc of 150-180 deg, radius 16-25 m;
- ``chicane``: two opposite arcs of 25-50 deg, radius 20-45 m, 10-30 m apart (net heading 0);
- ``esses``: 3-4 alternating arcs of 30-70 deg, radius 40-120 m, 0-25 m apart;
- ``sweeper``: one arc of 30-100 deg, radius 150-300 m;
- ``corner``: one arc of 45-120 deg, radius 30-100 m.

Every draw holds at least one hairpin, one chicane, one esses and one sweeper, 8-12 motifs in a
random order. Their arcs are then made to turn through one full lap: the turns of the hairpins,
sweepers and corners are scaled within their ranges so that all the turns sum to +-2 pi.

Between consecutive motifs runs a straight whose length is free. Given the arcs, the end point of
the lap is linear in those lengths, so the lengths that close the lap are a bounded least-squares
problem (``scipy.optimize.lsq_linear``): at least 40 m each, at most 900 m, near a drawn target,
closing to 5 cm.
The path (0.5 m steps) is smoothed like the real circuits (``smoothing.py``, sigma 3 m). A draw is
rejected and redrawn when:
- the lap does not close;
- the smoothed radius falls below 15 m;
- the lap is outside 3000-6500 m;
- the circuit comes within 30 m of itself between points more than 200 m apart.

``Track.meta`` lists the motifs with their arcs. The lap starts in the middle of the longest
straight.

**Version 2** (``procedural_f1v2_<seed>``, ``generate_f1_track(seed, version=2)``): the same
motifs, with the spread of corner severity of real circuits. Version 1's corners are one band:
every arc meets its straights with a curvature step that only the 3 m smoothing softens, and no
hairpin is tighter than 16 m, so the steering rate an exact follower needs
(``glc_torchrl.reference.steer_rate_demand``) lies within 0.15-0.21 rad/s on its first 40 seeds,
where F1 circuits range from gentle, long entries to hairpins of about 10 m met at speed. Version 2:
- hairpins of radius 10-25 m, chicanes of radius 11-45 m with 0-30 m between their two arcs, and
  corners of radius 20-100 m;
- each arc enters and leaves through a transition curve (curvature linear in arc length, from 0 to
  the arc's), 0-40 m long, drawn per arc; the transitions take part of the arc's turn, so the
  motif turns as much as in version 1;
- the smoothed radius may fall to 9 m.
Everything else (motifs, closure, clearance, length) is version 1's; version 1's circuits are
unchanged.

**Version 3** (``procedural_f1v3_<seed>``): version 2's corners at the density of real circuits.
Versions 1 and 2 turn 3.4-4.3 rad per km in all (the absolute heading change, S-bends counted
both ways), F1 circuits 4.5-6.3: they have more corners and shorter straights between them, so a
corner often begins before the car has settled from the last. Version 3 draws 16-22 motifs, turns
a corner against the lap with probability 0.4 (0.25), and draws the straights' target lengths
from 20-180 m (80-500), bounded to 15-900 m (40-900).
"""

from __future__ import annotations

import math

import numpy as np

from .procedural import SMOOTH_SIGMA_M, drivable
from .smoothing import smooth_closed_polyline
from .track import Track, TrackError

__all__ = ["generate_f1_track", "MOTIFS"]

#: motif -> (turn range deg, radius range m) of its arcs (module doc)
MOTIFS = {
    "hairpin": ((150.0, 180.0), (16.0, 25.0)),
    "chicane": ((25.0, 50.0), (20.0, 45.0)),
    "esses": ((30.0, 70.0), (40.0, 120.0)),
    "sweeper": ((30.0, 100.0), (150.0, 300.0)),
    "corner": ((45.0, 120.0), (30.0, 100.0)),
}
#: the ranges of versions 2 and 3 where they differ from ``MOTIFS`` (module doc)
MOTIFS_V2 = {**MOTIFS, "hairpin": ((150.0, 180.0), (10.0, 25.0)), "chicane": ((25.0, 50.0), (11.0, 45.0)),
             "corner": ((45.0, 120.0), (20.0, 100.0))}
#: the pieces of constant curvature a transition is traced as
_TRANSITION_PIECES = 12
REQUIRED = ("hairpin", "chicane", "esses", "sweeper")
#: motifs whose turn is scaled to close the heading (within their range)
_ADJUSTABLE = ("hairpin", "sweeper", "corner")
STRAIGHT_RANGE_M = (40.0, 900.0)
#: what each version draws (module doc): its motifs' ranges, the length range (m) of each arc's entry
#: and exit transition (None: none), the straight between a chicane's arcs (m), motifs per lap (low,
#: high exclusive), the chance that a corner turns with the lap, the range the straights' target
#: lengths are drawn from and their bounds (m), and the smallest smoothed radius kept (m)
VERSIONS = {
    1: {"motifs": MOTIFS, "transition_m": None, "chicane_link_m": (10.0, 30.0), "motif_count": (8, 13),
        "with_lap": 0.75, "straight_target_m": (80.0, 500.0), "straight_m": STRAIGHT_RANGE_M, "min_radius_m": 15.0},
    2: {"motifs": MOTIFS_V2, "transition_m": (0.0, 40.0), "chicane_link_m": (0.0, 30.0), "motif_count": (8, 13),
        "with_lap": 0.75, "straight_target_m": (80.0, 500.0), "straight_m": STRAIGHT_RANGE_M, "min_radius_m": 9.0},
    3: {"motifs": MOTIFS_V2, "transition_m": (0.0, 40.0), "chicane_link_m": (0.0, 30.0), "motif_count": (16, 23),
        "with_lap": 0.6, "straight_target_m": (20.0, 180.0), "straight_m": (15.0, 900.0), "min_radius_m": 9.0},
}
LENGTH_RANGE_M = (3000.0, 6500.0)
MAX_ATTEMPTS = 400
#: the gap left between the lap's end and start (the smoothing closes it)
CLOSURE_TOL_M = 0.05
_STEP_M = 0.5


def _draw_motifs(rng: np.random.Generator, direction: int, spec: dict) -> list[dict]:
    """A version's (``spec``, of ``VERSIONS``) motifs in random order, each its arcs as (signed turn
    rad, radius m, link m after it) and each arc's transition length (``transitions_m``; 0 where the
    version has none, drawing nothing)."""
    table = spec["motifs"]
    n = int(rng.integers(*spec["motif_count"]))
    kinds = list(REQUIRED) + list(rng.choice(["corner", "corner", "corner", "sweeper", "chicane", "esses"],
                                             size=n - len(REQUIRED)))
    rng.shuffle(kinds)
    motifs = []
    for kind in kinds:
        (t_lo, t_hi), (r_lo, r_hi) = table[kind]
        # most corners turn with the lap; some against it (S-bends)
        sign = direction if (kind == "hairpin" or rng.random() < spec["with_lap"]) else -direction
        if kind == "chicane":
            turn, r = math.radians(rng.uniform(t_lo, t_hi)), rng.uniform(r_lo, r_hi)
            gap = rng.uniform(*spec["chicane_link_m"])
            arcs = [(sign * turn, r, gap), (-sign * turn, r, 0.0)]
        elif kind == "esses":
            k = int(rng.integers(3, 5))
            arcs = [((sign if i % 2 == 0 else -sign) * math.radians(rng.uniform(t_lo, t_hi)), rng.uniform(r_lo, r_hi),
                     rng.uniform(0.0, 25.0) if i < k - 1 else 0.0) for i in range(k)]
        else:
            arcs = [(sign * math.radians(rng.uniform(t_lo, t_hi)), rng.uniform(r_lo, r_hi), 0.0)]
        e = spec["transition_m"]
        transitions = [0.0] * len(arcs) if e is None else [float(rng.uniform(*e)) for _ in arcs]
        motifs.append({"kind": str(kind), "arcs": arcs, "transitions_m": transitions})
    return motifs


def _close_heading(motifs: list[dict], direction: int, rng: np.random.Generator, table: dict = MOTIFS) -> bool:
    """Make all turns sum to 2 pi * direction by changing the adjustable arcs (hairpins, sweepers,
    corners): flip the sign of a random one while the target is out of their reach, then move their
    turns as little as possible within their ranges (bounded least squares). False if impossible."""
    from scipy.optimize import lsq_linear

    adj = [(m, i) for m in motifs if m["kind"] in _ADJUSTABLE for i in range(len(m["arcs"]))]
    fixed = sum(t for m in motifs if m["kind"] not in _ADJUSTABLE for t, _, _ in m["arcs"])
    need = 2.0 * math.pi * direction - fixed
    lo = np.array([math.radians(table[m["kind"]][0][0]) for m, _ in adj])
    hi = np.array([math.radians(table[m["kind"]][0][1]) for m, _ in adj])
    sign = np.array([1.0 if m["arcs"][i][0] > 0 else -1.0 for m, i in adj])
    for _ in range(2 * len(adj)):
        reach = (np.where(sign > 0, lo, -hi).sum(), np.where(sign > 0, hi, -lo).sum())
        if reach[0] <= need <= reach[1]:
            break
        wrong = np.flatnonzero(sign < 0) if need > reach[1] else np.flatnonzero(sign > 0)
        if wrong.size == 0:
            return False
        sign[rng.choice(wrong)] *= -1.0
    else:
        return False
    drawn = np.array([abs(m["arcs"][i][0]) for m, i in adj])
    w = 1e3  # the sum is a constraint; the drawn turns only a preference
    M = np.vstack([w * sign[None, :], np.eye(len(adj))])
    b = np.concatenate([[w * need], drawn])
    mag = lsq_linear(M, b, bounds=(lo, hi)).x
    if abs(float(sign @ mag) - need) > 1e-6:
        return False
    for (m, i), sg, mg in zip(adj, sign, mag):
        _, r, gap = m["arcs"][i]
        m["arcs"][i] = (float(sg * mg), r, gap)
    return True


def _arc(p: np.ndarray, h: float, turn: float, r: float) -> tuple[list[np.ndarray], np.ndarray, float]:
    """Points of an arc from ``p`` at heading ``h``; its end point and heading."""
    n = max(2, int(math.ceil(r * abs(turn) / _STEP_M)))
    sign = 1.0 if turn > 0 else -1.0
    centre = p + r * sign * np.array([-math.sin(h), math.cos(h)])
    phi = h + turn * np.arange(n + 1) / n
    pts = centre + r * sign * np.stack([np.sin(phi), -np.cos(phi)], 1)
    return list(pts[:-1]), pts[-1], h + turn


def _pieces(turn: float, r: float, transition_m: float) -> list[tuple[float, float]]:
    """An arc of ``turn`` rad and radius ``r`` with entry and exit transitions of ``transition_m``
    (curvature linear in arc length, 0 to 1 / r), as pieces (turn, radius) of constant curvature.
    The transitions turn r^-1 transition_m / 2 each; they are shortened to leave the circular part
    a tenth of the turn at least. The pieces turn ``turn`` in all."""
    e = min(transition_m, 0.9 * abs(turn) * r)  # both transitions together turn e / r
    if e <= 0.0:
        return [(turn, r)]
    sign = 1.0 if turn > 0 else -1.0
    n = _TRANSITION_PIECES
    ramp = [(i + 0.5) / n for i in range(n)]  # the pieces' curvature as a fraction of 1 / r
    entry = [(sign * f * e / (n * r), r / f) for f in ramp]
    middle = (turn - sign * e / r, r)
    return entry + [middle] + entry[::-1]


def _trace(motifs: list[dict], straights: np.ndarray) -> tuple[np.ndarray, list[float]]:
    """The lap's points: motif i, then straight i; returns the points and where the straights start."""
    p, h = np.zeros(2), 0.0
    pts: list[np.ndarray] = []
    starts = []
    for m, L in zip(motifs, straights):
        for (turn, r, gap), e in zip(m["arcs"], m["transitions_m"]):
            for piece_turn, piece_r in _pieces(turn, r, e):
                seg, p, h = _arc(p, h, piece_turn, piece_r)
                pts += seg
            if gap > 0:
                u = np.array([math.cos(h), math.sin(h)])
                n = max(1, int(math.ceil(gap / _STEP_M)))
                pts += list(p + u * (gap * np.arange(n) / n)[:, None])
                p = p + u * gap
        u = np.array([math.cos(h), math.sin(h)])
        n = max(1, int(math.ceil(L / _STEP_M)))
        starts.append(len(pts))
        pts += list(p + u * (L * np.arange(n) / n)[:, None])
        p = p + u * L
    return np.array(pts), starts, p


def _straights_that_close(motifs: list[dict], target: np.ndarray,
                          bounds: tuple[float, float] = STRAIGHT_RANGE_M) -> np.ndarray | None:
    """Straight lengths (bounded, near ``target``) after which the lap ends where it began."""
    from scipy.optimize import lsq_linear

    zero = np.zeros(len(motifs))
    _, _, c = _trace(motifs, zero)  # the arcs' own displacement
    heads, h = [], 0.0
    for m in motifs:
        h += sum(t for t, _, _ in m["arcs"])
        heads.append(h)
    A = np.stack([np.cos(heads), np.sin(heads)])  # [2, n]: end point per metre of each straight
    W = 1e4  # closure is the constraint, the target lengths only a preference
    M = np.vstack([W * A, np.eye(len(motifs))])
    b = np.concatenate([-W * c, target])
    L = lsq_linear(M, b, bounds=bounds).x
    if np.linalg.norm(A @ L + c) > CLOSURE_TOL_M:
        return None
    return L


def generate_f1_track(seed: int, *, ds_m: float = 1.0, width_m: float = 12.0,
                      max_attempts: int = MAX_ATTEMPTS, version: int = 1) -> Track:
    """A closed circuit of F1 corner sequences (module doc), identical for identical arguments;
    ``version`` 1 (``procedural_f1_<seed>``), 2 (``procedural_f1v2_<seed>``: the spread of corner
    severity of real circuits) or 3 (``procedural_f1v3_<seed>``: that, and their density of corners)."""
    if version not in VERSIONS:
        raise TrackError(f"procedural_f1 track: unknown version {version!r}; versions: "
                         f"{', '.join(map(str, VERSIONS))}")
    spec = VERSIONS[version]
    name = f"procedural_f1_{seed}" if version == 1 else f"procedural_f1v{version}_{seed}"
    rng = np.random.default_rng(np.random.PCG64(int(seed)))
    for attempt in range(max_attempts):
        direction = 1 if rng.random() < 0.5 else -1
        motifs = _draw_motifs(rng, direction, spec)
        target = rng.uniform(*spec["straight_target_m"], len(motifs))
        target[int(rng.integers(len(motifs)))] = rng.uniform(600.0, 900.0)  # a start / finish straight
        if not _close_heading(motifs, direction, rng, spec["motifs"]):
            continue
        L = _straights_that_close(motifs, target, spec["straight_m"])
        if L is None:
            continue
        path, starts, _ = _trace(motifs, L)
        j = int(np.argmax(L))
        mid = starts[j] + int(L[j] / _STEP_M) // 2  # start in the middle of the longest straight
        path = np.vstack([path[mid:], path[:mid]])
        length = float(np.linalg.norm(np.diff(np.vstack([path, path[:1]]), axis=0), axis=1).sum())
        if not (LENGTH_RANGE_M[0] <= length <= LENGTH_RANGE_M[1]):
            continue
        try:  # a lap that crosses itself has no consistent heading: the smoothing refuses it
            track = smooth_closed_polyline(
                path, name=name, source="procedural_f1", ds_m=ds_m, default_width_m=width_m,
                sigma_m=SMOOTH_SIGMA_M,
                meta={"seed": int(seed), "version": int(version), "attempt": attempt, "clockwise": direction < 0,
                      "motifs": [{"kind": m["kind"],
                                  "arcs": [{"turn_rad": t, "radius_m": r, "link_m": g, "transition_m": e}
                                           for (t, r, g), e in zip(m["arcs"], m["transitions_m"])]}
                                 for m in motifs],
                      "straight_lengths_m": L.tolist()})
        except (TrackError, ValueError):
            continue
        if drivable(track, min_radius_m=spec["min_radius_m"]):
            return track
    raise TrackError(f"{name}: no valid circuit for seed {seed} in {max_attempts} attempts")
