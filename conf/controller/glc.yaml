# Graph-based Lateral Controller with the Graph Vehicle Model learning online (paper III-IV).
# Without a checkpoint it is pre-trained first on a procedural circuit (never an evaluation track)
# from a dithered Stanley drive at nominal conditions. One Collector frame per step, then the GVM
# and GLC updates.
defaults:
  - schema_glc
  - _self_
name: glc
variant: improved      # paper | lateral | improved (GLC_VARIANTS); the null fields below take its values
error: null           # xy (paper) | lateral; null = the variant's
desired: null         # algorithm1 (paper) | lookahead
lookahead_steps: null
rate_weight: null
horizon_steps: null
steer_rate_limit_rad_s: null  # rad/s: the command moves at most this far per second (straight-through gradient); 0 = off
horizon_loss: null    # end | every_step | closed_loop: where along the H-step GVM rollout the error is taken (closed_loop: the GLC re-evaluated at each predicted state)
rate_reduce: null     # mean | max: the rate term over the rollout's H commands, their mean or each row's largest
feedforward: null     # none | curvature: the command adds atan(wheelbase * curvature) of the reference ...
feedforward_steps: null  # ... this many steps of v*t_s ahead of the car (curvature)
steer_filter_s: null  # s: time constant of a first-order low-pass on the command (the loss's rollout sees it); 0 = off
preview_steps: null   # [n, ...]: G_c's preview nodes, the reference n steps of v*t_s ahead (heading change, curvature); [] = off
hidden_dim: 32
heads: 2
num_layers: 2
out_dim: 16
gvm_bias: null
gvm_frame: null       # global (paper) | body
lr_gvm: 1.0e-5         # online; 3e-4 / 1e-4 jitter the pre-trained GVM behind the bare prior (ARCHITECTURE.md)
lr_glc: 1.0e-5         # online rate; 1e-4 went unstable within a Kyalami lap
gvm_epsilon_m: 0.0
online: true
compile: null          # compiled online step (torch.compile): null = wherever a C++ compiler is found; true | false
seed: 0
checkpoint: auto       # auto: per-vehicle file in $GLC_CACHE_DIR/checkpoints, made on first use | none | a path
# pre-training (envs/pretraining.py) on procedural circuits pretrain_track_seed, +1 (and +2)
pretrain_track_seed: 1
pretrain_steps: 3000            # excitation drive (steps, sines, chirps, holds across speeds): GVM data
pretrain_dither_steps: 600      # dithered Stanley: GVM data and the GLC warm start
pretrain_gvm_steps: 2000        # minibatch Adam steps of the GVM
pretrain_gvm_batch: 256
pretrain_lr_gvm: 1.0e-3
pretrain_finetune_dither_steps: 3000  # then a fine-tune on dithered Stanley laps (procedural circuit +1):
pretrain_finetune_gvm_steps: 1000     #   the excitation fit alone loses to the bare prior on gentle laps
pretrain_finetune_lr_gvm: 3.0e-4
pretrain_glc_steps: 200         # GLC warm start on the recorded dither states (ours)
pretrain_lr_glc: 1.0e-3
pretrain_closed_loop_steps: 1500  # the paper's GLC pre-training: the GLC drives the GVM, learning online
pretrain_closed_loop_lr_glc: 1.0e-5  # the online rate; 1e-4 left the circuit 38 times in 1500 steps
pretrain_plant_steps: 0         # then the deployment loop on the plant, procedural circuit +2 (ours); 0 = off
speed:
  kp: 0.5
  ki: 0.1
  kd: 0.0
