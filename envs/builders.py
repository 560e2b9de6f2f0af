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
from envs.track_env import TrackEnv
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
    from envs.track_env import ensure_env_params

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


def _make_mpc_lateral(cfg, env: TrackEnv) -> TensorDictModuleBase:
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


#: controller name -> factory(cfg_controller, env) -> lateral TensorDictModule.
LATERAL_CONTROLLERS: dict[str, Callable[[Any, TrackEnv], TensorDictModuleBase]] = {
    "stanley": lambda cfg, env: make_stanley(cfg.gain_k, cfg.softening_m_s),
    "mpc": _make_mpc_lateral,
}


def make_policy(cfg_controller, env: TrackEnv) -> TensorDictModuleBase:
    name = cfg_controller.name
    if name not in LATERAL_CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; valid controllers: {', '.join(sorted(LATERAL_CONTROLLERS))}")
    lateral = LATERAL_CONTROLLERS[name](cfg_controller, env)
    sp = cfg_controller.speed
    longitudinal = make_pid(sp.kp, sp.ki, sp.kd, env.dt_s, sp.integral_limit, sp.brake_gain)
    return compose(lateral, longitudinal)
