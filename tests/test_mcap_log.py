"""McapRunLogger: files read back with the independent ``mcap`` reader and mcap-protobuf-support."""

from __future__ import annotations

import gc
import json
import math
import os
import subprocess
import sys
import textwrap
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from glc_torchrl.logging import McapLogError, McapRunLogger

mcap_protobuf = pytest.importorskip("mcap_protobuf.decoder")
DecoderFactory = mcap_protobuf.DecoderFactory

REPO_ROOT = Path(__file__).resolve().parents[1]
R_M = 30.0
N_TRACK = 64
PROTO_TOPICS = ["/track", "/ego/marker", "/tf", "/ego/pose", "/reference/pose", "/events"]


def circle_track(n: int = N_TRACK, r: float = R_M) -> np.ndarray:
    th = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return np.stack([r * np.cos(th), r * np.sin(th)], axis=1)  # counter-clockwise


def ego_at(k: int) -> dict[str, float]:
    a = 0.02 * k
    return dict(
        ego_x_m=(R_M + 0.5) * math.cos(a), ego_y_m=(R_M + 0.5) * math.sin(a),
        ego_heading_rad=a + math.pi / 2 + 0.01,
        ref_x_m=R_M * math.cos(a), ref_y_m=R_M * math.sin(a), ref_heading_rad=a + math.pi / 2,
    )


def log_steps(lg: McapRunLogger, n: int, *, start: int = 0, with_extra: bool = True) -> None:
    for k in range(start, start + n):
        lg.log_step(
            0.1 * k,
            **ego_at(k),
            controls={"steer_cmd_rad": 0.001 * k, "steer_applied_rad": 0.0009 * k,
                      "throttle": 0.3, "brake": np.float64(0.0)},
            errors={"lateral_error_m": -0.5 + 0.01 * k,
                    "heading_error_rad": float("nan") if k == 3 else 0.01},
            extra={"speed_m_s": 10.0 + k} if with_extra else None,
        )


def read_summary(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        topics = [ch.topic for _, ch, _ in reader.iter_messages()]
    return summary, metadata, Counter(topics)


def decoded(path: Path, topic: str):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(msg.log_time, obj) for _, _, msg, obj in reader.iter_decoded_messages(topics=[topic])]


def json_messages(path: Path, topic: str):
    with open(path, "rb") as f:
        reader = make_reader(f)
        return [(msg.log_time, json.loads(msg.data)) for _, _, msg in reader.iter_messages(topics=[topic])]


def test_small_run_reads_back(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    w_left, w_right = 4.0, np.full(N_TRACK, 6.0)
    with McapRunLogger(path, track_xy_m=circle_track(), track_width_left_m=w_left,
                       track_width_right_m=w_right,
                       metadata={"track": "circle", "controller": "stanley", "seed": 3}) as lg:
        log_steps(lg, 50)
        lg.log_event(2.0, "warning", "solver failed: max iterations")
        lg.log_event(2.5, "error", "off_track")
    assert lg.closed

    summary, metadata, counts = read_summary(path)
    assert summary is not None and summary.statistics is not None
    schema_of = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
    encoding_of = {ch.topic: ch.message_encoding for ch in summary.channels.values()}
    assert schema_of == {
        "/track": "foxglove.SceneUpdate", "/ego/marker": "foxglove.SceneUpdate",
        "/tf": "foxglove.FrameTransform", "/ego/pose": "foxglove.PoseInFrame",
        "/reference/pose": "foxglove.PoseInFrame", "/controls": "glc_torchrl.Controls",
        "/errors": "glc_torchrl.Errors", "/metrics": "glc_torchrl.Metrics", "/events": "foxglove.Log",
    }
    for topic in PROTO_TOPICS:
        assert encoding_of[topic] == "protobuf"
    for topic in ("/controls", "/errors", "/metrics"):
        assert encoding_of[topic] == "json"
    assert dict(counts) == {"/track": 1, "/ego/marker": 1, "/tf": 50, "/ego/pose": 50,
                            "/reference/pose": 50, "/controls": 50, "/errors": 50,
                            "/metrics": 50, "/events": 4}
    by_id = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    assert by_id == dict(counts)
    assert summary.statistics.message_start_time == 0
    assert summary.statistics.message_end_time == round(4.9 * 1e9)
    assert metadata["run"] == {"track": "circle", "controller": "stanley", "seed": "3"}
    assert metadata["glc_torchrl.mcap_log"]["frame_id"] == "map"

    # JSON schemas are object schemas with numeric fields (what Foxglove's Plot panel needs)
    sch = json.loads(summary.schemas[next(c.schema_id for c in summary.channels.values()
                                          if c.topic == "/controls")].data)
    assert sch["type"] == "object"
    assert set(sch["properties"]) == {"t_s", "steer_cmd_rad", "steer_applied_rad", "throttle", "brake"}
    assert all(p["type"] == "number" for p in sch["properties"].values())

    # track: centre line and the two borders, N points each, at t = 0
    [(t0, track)] = decoded(path, "/track")
    assert t0 == 0
    [entity] = track.entities
    assert entity.frame_id == "map" and entity.id == "track"
    assert len(entity.lines) == 3
    assert all(len(line.points) == N_TRACK for line in entity.lines)
    centre, left, right = ([np.hypot(p.x, p.y) for p in line.points] for line in entity.lines)
    np.testing.assert_allclose(centre, R_M, atol=1e-9)
    # counter-clockwise circle: left of the direction of travel is inside
    np.testing.assert_allclose(left, R_M - 4.0, atol=1e-6)
    np.testing.assert_allclose(right, R_M + 6.0, atol=1e-6)

    [(_, marker)] = decoded(path, "/ego/marker")
    assert marker.entities[0].frame_id == "base_link" and marker.entities[0].frame_locked

    # ego pose, transform, reference
    ego = decoded(path, "/ego/pose")
    assert [t for t, _ in ego] == [round(0.1 * k * 1e9) for k in range(50)]
    for k, (t, msg) in enumerate(ego):
        e = ego_at(k)
        assert msg.frame_id == "map"
        assert msg.pose.position.x == pytest.approx(e["ego_x_m"], abs=1e-12)
        assert msg.pose.position.y == pytest.approx(e["ego_y_m"], abs=1e-12)
        q = msg.pose.orientation
        heading = 2.0 * math.atan2(q.z, q.w)
        assert math.remainder(heading - e["ego_heading_rad"], 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
        assert msg.timestamp.ToNanoseconds() == t
    tf = decoded(path, "/tf")
    assert tf[7][1].parent_frame_id == "map" and tf[7][1].child_frame_id == "base_link"
    assert tf[7][1].translation.x == pytest.approx(ego_at(7)["ego_x_m"], abs=1e-12)
    ref = decoded(path, "/reference/pose")
    assert ref[9][1].pose.position.y == pytest.approx(ego_at(9)["ref_y_m"], abs=1e-12)

    # JSON controls/errors/metrics decode to the logged numbers; NaN became null
    controls = json_messages(path, "/controls")
    assert len(controls) == 50
    t, c = controls[20]
    assert t == 2_000_000_000
    assert c == {"t_s": pytest.approx(2.0), "steer_cmd_rad": pytest.approx(0.02),
                 "steer_applied_rad": pytest.approx(0.018), "throttle": 0.3, "brake": 0.0}
    errors = json_messages(path, "/errors")
    assert errors[3][1]["heading_error_rad"] is None
    assert errors[4][1]["lateral_error_m"] == pytest.approx(-0.46)
    assert json_messages(path, "/metrics")[5][1]["speed_m_s"] == 15.0

    events = decoded(path, "/events")
    assert [(t, e.message) for t, e in events[1:3]] == [(2_000_000_000, "solver failed: max iterations"),
                                                        (2_500_000_000, "off_track")]
    assert [e.level for _, e in events] == [2, 3, 4, 2]  # INFO, WARNING, ERROR, INFO
    assert events[0][0] == 0 and events[0][1].message.startswith("run started")
    assert events[-1][0] == round(4.9e9) and events[-1][1].message == "run closed after 50 steps"


@pytest.mark.parametrize("exc_type", [RuntimeError, KeyboardInterrupt])
def test_exception_inside_with_still_finalizes(tmp_path: Path, exc_type) -> None:
    path = tmp_path / "crash.mcap"
    with pytest.raises(exc_type):
        with McapRunLogger(path, track_xy_m=circle_track()) as lg:
            log_steps(lg, 12)
            raise exc_type("boom")
    assert lg.closed
    summary, _, counts = read_summary(path)
    assert summary is not None and summary.statistics.message_count == sum(counts.values())
    assert counts["/ego/pose"] == 12 and counts["/controls"] == 12 and counts["/track"] == 1
    [(_, started), (t, event)] = decoded(path, "/events")
    assert started.message.startswith("run started")
    assert t == round(1.1e9) and exc_type.__name__ in event.message and "boom" in event.message
    assert event.level == (4 if exc_type is RuntimeError else 5)  # ERROR / FATAL
    # borders are optional: only the centre line without widths
    [(_, track)] = decoded(path, "/track")
    assert len(track.entities[0].lines) == 1


def test_unwritable_path_raises_before_writing(tmp_path: Path) -> None:
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    bad = a_file / "run.mcap"  # parent is a regular file: refused even for root
    with pytest.raises(McapLogError, match="a_file") as info:
        McapRunLogger(bad, track_xy_m=circle_track())
    assert isinstance(info.value, OSError) and info.value.filename == str(bad)
    assert "run.mcap" in str(info.value)
    assert a_file.read_text() == "not a folder"

    missing = tmp_path / "no" / "such" / "dir" / "run.mcap"
    with pytest.raises(McapLogError, match="does not exist"):
        McapRunLogger(missing, track_xy_m=circle_track())
    assert not (tmp_path / "no").exists()

    if Path("/proc").is_dir():  # procfs refuses new files, also for root
        with pytest.raises(McapLogError, match="/proc/"):
            McapRunLogger("/proc/glc_torchrl_test.mcap", track_xy_m=circle_track())

    existing = tmp_path / "old.mcap"
    existing.write_bytes(b"keep me")
    with pytest.raises(McapLogError, match="exists"):
        McapRunLogger(existing, track_xy_m=circle_track())
    assert existing.read_bytes() == b"keep me"
    with McapRunLogger(existing, track_xy_m=circle_track(), overwrite=True) as lg:
        log_steps(lg, 2)
    assert read_summary(existing)[2]["/tf"] == 2

    with pytest.raises(ValueError, match="track_xy_m"):
        McapRunLogger(tmp_path / "bad_track.mcap", track_xy_m=np.zeros((5, 3)))
    with pytest.raises(ValueError, match="track_width_left_m"):
        McapRunLogger(tmp_path / "bad_w.mcap", track_xy_m=circle_track(), track_width_left_m=np.ones(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "old.mcap"]


def test_two_loggers_in_sequence_and_at_once_are_independent(tmp_path: Path) -> None:
    import foxglove

    paths = [tmp_path / "first.mcap", tmp_path / "second.mcap"]
    with McapRunLogger(paths[0], track_xy_m=circle_track(), metadata={"run": "1"}) as lg:
        log_steps(lg, 5)
    with McapRunLogger(paths[1], track_xy_m=circle_track(n=10), metadata={"run": "2"}) as lg:
        log_steps(lg, 8, start=100, with_extra=False)
    for path, n, run in ((paths[0], 5, "1"), (paths[1], 8, "2")):
        summary, metadata, counts = read_summary(path)
        assert summary is not None and metadata["run"] == {"run": run}
        assert counts["/ego/pose"] == n and counts["/track"] == 1
        assert ("/metrics" in counts) == (n == 5)
    [(_, track2)] = decoded(paths[1], "/track")
    assert len(track2.entities[0].lines[0].points) == 10
    assert decoded(paths[1], "/ego/pose")[0][1].pose.position.x == pytest.approx(ego_at(100)["ego_x_m"])

    # two open at once, plus a writer on the SDK's global context: nothing crosses over
    global_path = tmp_path / "global.mcap"
    global_writer = foxglove.open_mcap(global_path)
    try:
        a = McapRunLogger(tmp_path / "a.mcap", track_xy_m=circle_track())
        b = McapRunLogger(tmp_path / "b.mcap", track_xy_m=circle_track())
        log_steps(a, 3)
        log_steps(b, 4)
        a.close()
        log_steps(b, 1, start=4)
        b.close()
    finally:
        global_writer.close()
    assert read_summary(tmp_path / "a.mcap")[2]["/ego/pose"] == 3
    assert read_summary(tmp_path / "b.mcap")[2]["/ego/pose"] == 5
    assert sum(read_summary(global_path)[2].values()) == 0


def test_close_idempotent_and_log_after_close(tmp_path: Path) -> None:
    lg = McapRunLogger(tmp_path / "r.mcap", track_xy_m=circle_track())
    log_steps(lg, 3)
    lg.flush()
    lg.close()
    lg.close()
    with pytest.raises(ValueError, match="closed"):
        log_steps(lg, 1)
    with pytest.raises(ValueError, match="closed"):
        lg.log_event(0.0, "info", "late")
    assert read_summary(tmp_path / "r.mcap")[2]["/tf"] == 3


def test_garbage_collected_logger_finalizes(tmp_path: Path) -> None:
    path = tmp_path / "dropped.mcap"
    lg = McapRunLogger(path, track_xy_m=circle_track())
    log_steps(lg, 4)
    del lg
    gc.collect()
    summary, _, counts = read_summary(path)
    assert summary is not None and counts["/ego/pose"] == 4


@pytest.mark.parametrize("ending", ["exit", "raise", "interrupt"])
def test_process_ending_without_close_finalizes(tmp_path: Path, ending: str) -> None:
    path = tmp_path / f"{ending}.mcap"
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(REPO_ROOT)!r})
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_mcap_log import circle_track, log_steps
        from glc_torchrl.logging import McapRunLogger
        lg = McapRunLogger({str(path)!r}, track_xy_m=circle_track())
        log_steps(lg, 7)
        keep = [lg]  # still referenced at exit: only atexit can finalize
        if {ending!r} == "raise":
            raise RuntimeError("simulated crash")
        if {ending!r} == "interrupt":
            raise KeyboardInterrupt
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert (proc.returncode == 0) == (ending == "exit"), proc.stderr
    summary, _, counts = read_summary(path)
    assert summary is not None and counts["/ego/pose"] == 7


def test_files_are_deterministic(tmp_path: Path) -> None:
    digests = []
    for name in ("x.mcap", "y.mcap"):
        with McapRunLogger(tmp_path / name, track_xy_m=circle_track(), track_width_left_m=3.0,
                           track_width_right_m=3.0, metadata={"track": "circle"}) as lg:
            log_steps(lg, 20)
            lg.log_event(1.0, "info", "lap")
        digests.append((tmp_path / name).read_bytes())
    assert digests[0] == digests[1]
