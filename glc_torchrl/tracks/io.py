"""Track file readers (GeoJSON, TUMFTM CSV, OpenDRIVE) and `load_track`.

GeoJSON projection: [lon, lat] (WGS84) go to a local east-north tangent plane about the centroid
of the points (geodetic -> ECEF -> ENU, height 0). This is an orthographic projection onto the
tangent plane; within 3 km of the centroid its distance error is below (r / R_earth)^2 / 2 ~ 1e-7
relative (sub-millimetre on a lap), far below the files' digitisation error (metres). x is east,
y is north, so counter-clockwise in the plane is counter-clockwise on the map.

Closure: a polyline whose last point repeats the first (GeoJSON) drops the duplicate; otherwise
the closing segment is implied (TUMFTM) if the gap is at most `closure_tol_m` =
max(20 m, 3 x the median segment length); a larger gap is an open polyline -> TrackError.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np

from . import download
from .download import OFFICIAL_LENGTH_M, TRACK_NAMES
from .smoothing import smooth_closed_polyline
from .track import Track, TrackError

#: ``procedural_<seed>``: the seeded procedural circuit of that seed (``generate_procedural_track``);
#: ``procedural_f1_<seed>``: one of F1 corner sequences (``generate_f1_track``); ``procedural_f1v<version>_<seed>``:
#: a later version of that generator (2: the corner severity of real circuits, 3: and their density)
PROCEDURAL_NAME = re.compile(r"procedural_(f1(?:v(\d+))?_)?(\d+)")

__all__ = ["load_track", "read_geojson", "read_tumftm_csv", "lonlat_to_local_xy", "closure_tol_m"]

MIN_POINTS = 4
CLOSURE_MIN_TOL_M = 20.0

SIGMA0_TUMFTM_M = 3.0  # TUMFTM lines are already smoothed (5 m chords): start with less smoothing
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563


def lonlat_to_local_xy(lon_deg: np.ndarray, lat_deg: np.ndarray) -> np.ndarray:
    """WGS84 lon/lat (deg) -> (P, 2) east/north metres in the tangent plane at the centroid."""
    e2 = WGS84_F * (2.0 - WGS84_F)

    def ecef(lam, phi):
        n = WGS84_A_M / np.sqrt(1.0 - e2 * np.sin(phi) ** 2)
        return np.stack([n * np.cos(phi) * np.cos(lam), n * np.cos(phi) * np.sin(lam), n * (1.0 - e2) * np.sin(phi)], -1)

    lam, phi = np.radians(lon_deg), np.radians(lat_deg)
    lam0, phi0 = float(np.mean(lam)), float(np.mean(phi))
    d = ecef(lam, phi) - ecef(np.array(lam0), np.array(phi0))
    east = -np.sin(lam0) * d[:, 0] + np.cos(lam0) * d[:, 1]
    north = -np.sin(phi0) * np.cos(lam0) * d[:, 0] - np.sin(phi0) * np.sin(lam0) * d[:, 1] + np.cos(phi0) * d[:, 2]
    return np.stack([east, north], axis=1)


def closure_tol_m(xy: np.ndarray) -> float:
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    return max(CLOSURE_MIN_TOL_M, 3.0 * float(np.median(seg)))


def _close_polyline(xy: np.ndarray, where: str, *extra: np.ndarray) -> tuple[np.ndarray, ...]:
    """Drop consecutive duplicates and a repeated closing point; reject open polylines."""
    keep = np.ones(xy.shape[0], dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6
    xy = xy[keep]
    extra = tuple(e[keep] for e in extra)
    if xy.shape[0] < MIN_POINTS:
        raise TrackError(f"{where}: too few points ({xy.shape[0]} distinct, need at least {MIN_POINTS})")
    gap = float(np.linalg.norm(xy[-1] - xy[0]))
    tol = closure_tol_m(xy)
    if gap > tol:
        raise TrackError(
            f"{where}: open polyline, the first and last points are {gap:.1f} m apart "
            f"(a closed circuit needs at most {tol:.1f} m)"
        )
    if gap <= 1e-3:  # explicit closing point
        xy = xy[:-1]
        extra = tuple(e[:-1] for e in extra)
    if xy.shape[0] < MIN_POINTS:
        raise TrackError(f"{where}: too few points ({xy.shape[0]} distinct, need at least {MIN_POINTS})")
    return (xy, *extra)


def read_geojson(path: str | os.PathLike) -> tuple[np.ndarray, dict]:
    """Closed polyline (P, 2) in local metres and the feature's properties."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise TrackError(f"{path}: cannot read GeoJSON file: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise TrackError(f"{path}: malformed JSON: {exc}") from exc

    def line_of(obj) -> tuple[dict, dict] | None:
        if not isinstance(obj, dict):
            return None
        kind = obj.get("type")
        if kind == "FeatureCollection":
            for feat in obj.get("features") or []:
                found = line_of(feat)
                if found is not None:
                    return found
            return None
        if kind == "Feature":
            geom = obj.get("geometry")
            if isinstance(geom, dict) and geom.get("type") == "LineString":
                return geom, obj.get("properties") or {}
            return None
        if kind == "LineString":
            return obj, {}
        return None

    found = line_of(data)
    if found is None:
        raise TrackError(f"{path}: no LineString geometry found (expected a FeatureCollection/Feature with a LineString)")
    geom, props = found
    try:
        coords = np.asarray(geom.get("coordinates"), dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TrackError(f"{path}: LineString coordinates are not numeric [lon, lat] pairs: {exc}") from exc
    if coords.ndim != 2 or coords.shape[1] < 2:
        raise TrackError(f"{path}: LineString coordinates must be a list of [lon, lat] pairs, got shape {coords.shape}")
    lon, lat = coords[:, 0], coords[:, 1]
    if not (np.all(np.isfinite(lon)) and np.all(np.isfinite(lat))):
        raise TrackError(f"{path}: coordinates contain NaN or infinite values")
    if np.any(np.abs(lat) > 90.0) or np.any(np.abs(lon) > 180.0):
        raise TrackError(f"{path}: coordinates out of range for [lon, lat] degrees")
    if coords.shape[0] < MIN_POINTS:
        raise TrackError(f"{path}: too few points ({coords.shape[0]}, need at least {MIN_POINTS})")
    xy = lonlat_to_local_xy(lon, lat)
    (xy,) = _close_polyline(xy, str(path))
    return xy, dict(props)


TUMFTM_COLUMNS = ("x_m", "y_m", "w_tr_right_m", "w_tr_left_m")


def read_tumftm_csv(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed polyline (P, 2), right widths (P,), left widths (P,) from a TUMFTM CSV."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise TrackError(f"{path}: cannot read CSV file: {exc}") from exc
    rows = []
    for lineno, line in enumerate(lines, 1):
        text = line.strip()
        if not text:
            continue
        if text.startswith("#"):
            cols = tuple(c.strip() for c in text.lstrip("#").split(","))
            if cols != TUMFTM_COLUMNS:
                raise TrackError(f"{path}:{lineno}: header has columns {cols}, expected {TUMFTM_COLUMNS}")
            continue
        fields = text.split(",")
        if len(fields) != 4:
            raise TrackError(f"{path}:{lineno}: expected 4 columns {TUMFTM_COLUMNS}, got {len(fields)}")
        try:
            values = [float(f) for f in fields]
        except ValueError as exc:
            raise TrackError(f"{path}:{lineno}: non-numeric value: {exc}") from exc
        if not all(math.isfinite(v) for v in values):
            raise TrackError(f"{path}:{lineno}: NaN or infinite value in {fields}")
        rows.append(values)
    if len(rows) < MIN_POINTS:
        raise TrackError(f"{path}: too few points ({len(rows)}, need at least {MIN_POINTS})")
    a = np.asarray(rows, dtype=np.float64)
    if np.any(a[:, 2:] < 0):
        raise TrackError(f"{path}: negative track width")
    xy, w_right, w_left = _close_polyline(a[:, :2], str(path), a[:, 2], a[:, 3])
    return xy, w_right, w_left


def _load_file(path: Path, *, name: str, ds_m: float, default_width_m: float, kind: str | None = None) -> Track:
    problem = track_file_problem(path)
    if problem:
        raise TrackError(problem)
    suffix = (kind or path.suffix.lower().lstrip("."))
    if suffix in ("geojson", "json"):
        xy, props = read_geojson(path)
        meta = {"format": "geojson"}
        if "length" in props:
            meta["official_length_m"] = float(props["length"])
        return smooth_closed_polyline(
            xy, name=name, source=str(path), ds_m=ds_m, default_width_m=default_width_m, meta=meta
        )
    if suffix in ("csv", "tumftm"):
        xy, w_right, w_left = read_tumftm_csv(path)
        return smooth_closed_polyline(
            xy,
            name=name,
            source=str(path),
            ds_m=ds_m,
            width_left_m=w_left,
            width_right_m=w_right,
            sigma0_m=SIGMA0_TUMFTM_M,
            meta={"format": "tumftm"},
        )
    if suffix == "xodr":
        from .xodr import read_xodr

        return read_xodr(path, name=name, ds_m=ds_m, default_width_m=default_width_m)
    raise TrackError(f"{path}: unsupported track file type {path.suffix!r} (use .geojson, .json, .csv or .xodr)")


#: Named tracks whose TUMFTM file is an older layout than the official length: auto picks GeoJSON.
TUMFTM_OUTDATED_LAYOUTS = ("yas_marina", "melbourne")


def track_file_problem(path: str | os.PathLike) -> str | None:
    """Why ``path`` cannot be read as a track file (a folder, missing), or None."""
    p = Path(path).expanduser()
    if p.is_dir():
        return f"track file {p} is a folder; give a .geojson, .csv or .xodr file in it"
    if not p.is_file():
        return f"track file {p} does not exist"
    return None


def load_track(
    spec: str | os.PathLike,
    *,
    source: str = "auto",
    ds_m: float = 1.0,
    default_width_m: float = 12.0,
    cache_dir: str | os.PathLike | None = None,
    allow_download: bool = True,
    base_url: str | None = None,
    verify: bool = True,
) -> Track:
    """Load one of `TRACK_NAMES`, a procedural circuit ``procedural_<seed>`` or
    ``procedural_f1_<seed>`` / ``procedural_f1v<version>_<seed>`` (generated; the tuning circuits: ``generate_procedural_track``,
    ``generate_f1_track``) or a track file (.geojson/.json, .csv, .xodr) as a smooth `Track`.

    For a name, `source="auto"` takes the TUMFTM centre line (smoothed, with measured widths) where
    it exists in the current layout (montreal, sao_paulo, barcelona), else the GeoJSON one
    (kyalami has no TUMFTM file; TUMFTM Yas Marina and Melbourne are the pre-2021 layouts,
    5.55 km and 5.30 km, while the official lengths are 5281 m and 5278 m); "tumftm"/"geojson"
    force one. Files are found as described in `glc_torchrl.tracks.download`.
    """
    if ds_m <= 0 or not math.isfinite(ds_m):
        raise TrackError(f"ds_m must be a positive number, got {ds_m}")
    if source not in ("auto", "tumftm", "geojson"):
        raise TrackError(f"unknown source {source!r}; use 'auto', 'tumftm' or 'geojson'")
    text = os.fspath(spec)
    proc = PROCEDURAL_NAME.fullmatch(text)
    if proc:  # tuning circuits: generated, never a file (glc_torchrl.tracks.procedural, procedural_f1)
        from .procedural import generate_procedural_track
        from .procedural_f1 import generate_f1_track

        seed = int(proc.group(3))
        if proc.group(1):
            return generate_f1_track(seed, ds_m=ds_m, width_m=default_width_m, version=int(proc.group(2) or 1))
        return generate_procedural_track(seed, ds_m=ds_m, width_m=default_width_m)
    if text in TRACK_NAMES:
        if source == "auto":
            current = (text, "tumftm") in download.REGISTRY and text not in TUMFTM_OUTDATED_LAYOUTS
            source = "tumftm" if current else "geojson"
        path = download.resolve_track_file(
            text, source, cache_dir=cache_dir, allow_download=allow_download, base_url=base_url, verify=verify
        )
        track = _load_file(path, name=text, ds_m=ds_m, default_width_m=default_width_m, kind=source)
        track.meta.setdefault("official_length_m", OFFICIAL_LENGTH_M[text])
        track.meta["track_source"] = source
        return track
    path = Path(text).expanduser()
    looks_like_path = path.suffix != "" or os.sep in text or (os.altsep and os.altsep in text)
    if not looks_like_path:
        raise TrackError(f"unknown track {text!r}; valid names: {', '.join(TRACK_NAMES)}, procedural_<seed>, "
                         "procedural_f1_<seed> or procedural_f1v<version>_<seed> (generated circuits), or a path to a .geojson/.csv/.xodr file")
    if path.is_dir():
        raise TrackError(f"track file {path} is a folder; give a .geojson, .csv or .xodr file in it")
    if not path.is_file():
        raise TrackError(f"track file {path} does not exist")
    return _load_file(path, name=path.stem, ds_m=ds_m, default_width_m=default_width_m)
