defaults:
  - schema_plant
  - _self_
name: dynamic
