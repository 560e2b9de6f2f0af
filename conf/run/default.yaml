defaults:
  - schema_run
  - _self_
seed: 0
max_steps: null
batch_size: 1
steps_per_batch: 20
num_threads: 1
keep_freed_memory: true  # glibc: keep freed memory mapped for the next step (glc_torchrl/allocator.py)
progress: true
