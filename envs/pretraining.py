"""Pre-training of the GVM and the GLC before deployment (the paper's Sec. IV), on procedural
circuits only (never an evaluation track), at the vehicle's nominal parameters.

1. **GVM.** The plant is driven with predetermined, diverse manoeuvres (``ExcitationDrive``:
   steps, sines, chirps and random holds of the steer across speeds, on top of a Stanley + PID that
   keeps the car on the circuit) plus a gentler dithered Stanley lap; the GVM is fitted to those
   transitions by minibatch Adam on e_m. The paper learns "on the fly" while driving; fitting the
   recorded stream is the same loss on the same data, with several passes.
   **Then a fine-tune on closed-loop laps (ours):** a few Adam steps at a lower rate on dithered
   Stanley laps of two procedural circuits only. Why: SmoothL1 on metres weighs the excitation's
   large errors most, so the fit is best where the prior is worst and biased where driving is
   gentle; frozen, such a GVM lost to the bare prior on every recorded F1 Stanley lap (Kyalami,
   Barcelona, Melbourne, none and D2) on both plants, and after the fine-tune it beat it on all of
   them while keeping most of its gain on the excitation (see ARCHITECTURE.md).
2. **GLC warm start (ours).** A few full-batch steps of e_c through that GVM on the RECORDED states
   of the dithered lap: cheap, and it keeps the first closed-loop steps on the circuit.
3. **GLC in the GVM's closed loop (the paper).** A ``TrackEnv`` whose plant is the GVM itself
   (``envs.plants.gvm.GVMPlant``: X_k is the GVM's own X_hat_k) on a second procedural circuit;
   the GLC drives it and learns online (the deployment loop with the GVM frozen). A car that
   leaves the circuit is reset and the learning goes on.
4. **The deployment loop on the plant (ours, ``pretrain_plant_steps``; off by default).** The GLC
   drives the plant itself on a third procedural circuit and the GVM and the GLC learn online at the
   deployment rates, as they will on the scored laps: the online learning the method relies on,
   spent on a circuit nobody scores before the first lap that is.

``pretrain_learner`` runs the stages and returns their figures (reported by ``launch/pretrain.py``).
"""
from __future__ import annotations

import time

import numpy as np
import torch
from tensordict import TensorDictBase

from envs.plants.base import Plant
from envs.plants.gvm import GVMPlant
from envs.track_env import TrackEnv
from glc_torchrl.controllers import compose, make_pid
from glc_torchrl.controllers.excitation import ExcitationDrive
from glc_torchrl.controllers.glc import OnlineGLCLearner, make_glc_policy
from glc_torchrl.controllers.online import DitheredStanley
from glc_torchrl.reference import build_reference
from glc_torchrl.tracks import generate_procedural_track

__all__ = ["record_excitation", "record_dither", "stack_streams", "fit_gvm", "finetune_gvm",
           "pretrain_glc_closed_loop", "pretrain_on_plant", "pretrain_learner"]


def _env(track_seed: int, plant: Plant, params: TensorDictBase, dt_s: float, seed: int, max_steps: int) -> TrackEnv:
    track = generate_procedural_track(int(track_seed))
    return TrackEnv(track, build_reference(track, dt_s=dt_s), plant, params, dt_s=dt_s, start_s_m=0.0,
                    seed=int(seed), max_steps=int(max_steps))


def record_excitation(plant: Plant, params: TensorDictBase, dt_s: float, steps: int, *, track_seed: int,
                      seed: int = 0) -> TensorDictBase:
    """``steps`` transitions ``[T]`` of ``ExcitationDrive`` on procedural circuit ``track_seed``
    (a car that leaves it is reset and the schedule goes on)."""
    env = _env(track_seed, plant, params, dt_s, seed, max_steps=max(1, int(steps)) + 1)
    drive = ExcitationDrive(int(steps), dt_s, seed=int(seed))
    return env.rollout(int(steps), drive, break_when_any_done=False)[0]


def record_dither(plant: Plant, params: TensorDictBase, dt_s: float, steps: int, *, track_seed: int,
                  seed: int = 0) -> TensorDictBase:
    """``steps`` transitions ``[T]`` of a dithered Stanley + PID (stops early if the car leaves)."""
    env = _env(track_seed, plant, params, dt_s, seed, max_steps=max(1, int(steps)) + 1)
    return env.rollout(int(steps), compose(DitheredStanley(), make_pid(dt_s=dt_s)), break_when_any_done=True)[0]


def stack_streams(streams: list[TensorDictBase]) -> TensorDictBase:
    """One learner's stream ``[T]`` as it is; E learners' streams ``[E, T_max]``, each padded with
    its last transition and ``("collector", "mask")`` False there (the losses skip masked rows, so
    learner e sees exactly its own stream)."""
    if len(streams) == 1:
        return streams[0]
    T = max(int(x.shape[0]) for x in streams)
    out = []
    for x in streams:
        n = int(x.shape[0])
        pad = x[torch.full((T - n,), n - 1, dtype=torch.long)] if T > n else x[:0]
        y = torch.cat([x, pad]) if T > n else x.clone()
        y.set(("collector", "mask"), torch.arange(T) < n)
        out.append(y)
    return torch.stack(out)


def stream_lengths(stream: TensorDictBase, E: int) -> list[int]:
    """The valid transitions of each learner's stream (``stack_streams``)."""
    if E == 1:
        return [int(stream.shape[0])]
    return [int(m.sum()) for m in stream.get(("collector", "mask"))]


def fit_gvm(learner: OnlineGLCLearner, stream: TensorDictBase, steps: int, batch_size: int,
            seed: int | list[int] = 0) -> list[float]:
    """``steps`` Adam steps of e_m (the learner's GVM optimiser) on minibatches of ``batch_size``
    transitions, learner e's drawn from its own stream with a generator seeded ``seed[e]`` (the
    draws of a single learner of that seed); the full stream when one is smaller. Returns each
    learner's final full-stream loss."""
    E = learner.E
    seeds = [int(seed)] * E if isinstance(seed, int) else [int(x) for x in seed]
    lengths = stream_lengths(stream, E)
    gens = [torch.Generator().manual_seed(x) for x in seeds]
    full = batch_size >= min(lengths)
    for _ in range(int(steps)):
        if full:
            batch = stream
        elif E == 1:
            batch = stream[torch.randint(lengths[0], (int(batch_size),), generator=gens[0])]
        else:
            batch = torch.stack([stream[e][torch.randint(n, (int(batch_size),), generator=g)]
                                 for e, (n, g) in enumerate(zip(lengths, gens))])
        learner.train_step("gvm", batch)
    return [float(x) for x in learner.evaluate("gvm", stream)["loss_gvm"]] if min(lengths) else [None] * E


def finetune_gvm(learner: OnlineGLCLearner, cfg, plant: Plant, params: TensorDictBase, dt_s: float,
                 dithers: list[TensorDictBase], seeds: list[int] | None = None) -> list[dict[str, float]]:
    """Stage 1b (module doc): ``pretrain_finetune_gvm_steps`` minibatch Adam steps, a fresh Adam at
    ``pretrain_finetune_lr_gvm``, on learner e's dither lap plus ``pretrain_finetune_dither_steps``
    transitions of a dithered Stanley (seed ``seeds[e] + 1``) on procedural circuit
    ``pretrain_track_seed + 1``. Returns per learner the GVM's and the prior's one-step RMSE on those
    laps after it (``finetune_*``)."""
    steps = int(cfg.pretrain_finetune_gvm_steps)
    seeds = [int(cfg.seed)] if seeds is None else [int(x) for x in seeds]
    if steps <= 0:
        return [{"finetune_transitions": 0} for _ in seeds]
    track_seed = int(cfg.pretrain_track_seed)
    laps = []
    for sd, dither in zip(seeds, dithers):
        parts = [dither]
        if int(cfg.pretrain_finetune_dither_steps) > 0:
            parts.append(record_dither(plant, params, dt_s, int(cfg.pretrain_finetune_dither_steps),
                                       track_seed=track_seed + 1, seed=sd + 1))
        laps.append(torch.cat(parts) if len(parts) > 1 else parts[0])
    laps_td = stack_streams(laps)
    learner.reset_optimizer("gvm", float(cfg.pretrain_finetune_lr_gvm))
    loss = fit_gvm(learner, laps_td, steps, int(cfg.pretrain_gvm_batch), seed=seeds)
    m = learner.evaluate("gvm", laps_td)
    return [{"finetune_transitions": int(x.shape[0]), "finetune_loss_gvm": loss[e],
             "finetune_gvm_position_rmse_m": float(m["position_rmse_m"][e]),
             "finetune_prior_position_rmse_m": float(m["prior_position_rmse_m"][e])} for e, x in enumerate(laps)]


def _drive_online(learner: OnlineGLCLearner, env: TrackEnv, steps: int, *, train_gvm: bool) -> list[dict[str, float]]:
    """The GLC (its learner's E rows) drives ``env`` for ``steps`` steps and the learner updates after
    every step (the GVM too where ``train_gvm``); a car that leaves the circuit is reset and the
    learning goes on. Per learner: the resets, the laps completed and the max / RMS lateral error (m)."""
    E = learner.E
    policy = compose(make_glc_policy(learner), make_pid(dt_s=env.dt_s))
    was = learner.train_gvm
    learner.train_gvm = bool(train_gvm)
    resets, laps = np.zeros(E, dtype=int), np.zeros(E, dtype=int)
    d_all: list[np.ndarray] = []
    try:
        td = env.reset()
        for _ in range(int(steps)):
            td = policy(td)
            td, nxt = env.step_and_maybe_reset(td)
            learner.update(td)
            d_all.append(td["next", "lateral_error_m"].abs().reshape(E).numpy())
            done = td["next", "done"].reshape(E).numpy()
            if done.any():
                lap = td["next", "lap_completed"].reshape(E).numpy()
                laps += done & lap
                resets += done & ~lap
            td = nxt
    finally:
        learner.train_gvm = was
    d = np.stack(d_all)  # [steps, E]
    return [{"steps": int(steps), "resets": int(resets[e]), "laps": int(laps[e]),
             "max_lateral_error_m": float(d[:, e].max()), "rmse_m": float(np.sqrt(np.mean(d[:, e] ** 2)))}
            for e in range(E)]


def _rows(params: TensorDictBase, E: int) -> TensorDictBase:
    return params if E == 1 else params[:1].expand(E).clone()


def _no_drive(E: int) -> list[dict]:
    return [{"steps": 0, "resets": 0, "laps": 0, "max_lateral_error_m": None, "rmse_m": None} for _ in range(E)]


def pretrain_glc_closed_loop(learner: OnlineGLCLearner, params: TensorDictBase, dt_s: float, steps: int, *,
                             track_seed: int, lr_glc: float, seed: int = 0) -> list[dict[str, float]]:
    """Each learner's GLC drives its own GVM (``GVMPlant``, the GVMs as they are now; E learners:
    E rows) on procedural circuit ``track_seed`` for ``steps`` steps and learns online after every
    step, a fresh Adam at ``lr_glc`` (GVM frozen). Returns per learner the resets (cars that left
    the circuit), the laps completed and the max / RMS lateral error (m) of its drive."""
    E = learner.E
    if steps <= 0:
        return _no_drive(E)
    gvms = learner.gvm if E == 1 else [learner.network("gvm", e) for e in range(E)]
    env = _env(track_seed, GVMPlant(gvms), _rows(params, E), dt_s, seed, max_steps=int(steps) + 1)
    learner.reset_optimizer("glc", float(lr_glc))
    return _drive_online(learner, env, steps, train_gvm=False)


def pretrain_on_plant(learner: OnlineGLCLearner, plant: Plant, params: TensorDictBase, dt_s: float, steps: int, *,
                      track_seed: int, lr_gvm: float, lr_glc: float, seed: int = 0) -> list[dict[str, float]]:
    """Stage 4 (ours): the deployment loop on a procedural circuit before any scored lap. Each
    learner's GLC drives ``plant`` (E rows, nominal ``params``) on circuit ``track_seed`` for
    ``steps`` steps, and the GVM and the GLC learn online after every step with fresh Adams at the
    deployment rates ``lr_gvm`` / ``lr_glc``. Returns what ``pretrain_glc_closed_loop`` returns."""
    E = learner.E
    if steps <= 0:
        return _no_drive(E)
    env = _env(track_seed, plant, _rows(params, E), dt_s, seed, max_steps=int(steps) + 1)
    learner.reset_optimizer("gvm", float(lr_gvm))
    learner.reset_optimizer("glc", float(lr_glc))
    return _drive_online(learner, env, steps, train_gvm=True)


def pretrain_learner(learner: OnlineGLCLearner, cfg, plant: Plant, params: TensorDictBase, dt_s: float,
                     seeds: list[int] | None = None) -> dict[str, float] | list[dict[str, float]]:
    """The stages of the module doc with the settings of ``controller=glc`` (``cfg``);
    ``params`` [1] nominal. Returns their figures (GVM one-step RMSE vs the prior on the stream).

    ``seeds``: E learners pre-trained in one process, learner e as a single learner of
    ``controller.seed = seeds[e]`` would be (its data, its minibatch draws; its initial weights are
    the caller's), batched; returns one dict per learner. Without it, one learner of ``cfg.seed``.
    ``cfg.pretrain_plant_steps`` > 0 adds stage 4 (``plant_drive_*`` figures); absent or 0, none."""
    t0 = time.perf_counter()
    single = seeds is None
    seeds = [int(cfg.seed)] if single else [int(x) for x in seeds]
    if len(seeds) != learner.E:
        raise ValueError(f"pretrain: {len(seeds)} seeds for {learner.E} learners")
    track_seed = int(cfg.pretrain_track_seed)
    streams, dithers = [], []
    for sd in seeds:
        parts = []
        if int(cfg.pretrain_steps) > 0:
            parts.append(record_excitation(plant, params, dt_s, int(cfg.pretrain_steps), track_seed=track_seed,
                                           seed=sd))
        dither = record_dither(plant, params, dt_s, int(cfg.pretrain_dither_steps), track_seed=track_seed, seed=sd)
        parts.append(dither)
        dithers.append(dither)
        streams.append(torch.cat(parts) if len(parts) > 1 else parts[0])
    stream = stack_streams(streams)
    learner.reset_optimizer("gvm", float(cfg.pretrain_lr_gvm))
    loss_gvm = fit_gvm(learner, stream, int(cfg.pretrain_gvm_steps), int(cfg.pretrain_gvm_batch), seed=seeds)
    m = learner.evaluate("gvm", stream)
    outs = [{"transitions": int(x.shape[0]), "loss_gvm": loss_gvm[e],
             "gvm_position_rmse_m": float(m["position_rmse_m"][e]),
             "prior_position_rmse_m": float(m["prior_position_rmse_m"][e])} for e, x in enumerate(streams)]
    for out, ft in zip(outs, finetune_gvm(learner, cfg, plant, params, dt_s, dithers, seeds)):
        out.update(ft)
    learner.reset_optimizer("glc", float(cfg.pretrain_lr_glc))
    dither_td = stack_streams(dithers)
    for _ in range(int(cfg.pretrain_glc_steps)):  # stage 2: warm start on the recorded states
        learner.train_step("glc", dither_td)
    cl = pretrain_glc_closed_loop(learner, params, dt_s, int(cfg.pretrain_closed_loop_steps),
                                  track_seed=track_seed + 1, lr_glc=float(cfg.pretrain_closed_loop_lr_glc),
                                  seed=seeds[0])
    plant_steps = int(getattr(cfg, "pretrain_plant_steps", 0) or 0)
    drive = None
    if plant_steps > 0:  # stage 4
        drive = pretrain_on_plant(learner, plant, params, dt_s, plant_steps, track_seed=track_seed + 2,
                                  lr_gvm=float(cfg.lr_gvm), lr_glc=float(cfg.lr_glc), seed=seeds[0])
    wall_s = time.perf_counter() - t0
    for e, out in enumerate(outs):
        out.update({f"closed_loop_{k}": v for k, v in cl[e].items()})
        if drive is not None:
            out.update({f"plant_drive_{k}": v for k, v in drive[e].items()})
        out["wall_s"] = wall_s
        if not single:
            out.update(seed=seeds[e], batched_seeds=list(seeds))
    return outs[0] if single else outs
