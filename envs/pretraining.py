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

``pretrain_learner`` runs the three stages and returns their figures (reported by
``launch/pretrain.py``).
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

__all__ = ["record_excitation", "record_dither", "fit_gvm", "finetune_gvm", "pretrain_glc_closed_loop",
           "pretrain_learner"]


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


def fit_gvm(learner: OnlineGLCLearner, stream: TensorDictBase, steps: int, batch_size: int, seed: int = 0) -> float:
    """``steps`` Adam steps of e_m (the learner's GVM optimiser) on minibatches of ``batch_size``
    transitions drawn (seeded) from ``stream`` (full batch when it is smaller). Returns the final
    full-stream loss."""
    n = int(stream.shape[0])
    g = torch.Generator().manual_seed(int(seed))
    for _ in range(int(steps)):
        batch = stream if batch_size >= n else stream[torch.randint(n, (int(batch_size),), generator=g)]
        learner.train_step("gvm", batch)
    return float(learner.evaluate("gvm", stream)["loss_gvm"][0]) if n else None


def finetune_gvm(learner: OnlineGLCLearner, cfg, plant: Plant, params: TensorDictBase, dt_s: float,
                 dither: TensorDictBase) -> dict[str, float]:
    """Stage 1b (module doc): ``pretrain_finetune_gvm_steps`` minibatch Adam steps, a fresh Adam at
    ``pretrain_finetune_lr_gvm``, on ``dither`` plus ``pretrain_finetune_dither_steps`` transitions
    of a dithered Stanley on procedural circuit ``pretrain_track_seed + 1``. Returns the GVM's and
    the prior's one-step RMSE on those laps after it (``finetune_*``)."""
    steps = int(cfg.pretrain_finetune_gvm_steps)
    if steps <= 0:
        return {"finetune_transitions": 0}
    seed, track_seed = int(cfg.seed), int(cfg.pretrain_track_seed)
    laps = [dither]
    if int(cfg.pretrain_finetune_dither_steps) > 0:
        laps.append(record_dither(plant, params, dt_s, int(cfg.pretrain_finetune_dither_steps),
                                  track_seed=track_seed + 1, seed=seed + 1))
    laps_td = torch.cat(laps) if len(laps) > 1 else laps[0]
    learner.reset_optimizer("gvm", float(cfg.pretrain_finetune_lr_gvm))
    loss = fit_gvm(learner, laps_td, steps, int(cfg.pretrain_gvm_batch), seed=seed)
    m = learner.evaluate("gvm", laps_td)
    return {"finetune_transitions": int(laps_td.shape[0]), "finetune_loss_gvm": loss,
            "finetune_gvm_position_rmse_m": float(m["position_rmse_m"][0]),
            "finetune_prior_position_rmse_m": float(m["prior_position_rmse_m"][0])}


def pretrain_glc_closed_loop(learner: OnlineGLCLearner, params: TensorDictBase, dt_s: float, steps: int, *,
                             track_seed: int, lr_glc: float, seed: int = 0) -> dict[str, float]:
    """The GLC drives the GVM (``GVMPlant``, learner 0's GVM as it is now) on procedural circuit
    ``track_seed`` for ``steps`` steps and learns online after every step, a fresh Adam at
    ``lr_glc`` (GVM frozen). Returns the resets (cars that left the circuit), the laps completed
    and the max / RMS lateral error (m) of the drive."""
    if steps <= 0:
        return {"steps": 0, "resets": 0, "laps": 0, "max_lateral_error_m": None, "rmse_m": None}
    env = _env(track_seed, GVMPlant(learner.gvm), params, dt_s, seed, max_steps=int(steps) + 1)
    policy = compose(make_glc_policy(learner), make_pid(dt_s=dt_s))
    train_gvm = learner.train_gvm
    learner.train_gvm = False
    learner.reset_optimizer("glc", float(lr_glc))
    resets = laps = 0
    d_all: list[float] = []
    try:
        td = env.reset()
        for _ in range(int(steps)):
            td = policy(td)
            td, nxt = env.step_and_maybe_reset(td)
            learner.update(td)
            d_all.append(float(td["next", "lateral_error_m"].abs().max()))
            if bool(td["next", "done"].any()):
                done_lap = bool(td["next", "lap_completed"].any())
                laps += int(done_lap)
                resets += int(not done_lap)
            td = nxt
    finally:
        learner.train_gvm = train_gvm
    d = np.asarray(d_all)
    return {"steps": int(steps), "resets": resets, "laps": laps, "max_lateral_error_m": float(d.max()),
            "rmse_m": float(np.sqrt(np.mean(d * d)))}


def pretrain_learner(learner: OnlineGLCLearner, cfg, plant: Plant, params: TensorDictBase, dt_s: float
                     ) -> dict[str, float]:
    """The three stages of the module doc with the settings of ``controller=glc`` (``cfg``);
    ``params`` [1] nominal. Returns their figures (GVM one-step RMSE vs the prior on the stream)."""
    t0 = time.perf_counter()
    seed, track_seed = int(cfg.seed), int(cfg.pretrain_track_seed)
    parts = []
    if int(cfg.pretrain_steps) > 0:
        parts.append(record_excitation(plant, params, dt_s, int(cfg.pretrain_steps), track_seed=track_seed,
                                       seed=seed))
    dither = record_dither(plant, params, dt_s, int(cfg.pretrain_dither_steps), track_seed=track_seed, seed=seed)
    parts.append(dither)
    stream = torch.cat(parts) if len(parts) > 1 else parts[0]
    learner.reset_optimizer("gvm", float(cfg.pretrain_lr_gvm))
    loss_gvm = fit_gvm(learner, stream, int(cfg.pretrain_gvm_steps), int(cfg.pretrain_gvm_batch), seed=seed)
    m = learner.evaluate("gvm", stream)
    out = {"transitions": int(stream.shape[0]), "loss_gvm": loss_gvm,
           "gvm_position_rmse_m": float(m["position_rmse_m"][0]),
           "prior_position_rmse_m": float(m["prior_position_rmse_m"][0])}
    out.update(finetune_gvm(learner, cfg, plant, params, dt_s, dither))
    learner.reset_optimizer("glc", float(cfg.pretrain_lr_glc))
    for _ in range(int(cfg.pretrain_glc_steps)):  # stage 2: warm start on the recorded states
        learner.train_step("glc", dither)
    cl = pretrain_glc_closed_loop(learner, params, dt_s, int(cfg.pretrain_closed_loop_steps),
                                  track_seed=track_seed + 1, lr_glc=float(cfg.pretrain_closed_loop_lr_glc), seed=seed)
    out.update({f"closed_loop_{k}": v for k, v in cl.items()})
    out["wall_s"] = time.perf_counter() - t0
    return out
