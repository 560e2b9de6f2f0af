"""Where the six circuits' files come from: local folder, user cache, or a pinned download.

Resolution order for a track name and a source ("tumftm" or "geojson"):

1. `$GLC_TRACKS_DIR/<source>/<name>.<ext>` (a folder laid out like the project's shared/tracks:
   geojson/<name>.geojson, tumftm/<name>.csv). Its SHA-256 must match the pinned one
   (`verify=False` skips the check, e.g. for locally edited files).
2. The user cache: `cache_dir` argument, else `$GLC_CACHE_DIR`, else `pooch.os_cache("glc-torchrl")`,
   same layout. A cached file whose hash does not match is deleted and fetched again.
3. Download with pooch from the public raw address at the pinned commit (below), checked
   against the pinned SHA-256; a mismatch is refused (pooch writes to a temporary file and only
   moves it into the cache once the hash matches). `base_url` or `$GLC_TRACKS_BASE_URL` replaces
   the public addresses by a mirror laid out like `GLC_TRACKS_DIR` (`<base>/geojson/<name>.geojson`,
   `<base>/tumftm/<name>.csv`), e.g. a local HTTP server in the tests.

Sources: github.com/bacinger/f1-circuits (MIT) and github.com/TUMFTM/racetrack-database (LGPL-3.0);
the files are data, downloaded at run time, never committed.
"""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path

from .track import TrackError

__all__ = [
    "TRACK_NAMES",
    "SOURCES",
    "OFFICIAL_LENGTH_M",
    "TrackFile",
    "REGISTRY",
    "tracks_dir",
    "cache_root",
    "resolve_track_file",
    "sha256_of",
]

log = logging.getLogger(__name__)

TRACK_NAMES = ("montreal", "sao_paulo", "barcelona", "kyalami", "yas_marina", "melbourne")
SOURCES = ("tumftm", "geojson")
EXTENSIONS = {"geojson": "geojson", "tumftm": "csv"}

# Official lap lengths (m) of the current layouts (also the GeoJSON `length` property).
OFFICIAL_LENGTH_M = {
    "montreal": 4361.0,
    "sao_paulo": 4309.0,
    "barcelona": 4655.0,
    "kyalami": 4529.0,
    "yas_marina": 5281.0,
    "melbourne": 5278.0,
}
# The TUMFTM files of Yas Marina and Melbourne are the pre-2021 layouts: their official lengths.
TUMFTM_LAYOUT_LENGTH_M = {**OFFICIAL_LENGTH_M, "yas_marina": 5554.0, "melbourne": 5303.0}

GEOJSON_COMMIT = "4c9c9aaae234172c52b7edac1d5d2a42e897eed8"
TUMFTM_COMMIT = "e59595d1f3573b30d1ded6a08984935b957688e0"
GEOJSON_BASE_URL = f"https://raw.githubusercontent.com/bacinger/f1-circuits/{GEOJSON_COMMIT}/circuits/"
TUMFTM_BASE_URL = f"https://raw.githubusercontent.com/TUMFTM/racetrack-database/{TUMFTM_COMMIT}/tracks/"


@dataclass(frozen=True)
class TrackFile:
    name: str
    source: str  # "geojson" | "tumftm"
    remote_file: str  # file name at the public address
    sha256: str

    @property
    def local_relpath(self) -> str:
        return f"{self.source}/{self.name}.{EXTENSIONS[self.source]}"

    def public_url(self) -> str:
        base = GEOJSON_BASE_URL if self.source == "geojson" else TUMFTM_BASE_URL
        return base + self.remote_file


def _entries() -> dict[tuple[str, str], TrackFile]:
    geojson = {
        "montreal": ("ca-1978", "8ae58f4f6c32dc1b5f0df475bc3f6ef6441c63838e3ead4fd38299e2dc6cb5e6"),
        "sao_paulo": ("br-1940", "e650e59b876af7c455ec3222e0801b5aab008ed858c71bf6bc84e7af6d6f2bba"),
        "barcelona": ("es-1991", "739784fa7fe51e38040b7a30a21fe5288564f8901a87fbb27c8cc22462a05c29"),
        "kyalami": ("za-1961", "8501d879d9063a1838ee02fe9bbb05970e938d6204382ed6f76c52537322f24e"),
        "yas_marina": ("ae-2009", "91ea23fc8bdcdbc1e23b007f99910c84fc0ff595663b3bf5c9954f54f882caa3"),
        "melbourne": ("au-1953", "a686ec41ebbc1ca6f9c8e24c2c4bd0a2e1743d0cff730aaa26479059abd99ee5"),
    }
    tumftm = {
        "montreal": ("Montreal", "0b27cf74193ea20ebab058a300cd935d2c07bb6003a898e108febcd63a3c42be"),
        "sao_paulo": ("SaoPaulo", "7383caa2b7af9af6c321aa5442cc5b47b6cfe1a56f70b56f3216ba1a3c015a04"),
        "barcelona": ("Catalunya", "8d6dc9d50e98bdecd818cb880a4b12bb5cec25d699a6b774e0b593c0f8a9da5e"),
        "yas_marina": ("YasMarina", "befab5a3be5a6ab320ce16d5ac5ec9016d633c5d6e739b9483f4d6364f0fe017"),
        "melbourne": ("Melbourne", "f9ea4395a25dc4189d8b8c692ce9656682de62ad7b784dfd7c024ac8d4f245e9"),
    }
    out = {}
    for name, (fid, sha) in geojson.items():
        out[(name, "geojson")] = TrackFile(name, "geojson", f"{fid}.geojson", sha)
    for name, (fid, sha) in tumftm.items():
        out[(name, "tumftm")] = TrackFile(name, "tumftm", f"{fid}.csv", sha)
    return out


# (name, source) -> pinned file. Tests monkeypatch entries to simulate a wrong pinned hash.
REGISTRY: dict[tuple[str, str], TrackFile] = _entries()


def offline_hint(entry: TrackFile | None = None) -> str:
    what = f" ({entry.local_relpath}, from {entry.public_url()})" if entry is not None else ""
    return (
        "To work offline, set GLC_TRACKS_DIR to a folder holding geojson/<name>.geojson and/or "
        f"tumftm/<name>.csv{what}, or place the file in the cache folder "
        "(GLC_CACHE_DIR), or set GLC_TRACKS_BASE_URL to a reachable mirror with the same layout."
    )


def tracks_dir() -> Path | None:
    value = os.environ.get("GLC_TRACKS_DIR")
    return Path(value).expanduser() if value else None


def cache_root(cache_dir: str | os.PathLike | None = None) -> Path:
    if cache_dir is not None:
        return Path(cache_dir).expanduser()
    env = os.environ.get("GLC_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    import pooch

    return Path(pooch.os_cache("glc-torchrl"))


def sha256_of(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 16), b""):
            h.update(chunk)
    return h.hexdigest()


def _check_hash(path: Path, entry: TrackFile, where: str) -> None:
    got = sha256_of(path)
    if got != entry.sha256:
        raise TrackError(
            f"{path}: SHA-256 {got} does not match the pinned {entry.sha256} for track "
            f"{entry.name!r} ({entry.source}, {where}). Replace the file with the pinned version "
            f"from {entry.public_url()}, or pass verify=False to use it anyway."
        )


def resolve_track_file(
    name: str,
    source: str,
    *,
    cache_dir: str | os.PathLike | None = None,
    allow_download: bool = True,
    base_url: str | None = None,
    verify: bool = True,
) -> Path:
    """Local path of a known track's file, following the module's resolution order."""
    entry = REGISTRY.get((name, source))
    if entry is None:
        have = sorted(s for (n, s) in REGISTRY if n == name)
        if not have:
            raise TrackError(f"unknown track {name!r}; valid names: {', '.join(TRACK_NAMES)}")
        raise TrackError(f"track {name!r} has no {source!r} file; available sources: {', '.join(have)}")

    # 1. local folder
    local = tracks_dir()
    if local is not None:
        path = local / entry.local_relpath
        if path.is_file():
            if verify:
                _check_hash(path, entry, "GLC_TRACKS_DIR")
            return path
        log.debug("%s not in GLC_TRACKS_DIR=%s, trying the cache", entry.local_relpath, local)

    # 2. cache
    cache = cache_root(cache_dir)
    cached = cache / entry.local_relpath
    if cached.is_file():
        if not verify or sha256_of(cached) == entry.sha256:
            return cached
        log.warning("cached %s has a wrong SHA-256; fetching it again", cached)
        cached.unlink()

    # 3. download
    if not allow_download:
        raise TrackError(
            f"track {name!r} ({source}) is not available locally and downloads are disabled "
            f"(looked in GLC_TRACKS_DIR={local} and cache {cache}). " + offline_hint(entry)
        )
    base = base_url if base_url is not None else os.environ.get("GLC_TRACKS_BASE_URL")
    url = base.rstrip("/") + "/" + entry.local_relpath if base else entry.public_url()
    return _download(entry, url, cached)


def _download(entry: TrackFile, url: str, target: Path) -> Path:
    import pooch

    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        path = pooch.retrieve(
            url,
            known_hash=f"sha256:{entry.sha256}",
            fname=target.name,
            path=target.parent,
            downloader=pooch.HTTPDownloader(progressbar=False, timeout=30),
        )
    except ValueError as exc:  # pooch: hash mismatch (file not kept)
        if target.exists() and sha256_of(target) != entry.sha256:
            target.unlink()
        raise TrackError(
            f"download of track {entry.name!r} ({entry.source}) from {url} was refused: the file's "
            f"SHA-256 does not match the pinned {entry.sha256} ({exc}). " + offline_hint(entry)
        ) from exc
    except Exception as exc:  # network: connection refused, DNS, HTTP 404, timeout
        raise TrackError(
            f"could not download track {entry.name!r} ({entry.source}) from {url}: "
            f"{type(exc).__name__}: {exc}. " + offline_hint(entry)
        ) from exc
    return Path(path)
