"""Race-track centre lines: loading (GeoJSON, TUMFTM CSV, OpenDRIVE), smoothing, resolution and
download, procedural circuits and batched Frenet projection.

    from glc_torchrl.tracks import Track, load_track, TRACK_NAMES, TrackError, project, generate_procedural_track

See `io` (file formats, GeoJSON projection), `smoothing` (method, minimum radius bound),
`download` (GLC_TRACKS_DIR -> cache -> pinned download), `frenet`, `procedural` and `procedural_f1`
(circuits of F1 corner sequences, the tuning circuits).
"""

from .download import OFFICIAL_LENGTH_M, TRACK_NAMES, resolve_track_file
from .frenet import project, project_near, wrap_angle
from .io import load_track
from .procedural import generate_procedural_track
from .procedural_f1 import generate_f1_track
from .smoothing import R_MIN_M, STRAIGHT_KAPPA_1_M, curvature_stats
from .track import Track, TrackError

__all__ = [
    "Track",
    "TrackError",
    "TRACK_NAMES",
    "OFFICIAL_LENGTH_M",
    "R_MIN_M",
    "STRAIGHT_KAPPA_1_M",
    "load_track",
    "resolve_track_file",
    "project",
    "project_near",
    "wrap_angle",
    "generate_procedural_track",
    "generate_f1_track",
    "curvature_stats",
]
