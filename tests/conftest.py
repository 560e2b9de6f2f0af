"""Shared fixtures: the shared track folder and small synthetic tracks (fast tests)."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session", autouse=True)
def _private_cache(tmp_path_factory):
    """GLC checkpoints (controller.checkpoint=auto) go to a cache of this test session only."""
    old = os.environ.get("GLC_CACHE_DIR")
    os.environ["GLC_CACHE_DIR"] = str(tmp_path_factory.mktemp("glc_cache"))
    yield
    if old is None:
        os.environ.pop("GLC_CACHE_DIR", None)
    else:
        os.environ["GLC_CACHE_DIR"] = old


#: the GLC's online step eager in the tests (controller.compile=null -> auto, learning.compiler_available):
#: compiling takes minutes; the tests that compile ask for it (tests/test_online_learner.py)
os.environ.setdefault("GLC_COMPILE", "0")

#: torch intra-op threads per test: 1 (small tensors on 2 shared cores: more threads only add
#: contention, ARCHITECTURE.md); GLC_TEST_THREADS=n runs the tests on n threads (make test-portability)
TEST_THREADS = int(os.environ.get("GLC_TEST_THREADS", "1"))


@pytest.fixture(autouse=True)
def _test_threads():
    n = torch.get_num_threads()
    torch.set_num_threads(TEST_THREADS)
    yield
    torch.set_num_threads(n)


def shared_tracks_dir() -> Path:
    env = os.environ.get("GLC_TRACKS_DIR")
    return Path(env) if env else ROOT.parent / "shared" / "tracks"


@pytest.fixture
def tracks_dir(monkeypatch) -> Path:
    d = shared_tracks_dir()
    if not d.is_dir():
        pytest.skip(f"no track folder at {d}")
    monkeypatch.setenv("GLC_TRACKS_DIR", str(d))
    return d


def stadium_arrays(straight_m: float = 150.0, radius_m: float = 40.0, ds_m: float = 0.5):
    """A counter-clockwise stadium: two straights joined by two half circles, sampled every ds."""
    length = 2 * straight_m + 2 * math.pi * radius_m
    n = int(round(length / ds_m))
    s = np.arange(n) * (length / n)
    xy = np.zeros((n, 2))
    heading = np.zeros(n)
    kappa = np.zeros(n)
    a, b = straight_m, straight_m + math.pi * radius_m
    c = 2 * straight_m + math.pi * radius_m
    for i, si in enumerate(s):
        if si < a:  # bottom straight, heading +x
            xy[i] = (si, 0.0); heading[i] = 0.0
        elif si < b:  # right half circle
            phi = (si - a) / radius_m
            xy[i] = (straight_m + radius_m * math.sin(phi), radius_m - radius_m * math.cos(phi))
            heading[i] = phi; kappa[i] = 1.0 / radius_m
        elif si < c:  # top straight, heading -x
            xy[i] = (straight_m - (si - b), 2 * radius_m); heading[i] = math.pi
        else:
            phi = (si - c) / radius_m
            xy[i] = (-radius_m * math.sin(phi), radius_m + radius_m * math.cos(phi))
            heading[i] = math.pi + phi; kappa[i] = 1.0 / radius_m
    return xy, heading, kappa, length


@pytest.fixture(scope="session")
def stadium_track():
    from glc_torchrl.tracks import Track

    xy, heading, kappa, length = stadium_arrays()
    w = np.full(len(heading), 6.0)
    return Track.from_arrays("stadium", xy, heading, kappa, w, w, length_m=length, source="test:stadium")
