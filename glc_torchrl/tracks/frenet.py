"""Batched Frenet projection of points onto a `Track`'s closed centre line.

`project(track, xy, s_guess)` returns (s, d, ref_heading):
- s in [0, length): arc length of the foot point (exact projection onto the chord segment
  between samples, not just the nearest vertex; chord vs arc differs by ds^2 kappa / 8, 1.2 cm at
  ds = 1 m on a 10 m radius),
- d: signed distance, positive to the left of the driving direction,
- ref_heading: `track.sample(s)["heading_rad"]` (the lap's unwrapped heading).

With `s_guess` only a window of +- `window_m` around the guess is searched (wrapping at the lap
end), so a point between two nearby parts of the circuit (hairpin legs, a back straight passing
close to the start) stays on the part it is following. The local search is coarse-to-fine:
every `stride`-th vertex of the window (about 5 m apart), then the vertices within stride / 2 + 1
of the nearest coarse one, then an exact projection onto the two segments at the nearest vertex
(fixed work per point, no Python loop over the batch). Without `s_guess` the coarse vertex is
searched over the whole lap in chunks (bounded memory), then refined the same way.
Run it with torch.set_num_threads(1) on small CPUs: at B = 4096 intra-op threading costs more
than it saves.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .track import Track

__all__ = ["project", "project_near", "wrap_angle"]

_COARSE_SPACING_M = 5.0
_GLOBAL_CHUNK_ELEMS = 1 << 22  # points x vertices per chunk of the global search


def wrap_angle(a: Tensor) -> Tensor:
    """Wrap angles (rad) to (-pi, pi]."""
    a = torch.as_tensor(a)
    w = torch.remainder(a + math.pi, 2 * math.pi) - math.pi  # [-pi, pi)
    return torch.where(w <= -math.pi, w + 2 * math.pi, w)


def _padded(track: Track, pad: int) -> dict[str, Tensor]:
    """Vertex tables indexed by unwrapped vertex number g in [-pad, N + pad] (stored at g + pad).

    Padding replaces a modulo per candidate (slow on int64) by one offset; the heading table adds
    the lap turn per lap so that interpolation across the lap end stays continuous.
    """
    cache = track.__dict__.setdefault("_frenet_cache", {})
    key = (pad, track.xy_m.dtype, track.xy_m.device)
    if key not in cache:
        n = track.num_points
        g = torch.arange(-pad, n + pad + 1, device=track.xy_m.device)
        i = torch.remainder(g, n)
        laps = torch.div(g - i, n, rounding_mode="floor").to(track.xy_m.dtype)
        cache[key] = {
            "x": track.xy_m[i, 0].contiguous(),
            "y": track.xy_m[i, 1].contiguous(),
            "h": (track.heading_rad[i] + laps * track.heading_turn_rad).contiguous(),
            "pad": pad,
        }
    return cache[key]


def _refine(track: Track, tab: dict[str, Tensor], px: Tensor, py: Tensor, j: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Exact projection onto the two segments at vertex j (unwrapped index) -> s, d, heading."""
    k = j + tab["pad"]
    xs, ys, hs = tab["x"], tab["y"], tab["h"]
    km, kp = k - 1, k + 1
    x0, y0, x1, y1, x2, y2 = (torch.take(t, i) for t, i in ((xs, km), (ys, km), (xs, k), (ys, k), (xs, kp), (ys, kp)))

    def on_segment(ax, ay, bx, by):
        ex, ey = bx - ax, by - ay
        qx, qy = px - ax, py - ay
        t = ((qx * ex + qy * ey) / (ex * ex + ey * ey).clamp_min(1e-18)).clamp(0.0, 1.0)
        rx, ry = qx - t * ex, qy - t * ey
        return t, rx * rx + ry * ry, ex * qy - ey * qx  # cross > 0: left of the segment

    t_a, d2_a, c_a = on_segment(x0, y0, x1, y1)  # segment j-1 -> j
    t_b, d2_b, c_b = on_segment(x1, y1, x2, y2)  # segment j -> j+1
    use_b = d2_b <= d2_a
    t = torch.where(use_b, t_b, t_a)
    start = torch.where(use_b, j, j - 1)
    d = torch.copysign(torch.where(use_b, d2_b, d2_a).sqrt(), torch.where(use_b, c_b, c_a))
    h_mid = torch.take(hs, k)
    h_start = torch.where(use_b, h_mid, torch.take(hs, km))
    h_end = torch.where(use_b, torch.take(hs, kp), h_mid)
    heading = h_start + t * (h_end - h_start)
    # heading table is unwrapped across laps: bring it back to the lap of s in [0, length)
    laps = torch.div(start, track.num_points, rounding_mode="floor")
    heading = heading - laps.to(heading.dtype) * track.heading_turn_rad
    s = torch.remainder((start.to(px.dtype) + t) * track.ds_m, track.length_m)
    s = torch.where(s >= track.length_m, torch.zeros_like(s), s)
    return s, d, heading


def _nearest(tab: dict[str, Tensor], px: Tensor, py: Tensor, cand: Tensor) -> Tensor:
    """Candidate vertex (unwrapped index, [M, K] -> [M]) nearest to each point."""
    k = cand + tab["pad"]
    dx = torch.take(tab["x"], k) - px[:, None]  # take: faster than advanced indexing on CPU
    dy = torch.take(tab["y"], k) - py[:, None]
    best = (dx * dx + dy * dy).argmin(-1, keepdim=True)
    return cand.gather(-1, best).squeeze(-1)


def project(
    track: Track,
    xy: Tensor,
    s_guess: Tensor | None = None,
    window_m: float = 50.0,
) -> tuple[Tensor, Tensor, Tensor]:
    """Project points xy [..., 2] onto the centre line; returns s, d, ref_heading, each [...]."""
    xy = torch.as_tensor(xy, dtype=track.xy_m.dtype, device=track.xy_m.device)
    if xy.shape[-1] != 2:
        raise ValueError(f"xy must have a trailing dimension of 2, got shape {tuple(xy.shape)}")
    batch_shape = xy.shape[:-1]
    p = xy.reshape(-1, 2)
    px, py = p[:, 0].contiguous(), p[:, 1].contiguous()
    n = track.num_points
    dev = p.device
    stride = max(1, int(round(_COARSE_SPACING_M / track.ds_m)))
    # the nearest coarse vertex is within about stride / 2 of the nearest vertex
    fine_offs = torch.arange(-(stride // 2 + 1), stride // 2 + 2, device=dev)

    if s_guess is not None:
        s_guess = torch.as_tensor(s_guess, dtype=p.dtype, device=dev).expand(batch_shape).reshape(-1)
        half = min(max(stride, int(math.ceil(window_m / track.ds_m))), n // 2)
        tab = _padded(track, half + stride + 2)
        base = torch.floor(torch.remainder(s_guess, track.length_m) / track.ds_m).long().clamp_(0, n - 1)
        coarse = _nearest(tab, px, py, base[:, None] + torch.arange(-half, half + 1, stride, device=dev))
        j = _nearest(tab, px, py, coarse[:, None] + fine_offs)
        s, d, h = _refine(track, tab, px, py, j)
    else:
        tab = _padded(track, stride + 2)
        grid = torch.arange(0, n, stride, device=dev)
        coarse_xy = track.xy_m[grid]
        chunk = max(1, _GLOBAL_CHUNK_ELEMS // grid.shape[0])
        parts = []
        for start in range(0, p.shape[0], chunk):  # chunks bound memory at chunk x N/stride
            q = p[start : start + chunk]
            parts.append(grid[torch.cdist(q, coarse_xy).argmin(-1)])
        coarse = torch.cat(parts) if parts else grid.new_zeros(0)
        j = _nearest(tab, px, py, coarse[:, None] + fine_offs)
        s, d, h = _refine(track, tab, px, py, j)
    return s.reshape(batch_shape), d.reshape(batch_shape), h.reshape(batch_shape)


def project_near(track: Track, xy: Tensor, s_guess: Tensor, reach_samples: int = 2) -> tuple[Tensor, Tensor, Tensor]:
    """Exact projection of points whose foot point is within ``reach_samples`` samples of s_guess.

    For points rigidly attached to one already projected (the wheels and the front axle of a car
    whose centre was just projected): no window search, only the vertices next to the guess and
    the exact segment projection. Same outputs as :func:`project`.
    """
    xy = torch.as_tensor(xy, dtype=track.xy_m.dtype, device=track.xy_m.device)
    batch_shape = xy.shape[:-1]
    p = xy.reshape(-1, 2)
    px, py = p[:, 0].contiguous(), p[:, 1].contiguous()
    n = track.num_points
    s_guess = torch.as_tensor(s_guess, dtype=p.dtype, device=p.device).expand(batch_shape).reshape(-1)
    tab = _padded(track, reach_samples + 2)
    base = torch.floor(torch.remainder(s_guess, track.length_m) / track.ds_m + 0.5).long().clamp_(0, n)
    j = _nearest(tab, px, py, base[:, None] + torch.arange(-reach_samples, reach_samples + 1, device=p.device))
    s, d, h = _refine(track, tab, px, py, j)
    return s.reshape(batch_shape), d.reshape(batch_shape), h.reshape(batch_shape)
