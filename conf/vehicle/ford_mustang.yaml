defaults:
  - schema_vehicle
  - _self_
name: ford_mustang
overrides: {}
