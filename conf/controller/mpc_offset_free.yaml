# Offset-free MPC (ours, issue 14): the paper's LTV-MPC (controller=mpc) with an integrating input
# disturbance, a steering offset d estimated online from the yaw change; the prediction steers with
# command + d and the steering penalty is on command + d (glc_torchrl/controllers/mpc.py). The MPC a
# control engineer would pick against a steady offset (D1); reported beside the paper's MPC.
defaults:
  - mpc
  - _self_
name: mpc_offset_free
disturbance_model: steer_offset
