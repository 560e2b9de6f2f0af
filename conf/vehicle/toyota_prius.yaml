defaults:
  - schema_vehicle
  - _self_
name: toyota_prius
overrides: {}
