# Stanley at the front axle (paper section V-B-2), PID on the reference speed.
defaults:
  - schema_stanley
  - _self_
name: stanley
gain_k: 1.0
softening_m_s: 0.1
speed:
  kp: 0.5
  ki: 0.1
  kd: 0.0
