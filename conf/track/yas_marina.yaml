defaults:
  - schema_track
  - _self_
name: yas_marina
