"""Download path: a local HTTP mirror of the tracks folder, a fresh cache, no GLC_TRACKS_DIR."""

from __future__ import annotations

import functools
import http.server
import os
import socket
import threading
from dataclasses import replace
from pathlib import Path

import pytest

from glc_torchrl.tracks import TrackError, load_track
from glc_torchrl.tracks import download
from glc_torchrl.tracks.download import REGISTRY, sha256_of


def shared_tracks_dir() -> Path:
    env = os.environ.get("GLC_TRACKS_DIR")
    path = Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "tracks"
    return path.resolve()


class _Mirror:
    def __init__(self, root: Path):
        self.requests: list[str] = []
        mirror = self

        class Handler(http.server.SimpleHTTPRequestHandler):
            def do_GET(self):  # noqa: N802 (http.server API)
                mirror.requests.append(self.path)
                super().do_GET()

            def log_message(self, *args):  # keep pytest output clean
                pass

        handler = functools.partial(Handler, directory=str(root))
        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture(scope="module")
def mirror():
    root = shared_tracks_dir()
    if not (root / "geojson").is_dir():
        pytest.skip(f"track data folder {root} not found (set GLC_TRACKS_DIR)")
    m = _Mirror(root)
    yield m
    m.close()


@pytest.fixture
def clean_env(monkeypatch, tmp_path, mirror):
    monkeypatch.delenv("GLC_TRACKS_DIR", raising=False)
    monkeypatch.delenv("GLC_TRACKS_BASE_URL", raising=False)
    monkeypatch.setenv("GLC_CACHE_DIR", str(tmp_path / "env-cache"))
    mirror.requests.clear()
    return tmp_path / "cache"


def test_download_then_cache_hit(mirror, clean_env):
    cache = clean_env
    track = load_track("kyalami", cache_dir=cache, base_url=mirror.url)
    cached = cache / "geojson" / "kyalami.geojson"
    assert cached.is_file() and Path(track.source) == cached
    assert sha256_of(cached) == REGISTRY["kyalami", "geojson"].sha256
    assert mirror.requests == ["/geojson/kyalami.geojson"]
    again = load_track("kyalami", cache_dir=cache, base_url=mirror.url)
    assert mirror.requests == ["/geojson/kyalami.geojson"]  # cache hit: no second request
    assert again.length_m == track.length_m


def test_env_base_url_and_cache_dir(mirror, clean_env, monkeypatch, tmp_path):
    monkeypatch.setenv("GLC_TRACKS_BASE_URL", mirror.url + "/")
    track = load_track("montreal")  # auto -> TUMFTM
    assert Path(track.source) == tmp_path / "env-cache" / "tumftm" / "montreal.csv"
    assert mirror.requests == ["/tumftm/montreal.csv"]


def test_wrong_pinned_hash_is_refused(mirror, clean_env, monkeypatch):
    cache = clean_env
    key = ("sao_paulo", "geojson")
    monkeypatch.setitem(REGISTRY, key, replace(REGISTRY[key], sha256="0" * 64))
    with pytest.raises(TrackError, match="SHA-256 does not match the pinned 0000") as exc:
        load_track("sao_paulo", source="geojson", cache_dir=cache, base_url=mirror.url)
    assert "GLC_TRACKS_DIR" in str(exc.value)
    assert mirror.requests == ["/geojson/sao_paulo.geojson"]
    folder = cache / "geojson"
    leftovers = list(folder.iterdir()) if folder.exists() else []
    assert leftovers == []  # neither the bad file nor a temporary one stays in the cache


def test_corrupt_cache_entry_is_fetched_again(mirror, clean_env):
    cache = clean_env
    bad = cache / "geojson" / "barcelona.geojson"
    bad.parent.mkdir(parents=True)
    bad.write_text("{}")
    track = load_track("barcelona", source="geojson", cache_dir=cache, base_url=mirror.url)
    assert mirror.requests == ["/geojson/barcelona.geojson"]
    assert sha256_of(bad) == REGISTRY["barcelona", "geojson"].sha256 and track.length_m > 4500


def test_unreachable_server_gives_offline_instructions(clean_env):
    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    with pytest.raises(TrackError) as exc:
        load_track("melbourne", cache_dir=clean_env, base_url=f"http://127.0.0.1:{port}")
    msg = str(exc.value)
    assert "could not download track 'melbourne'" in msg
    assert "GLC_TRACKS_DIR" in msg and "tumftm/<name>.csv" in msg and "geojson/<name>.geojson" in msg
    assert not (clean_env / "tumftm" / "melbourne.csv").exists()


def test_missing_on_server(mirror, clean_env, tmp_path):
    with pytest.raises(TrackError, match="could not download"):
        load_track("yas_marina", cache_dir=clean_env, base_url=mirror.url + "/nothing-here")


def test_public_urls_are_pinned():
    for entry in REGISTRY.values():
        url = entry.public_url()
        assert url.startswith("https://raw.githubusercontent.com/")
        assert download.GEOJSON_COMMIT in url or download.TUMFTM_COMMIT in url
    assert REGISTRY["montreal", "geojson"].remote_file == "ca-1978.geojson"
    assert REGISTRY["barcelona", "tumftm"].remote_file == "Catalunya.csv"
