defaults:
  - schema_track
  - _self_
name: sao_paulo
