"""MCAP run log for Foxglove: track, ego car, reference point, controls, errors and events.

One :class:`McapRunLogger` writes one run (one vehicle on one track) to one ``.mcap`` file that
opens directly in Foxglove (3D panel: ``/track``, ``/tf``, ``/ego/pose``, ``/reference/pose``;
Plot panel: ``/controls.<key>``, ``/errors.<key>``, ``/metrics.<key>``; Log panel: ``/events``).

Topics and schemas
------------------

==================== =========================== =========== =====================================
topic                schema                      encoding    when
==================== =========================== =========== =====================================
``/track``           ``foxglove.SceneUpdate``    protobuf    once, at t = 0 (centre line, borders,
                                                             road surface)
``/ego/marker``      ``foxglove.SceneUpdate``    protobuf    once, at t = 0 (car body cube and a
                                                             heading arrow, frame-locked to
                                                             ``base_link``)
``/tf``              ``foxglove.FrameTransform`` protobuf    every step (``map`` -> ``base_link``)
``/ego/pose``        ``foxglove.PoseInFrame``    protobuf    every step
``/reference/pose``  ``foxglove.PoseInFrame``    protobuf    every step
``/controls``        ``glc_torchrl.Controls``    json        every step
``/errors``          ``glc_torchrl.Errors``      json        every step
``/metrics``         ``glc_torchrl.Metrics``     json        steps with ``extra`` (first use
                                                             creates the channel)
``/events``          ``foxglove.Log``            protobuf    "run started" at t = 0, each
                                                             :meth:`McapRunLogger.log_event`,
                                                             "run closed after N steps" (clean
                                                             close) or "run ended by <exc>"
==================== =========================== =========== =====================================
 
Metadata records: ``"run"`` (the caller's ``metadata``, e.g. track, controller, vehicle) and
``"glc_torchrl.mcap_log"`` (format version, time base, frame ids, NaN policy).

Time base (deterministic): ``log_time_ns = start_time_ns + round(t_s * 1e9)`` with
``start_time_ns = 0`` by default, so two identical runs give byte-identical files. Wall-clock
time is deliberately not written; put it in ``metadata`` yourself if you want it.

JSON messages: each holds ``t_s`` and one number per key. A value that is NaN or +-inf is
written as ``null`` (JSON has no NaN; Foxglove's Plot panel leaves a gap). The JSON schema of a
channel is fixed by the keys of the first call; keys first seen later are still written but are
not listed in the schema (Foxglove may not autocomplete them).

Finalizing: :meth:`McapRunLogger.close` (idempotent) writes the summary section and index. It
runs on ``with`` exit (also on exceptions and ``KeyboardInterrupt``), when the logger is garbage
collected, and at interpreter exit (``atexit``, registered after foxglove's own exit hook so it
runs before the SDK shuts down). A process killed by a signal Python does not handle
(``SIGKILL``, default ``SIGTERM``) cannot finalize; ``mcap recover`` can salvage such a file.

Isolation: every logger uses its own ``foxglove.Context``, so loggers opened one after another
(or at the same time) in one process write separate complete files, and nothing is logged to
the SDK's global context (a global ``foxglove.open_mcap`` or ``start_server`` does not see it).
"""

from __future__ import annotations

import atexit
import json
import math
import os
import weakref
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

import foxglove
from foxglove.channels import (
    FrameTransformChannel,
    LogChannel,
    PoseInFrameChannel,
    SceneUpdateChannel,
)
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    FrameTransform,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    Timestamp,
    TriangleListPrimitive,
    Vector3,
)

__all__ = ["McapLogError", "McapRunLogger", "FORMAT_VERSION", "TOPICS"]

FORMAT_VERSION = "1"

TOPICS = {
    "track": "/track",
    "ego_marker": "/ego/marker",
    "tf": "/tf",
    "ego_pose": "/ego/pose",
    "reference_pose": "/reference/pose",
    "controls": "/controls",
    "errors": "/errors",
    "metrics": "/metrics",
    "events": "/events",
}

_JSON_SCHEMA_TITLES = {
    "controls": "glc_torchrl.Controls",
    "errors": "glc_torchrl.Errors",
    "metrics": "glc_torchrl.Metrics",
}

_LEVELS = {
    "debug": LogLevel.Debug,
    "info": LogLevel.Info,
    "warn": LogLevel.Warning,
    "warning": LogLevel.Warning,
    "error": LogLevel.Error,
    "critical": LogLevel.Fatal,
    "fatal": LogLevel.Fatal,
}

_NS = 1_000_000_000
_IDENTITY_Q = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


class McapLogError(OSError):
    """The MCAP file cannot be created (bad or unwritable path); ``filename`` names the path."""

    def __init__(self, path: str | os.PathLike, reason: str) -> None:
        self.message = f"cannot write MCAP run log {os.fspath(path)!r}: {reason}"
        super().__init__(self.message)
        self.filename = os.fspath(path)
        self.reason = reason

    def __str__(self) -> str:  # OSError would print "[Errno None] None: path" once filename is set
        return self.message


class _WriterState:
    """What must be closed; held by atexit and the GC finalizer, never referencing the logger."""

    __slots__ = ("writer", "channels", "closed", "__weakref__")

    def __init__(self, writer: Any) -> None:
        self.writer = writer
        self.channels: list[Any] = []
        self.closed = False

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        writer, self.writer = self.writer, None
        channels, self.channels = self.channels, []
        try:
            if writer is not None:
                writer.close()  # finishes the last chunk, writes summary + footer
        finally:
            for ch in channels:
                try:
                    ch.close()
                except Exception:  # pragma: no cover - best effort
                    pass
                # foxglove.Channel (JSON channels) registers itself in a module-global dict and
                # never removes itself; drop it so loggers do not leak into each other.
                base = getattr(ch, "base", None)
                registry = getattr(getattr(foxglove, "channel", None), "_channels_by_id", None)
                if base is not None and isinstance(registry, dict):
                    try:
                        registry.pop(base.id(), None)
                    except Exception:  # pragma: no cover
                        pass
            try:
                atexit.unregister(self.close)
            except Exception:  # pragma: no cover
                pass


def _check_path(path: Path, overwrite: bool) -> None:
    """Refuse a path that cannot be written, before anything is created."""
    if path.name in ("", ".", ".."):
        raise McapLogError(path, "not a file name")
    parent = path.parent
    try:
        st_is_dir = parent.is_dir()
    except OSError as e:  # e.g. ENOTDIR / EACCES on the way
        raise McapLogError(path, f"its folder {os.fspath(parent)!r} is not accessible ({e})") from e
    if not st_is_dir:
        # find what is in the way to give a useful message
        probe = parent
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        if probe.exists() and not probe.is_dir():
            reason = f"{os.fspath(probe)!r} is a file, not a folder"
        else:
            reason = f"its folder {os.fspath(parent)!r} does not exist"
        raise McapLogError(path, reason)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise McapLogError(path, f"its folder {os.fspath(parent)!r} is not writable")
    if path.is_dir():
        raise McapLogError(path, "is a folder")
    if path.exists() and not overwrite:
        raise McapLogError(path, "the file exists (pass overwrite=True to replace it)")


def _as_track_array(name: str, a: Any, n: int | None) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if n is not None:
        if arr.ndim == 0:
            arr = np.full(n, float(arr))
        if arr.shape != (n,):
            raise ValueError(f"{name} must have shape [{n}] (one width per centre-line point), got {arr.shape}")
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise ValueError(f"{name} must be finite and >= 0")
    return arr


def _left_normals(xy: np.ndarray, closed: bool) -> np.ndarray:
    """Unit normals pointing to the left of the direction of travel (Frenet d > 0)."""
    if closed:
        tangent = np.roll(xy, -1, axis=0) - np.roll(xy, 1, axis=0)
    else:
        tangent = np.gradient(xy, axis=0)
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)
    tangent = tangent / np.maximum(norm, 1e-12)
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def _points(xy: np.ndarray, z: float = 0.0) -> list[Point3]:
    return [Point3(x=float(x), y=float(y), z=z) for x, y in xy.tolist()]


def _timestamp(ns: int) -> Timestamp:
    return Timestamp(ns // _NS, ns % _NS)


def _json_schema(kind: str, keys: list[str]) -> dict[str, Any]:
    props: dict[str, Any] = {"t_s": {"type": "number", "description": "simulated time [s]"}}
    for k in keys:
        props[k] = {"type": "number", "description": "null when the value was NaN or infinite"}
    return {"title": _JSON_SCHEMA_TITLES[kind], "type": "object", "properties": props}


class McapRunLogger:
    """Log one run to an MCAP file for Foxglove. See the module docstring for topics and rules.

    :param path: the ``.mcap`` file. Its folder must exist and be writable; an existing file is
        refused unless ``overwrite``. Raises :class:`McapLogError` before creating anything.
    :param track_xy_m: centre line ``[N, 2]`` (x, y) in ``frame_id``.
    :param track_width_left_m: distance centre line -> left border, ``[N]`` or a scalar.
    :param track_width_right_m: distance centre line -> right border, ``[N]`` or a scalar.
    :param metadata: run configuration (track, controller, vehicle, seed...), written as the
        ``"run"`` metadata record; non-string values are converted (``json.dumps`` for
        dict/list/tuple, ``str`` otherwise).
    :param frame_id: the world frame (``"map"``); the car frame is ``child_frame_id``.
    :param track_closed: draw the track as a closed loop (default True: race circuits).
    :param start_time_ns: log time of ``t_s = 0`` (default 0, deterministic).
    :param child_frame_id: the car frame (``"base_link"``, at the ego pose = centre of wheelbase).
    :param vehicle_length_m, vehicle_width_m: size of the car cube drawn at ``base_link``.
    :param overwrite: replace an existing file (default False: refuse with :class:`McapLogError`).
    :param compression: chunk compression, ``"zstd"`` (default), ``"lz4"`` or None.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        track_xy_m: np.ndarray,
        track_width_left_m: np.ndarray | float | None = None,
        track_width_right_m: np.ndarray | float | None = None,
        metadata: Mapping[str, Any] | None = None,
        frame_id: str = "map",
        child_frame_id: str = "base_link",
        track_closed: bool = True,
        start_time_ns: int = 0,
        vehicle_length_m: float = 4.5,
        vehicle_width_m: float = 1.9,
        overwrite: bool = False,
        compression: str | None = "zstd",
    ) -> None:
        self._state: _WriterState | None = None  # so close()/repr work if __init__ fails
        self.path = Path(os.fspath(path))
        self.frame_id = str(frame_id)
        self.child_frame_id = str(child_frame_id)
        self.start_time_ns = int(start_time_ns)
        if self.start_time_ns < 0:
            raise ValueError(f"start_time_ns must be >= 0, got {start_time_ns!r}")

        # ---- validate everything before touching the file system
        xy = np.asarray(track_xy_m, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 2:
            raise ValueError(f"track_xy_m must have shape [N, 2] with N >= 2, got {xy.shape}")
        if not np.all(np.isfinite(xy)):
            raise ValueError("track_xy_m must be finite")
        n = xy.shape[0]
        wl = None if track_width_left_m is None else _as_track_array("track_width_left_m", track_width_left_m, n)
        wr = None if track_width_right_m is None else _as_track_array("track_width_right_m", track_width_right_m, n)
        run_meta = {}
        for k, v in (metadata or {}).items():
            if not isinstance(k, str):
                raise TypeError(f"metadata keys must be str, got {k!r}")
            run_meta[k] = v if isinstance(v, str) else (
                json.dumps(v) if isinstance(v, (dict, list, tuple)) else str(v)
            )
        if compression not in (None, "zstd", "lz4"):
            raise ValueError(f"compression must be 'zstd', 'lz4' or None, got {compression!r}")
        _check_path(self.path, overwrite)

        # ---- open, on a private context
        self._ctx = foxglove.Context()
        options = MCAPWriteOptions(
            compression={"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, None: None}[compression],
            compression_threads=0,  # deterministic and cheap on small machines
        )
        try:
            writer = foxglove.open_mcap(
                self.path, allow_overwrite=overwrite, context=self._ctx, writer_options=options
            )
        except OSError as e:
            raise McapLogError(self.path, e.strerror or str(e)) from e
        state = _WriterState(writer)
        self._state = state
        atexit.register(state.close)  # runs before foxglove's atexit shutdown (LIFO)
        self._finalizer = weakref.finalize(self, state.close)
        self._finalizer.atexit = False  # atexit handled above, in the right order

        try:
            ctx = self._ctx
            self._ch_track = SceneUpdateChannel(TOPICS["track"], context=ctx)
            self._ch_marker = SceneUpdateChannel(TOPICS["ego_marker"], context=ctx)
            self._ch_tf = FrameTransformChannel(TOPICS["tf"], context=ctx)
            self._ch_ego = PoseInFrameChannel(TOPICS["ego_pose"], context=ctx)
            self._ch_ref = PoseInFrameChannel(TOPICS["reference_pose"], context=ctx)
            self._ch_events = LogChannel(TOPICS["events"], context=ctx)
            state.channels += [self._ch_track, self._ch_marker, self._ch_tf, self._ch_ego,
                               self._ch_ref, self._ch_events]
            self._json: dict[str, Any] = {}  # kind -> foxglove.Channel, created on first use

            writer.write_metadata("run", run_meta)  # no-op when empty
            writer.write_metadata(
                "glc_torchrl.mcap_log",
                {
                    "format_version": FORMAT_VERSION,
                    "time_base": "log_time_ns = start_time_ns + round(t_s * 1e9)",
                    "start_time_ns": str(self.start_time_ns),
                    "frame_id": self.frame_id,
                    "child_frame_id": self.child_frame_id,
                    "track_points": str(n),
                    "track_closed": str(bool(track_closed)).lower(),
                    "nan_encoding": "json null",
                },
            )
            self._log_track(xy, wl, wr, track_closed)
            self._log_car_marker(float(vehicle_length_m), float(vehicle_width_m))
            self.n_steps = 0
            self.last_t_s = 0.0
            self._ended_by_exception = False
            self.log_event(0.0, "info", f"run started: {n}-point track, frame {self.frame_id!r}")
        except BaseException:
            state.close()
            raise

    # ------------------------------------------------------------------ static scene
    def _log_track(self, xy: np.ndarray, wl: np.ndarray | None, wr: np.ndarray | None,
                   closed: bool) -> None:
        line_type = LinePrimitiveLineType.LineLoop if closed else LinePrimitiveLineType.LineStrip
        lines = [LinePrimitive(type=line_type, thickness=0.15, points=_points(xy, 0.02),
                               color=Color(r=1.0, g=1.0, b=1.0, a=0.8))]
        triangles = []
        normals = _left_normals(xy, closed) if (wl is not None or wr is not None) else None
        border_color = Color(r=0.95, g=0.25, b=0.2, a=1.0)
        left = right = None
        if wl is not None:
            left = xy + normals * wl[:, None]
            lines.append(LinePrimitive(type=line_type, thickness=0.3, points=_points(left, 0.02),
                                       color=border_color))
        if wr is not None:
            right = xy - normals * wr[:, None]
            lines.append(LinePrimitive(type=line_type, thickness=0.3, points=_points(right, 0.02),
                                       color=border_color))
        if left is not None and right is not None:
            # road surface: a strip of quads, two triangles each, slightly below the lines
            n = xy.shape[0]
            pts = _points(left, -0.01) + _points(right, -0.01)
            idx = []
            last = n if closed else n - 1
            for i in range(last):
                j = (i + 1) % n
                idx += [i, j, n + i, j, n + j, n + i]
            triangles.append(TriangleListPrimitive(points=pts, indices=idx,
                                                   color=Color(r=0.3, g=0.3, b=0.32, a=1.0)))
        entity = SceneEntity(timestamp=_timestamp(self.start_time_ns), frame_id=self.frame_id,
                             id="track", lines=lines, triangles=triangles or None)
        self._ch_track.log(SceneUpdate(entities=[entity]), log_time=self.start_time_ns)

    def _log_car_marker(self, length: float, width: float) -> None:
        height = 1.4
        body = CubePrimitive(
            pose=Pose(position=Vector3(x=0.0, y=0.0, z=height / 2), orientation=_IDENTITY_Q),
            size=Vector3(x=length, y=width, z=height),
            color=Color(r=0.1, g=0.45, b=0.95, a=0.8),
        )
        arrow = ArrowPrimitive(
            pose=Pose(position=Vector3(x=0.0, y=0.0, z=height + 0.1), orientation=_IDENTITY_Q),
            shaft_length=0.6 * length, shaft_diameter=0.15, head_length=0.3 * length,
            head_diameter=0.4, color=Color(r=1.0, g=0.85, b=0.1, a=1.0),
        )
        entity = SceneEntity(timestamp=_timestamp(self.start_time_ns),
                             frame_id=self.child_frame_id, id="ego", frame_locked=True,
                             cubes=[body], arrows=[arrow])
        self._ch_marker.log(SceneUpdate(entities=[entity]), log_time=self.start_time_ns)

    # ------------------------------------------------------------------ per step
    def _time_ns(self, t_s: float) -> int:
        t = float(t_s)
        if not math.isfinite(t):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        ns = self.start_time_ns + round(t * 1e9)
        if ns < 0:
            raise ValueError(f"t_s = {t_s!r} is before the start of the log (start_time_ns)")
        return ns

    def _require_open(self) -> _WriterState:
        state = self._state
        if state is None or state.closed:
            raise ValueError(f"McapRunLogger({os.fspath(self.path)!r}) is closed")
        return state

    def _log_json(self, kind: str, t_s: float, values: Mapping[str, float], log_time: int) -> None:
        msg: dict[str, Any] = {"t_s": t_s}
        for k, v in values.items():
            f = float(v)
            msg[k] = f if math.isfinite(f) else None
        ch = self._json.get(kind)
        if ch is None:
            keys = [k for k in msg if k != "t_s"]
            ch = foxglove.Channel(TOPICS[kind], schema=_json_schema(kind, keys), context=self._ctx)
            self._json[kind] = ch
            self._state.channels.append(ch)
        ch.base.log(json.dumps(msg, allow_nan=False).encode(), log_time)

    def log_step(
        self,
        t_s: float,
        *,
        ego_x_m: float,
        ego_y_m: float,
        ego_heading_rad: float,
        ref_x_m: float,
        ref_y_m: float,
        ref_heading_rad: float,
        controls: Mapping[str, float],
        errors: Mapping[str, float],
        extra: Mapping[str, float] | None = None,
    ) -> None:
        """Log one control step at simulated time ``t_s`` [s].

        ``controls`` (e.g. steer_cmd_rad, steer_applied_rad, throttle, brake), ``errors`` (e.g.
        lateral_error_m, heading_error_rad) and ``extra`` (anything else, on ``/metrics``) map
        names to numbers (Python/numpy scalars, 0-d tensors); NaN/inf become JSON ``null``.
        """
        self._require_open()
        log_time = self._time_ns(t_s)
        stamp = Timestamp(log_time // _NS, log_time % _NS)
        t = float(t_s)

        ex, ey, eh = float(ego_x_m), float(ego_y_m), float(ego_heading_rad)
        half = 0.5 * eh
        q = Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))
        pos = Vector3(x=ex, y=ey, z=0.0)
        self._ch_tf.log(
            FrameTransform(timestamp=stamp, parent_frame_id=self.frame_id,
                           child_frame_id=self.child_frame_id, translation=pos, rotation=q),
            log_time=log_time,
        )
        self._ch_ego.log(
            PoseInFrame(timestamp=stamp, frame_id=self.frame_id, pose=Pose(position=pos, orientation=q)),
            log_time=log_time,
        )
        half = 0.5 * float(ref_heading_rad)
        self._ch_ref.log(
            PoseInFrame(
                timestamp=stamp, frame_id=self.frame_id,
                pose=Pose(position=Vector3(x=float(ref_x_m), y=float(ref_y_m), z=0.0),
                          orientation=Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))),
            ),
            log_time=log_time,
        )
        self._log_json("controls", t, controls, log_time)
        self._log_json("errors", t, errors, log_time)
        if extra:
            self._log_json("metrics", t, extra, log_time)
        self.n_steps += 1
        self.last_t_s = t

    def log_event(self, t_s: float, level: str | int, message: str, *, name: str = "glc_torchrl") -> None:
        """A Foxglove Log message on ``/events`` (solver failure, off track, lap done...).

        ``level``: "debug", "info", "warning"/"warn", "error", "fatal"/"critical" (any case), or
        a :mod:`logging` integer level. Anything else is logged with level Unknown.
        """
        self._require_open()
        log_time = self._time_ns(t_s)
        if isinstance(level, int):
            lvl = (LogLevel.Debug if level < 20 else LogLevel.Info if level < 30 else
                   LogLevel.Warning if level < 40 else LogLevel.Error if level < 50 else LogLevel.Fatal)
        else:
            lvl = _LEVELS.get(str(level).lower(), LogLevel.Unknown)
        self._ch_events.log(
            Log(timestamp=_timestamp(log_time), level=lvl, message=str(message), name=name),
            log_time=log_time,
        )

    # ------------------------------------------------------------------ lifetime
    @property
    def closed(self) -> bool:
        return self._state is None or self._state.closed

    def flush(self) -> None:
        """End the current chunk and flush it to disk (a crash then loses only later steps)."""
        state = self._require_open()
        state.writer.flush()

    def close(self) -> None:
        """Finalize the file (summary section, indexes). Idempotent.

        A clean close first logs an info event "run closed after N steps" on ``/events`` (a
        file finalized by the GC or atexit path lacks it).
        """
        state = self._state
        if state is None or state.closed:
            return
        try:
            if not self._ended_by_exception:
                self.log_event(self.last_t_s, "info", f"run closed after {self.n_steps} steps")
        finally:
            state.close()

    def __enter__(self) -> McapRunLogger:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is not None and not self.closed:
                self._ended_by_exception = True
                try:
                    self.log_event(self.last_t_s, "fatal" if not issubclass(exc_type, Exception) else "error",
                                   f"run ended by {exc_type.__name__}: {exc}")
                except Exception:
                    pass
        finally:
            self.close()

    def __repr__(self) -> str:
        return (f"McapRunLogger({os.fspath(self.path)!r}, steps={getattr(self, 'n_steps', 0)}, "
                f"closed={self.closed})")
