# A seeded circuit of F1 corner sequences, version 3 (glc_torchrl/tracks/procedural_f1.py): the
# corner severity and density of real circuits (version 2, with 16-22 motifs and short straights),
# for tuning: never one of the six scored tracks.
# python launch/run.py track=procedural_f1v3 track.seed=3
# Several in one process: 'run.rows.track=[procedural_f1v3_1,procedural_f1v3_2]'.
defaults:
  - schema_track
  - _self_
seed: 1
name: procedural_f1v3_${.seed}
