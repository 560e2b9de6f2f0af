defaults:
  - schema_plant
  - _self_
name: commonroad_mb
