# A seeded circuit of F1 corner sequences, version 2 (glc_torchrl/tracks/procedural_f1.py): the
# spread of corner severity of real circuits (transition curves, hairpins and chicanes down to 10-11 m),
# for tuning: never one of the six scored tracks.
# python launch/run.py track=procedural_f1v2 track.seed=3
# Several in one process: 'run.rows.track=[procedural_f1v2_1,procedural_f1v2_2]'.
defaults:
  - schema_track
  - _self_
seed: 1
name: procedural_f1v2_${.seed}
