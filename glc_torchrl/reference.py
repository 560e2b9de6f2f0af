"""Reference trajectory: speed profile, time parameterisation and the paper's Algorithm 1.

The paper's reference is CARLA's autopilot driving the lane centre at up to 10 m/s, sampled every
t_s = 0.1 s (position, heading, speed). Ours is built from the smoothed centre line:

    v(s) = min(v_max, sqrt(a_lat_max / |kappa(s)|)),

then limited by a forward pass (acceleration a_long_max) and a backward pass (deceleration
a_brake_max), each reduced by the lateral acceleration in use (a friction ellipse), both run twice
around the closed loop so the profile is periodic, and finally
time-parameterised at t_s into waypoints ``(x, y, heading, v, kappa, s)``. The waypoint list covers
one lap plus enough extra laps for any look-ahead window; ``s`` keeps increasing past the lap
length (it is the unwrapped arc length), so a car that is near the finish line still sees the
waypoints that lie after it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from glc_torchrl.tracks import Track
from glc_torchrl.validation import in_range

#: Columns of a waypoint row (``ReferenceTrajectory.waypoints[..., i]``).
REF_COLUMNS = ("x_m", "y_m", "heading_rad", "speed_m_s", "curvature_1_m", "s_m")
REF_X, REF_Y, REF_HEADING, REF_SPEED, REF_CURVATURE, REF_S = range(6)

#: Most waypoints one reference lap may have (about 28 h of driving at t_s = 0.1 s).
MAX_LAP_WAYPOINTS = 1_000_000

#: The paper's straight / turn boundary (|kappa| below it is straight), 1/m.
STRAIGHT_CURVATURE_1_M = 0.03


@dataclass
class SpeedProfileConfig:
    """The reference speed profile (also the `reference` section of the run config)."""

    # Lower bounds keep a lap finite: at 0.001 m/s a 5 km lap is 50 million waypoints.
    v_max_m_s: float = in_range(10.0, "[0.5, 150]", "m/s")  # the paper's autopilot limit
    a_lat_max_m_s2: float = in_range(4.0, "[0.05, 50]", "m/s^2")
    a_long_max_m_s2: float = in_range(2.0, "[0.05, 50]", "m/s^2")
    a_brake_max_m_s2: float = in_range(3.0, "[0.05, 50]", "m/s^2")


def speed_profile(track: Track, cfg: SpeedProfileConfig) -> torch.Tensor:
    """Periodic speed profile v(s) [N] (m/s) on the track's samples.

    The longitudinal limits shrink with the lateral acceleration already used (a friction
    ellipse, a_long <= a_max * sqrt(1 - (v^2 |kappa| / a_lat_max)^2)), so the profile brakes before a
    corner instead of in it: braking and cornering at once is what slides a car off on low friction.
    """
    kappa_t = track.curvature_1_m.abs().to(torch.float64)
    v = torch.clamp(torch.sqrt(cfg.a_lat_max_m_s2 / kappa_t.clamp_min(1e-9)), max=cfg.v_max_m_s)
    n = v.shape[0]
    ds = float(track.ds_m)
    # Forward/backward passes are sequential recurrences over ~5000 samples, done once per run.
    # Two sweeps around the loop make the result periodic.
    vals, kappa = v.tolist(), kappa_t.tolist()

    def reach(v_from: float, k_from: float, a_max: float) -> float:
        used = min(1.0, v_from * v_from * k_from / cfg.a_lat_max_m_s2)
        a = a_max * math.sqrt(max(0.0, 1.0 - used * used))
        return math.sqrt(v_from * v_from + 2.0 * a * ds)

    for _ in range(2):
        for i in range(1, 2 * n + 1):
            a, b = (i - 1) % n, i % n
            vals[b] = min(vals[b], reach(vals[a], kappa[a], cfg.a_long_max_m_s2))
        for i in range(2 * n, 0, -1):
            a, b = i % n, (i - 1) % n
            vals[b] = min(vals[b], reach(vals[a], kappa[a], cfg.a_brake_max_m_s2))
    return torch.tensor(vals, dtype=torch.float64)


@dataclass
class ReferenceTrajectory:
    """Time-parameterised reference: ``waypoints`` [M, 6] with columns ``REF_COLUMNS``.

    ``waypoints[:, REF_S]`` is strictly increasing and unwrapped (it goes past ``lap_length_m``).
    ``lap_waypoints`` counts the waypoints of the first lap, so the reference lap time is
    ``lap_waypoints * dt_s``.
    """

    waypoints: torch.Tensor
    dt_s: float
    lap_length_m: float
    lap_waypoints: int
    speed_at_s: torch.Tensor  # [N] speed profile on the track samples (m/s)
    track_ds_m: float

    @property
    def reference_lap_time_s(self) -> float:
        return self.lap_waypoints * self.dt_s

    def speed(self, s_m: torch.Tensor) -> torch.Tensor:
        """Reference speed at arc length s (periodic), linear interpolation (m/s)."""
        n = self.speed_at_s.shape[0]
        u = torch.remainder(s_m, self.lap_length_m) / self.track_ds_m
        i0 = torch.floor(u).long().clamp(0, n - 1)
        w = (u - i0.to(u.dtype)).clamp(0.0, 1.0)
        v = self.speed_at_s.to(s_m.dtype)
        return v[i0] * (1 - w) + v[(i0 + 1) % n] * w

    def first_index_ahead(self, progress_s_m: torch.Tensor) -> torch.Tensor:
        """Algorithm 1: index of the first waypoint whose arc length exceeds ``progress_s_m``.

        ``progress_s_m`` is the unwrapped arc length travelled (it may exceed the lap length).
        """
        s_wp = self.__dict__.get("_s_col")
        if s_wp is None or s_wp.dtype != progress_s_m.dtype:
            s_wp = self.waypoints[:, REF_S].to(progress_s_m.dtype).contiguous()
            self.__dict__["_s_col"] = s_wp
        idx = torch.searchsorted(s_wp, progress_s_m.contiguous(), right=True)
        return idx.clamp(max=s_wp.shape[0] - 1)

    def desired_point(self, progress_s_m: torch.Tensor) -> torch.Tensor:
        """Y_d of the paper's Algorithm 1: the first waypoint ahead, [..., 6]."""
        return self.waypoints[self.first_index_ahead(progress_s_m)]

    def window(self, progress_s_m: torch.Tensor, horizon: int) -> torch.Tensor:
        """The next ``horizon`` waypoints from the first one ahead, [..., horizon, 6]."""
        return self._window_from(self.first_index_ahead(progress_s_m), horizon)

    def ahead(self, progress_s_m: torch.Tensor, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``window`` and ``desired_point`` from one search of the first waypoint ahead."""
        start = self.first_index_ahead(progress_s_m)
        return self._window_from(start, horizon), self.waypoints[start]

    def _window_from(self, start: torch.Tensor, horizon: int) -> torch.Tensor:
        offsets = torch.arange(horizon, device=start.device)
        idx = (start.unsqueeze(-1) + offsets).clamp(max=self.waypoints.shape[0] - 1)
        if idx.numel() > 4096:  # the same rows; index_select is ~4x faster than indexing for many
            return self.waypoints.index_select(0, idx.reshape(-1)).reshape(*idx.shape, self.waypoints.shape[-1])
        return self.waypoints[idx]


def build_reference(track: Track, cfg: SpeedProfileConfig | None = None, *, dt_s: float = 0.1,
                    extra_laps: float = 1.0) -> ReferenceTrajectory:
    """Speed profile + time parameterisation every ``dt_s`` over one lap plus ``extra_laps``."""
    cfg = cfg or SpeedProfileConfig()
    if not (dt_s > 0 and math.isfinite(dt_s)):
        raise ValueError(f"reference: dt_s = {dt_s} must be a positive number of seconds")
    for name in ("v_max_m_s", "a_lat_max_m_s2", "a_long_max_m_s2", "a_brake_max_m_s2"):
        value = getattr(cfg, name)
        if not (value > 0 and math.isfinite(value)):
            raise ValueError(f"reference.{name} = {value} must be a positive number")
    v = speed_profile(track, cfg)
    n = v.shape[0]
    length = float(track.length_m)
    ds = float(track.ds_m)
    # Time at each sample by trapezoidal integration of ds / v.
    v_next = torch.roll(v, -1)
    dt_seg = 2.0 * ds / (v + v_next).clamp_min(1e-3)
    laps = 1 + int(math.ceil(extra_laps))
    dt_all = dt_seg.repeat(laps)
    t_nodes = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(dt_all, 0)])
    s_nodes = torch.arange(laps * n + 1, dtype=torch.float64) * ds
    lap_time = float(t_nodes[n])
    if lap_time / dt_s > MAX_LAP_WAYPOINTS:  # refuse before allocating them
        raise ValueError(f"reference: one lap of {track.name!r} takes {lap_time:.4g} s at this speed profile, "
                         f"{lap_time / dt_s:.3g} waypoints of dt_s = {dt_s} s (at most {MAX_LAP_WAYPOINTS:.0e}); "
                         "raise reference.v_max_m_s / a_lat_max_m_s2 or env.dt_s")
    t_wp = torch.arange(0.0, float(t_nodes[-1]), dt_s, dtype=torch.float64)
    s_wp = _interp(t_wp, t_nodes, s_nodes)
    # Keep one lap plus extra_laps of waypoints.
    s_wp = s_wp[s_wp <= length * (1.0 + extra_laps)]
    pts = track.sample(s_wp)
    heading = pts["heading_rad"]
    wp = torch.stack(
        [pts["x_m"], pts["y_m"], heading, _interp_periodic(s_wp, v, ds, length), pts["curvature_1_m"], s_wp],
        dim=-1,
    )
    lap_waypoints = int(math.ceil(lap_time / dt_s))
    return ReferenceTrajectory(
        waypoints=wp.to(torch.float64),
        dt_s=dt_s,
        lap_length_m=length,
        lap_waypoints=lap_waypoints,
        speed_at_s=v,
        track_ds_m=ds,
    )


def steer_rate_demand(track: Track, reference: ReferenceTrajectory, wheelbase_m: float) -> torch.Tensor:
    """The steering rate (rad/s) a car that follows the centre line exactly at the reference speed
    needs at each sample, kinematically: delta = atan(l kappa), so
    d delta / dt = l v |d kappa / ds| / (1 + (l kappa)^2), with d kappa / ds by central differences
    over the lap. [N]. Its maximum measures how sharply a circuit's corners begin and end at speed:
    the paper's MPC peaks close to it (docs/design_record.md)."""
    k = track.curvature_1_m
    dk_ds = (torch.roll(k, -1) - torch.roll(k, 1)) / (2.0 * track.ds_m)
    lk = wheelbase_m * k
    return wheelbase_m * reference.speed_at_s.to(k.dtype) * dk_ds.abs() / (1.0 + lk * lk)


def segment_is_turn(curvature_1_m: torch.Tensor, threshold_1_m: float = STRAIGHT_CURVATURE_1_M) -> torch.Tensor:
    """The paper's segment label: True where |kappa| >= 0.03 1/m (turn), False on straights."""
    return curvature_1_m.abs() >= threshold_1_m


def _interp(x: torch.Tensor, xp: torch.Tensor, fp: torch.Tensor) -> torch.Tensor:
    idx = torch.searchsorted(xp, x, right=True).clamp(1, xp.shape[0] - 1)
    x0, x1 = xp[idx - 1], xp[idx]
    w = ((x - x0) / (x1 - x0).clamp_min(1e-12)).clamp(0.0, 1.0)
    return fp[idx - 1] * (1 - w) + fp[idx] * w


def _interp_periodic(s: torch.Tensor, values: torch.Tensor, ds: float, length: float) -> torch.Tensor:
    n = values.shape[0]
    u = torch.remainder(s, length) / ds
    i0 = torch.floor(u).long().clamp(0, n - 1)
    w = u - i0.to(u.dtype)
    return values[i0] * (1 - w) + values[(i0 + 1) % n] * w


def interpolate_window(window: torch.Tensor, s_query_m: torch.Tensor) -> torch.Tensor:
    """The reference point at arc length ``s_query_m`` [B], interpolated linearly in s along a
    waypoint window [B, H, 6] (the env's ``ref_window``; s column unwrapped and increasing).

    Queries before the window's first waypoint or past its last are clamped to those points. The
    heading column is interpolated on its unwrapped difference, so a +-pi seam does not average to 0.
    Returns [B, 6] with the window's columns.
    """
    s_wp = window[..., REF_S]  # [B, H]
    H = s_wp.shape[-1]
    # searchsorted(right=True) of a short sorted row, as a count: fused into a compiled graph's loops
    # (searchsorted is an extern call there) and no copy under vmap
    idx = (s_wp <= s_query_m.unsqueeze(-1)).sum(-1, keepdim=True)
    i1 = idx.clamp(1, H - 1)  # [B, 1]
    i0 = i1 - 1
    p0 = torch.take_along_dim(window, i0.unsqueeze(-1), dim=-2).squeeze(-2)  # [B, 6]
    p1 = torch.take_along_dim(window, i1.unsqueeze(-1), dim=-2).squeeze(-2)
    s0, s1 = p0[..., REF_S], p1[..., REF_S]
    w = ((s_query_m - s0) / (s1 - s0).clamp_min(1e-9)).clamp(0.0, 1.0).unsqueeze(-1)
    d = p1 - p0
    dh = torch.atan2(torch.sin(d[..., REF_HEADING]), torch.cos(d[..., REF_HEADING]))
    d = torch.cat([d[..., :REF_HEADING], dh.unsqueeze(-1), d[..., REF_HEADING + 1:]], dim=-1)
    out = p0 + w * d
    h = out[..., REF_HEADING]
    return torch.cat([out[..., :REF_HEADING], torch.atan2(torch.sin(h), torch.cos(h)).unsqueeze(-1),
                      out[..., REF_HEADING + 1:]], dim=-1)


def project_on_window(window: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Frenet coordinates of points ``[B, P, 2]`` (m) on a waypoint window ``[B, H, 6]`` (the env's
    ``ref_window``): ``(s [B, P], d [B, P], reference heading at s [B, P])``, d positive left.

    About each point's nearest waypoint i, with the point at ``a`` along the waypoint's tangent and
    ``l`` along its left normal, the path taken as the arc of the waypoint's curvature kappa_i, to
    second order: ``s = s_i + a (1 + kappa_i l)``, ``d = l - kappa_i a^2 / 2``, heading
    ``h_i + kappa_i (s - s_i)``. The error is O(kappa^2 a^3): below 1e-3 m within 1.5 m of a waypoint
    on a 40 m radius. Differentiable in ``points`` (the nearest waypoint is chosen without a
    gradient). For predicted states near the window (a rollout's), not a search of the whole track
    (``tracks.frenet``)."""
    diff = points.unsqueeze(-2) - window[..., :2].unsqueeze(-3)  # [B, P, H, 2]
    i = (diff * diff).sum(-1).argmin(-1)  # [B, P]
    near = torch.gather(window, -2, i.unsqueeze(-1).expand(*i.shape, window.shape[-1]))  # [B, P, 6]
    dp = points - near[..., :2]
    c, s = torch.cos(near[..., REF_HEADING]), torch.sin(near[..., REF_HEADING])
    along = dp[..., 0] * c + dp[..., 1] * s
    left = -dp[..., 0] * s + dp[..., 1] * c
    kappa = near[..., REF_CURVATURE]
    ds = along * (1.0 + kappa * left)
    return near[..., REF_S] + ds, left - 0.5 * kappa * along * along, near[..., REF_HEADING] + kappa * ds
