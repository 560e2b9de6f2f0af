# A seeded procedural circuit (glc_torchrl/tracks/procedural.py), the tuning circuits: settings are
# chosen here, never on the six scored tracks. python launch/run.py track=procedural track.seed=101
# Several in one process: 'run.rows.track=[procedural_101,procedural_102]'.
defaults:
  - schema_track
  - _self_
seed: 101
name: procedural_${.seed}
