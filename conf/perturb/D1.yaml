# @package perturb.D1
# The paper's D1: a +2.5 deg steering offset (wheel misalignment) from the start.
kind: steer_offset
offset_deg: 2.5
