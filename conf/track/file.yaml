# Any track file: python launch/run.py track=file track.path=/some/circuit.xodr
defaults:
  - schema_track
  - _self_
name: file
path: null  # required: launch/run.py refuses track=file without it
