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
hidden_dim: 32
heads: 2
num_layers: 2
out_dim: 16
gvm_bias: null
gvm_frame: null       # global (paper) | body
lr_gvm: 1.0e-3
lr_glc: 1.0e-5         # online rate; 1e-4 went unstable within a Kyalami lap
gvm_epsilon_m: 0.0
online: true
seed: 0
checkpoint: auto       # auto: per-vehicle file in $GLC_CACHE_DIR/checkpoints, made on first use | none | a path
pretrain_track_seed: 1
pretrain_steps: 600
pretrain_gvm_steps: 50
pretrain_glc_steps: 200
pretrain_lr_glc: 1.0e-3
speed:
  kp: 0.5
  ki: 0.1
  kd: 0.0
