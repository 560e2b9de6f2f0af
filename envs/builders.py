"""``make_*`` functions: config sections -> the objects of one run.

Each takes the matching config section (a dataclass or DictConfig from ``glc_torchrl.config``) so
that launch scripts read as a list of ``make_*`` calls.
"""

from __future__ import annotations

from typing import Any, Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from envs.perturbations import apply_perturbations, get_perturbation
from envs.plants import make_plant as _make_plant_by_name
from envs.plants.base import Plant
from envs.track_env import TrackEnv, ensure_env_params
from glc_torchrl.controllers import compose, make_mpc, make_pid, make_stanley
from glc_torchrl.reference import ReferenceTrajectory, SpeedProfileConfig, build_reference
from glc_torchrl.tracks import Track, load_track
from glc_torchrl.vehicles import VehicleParams, get_vehicle, make_params, with_overrides


def make_track(cfg) -> Track:
    spec = cfg.path if cfg.path else cfg.name
    return load_track(spec, source=cfg.source, ds_m=cfg.ds_m, default_width_m=cfg.default_width_m)


def make_reference(track: Track, cfg, dt_s: float) -> ReferenceTrajectory:
    return build_reference(track, SpeedProfileConfig(
        v_max_m_s=cfg.v_max_m_s, a_lat_max_m_s2=cfg.a_lat_max_m_s2, a_long_max_m_s2=cfg.a_long_max_m_s2,
        a_brake_max_m_s2=cfg.a_brake_max_m_s2), dt_s=dt_s)


def make_vehicle(cfg) -> VehicleParams:
    vehicle = get_vehicle(cfg.name)
    overrides = dict(cfg.overrides or {})
    return with_overrides(vehicle, **overrides) if overrides else vehicle


def make_plant(cfg) -> Plant:
    kwargs: dict[str, Any] = {}
    if cfg.substeps:
        kwargs["substeps"] = int(cfg.substeps)
    if cfg.compile:
        kwargs["compile"] = True
    return _make_plant_by_name(cfg.name, **kwargs)


def make_perturbed_params(vehicle: VehicleParams, perturb_name: str, batch_size: int) -> TensorDictBase:
    get_perturbation(perturb_name)  # unknown names fail before anything is built
    params = ensure_env_params(make_params(vehicle, batch_size, dtype=torch.float64))
    return apply_perturbations(params, perturb_name)


def make_env(track: Track, reference: ReferenceTrajectory, plant: Plant, params: TensorDictBase, cfg_env,
             *, max_steps: int | None, seed: int) -> TrackEnv:
    return TrackEnv(
        track, reference, plant, params,
        dt_s=cfg_env.dt_s, horizon=cfg_env.horizon, off_track_margin_m=cfg_env.off_track_margin_m,
        max_steps=max_steps, laps=cfg_env.laps, initial_speed_m_s=cfg_env.initial_speed_m_s,
        start_s_m=cfg_env.start_s_m, seed=seed,
    )


def _make_mpc_lateral(cfg, env: TrackEnv, **_) -> TensorDictModuleBase:
    if cfg.horizon > env.horizon:
        raise ValueError(f"mpc: controller.horizon ({cfg.horizon}) must be <= env.horizon ({env.horizon}), "
                         "the reference waypoints the env provides")
    options = cfg.solver_options
    if options is not None and not isinstance(options, dict):
        from omegaconf import OmegaConf

        options = OmegaConf.to_container(options, resolve=True)
    return make_mpc(
        horizon=cfg.horizon, dt_s=env.dt_s, q_pos=cfg.q_pos, qf_pos=cfg.qf_pos, r_steer=cfg.r_steer,
        r_rate=cfg.r_rate, steer_limit_rad=cfg.steer_limit_rad, steer_rate_limit_rad_s=cfg.steer_rate_limit_rad_s,
        solver=cfg.solver, solver_options=options, warm_start=cfg.warm_start, integrator=cfg.integrator,
        substeps=cfg.substeps, speed_blend_tau_s=cfg.speed_blend_tau_s, reference_sampling=cfg.reference_sampling,
    )


GLC_ERRORS = {"paper": "xy", "lateral": "lateral"}


def _make_glc_lateral(cfg, env: TrackEnv, nominal_params: TensorDictBase | None = None) -> TensorDictModuleBase:
    """GVM + GLC + online learner; pre-trained on a procedural circuit unless a checkpoint exists."""
    from pathlib import Path

    from glc_torchrl.controllers.glc import GraphLateralController, OnlineGLCLearner, make_glc_policy
    from glc_torchrl.controllers.online import DitheredStanley, OnlineLearningPolicy
    from glc_torchrl.models.gvm import GraphVehicleModel
    from glc_torchrl.tracks import generate_procedural_track

    if cfg.error not in GLC_ERRORS:
        raise ValueError(f"glc: unknown error {cfg.error!r}; valid: {', '.join(GLC_ERRORS)}")
    torch.manual_seed(int(cfg.seed))
    net = dict(hidden_dim=cfg.hidden_dim, heads=cfg.heads, num_layers=cfg.num_layers, out_dim=cfg.out_dim)
    gvm = GraphVehicleModel(**net, bias=bool(cfg.gvm_bias))
    glc = GraphLateralController(**net)
    learner = OnlineGLCLearner(gvm, glc, env.dt_s, lr_gvm=cfg.lr_gvm, lr_glc=cfg.pretrain_lr_glc,
                               gvm_epsilon=cfg.gvm_epsilon_m, glc_error=GLC_ERRORS[cfg.error])
    ckpt = Path(cfg.checkpoint) if cfg.checkpoint else None
    if ckpt is not None and ckpt.is_file():
        learner.load_state_dict(torch.load(ckpt, weights_only=False), load_optimizers=False)
    else:
        # Pre-training before deployment, at nominal conditions, never on an evaluation track.
        track = generate_procedural_track(int(cfg.pretrain_track_seed))
        params = (nominal_params if nominal_params is not None else env.default_params[:1]).clone()
        pre_env = TrackEnv(track, build_reference(track, dt_s=env.dt_s), env.plant, params[:1], dt_s=env.dt_s,
                           start_s_m=0.0, seed=int(cfg.seed))
        stream = pre_env.rollout(int(cfg.pretrain_steps), compose(DitheredStanley(), make_pid(dt_s=env.dt_s)),
                                 break_when_any_done=True)
        learner.pretrain(stream, gvm_steps=int(cfg.pretrain_gvm_steps), glc_steps=int(cfg.pretrain_glc_steps))
        if ckpt is not None:
            ckpt.parent.mkdir(parents=True, exist_ok=True)
            torch.save(learner.state_dict(), ckpt)
    for group in learner.opt_glc.param_groups:
        group["lr"] = float(cfg.lr_glc)
    return OnlineLearningPolicy(make_glc_policy(glc, env.dt_s), learner, online=bool(cfg.online))


#: controller name -> factory(cfg_controller, env, **context) -> lateral TensorDictModule.
LATERAL_CONTROLLERS: dict[str, Callable[[Any, TrackEnv], TensorDictModuleBase]] = {
    "stanley": lambda cfg, env, **_: make_stanley(cfg.gain_k, cfg.softening_m_s),
    "mpc": _make_mpc_lateral,
    "glc": _make_glc_lateral,
}


def make_policy(cfg_controller, env: TrackEnv, *, nominal_params: TensorDictBase | None = None
                ) -> TensorDictModuleBase:
    """Lateral controller + PID. ``nominal_params``: the unperturbed parameters, for controllers
    that pre-train before deployment (GLC)."""
    name = cfg_controller.name
    if name not in LATERAL_CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; valid controllers: {', '.join(sorted(LATERAL_CONTROLLERS))}")
    lateral = LATERAL_CONTROLLERS[name](cfg_controller, env, nominal_params=nominal_params)
    sp = cfg_controller.speed
    longitudinal = make_pid(sp.kp, sp.ki, sp.kd, env.dt_s, sp.integral_limit, sp.brake_gain)
    return compose(lateral, longitudinal)
