defaults:
  - schema_track
  - _self_
name: montreal
