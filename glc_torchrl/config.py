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


@dataclass
class TrackConfig:
    name: str = "montreal"  # one of glc_torchrl.tracks.TRACK_NAMES, or a label when `path` is set
    path: Optional[str] = None  # a GeoJSON / TUMFTM CSV / OpenDRIVE file; overrides `name`
    source: str = "auto"  # auto | tumftm | geojson (for named tracks)
    ds_m: float = 1.0  # resampling step of the smoothed centre line
    default_width_m: float = 12.0  # total width where the file has none (GeoJSON)


@dataclass
class VehicleConfig:
    name: str = "tesla_model3"
    # Field overrides of glc_torchrl.vehicles.VehicleParams (e.g. vehicle.overrides.mass_kg=1500);
    # unknown field names are refused.
    overrides: Dict[str, float] = field(default_factory=dict)


@dataclass
class PlantConfig:
    name: str = "dynamic"  # kinematic | dynamic | commonroad_mb
    substeps: int = 0  # integrator substeps per control period; 0 = the plant's default
    compile: bool = False  # torch.compile the batched step (opt-in; compile takes a while)


@dataclass
class PerturbConfig:
    name: str = "none"  # a name of envs.perturbations.PERTURBATIONS


@dataclass
class PIDConfig:
    kp: float = 0.5
    ki: float = 0.1
    kd: float = 0.0
    integral_limit: float = 5.0
    brake_gain: float = 1.0


@dataclass
class ControllerConfig:
    name: str = MISSING
    speed: PIDConfig = field(default_factory=PIDConfig)


@dataclass
class StanleyConfig(ControllerConfig):
    name: str = "stanley"
    gain_k: float = 1.0  # the paper's k
    softening_m_s: float = 0.1  # eps in atan(k e / (v + eps))


@dataclass
class MPCConfig(ControllerConfig):
    """LTV-MPC, steering only (paper V-B-1); see glc_torchrl/controllers/mpc.py."""

    name: str = "mpc"
    horizon: int = 40  # p; at most env.horizon (the reference comes from ref_window)
    q_pos: float = 2.5  # Q = diag(q_pos, q_pos) on (x, y), k = 1..p-1
    qf_pos: float = 3.5  # Q_f at k = p
    r_steer: float = 1.0  # R_d on delta_k
    r_rate: float = 1.0  # R_d on delta_k - delta_{k-1}
    steer_limit_rad: float = 1.0  # |delta| <= 1 rad
    steer_rate_limit_rad_s: float = 0.5  # |delta_k - delta_{k-1}| <= this * t_s
    solver: str = "qpoases"  # osqp | hpipm | qpoases | ipopt (reference) | daqp | qrqp | proxqp
    solver_options: Dict[str, Any] = field(default_factory=dict)  # merged into the casadi conic options
    warm_start: bool = True  # start from the previous solution (and multipliers) shifted by one step
    integrator: str = "rk4"  # rk4 | euler discretisation of Eq. (1) at t_s
    substeps: int = 1
    speed_blend_tau_s: float = 1.0  # v_k = v_ref,k + (v_meas - v_ref,0) exp(-k t_s / tau)
    reference_sampling: str = "arc_length"  # arc_length | time


@dataclass
class EnvConfig:
    dt_s: float = 0.1  # the paper's t_s
    horizon: int = 40  # reference waypoints observed (MPC horizon p)
    off_track_margin_m: float = 1.0
    laps: int = 1
    initial_speed_m_s: Optional[float] = None  # None: start at the reference speed
    start_s_m: float = 0.0


@dataclass
class RunConfig:
    seed: int = 0
    max_steps: Optional[int] = None  # None: three reference lap times
    batch_size: int = 1  # envs in the batch (identical conditions unless a sweep says otherwise)
    # batched mode: one env row per perturbation name (e.g. [none, D1, D2]), each row a cell with its
    # own results in rows/<i>_<name>/ (controllers with online learners keep one learner per row)
    row_perturbs: Optional[List[str]] = None
    # Collector frames per env per iteration: more amortises the Collector's per-iteration cost;
    # online learners that update after every step set 1.
    steps_per_batch: int = 20
    num_threads: int = 1  # torch intra-op threads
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
    perturb: PerturbConfig = MISSING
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
    lookahead_steps: Optional[float] = None  # lookahead = lookahead_steps * v * t_s (desired=lookahead)
    rate_weight: Optional[float] = None  # weight of the steering-rate term in the GLC loss (1/(rad/s)^2)
    horizon_steps: Optional[int] = None  # H: the GLC loss is taken after an H-step GVM rollout (paper: 1)
    hidden_dim: int = 32
    heads: int = 2
    num_layers: int = 2
    out_dim: int = 16  # M, node embedding width
    gvm_bias: Optional[bool] = None  # additive bias channel in the GVM (a steering offset becomes representable)
    gvm_frame: Optional[str] = None  # global (paper: Gamma on x_dot, y_dot) | body (on the car's lon/lat velocity)
    lr_gvm: float = 1e-5  # online; each Adam step on one transition moves the weights by ~lr: 3e-4 and 1e-4
    # left the fine-tuned GVM behind the prior on half the cells tried (ARCHITECTURE.md)
    lr_glc: float = 1e-5  # online; 1e-4 made the GLC unstable within a lap (max steer rate 9.6 rad/s)
    gvm_epsilon_m: float = 0.0  # the paper's gate: update the GVM only when its one-step error exceeds it
    online: bool = True  # online learning while driving (the paper: always on)
    # compile the online step (inductor, C++; about 0.9 ms instead of 4.5 on one core; ~100 s the first
    # time, then cached): equal to the eager step to float rounding; falls back with a warning
    compile: bool = False
    seed: int = 0  # network initialisation
    # auto: a per-vehicle file in $GLC_CACHE_DIR/checkpoints (made on first use, then loaded);
    # none: pre-train in memory every run; a path: load it if it exists, else pre-train and save it
    checkpoint: Optional[str] = "auto"
    # Pre-training (envs/pretraining.py), on procedural circuits pretrain_track_seed (GVM data,
    # GLC warm start) and pretrain_track_seed + 1 (GLC in the GVM's closed loop); never an evaluation track
    pretrain_track_seed: int = 1
    pretrain_steps: int = 3000  # transitions of the predetermined excitation drive (GVM data)
    pretrain_dither_steps: int = 600  # transitions of a dithered Stanley (GVM data, GLC warm start)
    pretrain_gvm_steps: int = 2000  # minibatch Adam steps of the GVM on those transitions
    pretrain_gvm_batch: int = 256
    pretrain_lr_gvm: float = 1e-3
    # then a fine-tune on dithered Stanley laps (ours; envs/pretraining.py: finetune_gvm)
    pretrain_finetune_dither_steps: int = 3000  # transitions on procedural circuit pretrain_track_seed + 1
    pretrain_finetune_gvm_steps: int = 1000  # minibatch Adam steps on those and the dither lap above
    pretrain_finetune_lr_gvm: float = 3e-4
    pretrain_glc_steps: int = 200  # full-batch warm-start steps of the GLC on the recorded dither states (ours)
    pretrain_lr_glc: float = 1e-3
    pretrain_closed_loop_steps: int = 1500  # the paper's: the GLC drives the GVM and learns online
    pretrain_closed_loop_lr_glc: float = 1e-5  # the online rate; 1e-4 left the circuit 38 times in 1500 steps


#: controller name -> schema; later issues add theirs here.
CONTROLLER_SCHEMAS: dict[str, type] = {"stanley": StanleyConfig, "mpc": MPCConfig, "glc": GLCConfig}


def register_configs() -> None:
    cs = ConfigStore.instance()
    cs.store(name="config_schema", node=Config)
    cs.store(group="track", name="schema_track", node=TrackConfig)
    cs.store(group="vehicle", name="schema_vehicle", node=VehicleConfig)
    cs.store(group="plant", name="schema_plant", node=PlantConfig)
    cs.store(group="perturb", name="schema_perturb", node=PerturbConfig)
    cs.store(group="run", name="schema_run", node=RunConfig)
    cs.store(group="logger", name="schema_logger", node=LoggerConfig)
    for name, schema in CONTROLLER_SCHEMAS.items():
        cs.store(group="controller", name=f"schema_{name}", node=schema)


register_configs()
