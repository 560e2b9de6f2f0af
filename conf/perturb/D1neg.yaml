# @package perturb.D1neg
# D1 with the other sign: a -2.5 deg steering offset from the start.
kind: steer_offset
offset_deg: -2.5
