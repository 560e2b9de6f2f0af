# A seeded circuit of F1 corner sequences (hairpins, chicanes, esses, sweepers;
# glc_torchrl/tracks/procedural_f1.py), for tuning: never one of the six scored tracks.
# python launch/run.py track=procedural_f1 track.seed=3
# Several in one process: 'run.rows.track=[procedural_f1_1,procedural_f1_2]'.
defaults:
  - schema_track
  - _self_
seed: 1
name: procedural_f1_${.seed}
