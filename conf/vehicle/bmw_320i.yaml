defaults:
  - schema_vehicle
  - _self_
name: bmw_320i
overrides: {}
