defaults:
  - schema_vehicle
  - _self_
name: vw_vanagon
overrides: {}
