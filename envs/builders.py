"""``make_*`` functions: config sections -> the objects of one run.

Each takes the matching config section (a dataclass or DictConfig from ``glc_torchrl.config``) so
that launch scripts read as a list of ``make_*`` calls.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product
from typing import Any, Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from envs.perturbations import apply_perturbations, dirname_of, label_of, rows_from_spec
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


def make_perturbed_params(vehicle: VehicleParams, perturb, batch_size: int) -> TensorDictBase:
    """[B] parameters of ``vehicle`` with the perturbations ``perturb`` stored in ``params["perturb"]``:
    a preset or kind name, a composed ``perturb`` config node, perturbation objects (every row), or a
    sequence of B of those (one condition per row; ``envs.perturbations.rows_from_spec``)."""
    rows = rows_from_spec(perturb, batch_size)  # unknown names and bad settings fail before anything is built
    params = make_params(vehicle, batch_size, dtype=torch.float64)
    return apply_perturbations(params, rows)


@dataclass(frozen=True)
class RowCell:
    """One row of a batched run: its track, vehicle and perturbation (a name, or the run's node)."""

    track: str
    vehicle: str
    perturb: Any
    seed: int | None = None  # the controller's seed (run.rows.seed); None: controller.seed

    @property
    def perturb_label(self) -> str:
        return label_of(self.perturb)

    def dirname(self, i: int) -> str:
        return f"{i}_{self.track}_{dirname_of(self.perturb)}_{self.vehicle}" + ("" if self.seed is None else f"_s{self.seed}")


def row_cells(cfg) -> list[RowCell]:
    """The cells of ``run.rows`` (their product: tracks, then vehicles, then perturbations, then
    seeds; an empty list takes the run's own option); [] when the run is not batched."""
    rows = cfg.run.get("rows") or {}
    tracks, vehicles, perturbs, seeds = (list(rows.get(k) or []) for k in ("track", "vehicle", "perturb", "seed"))
    if not (tracks or vehicles or perturbs or seeds):
        return []
    if tracks and cfg.track.get("path"):
        raise ValueError("run.rows.track takes track names; drop track.path (a track file is one run's track)")
    return [RowCell(str(t), str(v), str(p) if perturbs else cfg.perturb, None if sd is None else int(sd))
            for t, v, p, sd in product(tracks or [cfg.track.name], vehicles or [cfg.vehicle.name], perturbs or [None],
                                       seeds or [None])]


@dataclass
class World:
    """What the env of a run is made of: its tracks and references, each row's track, vehicle and
    perturbations in ``params``; ``cells`` in batched mode (else [])."""

    tracks: list[Track]
    references: list[ReferenceTrajectory]
    row_track: list[int]
    params: TensorDictBase
    vehicles: list[VehicleParams]
    cells: list[RowCell]

    def reference_of(self, row: int) -> ReferenceTrajectory:
        return self.references[self.row_track[row]]


def make_world(cfg) -> World:
    """Tracks, references and the [B] parameters of ``cfg``: one track, vehicle and perturbation for
    ``run.batch_size`` rows, or the cells of ``run.rows`` (one row each)."""
    from omegaconf import OmegaConf

    cells = row_cells(cfg)
    if cells and int(cfg.run.batch_size) not in (1, len(cells)):
        raise ValueError(f"run.rows makes {len(cells)} cells but run.batch_size is {cfg.run.batch_size}; "
                         "leave batch_size at 1 (or equal)")
    names = list(dict.fromkeys(c.track for c in cells)) if cells else [None]
    tracks = [make_track(cfg.track if n is None else OmegaConf.merge(cfg.track, {"name": n})) for n in names]
    references = [make_reference(t, cfg.reference, cfg.env.dt_s) for t in tracks]
    if not cells:
        vehicle = make_vehicle(cfg.vehicle)
        B = int(cfg.run.batch_size)
        return World(tracks, references, [0] * B, make_perturbed_params(vehicle, cfg.perturb, B), [vehicle] * B, [])
    by_name = {n: make_vehicle(OmegaConf.merge(cfg.vehicle, {"name": n})) for n in dict.fromkeys(c.vehicle for c in cells)}
    vehicles = [by_name[c.vehicle] for c in cells]
    params = apply_perturbations(make_params(vehicles, len(cells), dtype=torch.float64),
                                 [rows_from_spec(c.perturb, 1)[0] for c in cells])
    return World(tracks, references, [names.index(c.track) for c in cells], params, vehicles, cells)


def make_env(track: Track | list[Track], reference: ReferenceTrajectory | list[ReferenceTrajectory], plant: Plant,
             params: TensorDictBase, cfg_env, *, max_steps: int | None, seed: int,
             row_track: list[int] | None = None) -> TrackEnv:
    return TrackEnv(
        track, reference, plant, params,
        dt_s=cfg_env.dt_s, horizon=cfg_env.horizon, off_track_margin_m=cfg_env.off_track_margin_m,
        max_steps=max_steps, laps=cfg_env.laps, initial_speed_m_s=cfg_env.initial_speed_m_s,
        start_s_m=cfg_env.start_s_m, seed=seed, row_track=row_track, compile_observation=bool(getattr(cfg_env, "compile", False)),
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
        disturbance_model=cfg.disturbance_model, disturbance_tau_s=cfg.disturbance_tau_s,
        disturbance_limit_rad=cfg.disturbance_limit_rad, disturbance_max_lat_accel_m_s2=cfg.disturbance_max_lat_accel_m_s2,
        disturbance_max_steer_rate_rad_s=cfg.disturbance_max_steer_rate_rad_s,
        disturbance_command_steps=cfg.disturbance_command_steps,
    )


GLC_ERRORS = {"paper": "xy", "xy": "xy", "lateral": "lateral"}
#: the controller.* fields a GLC variant presets (null = the variant's value)
VARIANT_FIELDS = ("error", "desired", "lookahead_steps", "horizon_steps", "rate_weight", "gvm_bias", "gvm_frame",
                  "steer_rate_limit_rad_s", "horizon_loss", "rate_reduce", "feedforward",
                  "feedforward_steps", "steer_filter_s", "preview_steps")


def glc_checkpoint_path(cfg, nominal_params: TensorDictBase, plant_name: str, dt_s: float,
                        vehicle_name: str = "vehicle") -> "Path | None":
    """Where ``controller=glc`` keeps its pre-trained GVM + GLC.

    ``cfg.checkpoint``: ``auto`` (default) -> ``<cache>/checkpoints/glc_<variant>_<vehicle>_<plant>_<hash>.pt``
    in ``$GLC_CACHE_DIR`` (else the user cache), the hash over everything the pre-training depends
    on (network sizes, variant settings, pre-training settings, seed, the nominal vehicle
    parameters, plant, t_s), so a changed setting never loads a stale file; ``none`` -> no file
    (pre-train in memory every run); any other value -> that path.
    """
    import hashlib
    import json
    from pathlib import Path

    from omegaconf import OmegaConf

    from glc_torchrl.tracks.download import cache_root

    spec = "auto" if cfg.checkpoint is None else str(cfg.checkpoint)
    if spec.lower() == "none":
        return None
    if spec.lower() != "auto":
        return Path(spec).expanduser()
    from glc_torchrl.controllers.glc import LATER_SETTING_DEFAULTS, resolve_variant

    c = OmegaConf.to_container(cfg, resolve=True) if not isinstance(cfg, dict) else dict(cfg)
    key = {k: v for k, v in c.items() if k not in ("checkpoint", "online", "compile", "lr_glc", "lr_gvm", "gvm_epsilon_m",
                                                     "speed", "name", *VARIANT_FIELDS)}
    # stage 4 (the deployment loop on the plant) learns at the online rates; off, the key (and the
    # file) is the one from before the stage existed
    if int(key.get("pretrain_plant_steps") or 0) > 0:
        key["online_rates"] = [float(c["lr_gvm"]), float(c["lr_glc"]), float(c.get("gvm_epsilon_m") or 0.0)]
    else:
        key.pop("pretrain_plant_steps", None)
    # the RESOLVED variant settings: a changed preset (GLC_VARIANTS) must not load an old file
    resolved = resolve_variant(c["variant"], **{k: c.get(k) for k in VARIANT_FIELDS})
    key["resolved"] = {k: x for k, x in resolved.items()
                       if not (k in LATER_SETTING_DEFAULTS and x == LATER_SETTING_DEFAULTS[k])}
    key["params"] = {k: [round(float(x), 12) for x in v.reshape(-1).tolist()]
                     for k, v in sorted(nominal_params[:1].items()) if torch.is_tensor(v) and v.is_floating_point()}
    key["plant"], key["dt_s"] = str(plant_name), float(dt_s)
    from glc_torchrl.learning import CHECKPOINT_FORMAT

    key["format"] = CHECKPOINT_FORMAT
    digest = hashlib.sha1(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:12]
    return cache_root() / "checkpoints" / f"glc_{cfg.variant}_{vehicle_name}_{plant_name}_{digest}.pt"


def make_glc_learner(cfg, plant: Plant, nominal_params: TensorDictBase, dt_s: float, *,
                     vehicle_name: str = "vehicle", plant_name: str | None = None):
    """GVM + GLC + ``OnlineGLCLearner`` of ``controller=glc``, pre-trained (Sec. IV) or loaded.

    Returns ``(learner, settings, info)``: ``settings`` is the resolved variant, ``info`` says
    where the weights came from (``{"checkpoint": path or None, "source": "loaded" | "pretrained"}``).
    Pre-training (``envs.pretraining.pretrain_learner``): the GVM on predetermined excitation and
    a dithered Stanley lap, then fine-tuned on dithered laps, then the GLC in the GVM's closed
    loop, on procedural circuits (never an evaluation track) at the nominal parameters; its
    figures are ``info["pretrain"]``. The checkpoint
    (``glc_checkpoint_path``) is written when missing and loaded when present; either way the
    online optimisers start fresh, so a run from a loaded checkpoint equals one that pre-trained.
    A checkpoint of another architecture is a ValueError naming the differing fields.
    """
    learner, v, infos = make_glc_learners(cfg, plant, nominal_params, dt_s, seeds=[int(cfg.seed)],
                                          vehicle_name=vehicle_name, plant_name=plant_name)
    return learner, v, infos[0]


def _with_seed(cfg, seed: int):
    if isinstance(cfg, dict):
        return {**cfg, "seed": int(seed)}
    from omegaconf import OmegaConf

    return OmegaConf.merge(cfg, {"seed": int(seed)})


def make_glc_learners(cfg, plant: Plant, nominal_params: TensorDictBase, dt_s: float, *, seeds: list[int],
                      vehicle_name: str = "vehicle", plant_name: str | None = None):
    """``make_glc_learner`` for several ``controller.seed`` values at once: one learner of
    ``len(seeds)`` learners, learner i that of ``seeds[i]`` (repeats allowed). Each seed has its own
    checkpoint (the file ``controller.seed = seed`` uses); the seeds without one are pre-trained
    together in one batched learner (``pretrain_learner(..., seeds=...)``: learner e as the single
    pre-training of its seed, to rounding) and written one file each. Returns ``(learner, settings,
    infos)``, ``infos[i]`` for ``seeds[i]``."""
    import os

    from glc_torchrl.controllers.glc import FEEDFORWARDS, GraphLateralController, OnlineGLCLearner, resolve_variant
    from glc_torchrl.learning import compiler_available
    from glc_torchrl.models.gvm import GraphVehicleModel

    v = resolve_variant(cfg.variant, **{k: cfg[k] if isinstance(cfg, dict) else getattr(cfg, k)
                                         for k in VARIANT_FIELDS})
    if v["error"] not in GLC_ERRORS:
        raise ValueError(f"glc: unknown error {v['error']!r}; valid: {', '.join(GLC_ERRORS)}")
    if v["feedforward"] not in FEEDFORWARDS:
        raise ValueError(f"glc: unknown feedforward {v['feedforward']!r}; valid: {', '.join(FEEDFORWARDS)}")
    plant_name = plant_name or plant.name
    net = dict(hidden_dim=cfg.hidden_dim, heads=cfg.heads, num_layers=cfg.num_layers, out_dim=cfg.out_dim)
    kw = dict(gvm_epsilon=cfg.gvm_epsilon_m, glc_error=GLC_ERRORS[v["error"]], desired=v["desired"],
              lookahead_steps=float(v["lookahead_steps"]), rate_weight=float(v["rate_weight"]),
              horizon_steps=int(v["horizon_steps"]), steer_rate_limit_rad_s=float(v["steer_rate_limit_rad_s"]),
              horizon_loss=str(v["horizon_loss"]), rate_reduce=str(v["rate_reduce"]),
              feedforward_steps=None if v["feedforward"] == "none" else float(v["feedforward_steps"]),
              steer_filter_s=float(v["steer_filter_s"]))
    compile_step = compiler_available() if cfg.compile is None else bool(cfg.compile)

    def fresh(seed: int) -> OnlineGLCLearner:  # the initial networks of controller.seed = seed
        torch.manual_seed(int(seed))
        gvm = GraphVehicleModel(**net, bias=bool(v["gvm_bias"]), frame=str(v["gvm_frame"]))
        glc = GraphLateralController(**net, preview_steps=v["preview_steps"])
        return OnlineGLCLearner(gvm, glc, dt_s, lr_gvm=cfg.pretrain_lr_gvm, lr_glc=cfg.pretrain_lr_glc,
                                compile=compile_step, **kw)

    unique = list(dict.fromkeys(int(x) for x in seeds))
    learners: dict[int, OnlineGLCLearner] = {}
    infos: dict[int, dict] = {}
    missing = []
    for sd in unique:
        learner = fresh(sd)
        ckpt = glc_checkpoint_path(_with_seed(cfg, sd), nominal_params, plant_name, dt_s, vehicle_name)
        if ckpt is not None and ckpt.is_file():
            try:
                state = torch.load(ckpt, weights_only=False)
            except Exception as e:  # a truncated or foreign file: say which
                raise ValueError(f"glc: cannot read checkpoint {ckpt}: {e}") from None
            try:
                learner.load_state_dict(state, load_optimizers=False)
            except ValueError as e:
                raise ValueError(f"glc: checkpoint {ckpt}: {e}") from None
            learners[sd] = learner
            infos[sd] = {"checkpoint": str(ckpt), "source": "loaded", "pretrain": state.get("pretrain")}
        else:
            missing.append((sd, learner, ckpt))
    if missing:
        from envs.pretraining import pretrain_learner
        from glc_torchrl.results import check_writable_dir

        for _, _, ckpt in missing:
            if ckpt is not None:  # before minutes of pre-training, not after
                check_writable_dir(ckpt.parent, "checkpoint folder",
                                   "; give controller.checkpoint=none (no file), another path, or set GLC_CACHE_DIR")
        nominal = nominal_params[:1].clone()
        if len(missing) == 1:  # one seed: the single learner's pre-training
            sd, batch, _ = missing[0]
            stats = [pretrain_learner(batch, _with_seed(cfg, sd), plant, nominal, dt_s)]
        else:
            batch = OnlineGLCLearner.concat([m[1] for m in missing])
            stats = pretrain_learner(batch, cfg, plant, nominal, dt_s, seeds=[m[0] for m in missing])
        for e, (sd, _, ckpt) in enumerate(missing):
            one = batch if len(missing) == 1 else batch.rows([e])
            learners[sd] = one
            infos[sd] = {"checkpoint": None if ckpt is None else str(ckpt), "source": "pretrained", "pretrain": stats[e]}
            if ckpt is not None:
                ckpt.parent.mkdir(parents=True, exist_ok=True)
                tmp = ckpt.with_name(f".{ckpt.name}.{os.getpid()}.tmp")  # parallel jobs: atomic replace
                torch.save({**one.state_dict(), "pretrain": stats[e]}, tmp)
                os.replace(tmp, ckpt)
    order = [int(x) for x in seeds]
    learner = learners[order[0]] if len(order) == 1 else OnlineGLCLearner.concat([learners[sd] for sd in order])
    # Online learning starts with fresh optimisers at the online rates (same for both sources).
    learner.reset_optimizer("gvm", float(cfg.lr_gvm))
    learner.reset_optimizer("glc", float(cfg.lr_glc))
    return learner, {"variant": cfg.variant, **v}, [infos[sd] for sd in order]


def _make_glc_lateral(cfg, env: TrackEnv, nominal_params: TensorDictBase | None = None,
                      vehicle_name: str = "vehicle", row_seeds: list[int | None] | None = None,
                      **_) -> TensorDictModuleBase:
    """GVM + GLC + online learner (``make_glc_learner``) as the lateral policy of the Collector; with
    B envs, B independent learners, each on its own row: each from these weights, or, with
    ``row_seeds`` (``run.rows.seed``), row i from the networks of ``controller.seed = row_seeds[i]``."""
    from glc_torchrl.controllers.glc import make_glc_policy
    from glc_torchrl.controllers.online import OnlineLearningPolicy

    nominal = nominal_params if nominal_params is not None else env.default_params[:1]
    B = int(env.batch_size[0])
    if row_seeds is not None and any(sd is not None for sd in row_seeds):
        seeds = [int(cfg.seed) if sd is None else int(sd) for sd in row_seeds]
        if len(seeds) != B:
            raise ValueError(f"glc: {len(seeds)} row seeds for {B} env rows")
        learner, v, infos = make_glc_learners(cfg, env.plant, nominal, env.dt_s, seeds=seeds, vehicle_name=vehicle_name)
        info = {"seeds": seeds, "checkpoints": [i["checkpoint"] for i in infos],
                "sources": [i["source"] for i in infos], "source": "+".join(sorted({i["source"] for i in infos})),
                "pretrain": {str(sd): i["pretrain"] for sd, i in zip(seeds, infos)}}
    else:
        learner, v, info = make_glc_learner(cfg, env.plant, nominal, env.dt_s, vehicle_name=vehicle_name)
        if B > 1:
            learner = learner.replicated(B)
    return OnlineLearningPolicy(make_glc_policy(learner), learner, online=bool(cfg.online), settings={**v, **info})


#: controller name -> factory(cfg_controller, env, **context) -> lateral TensorDictModule.
LATERAL_CONTROLLERS: dict[str, Callable[[Any, TrackEnv], TensorDictModuleBase]] = {
    "stanley": lambda cfg, env, **_: make_stanley(cfg.gain_k, cfg.softening_m_s),
    "mpc": _make_mpc_lateral,
    "mpc_offset_free": _make_mpc_lateral,  # the same MPC with disturbance_model=steer_offset
    "glc": _make_glc_lateral,
}


def make_policy(cfg_controller, env: TrackEnv, *, nominal_params: TensorDictBase | None = None,
                vehicle_name: str = "vehicle", row_seeds: list[int | None] | None = None) -> TensorDictModuleBase:
    """Lateral controller + PID. ``nominal_params``: the unperturbed parameters, for controllers
    that pre-train before deployment (GLC); ``vehicle_name`` names their checkpoints; ``row_seeds``:
    the controller seed of each row (``run.rows.seed``; learning controllers only)."""
    name = cfg_controller.name
    if name not in LATERAL_CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; valid controllers: {', '.join(sorted(LATERAL_CONTROLLERS))}")
    lateral = LATERAL_CONTROLLERS[name](cfg_controller, env, nominal_params=nominal_params,
                                        vehicle_name=vehicle_name, row_seeds=row_seeds)
    sp = cfg_controller.speed
    longitudinal = make_pid(sp.kp, sp.ki, sp.kd, env.dt_s, sp.integral_limit, sp.brake_gain)
    return compose(lateral, longitudinal)
