"""One run: a controller drives a lap of a track; results.json, trace.csv and run.mcap are written.

    python launch/run.py controller=stanley track=kyalami perturb=D1
    python launch/run.py -m controller=stanley track=montreal,kyalami perturb=none,D1,D2

Reads top to bottom: make_* calls, then the loop (TorchRL's Collector; ``OneFrameDriver`` for online
learners), then the results. ``main`` returns the overall lateral RMSE (m) for sweepers.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import signal
import sys
import threading
import time
import traceback
from pathlib import Path

# `python launch/run.py` puts launch/ first on sys.path; the project root must be importable too.
_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

import hydra  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

import glc_torchrl.config  # noqa: E402,F401  (registers the structured configs)
from envs.builders import make_env, make_perturbed_params, make_plant, make_policy, make_world  # noqa: E402
from envs.perturbations import from_config, label_of  # noqa: E402
from envs.run_checks import check_run_config, group_list_errors  # noqa: E402
from envs.track_env import TERMINATION_REASONS, true_values  # noqa: E402
from glc_torchrl.allocator import FrozenHeap, keep_freed_memory  # noqa: E402
from glc_torchrl.controllers import TimedModule  # noqa: E402
from glc_torchrl.metrics import percentiles_ms, run_metrics  # noqa: E402
from glc_torchrl.validation import ConfigValueError  # noqa: E402
from glc_torchrl.reference import REF_HEADING, REF_X, REF_Y, segment_is_turn  # noqa: E402
from glc_torchrl.results import (  # noqa: E402
    check_fresh_dir, check_writable_dir, write_failure_json, write_results_json, write_trace_csv,
)

#: Errors that are the user's input, reported as one clear line (no traceback).
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, KeyError, FileNotFoundError, OSError)


class RunInterrupted(BaseException):
    """SIGINT or SIGTERM arrived (a BaseException, like KeyboardInterrupt: no library's ``except
    Exception`` swallows it). The run writes what it drove; the process exits with 128 + signum."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


class _SignalGuard:
    """While a lap runs, the first SIGINT or SIGTERM (what SLURM / Ray send) raises RunInterrupted
    in the main thread; after ``defer()`` (the outputs are being written) and after a first signal,
    further ones are only noted: an interrupted write would lose the run. The handlers stay
    installed until the outputs are written, so no second signal finds Python's default handler."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.fired = False
        self.deferred = False
        self._old: dict = {}

    def _handler(self, signum, frame) -> None:
        if self.fired or self.deferred:
            return
        self.fired = True
        raise RunInterrupted(signum)

    def defer(self) -> None:
        self.deferred = True

    def __enter__(self) -> "_SignalGuard":
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handler) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> bool:
        for s, h in self._old.items():
            signal.signal(s, h)
        return False


def run(cfg: DictConfig, out_dir: str | os.PathLike) -> dict:
    """Drive one episode (lap) per env and write the outputs into ``out_dir``; returns results.

    SIGINT / SIGTERM during the lap end it early: the outputs are written with
    ``terminated_reason = "interrupted"`` and ``interrupt_signal`` (the caller exits non-zero). An
    error during the lap also writes what was driven (``terminated_reason = "error"``), then raises.
    """
    check_run_config(cfg)  # every value in range, no inapplicable combination: before any work
    out = check_writable_dir(out_dir)  # refuse an unwritable path before any work
    check_fresh_dir(out)  # and a folder that holds another run's outputs
    torch.manual_seed(cfg.run.seed)
    torch.set_num_threads(max(1, int(cfg.run.num_threads)))
    if cfg.run.keep_freed_memory:
        keep_freed_memory()  # process-wide, glibc only (glc_torchrl/allocator.py)

    world = make_world(cfg)  # tracks, references, rows (batched mode: the cells of run.rows)
    plant = make_plant(cfg.plant)
    env = make_env(world.tracks, world.references, plant, world.params, cfg.env, max_steps=cfg.run.max_steps,
                   seed=cfg.run.seed, row_track=world.row_track)
    policy = TimedModule(make_policy(cfg.controller, env,
                                     nominal_params=make_perturbed_params(world.vehicles[0], "none", 1),
                                     vehicle_name=world.cells[0].vehicle if world.cells else cfg.vehicle.name,
                                     row_seeds=[c.seed for c in world.cells] if world.cells else None))
    learners = [m for m in policy.modules() if callable(getattr(m, "online_update", None))]

    B = env.batch_size[0]
    # Online learners update after every transition, so they are driven one frame at a time by
    # OneFrameDriver; the others by TorchRL's Collector, run.steps_per_batch frames per batch.
    collector = OneFrameDriver(env, policy) if learners else make_collector(env, policy, cfg.run.steps_per_batch)
    # streamed as the lap runs; a batched run writes each row's run.mcap at the end instead
    mcap = _open_mcap(cfg, out, world.tracks[0]) if cfg.logger.mcap and not world.cells else None
    recorder = _Recorder(B, [c.kind for c in env.perturbations],
                         frames_per_flush=cfg.run.steps_per_batch if learners else 1)
    interrupt: RunInterrupted | None = None
    error: Exception | None = None
    # the loop's own parts (the policy times itself; the Collector calls it once before the loop)
    loop_s = {"update": 0.0, "record": 0.0, "first_policy_call": len(policy.times_s)}
    env_compile_before_s = env.compile_s  # the env's compiling in the loop is reported apart
    t_start = time.perf_counter()
    with _SignalGuard() as guard, FrozenHeap() as heap:
        try:
            try:
                with _progress(cfg, max(r.lap_waypoints for r in world.references), len(world.cells)) as bar:
                    for batch in collector:
                        # after the first batch (the env's and the learners' compiling, the Collector's
                        # set-up): what is alive now leaves the cyclic GC's full scans for the lap
                        heap.freeze()
                        t0 = time.perf_counter()
                        for learner in learners:  # the GVM then the GLC learn from this transition
                            learner.online_update(batch)
                        t1 = time.perf_counter()
                        n_new = recorder.add(batch, mcap)
                        bar.update(n_new)
                        loop_s["update"] += t1 - t0
                        loop_s["record"] += time.perf_counter() - t1
                        if recorder.all_done:
                            break
            finally:
                guard.defer()  # from here on a signal is noted, not obeyed: the outputs get written
        except RunInterrupted as e:
            interrupt = e  # keep what was driven so far: it is written below
        except KeyboardInterrupt:  # SIGINT where no handler could be installed (not the main thread)
            interrupt = RunInterrupted(signal.SIGINT)
        except Exception as e:  # noqa: BLE001  (written below, then raised: a failure loses nothing driven)
            error = e
        try:
            collector.shutdown()
        finally:
            try:
                t1 = time.perf_counter()
                recorder.flush(mcap)  # the frames still held: into the MCAP before it closes
                loop_s["record"] += time.perf_counter() - t1
            finally:
                if mcap is not None:
                    mcap.close()
        wall_s = time.perf_counter() - t_start
        loop_s["env_compile"] = env.compile_s - env_compile_before_s
        results = _write_outputs(cfg, out, env, recorder, policy, wall_s, interrupt, error, world, loop_s)
    if error is not None:
        raise error
    return results


def _write_outputs(cfg, out: Path, env, recorder, policy, wall_s, interrupt, error, world, loop_s: dict) -> dict:
    interrupted = interrupt is not None or error is not None
    trace = recorder.trace(row=0)
    results = _results(cfg, env, trace, policy, wall_s, interrupted, world.reference_of(0), loop_s)
    _mark_end(results, trace, interrupt, error)
    _merge_run_stats(results, policy)
    if env.batch_size[0] > 1:
        results["batch"] = [_row_summary(recorder.trace(row=i), env) for i in range(env.batch_size[0])]
    if world.cells:
        return _write_row_cells(cfg, out, env, recorder, policy, wall_s, interrupt, error, world, results, loop_s)
    if cfg.logger.trace_csv:
        write_trace_csv(out / "trace.csv", trace)
    if cfg.logger.results_json:
        write_results_json(out / "results.json", results)
    return results


def _mark_end(results: dict, trace: dict, interrupt, error) -> None:
    """An interrupted or failed lap: the reason, the signal or the error (a lap that completed
    before the signal keeps its own reason)."""
    if interrupt is not None:
        results["interrupt_signal"] = str(interrupt)
    if error is not None and not trace["_done"]:
        results["terminated_reason"] = "error"
        results["error"] = f"{type(error).__name__}: {error}"


def collector_options(env, policy) -> dict:
    """The Collector's options besides its sizes, for ``make_collector`` and benchmarks/bench_lap.py.

    No trajectory ids: nothing here reads them, and their update is part of the Collector's step.
    The env's device for policy, env and storage: without one the Collector strips the device off
    its carrier and the env copies the whole TensorDict onto its device every step. A policy without
    parameters (Stanley, the MPC, a plain callable) has no device to check: say so (trust_policy), or
    the Collector warns on every run."""
    params = getattr(policy, "parameters", None)
    return {"reset_at_each_iter": False, "auto_register_policy_transforms": False, "track_traj_ids": False,
            "device": env.device, "trust_policy": params is None or not any(True for _ in params())}


def make_collector(env, policy, steps_per_batch: int):
    """TorchRL's Collector over ``env``: ``steps_per_batch`` frames of every row per batch, until the
    longest episode can have ended (``env.max_steps``)."""
    from torchrl.collectors import Collector

    B, steps_per_batch = env.batch_size[0], max(1, int(steps_per_batch))
    batches = -(-(env.max_steps + 1) // steps_per_batch)  # ceil: the last batch may run past max_steps
    return Collector(env, policy, frames_per_batch=B * steps_per_batch, total_frames=B * steps_per_batch * batches,
                     **collector_options(env, policy))


class OneFrameDriver:
    """Batches of one frame per row from ``env.step_and_maybe_reset`` and the policy, without a
    Collector: at one frame per batch the Collector stacks every key of the frame into its buffers
    and copies them out again, which costs more than the env step itself (benchmarks/bench_lap.py).
    The same calls in the same order as the Collector's rollout: policy (without autograd), step,
    reset of done rows. A batch is the env's own [B] TensorDict (its consumers, the learners'
    ``read_rows`` and the recorder, read [B] and [B, T] alike): giving it the Collector's [B, 1]
    shape would unsqueeze each of its ~80-100 leaves every step."""

    def __init__(self, env, policy):
        self.env, self.policy = env, policy
        self.frames = env.max_steps + 1

    def __iter__(self):
        td = self.env.reset()
        for _ in range(self.frames):
            with torch.no_grad():
                td = self.policy(td)
            out, td = self.env.step_and_maybe_reset(td)
            yield out

    def shutdown(self) -> None:
        pass


class _Recorder:
    """Keeps each env row's steps up to its first done; logs row 0 to MCAP as it comes."""

    KEYS_ROOT = ("steer_cmd_rad", "throttle", "brake")
    #: the true pose and errors (an observation perturbation changes only what the controller sees)
    KEYS_TRUTH = ("frenet_s_m", "pose", "speed_m_s", "lateral_error_m", "heading_error_rad", "curvature_1_m")
    KEYS_NEXT = ("t_s", "steer_applied_rad", "desired", "terminated_reason", "done")

    def __init__(self, batch: int, perturbation_kinds: list[str] = (), frames_per_flush: int = 1):
        self.batch = batch
        self.kinds = list(perturbation_kinds)  # their weights w(t) per step: trace columns perturb_<kind>
        self.chunks: list[dict[str, np.ndarray]] = []
        self.length = np.full(batch, -1, dtype=np.int64)  # steps kept per row (-1: not done yet)
        self.steps_seen = 0
        #: frames held as tensors before they are converted and logged together: a one-frame batch
        #: (OneFrameDriver, whose frames are fresh tensors) pays the conversion once per this many.
        #: 1 for the Collector, whose batches already hold run.steps_per_batch frames.
        self.frames_per_flush = max(1, int(frames_per_flush))
        self._pending: list[dict[str, torch.Tensor]] = []  # steps_seen - steps_logged frames
        self.steps_logged = 0

    @property
    def all_done(self) -> bool:
        return bool((self.length >= 0).all())

    def add(self, batch, mcap) -> int:
        """``batch``: [B, T] (a Collector's) or [B], one frame per row (``OneFrameDriver``'s)."""
        # one pass over each level's entries (a dict of them costs about what two gets do); a
        # one-frame batch's [B] entries are held as they are and stacked along time at the flush
        root, next_td = dict(batch.items()), batch.get("next")
        nxt, truth_td = dict(next_td.items()), true_values(next_td)
        truth = nxt if truth_td is next_td else dict(truth_td.items())
        frame = {k: root[k] for k in self.KEYS_ROOT}
        frame.update({k: nxt[k] for k in self.KEYS_NEXT})
        frame.update({k: truth[k] for k in self.KEYS_TRUTH})
        if self.kinds:
            weights = nxt["perturb_weight"]
            frame.update({f"perturb_{k}": weights.get(k) for k in self.kinds})
        T = 1 if batch.batch_dims == 1 else frame["t_s"].shape[1]
        done = frame["done"].reshape(self.batch, T)
        if done.any():
            done = done.cpu().numpy()
            for i in range(self.batch):
                if self.length[i] < 0 and done[i].any():
                    self.length[i] = self.steps_seen + int(np.argmax(done[i])) + 1
        self._pending.append(frame)
        self.steps_seen += T
        if self.steps_seen - self.steps_logged >= self.frames_per_flush or self.all_done:
            self.flush(mcap)
        return T

    def flush(self, mcap) -> None:
        """The held frames converted into one chunk and, row 0, logged to ``mcap``."""
        if not self._pending:
            return
        frames, self._pending = self._pending, []
        if frames[0]["t_s"].dim() == 1:  # one frame per row, [B, ...] each: along a new time dimension
            chunk = {k: torch.stack([f[k] for f in frames], dim=1) for k in frames[0]}
        else:  # [B, T, ...] each
            chunk = {k: frames[0][k] if len(frames) == 1 else torch.cat([f[k] for f in frames], dim=1)
                     for k in frames[0]}
        chunk = {k: v.detach().cpu().numpy() for k, v in chunk.items()}
        T = chunk["t_s"].shape[1]
        if mcap is not None:
            _log_chunk(mcap, chunk, 0, self.steps_logged,
                       self.length[0] if self.length[0] >= 0 else self.steps_logged + T)
        self.chunks.append(chunk)
        self.steps_logged += T

    def log_row(self, mcap, row: int) -> None:
        """Row ``row``'s kept steps into ``mcap`` (a batched run's per-row MCAP, written at the end)."""
        self.flush(None)
        seen = 0
        limit = self.length[row] if self.length[row] >= 0 else self.steps_seen
        for chunk in self.chunks:
            _log_chunk(mcap, chunk, row, seen, limit)
            seen += chunk["t_s"].shape[1]

    def trace(self, row: int) -> dict[str, np.ndarray]:
        self.flush(None)
        if not self.chunks:
            return {k: np.zeros(0) for k in ("t", "lateral_error_m")} | {"_empty": True}
        cat = {k: np.concatenate([c[k][row] for c in self.chunks], axis=0) for k in self.chunks[0]}
        n = self.length[row] if self.length[row] >= 0 else self.steps_seen
        cat = {k: v[:n] for k, v in cat.items()}
        is_turn = segment_is_turn(torch.from_numpy(cat["curvature_1_m"])).numpy()
        return {
            "t": cat["t_s"], "s": cat["frenet_s_m"], "x": cat["pose"][:, 0], "y": cat["pose"][:, 1],
            "heading": cat["pose"][:, 2], "v": cat["speed_m_s"], "steer_cmd": cat["steer_cmd_rad"],
            "steer_applied": cat["steer_applied_rad"], "throttle": cat["throttle"], "brake": cat["brake"],
            "lateral_error_m": cat["lateral_error_m"], "curvature": cat["curvature_1_m"],
            "segment": np.where(is_turn, "turn", "straight"),
            **{f"perturb_{k}": cat[f"perturb_{k}"] for k in self.kinds}, "_is_turn": is_turn,
            "_reason": int(cat["terminated_reason"][-1]) if n > 0 else 0,
            "_done": bool(self.length[row] >= 0),
        }


def _log_chunk(mcap, chunk, row: int, first_step: int, limit: int) -> None:
    """Row ``row``'s steps of ``chunk`` (its first is step ``first_step`` of the run) before step ``limit``."""
    for t in range(max(0, min(chunk["t_s"].shape[1], limit - first_step))):
        _log_step(mcap, chunk, row, t)


def _log_step(mcap, chunk, row: int, t: int) -> None:
    pose, desired = chunk["pose"][row, t], chunk["desired"][row, t]
    mcap.log_step(
        float(chunk["t_s"][row, t]),
        ego_x_m=float(pose[0]), ego_y_m=float(pose[1]), ego_heading_rad=float(pose[2]),
        ref_x_m=float(desired[REF_X]), ref_y_m=float(desired[REF_Y]), ref_heading_rad=float(desired[REF_HEADING]),
        controls={"steer_cmd_rad": float(chunk["steer_cmd_rad"][row, t]),
                  "steer_applied_rad": float(chunk["steer_applied_rad"][row, t]),
                  "throttle": float(chunk["throttle"][row, t]), "brake": float(chunk["brake"][row, t])},
        errors={"lateral_error_m": float(chunk["lateral_error_m"][row, t]),
                "heading_error_rad": float(chunk["heading_error_rad"][row, t])},
        extra={"speed_m_s": float(chunk["speed_m_s"][row, t]), "s_m": float(chunk["frenet_s_m"][row, t]),
               **{k: float(v[row, t]) for k, v in chunk.items() if k.startswith("perturb_")}},
    )


def _reason_name(trace: dict, interrupted: bool) -> str:
    if interrupted and not trace["_done"]:
        return "interrupted"
    if not trace["_done"]:
        return "max_steps"
    return TERMINATION_REASONS[trace["_reason"]]


def _row_summary(trace: dict, env) -> dict:
    m = run_metrics(trace["lateral_error_m"], trace["_is_turn"], trace["steer_cmd"], env.dt_s)
    reason = _reason_name(trace, False)
    return {"steps": int(len(trace["t"])), "lap_completed": reason == "lap_completed",
            "terminated_reason": reason, "metrics": m}


def _results(cfg, env, trace, policy, wall_s: float, interrupted: bool, reference, loop_s: dict) -> dict:
    m = run_metrics(trace["lateral_error_m"], trace["_is_turn"], trace["steer_cmd"], env.dt_s)
    steps = int(len(trace["t"]))
    reason = _reason_name(trace, interrupted)
    lap_completed = reason == "lap_completed"
    pol = percentiles_ms(policy.times_s)
    metrics = {
        "overall": m["overall"], "straight": m["straight"], "turn": m["turn"],
        "max_steer_rate_rad_s": m["max_steer_rate_rad_s"],
        "lap_time_s": float(trace["t"][-1]) if lap_completed and steps else None,
        "off_track": reason == "off_track",
        "mean_signed_lateral_error_m": m["mean_signed_lateral_error_m"],
        "mean_signed_lateral_error_second_half_m": m["mean_signed_lateral_error_second_half_m"],
        "reference_lap_time_s": reference.reference_lap_time_s,
    }
    return {
        "track": cfg.track.name, "controller": cfg.controller.name, "perturb": label_of(cfg.perturb),
        "perturbations": [q.describe() for q in from_config(cfg.perturb)],
        "vehicle": cfg.vehicle.name, "plant": cfg.plant.name, "seed": int(cfg.run.seed), "steps": steps,
        "lap_completed": lap_completed, "terminated_reason": reason, "metrics": metrics,
        "timing": {"policy_ms_p50": pol["p50"], "policy_ms_p99": pol["p99"], "wall_s": wall_s,
                   "steps_per_s": steps / wall_s if wall_s > 0 else None, **_loop_timing(policy, wall_s, loop_s)},
        "config": OmegaConf.to_container(cfg, resolve=True),
        "versions": {"python": platform.python_version(), "torch": torch.version.__version__,
                     "torchrl": _version("torchrl"), "tensordict": _version("tensordict")},
    }


def _loop_timing(policy, wall_s: float, loop_s: dict) -> dict:
    """Where the loop's wall time went, in s: the policy's calls, the online learners' updates, the
    recorder (trace, MCAP) and the rest: the env step and what drives it (Collector or OneFrameDriver),
    of which ``env_compile_s`` compiling the env's step (``env.compile``, the first step of a
    process); per env step in ms, the env's compiling left out (it is paid once per process)."""
    in_loop = policy.times_s[int(loop_s["first_policy_call"]):]
    calls, policy_s = len(in_loop), float(sum(in_loop))
    rest_s = wall_s - policy_s - loop_s["update"] - loop_s["record"]
    env_compile_s = float(loop_s.get("env_compile", 0.0))
    per = (lambda v: 1e3 * v / calls) if calls else (lambda v: None)  # noqa: E731
    return {"policy_s": policy_s, "learner_update_s": loop_s["update"], "recorder_s": loop_s["record"],
            "env_and_driver_s": rest_s, "env_compile_s": env_compile_s,
            "env_and_driver_ms_per_step": per(rest_s - env_compile_s),
            "outside_controller_ms_per_step": per(rest_s - env_compile_s + loop_s["record"])}


def _write_row_cells(cfg, out: Path, env, recorder, policy, wall_s, interrupt, error, world, results, loop_s: dict) -> dict:
    """Batched mode: row i is the cell (controller, its track, perturbation and vehicle, plant); its
    results.json and trace.csv go to ``rows/<i>_<track>_<perturb>_<vehicle>/`` as a one-job-per-cell
    run would write them (per-row learner statistics where the policy reports them under
    ``gvm.rows``). The job's results.json is not written (the report reads the rows);
    ``batch_index.json`` lists them."""
    index, cells = [], []
    n = len(world.cells)
    for i, c in enumerate(world.cells):
        trace = recorder.trace(row=i)
        cell = _results(cfg, env, trace, policy, wall_s, interrupt is not None or error is not None,
                        world.reference_of(i), loop_s)
        _mark_end(cell, trace, interrupt, error)
        cell.update(track=c.track, vehicle=c.vehicle, perturb=c.perturb_label,
                    perturbations=[q.describe() for q in from_config(c.perturb)])
        cell["config"]["track"]["name"] = c.track  # the row's track, as its own run's config would say
        if c.seed is not None:  # the row's controller seed (run.rows.seed), as its config would say
            cell["controller_seed"] = c.seed
            cell["config"]["controller"]["seed"] = c.seed
        _merge_run_stats(cell, policy)
        rows = (cell.get("gvm") or {}).get("rows")
        if isinstance(rows, list) and len(rows) == n:
            cell["gvm"] = {**{k: v for k, v in cell["gvm"].items() if k != "rows"}, **rows[i]}
        cell["batched"] = {"row": i, "rows": n, "job_wall_s": wall_s}
        row_dir = out / "rows" / c.dirname(i)
        row_dir.mkdir(parents=True, exist_ok=True)
        if cfg.logger.trace_csv:
            write_trace_csv(row_dir / "trace.csv", trace)
        if cfg.logger.mcap:
            mcap = _open_mcap(cfg, row_dir, world.tracks[world.row_track[i]],
                              {"track": c.track, "vehicle": c.vehicle, "perturb": c.perturb_label})
            try:
                recorder.log_row(mcap, i)
            finally:
                mcap.close()
        write_results_json(row_dir / "results.json", cell)
        cells.append(cell)
        index.append({"row": i, "track": c.track, "vehicle": c.vehicle, "perturb": c.perturb_label, "seed": c.seed,
                      "dir": str(row_dir.relative_to(out)),
                      "terminated_reason": cell["terminated_reason"]})
    write_results_json(out / "batch_index.json", {"rows": index, "wall_s": wall_s,
                                                  "terminated_reason": results["terminated_reason"]})
    results["rows"] = index
    results["cells"] = cells
    return results


def _merge_run_stats(results: dict, policy) -> None:
    """Adds what controllers report about the run: any submodule of the policy with an optional
    ``run_stats() -> dict`` (e.g. the MPC: ``{"mpc": {...}, "timing": {"mpc_solve_ms_p50", ...}}``).
    Dict values are merged into the section of the same name; existing keys are never replaced."""
    for module in policy.modules():
        stats_fn = getattr(module, "run_stats", None)
        if not callable(stats_fn):
            continue
        for key, value in stats_fn().items():
            if isinstance(value, dict) and isinstance(results.get(key), dict):
                for k, v in value.items():
                    results[key].setdefault(k, v)
            else:
                results.setdefault(key, value)


def _version(pkg: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(pkg)
    except PackageNotFoundError:
        return None


def _open_mcap(cfg, out: Path, track, labels: dict | None = None):
    from glc_torchrl.logging import McapRunLogger

    meta = {k: str(v) for k, v in {"track": cfg.track.name, "controller": cfg.controller.name,
                                    "perturb": label_of(cfg.perturb), "vehicle": cfg.vehicle.name,
                                    "plant": cfg.plant.name, "seed": cfg.run.seed, **(labels or {})}.items()}
    return McapRunLogger(out / "run.mcap", track_xy_m=track.xy_m.numpy(),
                         track_width_left_m=track.width_left_m.numpy(),
                         track_width_right_m=track.width_right_m.numpy(), metadata=meta)


class _progress:
    """A tqdm bar on a terminal; elsewhere (a log file, a scheduler's output) one line every
    ``LINE_EVERY_PERCENT`` of the lap instead of a carriage-return update every few steps."""

    LINE_EVERY_PERCENT = 10

    def __init__(self, cfg, total: int, rows: int = 0):
        self.enabled = bool(cfg.run.progress)
        self.total = max(1, int(total))
        # a batched run's rows are the cells of run.rows, not the run's own track and perturbation
        self.desc = (f"{cfg.controller.name} {rows} rows" if rows else
                     f"{cfg.controller.name} {cfg.track.name} {label_of(cfg.perturb)}")
        self.bar = None
        self.done = 0
        self.next_line = self.LINE_EVERY_PERCENT

    def __enter__(self):
        if self.enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, desc=self.desc, unit="step")
        return self

    def update(self, n: int) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(n)
            return
        self.done += n
        percent = 100 * self.done // self.total
        if percent >= self.next_line:
            print(f"{self.desc}: {min(percent, 100)}% of a lap ({min(self.done, self.total)}/{self.total} steps)", file=sys.stderr,
                  flush=True)
            self.next_line = (percent // self.LINE_EVERY_PERCENT + 1) * self.LINE_EVERY_PERCENT

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.close()
        return False


def print_summary(res: dict) -> None:
    m = res["metrics"]
    fmt = lambda v: "n/a" if v is None else f"{v:.4f}"  # noqa: E731
    print(
        f"{res['controller']} on {res['track']} ({res['plant']}, {res['vehicle']}, perturb={res['perturb']}): "
        f"{res['terminated_reason']} after {res['steps']} steps | MLE {fmt(m['overall']['mle_m'])} m, "
        f"RMSE {fmt(m['overall']['rmse_m'])} m (straight {fmt(m['straight']['rmse_m'])}, "
        f"turn {fmt(m['turn']['rmse_m'])}), max steer rate {fmt(m['max_steer_rate_rad_s'])} rad/s, "
        f"lap time {fmt(m['lap_time_s'])} s, policy p50 {fmt(res['timing']['policy_ms_p50'])} ms"
    )
    if isinstance(res.get("mpc"), dict):
        mpc, t = res["mpc"], res["timing"]
        print(f"mpc ({mpc.get('solver')}): solve p50 {fmt(t.get('mpc_solve_ms_p50'))} ms, "
              f"p99 {fmt(t.get('mpc_solve_ms_p99'))} ms, iterations p50 {mpc.get('iterations_p50')}, "
              f"solver failures {mpc.get('solver_failures')}, fallbacks {mpc.get('fallbacks')}")


def run_job(cfg: DictConfig, out_dir: str, *, in_sweep: bool, job_label: str, summary) -> float:
    """``run`` as a Hydra job: errors become one line and ``failure.json``, signals an exit status.

    - a user error (bad value, missing file): ``error: <job>: <what is wrong>``, exit status 2;
    - any other error: the same line and the traceback, exit status 1;
    - SIGINT / SIGTERM: what was driven is written (``terminated_reason: interrupted``), exit
      status 128 + signum (130, 143).

    In a sweep a failed job returns NaN instead of exiting, so that the jobs beside it run and keep
    their outputs (a SystemExit inside a joblib worker ends the whole sweep); the sweep's summary
    (``glc_torchrl.results.SweepSummary``) names it and the sweep exits 1.
    """
    prefix = f"{job_label}: " if job_label else ""
    try:
        list_errors = group_list_errors(HydraConfig.get().overrides.task)
        if list_errors:
            raise ConfigValueError("; ".join(list_errors))
        with _SignalGuard():  # SIGTERM during set-up (pre-training) ends the job as cleanly as SIGINT
            res = run(cfg, out_dir)
    except (RunInterrupted, KeyboardInterrupt) as e:  # before anything was driven
        name = str(e) if isinstance(e, RunInterrupted) else "SIGINT"
        write_failure_json(out_dir, {"status": "interrupted", "error": f"{name} before the lap started",
                                     "job": job_label})
        print(f"error: {prefix}interrupted by {name} before the lap started", file=sys.stderr)
        raise SystemExit(128 + int(getattr(signal.Signals, name))) from None
    except Exception as e:  # noqa: BLE001
        return job_failed(e, out_dir, in_sweep=in_sweep, job_label=job_label)
    for cell in res.get("cells") or [res]:
        summary(cell)
    print(f"outputs: {out_dir}")
    if res.get("interrupt_signal"):
        name = res["interrupt_signal"]
        print(f"error: {prefix}interrupted by {name} after {res['steps']} steps; outputs written", file=sys.stderr)
        raise SystemExit(128 + int(getattr(signal.Signals, name)))
    rmse = res["metrics"]["overall"]["rmse_m"]
    return float("inf") if rmse is None else float(rmse)


def job_failed(e: Exception, out_dir: str, *, in_sweep: bool, job_label: str) -> float:
    """A job's error (call inside its ``except``): ``failure.json`` and one line naming the job; a
    user error exits 2, any other prints its traceback and exits 1; in a sweep it returns NaN so
    the jobs beside it go on. ``GLC_DEBUG=1`` re-raises outside sweeps."""
    user = isinstance(e, USER_ERRORS)
    what = f"{e}" if user else f"{type(e).__name__}: {e}"
    write_failure_json(out_dir, {"status": "failed", "error": what, "error_type": type(e).__name__,
                                 "job": job_label, "traceback": traceback.format_exc()})
    if os.environ.get("GLC_DEBUG") and not in_sweep:  # the full traceback, for developers
        raise e
    print(f"error: {job_label}: {what}" if job_label else f"error: {what}", file=sys.stderr)
    if not user:
        traceback.print_exc()
    elif not in_sweep:
        print("(set GLC_DEBUG=1 for the full traceback)", file=sys.stderr)
    if in_sweep:
        return float("nan")
    raise SystemExit(2 if user else 1) from None


def isolated_job(work, out_dir: str, job_label: str) -> float:
    """Run ``work()`` (a sweep job) in a forked child process and wait for it, so that a job that
    dies (killed, out of memory, a crash in native code) costs only itself: in a joblib worker, a
    dead worker ends the whole sweep and kills its neighbours mid-lap. A dead child leaves
    ``failure.json`` naming the signal; SIGINT / SIGTERM given to this process go to the child, which
    writes its outputs, and its exit status (130 / 143) ends the sweep. Without ``os.fork``
    (Windows) the job runs in this process."""
    if not hasattr(os, "fork") or threading.current_thread() is not threading.main_thread():
        return work()
    sys.stdout.flush()
    sys.stderr.flush()
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: run the job, report its value, never return into the launcher
        os.close(read_fd)
        code, value = 1, float("nan")
        try:
            value, code = work(), 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 1
        except BaseException:  # noqa: BLE001
            traceback.print_exc()
        finally:
            with contextlib.suppress(Exception):
                os.write(write_fd, json.dumps({"value": value}).encode())
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
    os.close(write_fd)

    forwarded: list[int] = []

    def forward(signum, frame):
        forwarded.append(signum)
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signum)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        _, status = os.waitpid(pid, 0)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    with os.fdopen(read_fd, "rb") as f:
        reply = f.read()
    if forwarded and (os.WIFSIGNALED(status) or os.WEXITSTATUS(status) != 0):
        raise SystemExit(128 + int(forwarded[0]))  # the sweep itself was interrupted: stop it
    if os.WIFSIGNALED(status):
        name = signal.Signals(os.WTERMSIG(status)).name
        why = f"the job process died of {name} (killed from outside, out of memory, or a crash in native code)"
        if not (Path(out_dir) / "results.json").exists():
            write_failure_json(out_dir, {"status": "failed", "error": why, "job": job_label})
        print(f"error: {job_label}: {why}", file=sys.stderr)
        return float("nan")
    code = os.WEXITSTATUS(status)
    if code != 0:  # an interrupt (130, 143) or an error the job could not report: stop here too
        raise SystemExit(code)
    try:
        return float(json.loads(reply.decode())["value"])  # json carries NaN and Infinity
    except (ValueError, KeyError, TypeError):
        return float("nan")


def job_context() -> tuple[str, bool, str]:
    """(output folder, in a sweep, a label naming the job: its number and overrides)."""
    from hydra.types import RunMode

    hc = HydraConfig.get()
    in_sweep = hc.mode == RunMode.MULTIRUN
    label = f"job {hc.job.num} ({' '.join(hc.overrides.task)})" if in_sweep else ""
    return hc.runtime.output_dir, in_sweep, label


@hydra.main(version_base=None, config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> float:
    out_dir, in_sweep, label = job_context()

    def work() -> float:
        return run_job(cfg, out_dir, in_sweep=in_sweep, job_label=label, summary=print_summary)

    return isolated_job(work, out_dir, label) if in_sweep else work()


if __name__ == "__main__":
    main()
