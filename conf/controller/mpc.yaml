# Linear time-varying MPC, steering only (paper section V-B-1, Table I), PID on the reference speed.
# Kinematic bicycle of Eq. (1) linearised along the shifted previous optimum; condensed QP in the
# p steering moves, solved by casadi's conic interface (glc_torchrl/controllers/mpc.py).
defaults:
  - schema_mpc
  - _self_
name: mpc
horizon: 40                  # p (at most env.horizon: the reference comes from ref_window)
q_pos: 2.5                   # Q = diag(q_pos, q_pos) on (x, y), k = 1..p-1
qf_pos: 3.5                  # Q_f at k = p
r_steer: 1.0                 # R_d on delta_k
r_rate: 1.0                  # R_d on delta_k - delta_{k-1} (delta_{-1}: the previous command)
steer_limit_rad: 1.0         # |delta| <= 1 rad
steer_rate_limit_rad_s: 0.5  # |delta_k - delta_{k-1}| <= 0.5 rad/s * t_s
solver: qpoases              # osqp | hpipm | qpoases | ipopt (reference), also daqp | proxqp (qrqp: not offered)
solver_options: {}           # merged into the casadi conic options: +controller.solver_options.osqp.eps_abs=1e-5
warm_start: true             # x0 / multipliers from the previous solution shifted by one step
integrator: rk4              # rk4 | euler discretisation of Eq. (1) at t_s
substeps: 1
speed_blend_tau_s: 1.0       # v_k = v_ref,k + (v_meas - v_ref,0) exp(-k t_s / tau)
reference_sampling: arc_length  # arc_length (reference at the predicted arc length) | time (at k t_s)
disturbance_model: none      # none (the paper's) | steer_offset: offset-free MPC (controller=mpc_offset_free)
disturbance_tau_s: 1.0       # time constant of the steering-offset estimate (chosen on procedural circuits)
disturbance_limit_rad: 0.2   # |estimate| <= this
disturbance_max_lat_accel_m_s2: 2.0  # the estimate learns only below this lateral acceleration (no slip)
disturbance_max_steer_rate_rad_s: 0.1  # ... and only while the command is steady (the yaw lags the wheels)
disturbance_command_steps: 2  # the yaw change is compared with the mean command of the last this many steps (the yaw lags)
speed:
  kp: 0.5
  ki: 0.1
  kd: 0.0
