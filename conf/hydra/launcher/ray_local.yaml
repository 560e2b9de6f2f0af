# A local Ray cluster on this machine (pip install -e '.[cluster]'), bound to 127.0.0.1, one CPU
# per job. Ray starts with the sweep and stops after it.
#   python launch/run.py -m hydra/launcher=ray_local perturb=none,D1,D2
# To use a running cluster instead: hydra.launcher.ray.init.address=auto (or ray://host:10001).
# GLC_N_JOBS caps the CPUs Ray may use (default: all cores).
defaults:
  - ray
  - _self_

ray:
  init:
    address: local
    num_cpus: ${oc.decode:${oc.env:GLC_N_JOBS,null}}
    include_dashboard: false
    _node_ip_address: 127.0.0.1
    log_to_driver: true
  remote:
    num_cpus: 1
