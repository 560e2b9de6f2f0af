defaults:
  - schema_vehicle
  - _self_
name: tesla_model3
overrides: {}
