defaults:
  - schema_track
  - _self_
name: kyalami
