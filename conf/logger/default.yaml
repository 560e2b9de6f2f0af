defaults:
  - schema_logger
  - _self_
results_json: true
trace_csv: true
mcap: true
