defaults:
  - schema_vehicle
  - _self_
name: ford_escort
overrides: {}
