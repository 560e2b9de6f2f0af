"""Structured configs: the schema of every config group, registered in Hydra's ConfigStore.

Each YAML option in ``conf/<group>/`` extends its group's schema (``defaults: [schema_<x>, _self_]``)
so that a misspelt key is an error at composition time, not a silent default. Experiments in
``conf/experiment/`` are ``# @package _global_`` deltas.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

from glc_torchrl.reference import SpeedProfileConfig
from glc_torchrl.validation import in_range


@dataclass
class TrackConfig:
    name: str = "montreal"  # one of glc_torchrl.tracks.TRACK_NAMES, or a label when `path` is set
    path: Optional[str] = None  # a GeoJSON / TUMFTM CSV / OpenDRIVE file; overrides `name`
    source: str = "auto"  # auto | tumftm | geojson (for named tracks)
    ds_m: float = in_range(1.0, "(0, 20]", "m")  # resampling step of the smoothed centre line
    default_width_m: float = in_range(12.0, "(0, 100]", "m")  # total width where the file has none (GeoJSON)
    seed: Optional[int] = in_range(None, "[0, 4294967294]")  # track=procedural: the circuit's seed (its name is procedural_<seed>)


@dataclass
class VehicleConfig:
    name: str = "tesla_model3"
    # Field overrides of glc_torchrl.vehicles.VehicleParams, added with a leading + on the command line
    # (+vehicle.overrides.mass_kg=1500); unknown names and values outside vehicles.PARAM_RANGES are refused.
    overrides: Dict[str, float] = field(default_factory=dict)


@dataclass
class PlantConfig:
    name: str = "dynamic"  # kinematic | dynamic | commonroad_mb
    substeps: int = in_range(0, "[0, 1000]")  # integrator substeps per control period; 0 = the plant's default
    compile: bool = False  # torch.compile the batched step (opt-in; compile takes a while)


@dataclass
class PIDConfig:
    kp: float = in_range(0.5, "[0, 1000]")
    ki: float = in_range(0.1, "[0, 1000]")
    kd: float = in_range(0.0, "[0, 1000]")
    integral_limit: float = in_range(5.0, "[0, 1e6]")
    brake_gain: float = in_range(1.0, "[0, 1000]")


@dataclass
class ControllerConfig:
    name: str = MISSING
    speed: PIDConfig = field(default_factory=PIDConfig)


@dataclass
class StanleyConfig(ControllerConfig):
    name: str = "stanley"
    gain_k: float = in_range(1.0, "[0, 1000]")  # the paper's k
    softening_m_s: float = in_range(0.1, "[0, 100]", "m/s")  # eps in atan(k e / (v + eps))


@dataclass
class MPCConfig(ControllerConfig):
    """LTV-MPC, steering only (paper V-B-1); see glc_torchrl/controllers/mpc.py."""

    name: str = "mpc"
    horizon: int = in_range(40, "[2, 400]")  # p (the condensed QP needs two moves); at most env.horizon (the reference comes from ref_window)
    q_pos: float = in_range(2.5, "[0, 1e6]")  # Q = diag(q_pos, q_pos) on (x, y), k = 1..p-1
    qf_pos: float = in_range(3.5, "[0, 1e6]")  # Q_f at k = p
    r_steer: float = in_range(1.0, "[0, 1e6]")  # R_d on delta_k
    r_rate: float = in_range(1.0, "[0, 1e6]")  # R_d on delta_k - delta_{k-1}
    steer_limit_rad: float = in_range(1.0, "(0, 1.5707963267948966)", "rad")  # |delta| <= 1 rad
    steer_rate_limit_rad_s: float = in_range(0.5, "(0, 100]", "rad/s")  # |delta_k - delta_{k-1}| <= this * t_s
    solver: str = "qpoases"  # osqp | hpipm | qpoases | ipopt (reference) | daqp | proxqp (all tested; not qrqp)
    solver_options: Dict[str, Any] = field(default_factory=dict)  # merged into the casadi conic options
    warm_start: bool = True  # start from the previous solution (and multipliers) shifted by one step
    integrator: str = "rk4"  # rk4 | euler discretisation of Eq. (1) at t_s
    substeps: int = in_range(1, "[1, 100]")
    speed_blend_tau_s: float = in_range(1.0, "(0, 1000]", "s")  # v_k = v_ref,k + (v_meas - v_ref,0) exp(-k t_s / tau)
    reference_sampling: str = "arc_length"  # arc_length | time
    disturbance_model: str = "none"  # none (the paper's MPC) | steer_offset (offset-free: an estimated steering offset)
    disturbance_tau_s: float = in_range(1.0, "(0, 1000]", "s")  # time constant of the offset estimate (0.5 s lost D2 laps; docs/design_record.md)
    disturbance_limit_rad: float = in_range(0.2, "[0, 1]", "rad")  # |estimated offset| at most this
    disturbance_max_lat_accel_m_s2: float = in_range(2.0, "(0, 1000]", "m/s^2")  # the estimate learns only below this
    disturbance_max_steer_rate_rad_s: float = in_range(0.1, "(0, 1000]", "rad/s")  # ... and while the command changed at most this fast over the last two steps
    disturbance_command_steps: int = in_range(2, "[1, 20]")  # the yaw change is compared with the mean command of this many last steps


@dataclass
class EnvConfig:
    dt_s: float = in_range(0.1, "(0, 1]", "s")  # the paper's t_s
    horizon: int = in_range(40, "[1, 400]")  # reference waypoints observed (MPC horizon p)
    off_track_margin_m: float = in_range(1.0, "[0, 100]", "m")  # beyond the track edge
    laps: int = in_range(1, "[1, 100]")
    initial_speed_m_s: Optional[float] = in_range(None, "[0, 100]", "m/s")  # None: start at the reference speed
    start_s_m: float = in_range(0.0, "[0, 1e6]", "m")  # arc length of the start (wraps around the lap)
    # torch.compile the step: a traceable plant's (kinematic, dynamic) with the observation as one graph,
    # else the observation's geometry (opt-in: ~40-60 s per batch size, then cached)
    compile: bool = False


@dataclass
class RowsConfig:
    """Batched mode: the product of these lists runs as the rows of one env in one process, each row
    a cell with its own results in ``rows/<i>_<track>_<perturb>_<vehicle>/`` (online learners keep
    one learner per row). An empty list takes the run's own option (``track=``, ``vehicle=``, ``perturb=``,
    ``controller.seed``)."""

    track: List[str] = field(default_factory=list)  # track names (glc_torchrl.tracks.TRACK_NAMES)
    vehicle: List[str] = field(default_factory=list)  # vehicle names; controller=glc takes one
    perturb: List[str] = field(default_factory=list)  # presets, kinds, or text specs: friction(scale=0.6)+D1
    seed: List[int] = field(default_factory=list)  # controller.seed per row (learning controllers: the GLC's networks
    #   and pre-training); rows/<i>_<track>_<perturb>_<vehicle>_s<seed>/; seeds without a checkpoint pre-train in one batch


@dataclass
class RunConfig:
    seed: int = in_range(0, "[0, 4294967295]")
    max_steps: Optional[int] = in_range(None, "[1, 10000000]")  # None: three reference lap times
    batch_size: int = in_range(1, "[1, 65536]")  # envs in the batch (identical conditions unless a sweep says otherwise)
    rows: RowsConfig = field(default_factory=RowsConfig)
    # Collector frames per env per iteration: more amortises the Collector's per-iteration cost;
    # online learners that update after every step set 1.
    steps_per_batch: int = in_range(20, "[1, 100000]")
    num_threads: int = in_range(1, "[1, 1024]")  # torch intra-op threads
    # glibc: freed memory stays mapped for the next step's buffers (glc_torchrl/allocator.py; a third
    # of a compiled B = 4096 env step was page faults without it)
    keep_freed_memory: bool = True
    progress: bool = True


@dataclass
class LoggerConfig:
    results_json: bool = True
    trace_csv: bool = True
    mcap: bool = True


@dataclass
class Config:
    controller: Any = MISSING
    track: TrackConfig = MISSING
    vehicle: VehicleConfig = MISSING
    plant: PlantConfig = MISSING
    # perturbations (envs/perturbations): a kind's settings at the top (perturb=friction
    # perturb.scale=0.6) and / or preset entries by name (perturb=[D1,D2]); checked by envs.run_checks
    perturb: Dict[str, Any] = field(default_factory=dict)
    run: RunConfig = MISSING
    logger: LoggerConfig = MISSING
    reference: SpeedProfileConfig = field(default_factory=SpeedProfileConfig)
    env: EnvConfig = field(default_factory=EnvConfig)


@dataclass
class GLCConfig(ControllerConfig):
    """GLC with the GVM learning online (paper III, IV); see glc_torchrl/controllers/glc.py."""

    name: str = "glc"
    # a named preset of the fields below that are left null (glc_torchrl.controllers.glc.GLC_VARIANTS):
    # paper (faithful), lateral, improved (default); an explicit field overrides the preset
    variant: str = "improved"
    # xy: the paper's x-y error Y_d - D X_hat; lateral: only its component along the path normal
    # (with the x-y error the GLC saturates and leaves the track here; ARCHITECTURE.md)
    error: Optional[str] = None
    desired: Optional[str] = None  # algorithm1 (the paper's Y_d) | lookahead (interpolated v*t_s ahead)
    lookahead_steps: Optional[float] = in_range(None, "[0, 100]")  # lookahead = lookahead_steps * v * t_s (desired=lookahead)
    rate_weight: Optional[float] = in_range(None, "[0, 1e6]")  # weight of the steering-rate term in the GLC loss (1/(rad/s)^2)
    horizon_steps: Optional[int] = in_range(None, "[1, 100]")  # H: the GLC loss is taken after an H-step GVM rollout (paper: 1)
    # the GLC's command moves at most this fast (rad/s; a hard limit, straight-through gradient, models/glc.py); 0 = off (paper)
    steer_rate_limit_rad_s: Optional[float] = in_range(None, "[0, 100]")
    # end: the error after the H-step rollout | every_step: at each of its H steps | closed_loop: at each
    # step of a rollout that evaluates the GLC again at each predicted state
    horizon_loss: Optional[str] = None
    # mean: the rate term averages the rollout's H steering rates | max: it takes each row's largest
    rate_reduce: Optional[str] = None
    # none (paper) | curvature: the command adds the kinematic steer atan(l kappa) of the reference
    # curvature feedforward_steps steps of v*t_s ahead of the car (models/glc.py)
    feedforward: Optional[str] = None
    feedforward_steps: Optional[float] = in_range(None, "[0, 100]")
    # time constant (s) of a first-order low-pass on the GLC's command (models/glc.py); 0 = off (paper)
    steer_filter_s: Optional[float] = in_range(None, "[0, 10]")
    # G_c sees the road ahead: one preview node per n, the reference point n steps of v*t_s ahead
    # (its heading change and curvature; models/graphs.py); [] = none (paper). Each n > 0; the
    # env's reference window ends 40 waypoints ahead (points past it are clamped to its end)
    preview_steps: Optional[List[float]] = None
    hidden_dim: int = in_range(32, "[1, 4096]")
    heads: int = in_range(2, "[1, 64]")
    num_layers: int = in_range(2, "[1, 64]")
    out_dim: int = in_range(16, "[1, 4096]")  # M, node embedding width
    gvm_bias: Optional[bool] = None  # additive bias channel in the GVM (a steering offset becomes representable)
    gvm_frame: Optional[str] = None  # global (paper: Gamma on x_dot, y_dot) | body (on the car's lon/lat velocity)
    lr_gvm: float = in_range(1e-5, "[0, 1]")  # online; each Adam step on one transition moves the weights by ~lr: 3e-4 and 1e-4
    # left the fine-tuned GVM behind the prior on half the cells tried (ARCHITECTURE.md)
    lr_glc: float = in_range(1e-5, "[0, 1]")  # online; 1e-4 made the GLC unstable within a lap (max steer rate 9.6 rad/s)
    gvm_epsilon_m: float = in_range(0.0, "[0, 100]", "m")  # the paper's gate: update the GVM only when its one-step error exceeds it
    online: bool = True  # online learning while driving (the paper: always on)
    # compile the online step (torch.compile, inductor's C++ backend): null = wherever a C++ compiler
    # is found; equal to the eager step to float rounding; falls back to eager with a warning
    compile: Optional[bool] = None
    seed: int = in_range(0, "[0, 4294967295]")  # network initialisation
    # auto: a per-vehicle file in $GLC_CACHE_DIR/checkpoints (made on first use, then loaded);
    # none: pre-train in memory every run; a path: load it if it exists, else pre-train and save it
    checkpoint: Optional[str] = "auto"
    # Pre-training (envs/pretraining.py), on procedural circuits pretrain_track_seed (GVM data,
    # GLC warm start) and pretrain_track_seed + 1 (GLC in the GVM's closed loop); never an evaluation track
    pretrain_track_seed: int = in_range(1, "[0, 4294967294]")
    pretrain_steps: int = in_range(3000, "[1, 10000000]")  # transitions of the predetermined excitation drive (GVM data)
    pretrain_dither_steps: int = in_range(600, "[1, 10000000]")  # transitions of a dithered Stanley (GVM data, GLC warm start)
    pretrain_gvm_steps: int = in_range(2000, "[0, 10000000]")  # minibatch Adam steps of the GVM on those transitions
    pretrain_gvm_batch: int = in_range(256, "[1, 1000000]")
    pretrain_lr_gvm: float = in_range(1e-3, "[0, 1]")
    # then a fine-tune on dithered Stanley laps (ours; envs/pretraining.py: finetune_gvm)
    pretrain_finetune_dither_steps: int = in_range(3000, "[1, 10000000]")  # transitions on procedural circuit pretrain_track_seed + 1
    pretrain_finetune_gvm_steps: int = in_range(1000, "[0, 10000000]")  # minibatch Adam steps on those and the dither lap above
    pretrain_finetune_lr_gvm: float = in_range(3e-4, "[0, 1]")
    pretrain_glc_steps: int = in_range(200, "[0, 10000000]")  # full-batch warm-start steps of the GLC on the recorded dither states (ours)
    pretrain_lr_glc: float = in_range(1e-3, "[0, 1]")
    pretrain_closed_loop_steps: int = in_range(1500, "[0, 10000000]")  # the paper's: the GLC drives the GVM and learns online
    pretrain_closed_loop_lr_glc: float = in_range(1e-5, "[0, 1]")  # the online rate; 1e-4 left the circuit 38 times in 1500 steps
    # then the deployment loop before any scored lap (ours): the GLC drives the run's plant on procedural
    # circuit pretrain_track_seed + 2 for this many steps, the GVM and the GLC learning online at lr_gvm /
    # lr_glc (envs/pretraining.py: pretrain_on_plant); 0 = off (the paper)
    pretrain_plant_steps: int = in_range(0, "[0, 10000000]")


#: controller name -> schema; later issues add theirs here.
CONTROLLER_SCHEMAS: dict[str, type] = {"stanley": StanleyConfig, "mpc": MPCConfig, "mpc_offset_free": MPCConfig,
                                       "glc": GLCConfig}


def register_configs() -> None:
    cs = ConfigStore.instance()
    cs.store(name="config_schema", node=Config)
    cs.store(group="track", name="schema_track", node=TrackConfig)
    cs.store(group="vehicle", name="schema_vehicle", node=VehicleConfig)
    cs.store(group="plant", name="schema_plant", node=PlantConfig)
    cs.store(group="run", name="schema_run", node=RunConfig)
    cs.store(group="logger", name="schema_logger", node=LoggerConfig)
    for name, schema in CONTROLLER_SCHEMAS.items():
        cs.store(group="controller", name=f"schema_{name}", node=schema)


register_configs()
