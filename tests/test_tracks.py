"""Loading, smoothing quality and error handling of the six circuits, and procedural tracks.

The track files come from GLC_TRACKS_DIR (CI sets it, possibly relative to the repository root),
else from ../shared/tracks next to the repository. Nothing here downloads.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from glc_torchrl.tracks import (
    OFFICIAL_LENGTH_M,
    R_MIN_M,
    TRACK_NAMES,
    Track,
    TrackError,
    curvature_stats,
    generate_procedural_track,
    load_track,
)
from glc_torchrl.tracks import download
from glc_torchrl.tracks.download import TUMFTM_LAYOUT_LENGTH_M
from glc_torchrl.tracks.procedural import (
    CORNER_R_MAX_M,
    PROC_R_MIN_M,
    STRAIGHT_MAX_M,
    STRAIGHT_MIN_M,
)

COMBOS = [(n, s) for n in TRACK_NAMES for s in ("geojson", "tumftm") if (n, s) in download.REGISTRY]


def shared_tracks_dir() -> Path:
    env = os.environ.get("GLC_TRACKS_DIR")
    path = Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "tracks"
    return path.resolve()


@pytest.fixture(scope="module")
def tracks_dir() -> Path:
    path = shared_tracks_dir()
    if not (path / "geojson").is_dir():
        pytest.skip(f"track data folder {path} not found (set GLC_TRACKS_DIR)")
    return path


@pytest.fixture(scope="module")
def local_env(tracks_dir, tmp_path_factory):
    """GLC_TRACKS_DIR set, an empty cache, and no mirror: loads must come from the folder."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("GLC_TRACKS_DIR", str(tracks_dir))
        mp.setenv("GLC_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
        mp.delenv("GLC_TRACKS_BASE_URL", raising=False)
        yield tracks_dir


@pytest.fixture(scope="module")
def loaded(local_env) -> dict[tuple[str, str], Track]:
    return {(n, s): load_track(n, source=s, allow_download=False) for n, s in COMBOS}


def reference_length_m(name: str, source: str) -> float:
    # TUMFTM Yas Marina / Melbourne are the pre-2021 layouts
    return TUMFTM_LAYOUT_LENGTH_M[name] if source == "tumftm" else OFFICIAL_LENGTH_M[name]


# --- loading -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", TRACK_NAMES)
def test_names_load_auto(local_env, name):
    track = load_track(name, allow_download=False)
    # kyalami has no TUMFTM file; TUMFTM's Yas Marina and Melbourne are pre-2021 layouts
    expected_source = "geojson" if name in ("kyalami", "yas_marina", "melbourne") else "tumftm"
    assert track.name == name
    assert track.meta["track_source"] == expected_source
    assert Path(track.source).is_relative_to(local_env)
    n = track.num_points
    assert track.s_m.dtype == torch.float64 and track.xy_m.shape == (n, 2)
    assert track.s_m[0] == 0.0
    assert abs(track.ds_m - 1.0) < 1e-3
    assert torch.allclose(torch.diff(track.s_m), torch.full((n - 1,), track.ds_m, dtype=torch.float64))
    assert abs(n * track.ds_m - track.length_m) < 1e-9
    # closed: the step from the last sample back to the first is one ds
    gap = float(torch.linalg.norm(track.xy_m[0] - track.xy_m[-1]))
    assert abs(gap - track.ds_m) < 0.01
    assert abs(abs(track.heading_turn_rad) - 2 * math.pi) < 1e-6
    assert bool((track.width_left_m > 0).all()) and bool((track.width_right_m > 0).all())


@pytest.mark.parametrize("name,source", COMBOS)
def test_length_within_2_percent(loaded, name, source):
    ref = reference_length_m(name, source)
    err = abs(loaded[name, source].length_m - ref) / ref
    assert err < 0.02, f"{name}/{source}: length {loaded[name, source].length_m:.0f} m vs {ref:.0f} m"


def test_geojson_length_property_is_official(local_env):
    for name in TRACK_NAMES:
        data = json.loads((local_env / "geojson" / f"{name}.geojson").read_text())
        assert data["features"][0]["properties"]["length"] == OFFICIAL_LENGTH_M[name]


@pytest.mark.parametrize("name,source", COMBOS)
def test_smoothness(loaded, name, source):
    track = loaded[name, source]
    st = curvature_stats(track)
    assert st["min_radius_m"] >= R_MIN_M * (1 - 1e-9)
    # heading continuous: a 1 m step turns at most ds / R_min
    assert st["max_dheading_rad"] <= track.ds_m / R_MIN_M + 0.01
    # curvature continuous: no jumps between samples (1 m) above 0.02 1/m
    assert st["max_dkappa_per_m"] * track.ds_m < 0.02
    # heading agrees with the direction of the samples
    step = torch.roll(track.xy_m, -1, 0) - track.xy_m
    chord_heading = torch.atan2(step[:, 1], step[:, 0])
    mid_heading = track.heading_rad + 0.5 * torch.diff(track.heading_rad, append=track.heading_rad[:1] + track.heading_turn_rad)
    err = torch.remainder(chord_heading - mid_heading + math.pi, 2 * math.pi) - math.pi
    assert float(err.abs().max()) < 3e-3  # O(ds^2 dkappa/ds)


@pytest.mark.parametrize("name,source", COMBOS)
def test_straight_fraction_and_no_wiggles(loaded, name, source):
    """Straight = |kappa| < 0.03 1/m (the paper's label).

    Real circuits spend little distance at radius < 33 m: the TUMFTM lines give 93-97 %, so the
    band is 85-99 %. Wiggles on straights would split the lap into many short "turn" sections:
    F1 circuits have 14-21 corners, several of them sweepers below the threshold, so > 25 sections
    would mean noise.
    """
    st = curvature_stats(loaded[name, source])
    assert 0.85 <= st["straight_fraction"] <= 0.99
    assert 4 <= st["turn_sections"] <= 25


@pytest.mark.parametrize("name", [n for n in TRACK_NAMES if (n, "tumftm") in download.REGISTRY and n not in ("yas_marina", "melbourne")])
def test_geojson_and_tumftm_agree(loaded, name):
    """Same layout from two independent sources: lengths and straight fractions agree."""
    a, b = loaded[name, "geojson"], loaded[name, "tumftm"]
    assert abs(a.length_m - b.length_m) / b.length_m < 0.02
    assert abs(curvature_stats(a)["straight_fraction"] - curvature_stats(b)["straight_fraction"]) < 0.05
    assert math.copysign(1, a.heading_turn_rad) == math.copysign(1, b.heading_turn_rad)  # same direction


def test_sample_periodic_batched(loaded):
    track = loaded["montreal", "tumftm"]
    s = torch.linspace(-3 * track.length_m, 3 * track.length_m, 600, dtype=torch.float64).reshape(3, 20, 10)
    a = track.sample(s)
    b = track.sample(s + track.length_m)
    for key in ("x_m", "y_m", "curvature_1_m", "width_left_m", "width_right_m", "heading_rad"):
        assert a[key].shape == (3, 20, 10)
        assert torch.allclose(a[key], b[key], atol=1e-6)
    # at the samples, sample() returns the stored values
    got = track.sample(track.s_m)
    assert torch.allclose(got["x_m"], track.xy_m[:, 0]) and torch.allclose(got["heading_rad"], track.heading_rad)
    # heading continuous up to the lap end (no 2 pi jump inside the lap)
    fine = torch.linspace(0, track.length_m - 1e-6, 20001, dtype=torch.float64)
    h = track.sample(fine)["heading_rad"]
    assert float(torch.diff(h).abs().max()) < 0.05
    assert abs(float(h[-1] - h[0]) - track.heading_turn_rad) < 0.05


def test_to_float32(loaded):
    t32 = loaded["kyalami", "geojson"].to(torch.float32)
    assert t32.xy_m.dtype == torch.float32 and t32.sample(torch.tensor([1.5]))["x_m"].dtype == torch.float32


def test_driving_direction_kept(local_env, tmp_path):
    """Reversing the file reverses the track: the file's order is the driving direction."""
    data = json.loads((local_env / "geojson" / "montreal.geojson").read_text())
    forward = load_track(local_env / "geojson" / "montreal.geojson")
    data["features"][0]["geometry"]["coordinates"].reverse()
    path = tmp_path / "reversed.geojson"
    path.write_text(json.dumps(data))
    backward = load_track(path)
    assert forward.heading_turn_rad * backward.heading_turn_rad < 0
    assert abs(forward.length_m - backward.length_m) < 1.0


def test_ds_option(local_env):
    track = load_track("montreal", ds_m=0.5, allow_download=False)
    assert abs(track.ds_m - 0.5) < 1e-3


# --- error cases ---------------------------------------------------------------------------


def test_unknown_name_lists_valid_names():
    with pytest.raises(TrackError) as exc:
        load_track("monza")
    msg = str(exc.value)
    assert "unknown track 'monza'" in msg
    for name in TRACK_NAMES:
        assert name in msg


def test_unknown_source():
    with pytest.raises(TrackError, match="unknown source"):
        load_track("montreal", source="osm")
    with pytest.raises(TrackError, match="no 'tumftm' file"):
        load_track("kyalami", source="tumftm")


def test_missing_file(tmp_path):
    with pytest.raises(TrackError, match="does not exist"):
        load_track(tmp_path / "nowhere.geojson")


def test_malformed_json(tmp_path):
    path = tmp_path / "bad.geojson"
    path.write_text('{"type": "FeatureCollection", "features": [')
    with pytest.raises(TrackError, match=r"bad\.geojson: malformed JSON"):
        load_track(path)


def test_geojson_without_linestring(tmp_path):
    path = tmp_path / "point.geojson"
    path.write_text(json.dumps({"type": "Feature", "geometry": {"type": "Point", "coordinates": [0, 0]}}))
    with pytest.raises(TrackError, match="no LineString"):
        load_track(path)


def test_geojson_open_polyline(local_env, tmp_path):
    data = json.loads((local_env / "geojson" / "montreal.geojson").read_text())
    coords = data["features"][0]["geometry"]["coordinates"]
    data["features"][0]["geometry"]["coordinates"] = coords[: len(coords) * 3 // 4]
    path = tmp_path / "open.geojson"
    path.write_text(json.dumps(data))
    with pytest.raises(TrackError, match=r"open\.geojson: open polyline, the first and last points are \d+\.\d m apart"):
        load_track(path)


def test_too_few_points(tmp_path):
    path = tmp_path / "tiny.geojson"
    path.write_text(json.dumps({"type": "LineString", "coordinates": [[0, 0], [0.001, 0], [0, 0]]}))
    with pytest.raises(TrackError, match="too few points"):
        load_track(path)


def test_csv_wrong_columns(local_env, tmp_path):
    rows = (local_env / "tumftm" / "montreal.csv").read_text().splitlines()
    three = tmp_path / "three.csv"
    three.write_text("\n".join(",".join(r.split(",")[:3]) for r in rows[1:]))
    with pytest.raises(TrackError, match=r"three\.csv:1: expected 4 columns"):
        load_track(three)
    header = tmp_path / "header.csv"
    header.write_text("\n".join(["# x,y,w_right,w_left"] + rows[1:]))
    with pytest.raises(TrackError, match=r"header\.csv:1: header has columns"):
        load_track(header)


def test_csv_nan_and_text(local_env, tmp_path):
    rows = (local_env / "tumftm" / "montreal.csv").read_text().splitlines()
    bad = list(rows)
    bad[10] = "nan,1.0,5.0,5.0"
    path = tmp_path / "nan.csv"
    path.write_text("\n".join(bad))
    with pytest.raises(TrackError, match=r"nan\.csv:11: NaN"):
        load_track(path)
    bad[10] = "abc,1.0,5.0,5.0"
    path.write_text("\n".join(bad))
    with pytest.raises(TrackError, match="non-numeric"):
        load_track(path)


def test_csv_open_polyline(local_env, tmp_path):
    rows = (local_env / "tumftm" / "montreal.csv").read_text().splitlines()
    path = tmp_path / "open.csv"
    path.write_text("\n".join(rows[: len(rows) // 2]))
    with pytest.raises(TrackError, match="open polyline, the first and last points are"):
        load_track(path)


def test_unsupported_extension(tmp_path):
    path = tmp_path / "track.kml"
    path.write_text("<kml/>")
    with pytest.raises(TrackError, match="unsupported track file type"):
        load_track(path)


def test_tracks_dir_hash_mismatch(local_env, tmp_path, monkeypatch):
    (tmp_path / "geojson").mkdir()
    src = local_env / "geojson" / "kyalami.geojson"
    dst = tmp_path / "geojson" / "kyalami.geojson"
    shutil.copy(src, dst)
    dst.write_text(dst.read_text().replace("Kyalami", "Kyalam1"))  # same geometry, other bytes
    monkeypatch.setenv("GLC_TRACKS_DIR", str(tmp_path))
    with pytest.raises(TrackError, match="does not match the pinned"):
        load_track("kyalami", allow_download=False)
    assert load_track("kyalami", allow_download=False, verify=False).length_m > 4000


def test_not_available_offline(tmp_path, monkeypatch):
    monkeypatch.setenv("GLC_TRACKS_DIR", str(tmp_path / "empty"))
    with pytest.raises(TrackError, match="GLC_TRACKS_DIR") as exc:
        load_track("barcelona", cache_dir=tmp_path / "cache", allow_download=False)
    assert "tumftm/barcelona.csv" in str(exc.value)


# --- procedural ----------------------------------------------------------------------------


def _segments_intersect(xy: np.ndarray) -> bool:
    """Brute-force proper intersection test between non-adjacent segments of a closed line."""
    a, b = xy, np.roll(xy, -1, 0)
    n = len(a)

    def orient(p, q, r):
        return np.sign((q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0]))

    A, B = a[:, None], b[:, None]
    C, D = a[None], b[None]
    hit = (orient(A, B, C) * orient(A, B, D) < 0) & (orient(C, D, A) * orient(C, D, B) < 0)
    idx = np.arange(n)
    sep = np.abs(idx[:, None] - idx[None])
    hit &= np.minimum(sep, n - sep) > 1
    return bool(hit.any())


@pytest.fixture(scope="module")
def procedural():
    return {seed: generate_procedural_track(seed) for seed in range(6)}


def test_procedural_seeded(procedural):
    again = generate_procedural_track(3)
    assert torch.equal(again.xy_m, procedural[3].xy_m) and again.length_m == procedural[3].length_m
    assert procedural[3].length_m != procedural[4].length_m
    assert not torch.allclose(procedural[1].xy_m[:100], procedural[2].xy_m[:100])


@pytest.mark.parametrize("seed", range(6))
def test_procedural_valid(procedural, seed):
    track = procedural[seed]
    assert 3000 <= track.length_m <= 6000
    assert abs(float(torch.linalg.norm(track.xy_m[0] - track.xy_m[-1])) - track.ds_m) < 0.01  # closed
    assert abs(abs(track.heading_turn_rad) - 2 * math.pi) < 1e-6
    st = curvature_stats(track)
    assert st["min_radius_m"] >= PROC_R_MIN_M
    assert st["max_dkappa_per_m"] * track.ds_m < 0.02
    radii = np.array(track.meta["corner_radii_m"])
    straights = np.array(track.meta["straight_lengths_m"])
    assert radii.min() >= PROC_R_MIN_M and radii.max() <= CORNER_R_MAX_M * 1.1
    assert straights.min() >= STRAIGHT_MIN_M * 0.99 and straights.max() <= STRAIGHT_MAX_M
    assert not _segments_intersect(track.xy_m[::5].numpy())


def test_procedural_length_option():
    track = generate_procedural_track(11, length_m=5000.0)
    assert abs(track.length_m - 5000.0) / 5000.0 < 0.01
    with pytest.raises(TrackError, match="outside"):
        generate_procedural_track(1, length_m=10000.0)


def test_self_intersection_detector_works():
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False) + 0.013  # crossing not at a vertex
    assert _segments_intersect(np.stack([np.sin(2 * t), np.sin(t)], 1))  # figure eight
    assert not _segments_intersect(np.stack([np.cos(t), np.sin(t)], 1))


def test_procedural_names_are_the_generated_circuits():
    """``procedural_<seed>`` (track=procedural, run.rows.track) loads the seeded procedural circuit."""
    from glc_torchrl.tracks import generate_procedural_track

    a, b = load_track("procedural_7", ds_m=2.0), generate_procedural_track(7, ds_m=2.0)
    assert a.name == "procedural_7" and a.length_m == pytest.approx(b.length_m, rel=1e-12)
    np.testing.assert_allclose(a.xy_m.numpy(), b.xy_m.numpy(), rtol=0, atol=1e-9)
    with pytest.raises(TrackError, match="procedural_<seed>"):
        load_track("procedural_x")


@pytest.mark.parametrize("seed", [0, 3, 7])
def test_f1_procedural_circuits_hold_f1_sequences_and_are_valid(seed):
    """procedural_f1_<seed>: hairpins, chicanes, esses and sweepers in every draw; a closed lap that
    keeps its distance from itself, radius >= 15 m, 3-6.5 km; the same seed the same circuit."""
    from glc_torchrl.tracks import generate_f1_track
    from glc_torchrl.tracks.procedural import min_clearance_m

    tr = generate_f1_track(seed, ds_m=2.0)
    kinds = [m["kind"] for m in tr.meta["motifs"]]
    assert {"hairpin", "chicane", "esses", "sweeper"} <= set(kinds)
    turns = [a["turn_rad"] for m in tr.meta["motifs"] for a in m["arcs"]]
    assert abs(abs(sum(turns)) - 2 * np.pi) < 1e-6  # one full lap of heading
    for m in tr.meta["motifs"]:
        if m["kind"] == "hairpin":
            assert np.degrees(abs(m["arcs"][0]["turn_rad"])) >= 150.0 - 1e-6
        if m["kind"] == "chicane":
            a, b = m["arcs"]
            assert a["turn_rad"] == pytest.approx(-b["turn_rad"], rel=1e-12)
    assert 1.0 / float(tr.curvature_1_m.abs().max()) >= 15.0
    assert min_clearance_m(tr.xy_m.numpy(), tr.ds_m) >= 30.0
    assert 3000.0 <= tr.length_m <= 6500.0
    again = load_track(f"procedural_f1_{seed}", ds_m=2.0)
    assert again.name == f"procedural_f1_{seed}"
    np.testing.assert_allclose(again.xy_m.numpy(), tr.xy_m.numpy(), rtol=0, atol=1e-9)


def test_f1_version_1_circuits_are_unchanged():
    """Version 2 of the generator leaves version 1's circuits as they were: the tuning runs recorded
    on ``procedural_f1_<seed>`` stay reproducible (lengths of three seeds, as generated before it)."""
    from glc_torchrl.tracks import generate_f1_track

    for seed, length in ((0, 3602.11793686473), (3, 3670.836609625799), (7, 4653.101806024726)):
        assert generate_f1_track(seed, ds_m=2.0).length_m == pytest.approx(length, rel=1e-9)


@pytest.mark.parametrize("version,seed", [(2, 1), (2, 5), (2, 14), (3, 1), (3, 10)])
def test_f1_version_2_circuits_have_transitions_tight_corners_and_are_valid(version, seed):
    """procedural_f1v2_<seed> / v3: version 1's motifs and checks, each arc with a transition of 0-40 m
    in its meta, hairpins and chicanes as tight as 10 / 11 m allowed (smoothed radius >= 9 m); the
    same seed the same circuit by name; version 3 turns at least 4 rad per km (16-22 motifs); an
    unknown version is refused with its name."""
    from glc_torchrl.tracks import generate_f1_track
    from glc_torchrl.tracks.procedural import min_clearance_m
    from glc_torchrl.tracks.procedural_f1 import MOTIFS_V2, VERSIONS

    TRANSITION_RANGE_M = VERSIONS[version]["transition_m"]

    tr = generate_f1_track(seed, ds_m=2.0, version=version)
    assert tr.name == f"procedural_f1v{version}_{seed}" and tr.meta["version"] == version
    if version == 3:
        assert 16 <= len(tr.meta["motifs"]) <= 22
        assert float(tr.curvature_1_m.abs().sum()) * tr.ds_m / (tr.length_m / 1000.0) >= 4.0
    assert {"hairpin", "chicane", "esses", "sweeper"} <= {m["kind"] for m in tr.meta["motifs"]}
    arcs = [(m["kind"], a) for m in tr.meta["motifs"] for a in m["arcs"]]
    assert abs(abs(sum(a["turn_rad"] for _, a in arcs)) - 2 * np.pi) < 1e-6
    for kind, a in arcs:
        assert TRANSITION_RANGE_M[0] <= a["transition_m"] <= TRANSITION_RANGE_M[1]
        r_lo, r_hi = MOTIFS_V2[kind][1]
        assert r_lo <= a["radius_m"] <= r_hi
    assert 1.0 / float(tr.curvature_1_m.abs().max()) >= 9.0
    assert min_clearance_m(tr.xy_m.numpy(), tr.ds_m) >= 30.0
    assert 3000.0 <= tr.length_m <= 6500.0
    again = load_track(f"procedural_f1v{version}_{seed}", ds_m=2.0)
    np.testing.assert_allclose(again.xy_m.numpy(), tr.xy_m.numpy(), rtol=0, atol=1e-9)
    with pytest.raises(TrackError, match="unknown version 4"):
        load_track("procedural_f1v4_1")


def test_f1_transition_pieces_turn_the_arc_and_ramp_its_curvature():
    """An arc with transitions is traced as pieces of constant curvature that turn as much as the
    arc, rising to 1 / r and back; a transition too long for the turn is shortened."""
    from glc_torchrl.tracks.procedural_f1 import _pieces

    for turn, r, e in ((1.2, 30.0, 25.0), (-0.5, 15.0, 40.0), (0.1, 20.0, 40.0), (2.0, 12.0, 0.0)):
        pieces = _pieces(turn, r, e)
        assert sum(t for t, _ in pieces) == pytest.approx(turn, rel=1e-12)
        assert all(np.sign(t) == np.sign(turn) for t, _ in pieces)
        curv = [1.0 / pr for _, pr in pieces]
        mid = len(curv) // 2
        assert curv[mid] == pytest.approx(1.0 / r) and max(curv) == pytest.approx(1.0 / r)
        assert curv[:mid + 1] == sorted(curv[:mid + 1]) and curv[mid:] == sorted(curv[mid:], reverse=True)
        # each transition is e' long (e' = e, cut to 0.9 |turn| r): the arc is r |turn| + e' long
        assert sum(abs(t) * pr for t, pr in pieces) == pytest.approx(abs(turn) * r + min(e, 0.9 * abs(turn) * r))
    assert len(_pieces(2.0, 12.0, 0.0)) == 1
    short = _pieces(0.1, 20.0, 40.0)  # 40 m of transition would turn 2 rad: cut to 0.9 of the turn
    assert abs(short[len(short) // 2][0]) == pytest.approx(0.1 * 0.1, rel=1e-9)


def test_steer_rate_demand_is_the_kinematic_rate_of_a_curvature_ramp():
    """``steer_rate_demand``: zero where the curvature is constant; on a ramp of slope c (1/m per m)
    at speed v, l v c / (1 + (l kappa)^2), the derivative of atan(l kappa) along the lap."""
    from glc_torchrl.reference import ReferenceTrajectory, steer_rate_demand
    from glc_torchrl.tracks import Track

    n, ds, l, v, c = 400, 1.0, 3.0, 12.0, 1e-3
    s = torch.arange(n, dtype=torch.float64) * ds
    kappa = torch.where((s >= 100) & (s < 150), (s - 100) * c, torch.where(s >= 150, torch.full_like(s, 50 * c),
                                                                             torch.zeros_like(s)))
    kappa = torch.where(s >= 300, torch.zeros_like(s), kappa)
    zeros = torch.zeros(n, dtype=torch.float64)
    track = Track("ramp", s, torch.stack([s, zeros], -1), zeros, kappa, zeros + 5, zeros + 5, n * ds, ds, "test")
    ref = ReferenceTrajectory(waypoints=torch.zeros(2, 6, dtype=torch.float64), dt_s=0.1, lap_length_m=n * ds,
                              lap_waypoints=1, speed_at_s=torch.full((n,), v, dtype=torch.float64), track_ds_m=ds)
    demand = steer_rate_demand(track, ref, l)
    inside = (s > 101) & (s < 149)
    expected = l * v * c / (1 + (l * kappa) ** 2)
    torch.testing.assert_close(demand[inside], expected[inside], rtol=1e-9, atol=0)
    flat = ((s > 151) & (s < 299)) | ((s > 1) & (s < 99)) | (s > 301) & (s < n - 2)
    assert float(demand[flat].abs().max()) < 1e-12


def test_launch_tracks_prints_the_demand_of_named_and_generated_circuits(capsys):
    """launch/tracks.py: one row per track, named ones and a family's seeds, sorted by the demand;
    the demand is steer_rate_demand's maximum; no track named is refused."""
    import importlib.util
    from pathlib import Path

    from glc_torchrl.reference import build_reference, steer_rate_demand
    from glc_torchrl.vehicles import get_vehicle

    path = Path(__file__).resolve().parents[1] / "launch" / "tracks.py"
    spec = importlib.util.spec_from_file_location("launch_tracks", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["procedural_f1_3", "--family", "procedural_f1v2", "--seeds", "1,2", "--sort"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| procedural")]
    assert sorted(ln.split("|")[1].strip() for ln in lines) == ["procedural_f1_3", "procedural_f1v2_1", "procedural_f1v2_2"]
    demands = [float(ln.split("|")[4]) for ln in lines]
    assert demands == sorted(demands)
    t = load_track("procedural_f1v2_2")
    expected = float(steer_rate_demand(t, build_reference(t), get_vehicle("tesla_model3").wheelbase_m).max())
    row = next(ln for ln in lines if "procedural_f1v2_2" in ln)
    assert float(row.split("|")[4]) == pytest.approx(expected, abs=6e-4)
    with pytest.raises(SystemExit):
        mod.main([])
