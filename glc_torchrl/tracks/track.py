"""The `Track` centre-line container and the package's error type.

A `Track` is a closed centre line sampled at uniform arc length: sample `i` sits at
`s_m[i] = i * ds_m`, and sample `N` would coincide with sample 0 (it is not stored). All
arrays are float64 torch tensors (ARCHITECTURE.md: simulation dtype).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

__all__ = ["Track", "TrackError"]


class TrackError(ValueError):
    """Any bad track input: unknown name, missing/malformed/open file, failed download or hash."""


@dataclass(eq=False)  # tensors: no field-wise ==
class Track:
    name: str
    s_m: Tensor  # [N] arc length of each sample, s_m[0] = 0, uniform spacing ds_m
    xy_m: Tensor  # [N, 2] centre line position
    heading_rad: Tensor  # [N] tangent direction, unwrapped (continuous over the lap)
    curvature_1_m: Tensor  # [N] signed curvature, left turns positive
    width_left_m: Tensor  # [N] distance from the centre line to the left edge
    width_right_m: Tensor  # [N] distance from the centre line to the right edge
    length_m: float  # lap length; sample N would be at s = length_m, equal to sample 0
    ds_m: float
    source: str  # file path, or "procedural"
    meta: dict = field(default_factory=dict)  # how it was built (smoothing sigma, ...)

    def __post_init__(self) -> None:
        n = self.s_m.shape[0]
        if n < 4:
            raise TrackError(f"track {self.name!r}: needs at least 4 samples, got {n}")
        for key in ("heading_rad", "curvature_1_m", "width_left_m", "width_right_m"):
            if getattr(self, key).shape != (n,):
                raise TrackError(f"track {self.name!r}: {key} has shape {tuple(getattr(self, key).shape)}, expected ({n},)")
        if self.xy_m.shape != (n, 2):
            raise TrackError(f"track {self.name!r}: xy_m has shape {tuple(self.xy_m.shape)}, expected ({n}, 2)")
        self.length_m = float(self.length_m)
        self.ds_m = float(self.ds_m)

    @property
    def num_points(self) -> int:
        return int(self.s_m.shape[0])

    @property
    def heading_turn_rad(self) -> float:
        """Total heading change over one lap (about +2 pi counter-clockwise, -2 pi clockwise)."""
        cached = self.__dict__.get("_turn_cache")
        if cached is not None and cached[0] is self.heading_rad:
            return cached[1]  # read on every projection: avoid a tensor -> float sync each time
        h = self.heading_rad
        last_to_first = math.remainder(float(h[0] - h[-1]), 2 * math.pi)
        turn = float(h[-1] - h[0]) + last_to_first
        self.__dict__["_turn_cache"] = (self.heading_rad, turn)
        return turn

    def _extended(self) -> dict[str, Tensor]:
        """Per-sample tables with sample N (= sample 0, heading + lap turn) appended."""
        cache = self.__dict__.get("_ext_cache")
        if cache is not None and cache["xy"].dtype == self.xy_m.dtype and cache["xy"].device == self.xy_m.device:
            return cache
        h_end = self.heading_rad[:1] + self.heading_turn_rad
        cache = {
            "xy": torch.cat([self.xy_m, self.xy_m[:1]], 0),
            "heading": torch.cat([self.heading_rad, h_end], 0),
            "curvature": torch.cat([self.curvature_1_m, self.curvature_1_m[:1]], 0),
            "wl": torch.cat([self.width_left_m, self.width_left_m[:1]], 0),
            "wr": torch.cat([self.width_right_m, self.width_right_m[:1]], 0),
        }
        self.__dict__["_ext_cache"] = cache
        return cache

    def index_frac(self, s: Tensor) -> tuple[Tensor, Tensor]:
        """Segment index i in [0, N) and fraction in [0, 1) of (periodic) arc length s."""
        s = torch.as_tensor(s, dtype=self.s_m.dtype, device=self.s_m.device)
        u = torch.remainder(s, self.length_m) / self.ds_m
        i = torch.floor(u).clamp(0, self.num_points - 1)
        frac = (u - i).clamp(0.0, 1.0)
        return i.long(), frac

    def sample(self, s: Tensor) -> dict[str, Tensor]:
        """Linear interpolation of the centre line at arc length `s` (any shape), periodic in the lap.

        Heading is interpolated continuously (no wrap jump inside a lap); it is the lap's unwrapped
        heading, so it lies within [heading_rad[0], heading_rad[0] + lap turn].
        """
        ext = self._extended()
        table = ext.get("table")
        if table is None:  # one [N + 1, 6] table: two row gathers instead of twelve
            table = torch.stack([ext["xy"][:, 0], ext["xy"][:, 1], ext["heading"], ext["curvature"],
                                 ext["wl"], ext["wr"]], dim=-1).contiguous()
            ext["table"] = table
        i, f = self.index_frac(s)
        a, b = table[i], table[i + 1]
        v = a + f.unsqueeze(-1) * (b - a)
        return {
            "x_m": v[..., 0],
            "y_m": v[..., 1],
            "heading_rad": v[..., 2],
            "curvature_1_m": v[..., 3],
            "width_left_m": v[..., 4],
            "width_right_m": v[..., 5],
        }

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> "Track":
        """A copy with every tensor cast (float32 for learned models; simulation stays float64)."""

        def cast(t: Tensor) -> Tensor:
            return t.to(dtype=dtype if dtype is not None else t.dtype, device=device if device is not None else t.device)

        return replace(
            self,
            s_m=cast(self.s_m),
            xy_m=cast(self.xy_m),
            heading_rad=cast(self.heading_rad),
            curvature_1_m=cast(self.curvature_1_m),
            width_left_m=cast(self.width_left_m),
            width_right_m=cast(self.width_right_m),
            meta=dict(self.meta),
        )

    def __repr__(self) -> str:  # tensors are long; keep the repr short
        return (
            f"Track(name={self.name!r}, length_m={self.length_m:.1f}, ds_m={self.ds_m:.4f}, "
            f"N={self.num_points}, source={self.source!r})"
        )

    @classmethod
    def from_arrays(
        cls,
        name: str,
        xy_m,
        heading_rad,
        curvature_1_m,
        width_left_m,
        width_right_m,
        *,
        length_m: float,
        source: str,
        meta: dict | None = None,
    ) -> "Track":
        """Build from numpy/torch arrays already sampled at uniform spacing length_m / N."""

        def t(a) -> Tensor:
            return torch.as_tensor(a, dtype=torch.float64).clone()

        xy = t(xy_m)
        n = xy.shape[0]
        ds = float(length_m) / n
        return cls(
            name=name,
            s_m=torch.arange(n, dtype=torch.float64) * ds,
            xy_m=xy,
            heading_rad=t(heading_rad),
            curvature_1_m=t(curvature_1_m),
            width_left_m=t(width_left_m),
            width_right_m=t(width_right_m),
            length_m=float(length_m),
            ds_m=ds,
            source=source,
            meta=dict(meta or {}),
        )
