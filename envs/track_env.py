"""TorchRL env: a batch of B cars, each on its track, each following its time-parameterised reference.

The env is stateless in TorchRL's sense: everything a step needs (plant state, unwrapped progress,
step count, the previous command, the physical parameters ``params``) travels in the TensorDict,
so a perturbation is an edit of ``td["params", ...]`` and partial resets only rewrite their rows.
See ARCHITECTURE.md for the key contract and the data flow of one step.
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from envs.perturbations import PERTURB_KEY, PerturbationError, kinds_in, weight
from envs.plants.base import Plant
from glc_torchrl.reference import REF_COLUMNS, ReferenceTrajectory
from glc_torchrl.models.bicycle import STEER_LIMIT_RAD
from glc_torchrl.models.graphs import body_points_world, wheel_offsets_body
from glc_torchrl.tracks import Track, project, project_near, wrap_angle

#: ``td["terminated_reason"]`` codes.
TERMINATION_REASONS = ("running", "lap_completed", "off_track", "non_finite", "max_steps")
RUNNING, LAP_COMPLETED, OFF_TRACK, NON_FINITE, MAX_STEPS = range(5)

#: Order of the four wheel nodes in ``wheels_xy_m`` / ``wheels_sd_m``.
WHEEL_ORDER = ("front_left", "front_right", "rear_left", "rear_right")

#: ``td["truth", k]``: the true values of observed quantities that an observation perturbation can
#: change (the metrics, the trace and the MCAP read these). Only an env with an observation kind
#: holds them; in any other the observed values are the true ones, and six leaves fewer a frame
#: save the Collector, step_mdp and the compiled step a few percent of a step (docs/results/env_speed.md).
TRUTH_KEYS = ("pose", "speed_m_s", "frenet_s_m", "lateral_error_m", "heading_error_rad", "curvature_1_m")


def true_values(td: TensorDictBase) -> TensorDictBase:
    """Where ``TRUTH_KEYS`` are read from: ``td["truth"]`` if the env that made ``td`` has an
    observation perturbation, else ``td`` itself (its observation is the truth)."""
    return td.get("truth", td)


#: observed keys computed from the measured pose / speed (the rest: from the plant's true state)
MEASURED_KEYS = ("pose", "speed_m_s", "wheels_xy_m", "wheels_heading_rad", "wheels_sd_m", "frenet_s_m",
                 "lateral_error_m", "heading_error_rad", "front_lateral_error_m", "front_heading_error_rad",
                 "curvature_1_m", "ref_speed_m_s")


class TrackEnv(EnvBase):
    """B cars on their tracks driven by a ``plant``, observed in the paper's terms.

    Args:
        track: the closed centre line, or several (a mixed batch: ``row_track`` says whose each row is).
        reference: the time-parameterised reference (``glc_torchrl.reference.build_reference``), one
            per track.
        plant: a plant of ``envs.plants`` (kinematic, dynamic, commonroad_mb).
        params: parameter TensorDict with batch [B] (``glc_torchrl.vehicles.make_params``, then
            perturbations applied); reset rows start from these unless the reset TensorDict
            carries its own ``params``.
        dt_s: control period (the paper's t_s = 0.1 s).
        horizon: reference waypoints in ``ref_window`` (the MPC horizon p = 40).
        off_track_margin_m: terminated when |d| exceeds the half width on that side plus this.
        max_steps: truncation (None: three reference lap times).
        laps: laps to complete before ``lap_completed``.
        initial_speed_m_s: start speed; None starts at the reference speed (a flying start).
        start_s_m: arc length of the start.
        row_track: [B] index into ``track`` of each row (several tracks; default: all rows on the first).
        compile_observation: run the observation's geometry (Frenet projection of the car's six points, what the
            track and the reference say there) through ``torch.compile`` (one fused kernel per track;
            ~20 s to compile per batch size, cached by inductor across runs); the same maths eagerly
            where compiling fails. Pays off for long runs and large batches.
    """

    batch_locked = True
    #: the env's float dtype. A class attribute, not an instance one: saving a compiled step pickles the
    #: env's guard state, and torch 2.13's guard pickler writes an untracked instance attribute as
    #: missing, the global torch.float64 object with it, and that file then fails to load
    dtype = torch.float64
    #: the plant's outputs the observation takes as they are, and those an observation perturbation
    #: measures (class attributes: a compiled function saved to disk cannot read module globals)
    plant_keys_seen = ("yaw_rate_rad_s", "steer_rad")
    plant_keys_measured = ("x_m", "y_m", "heading_rad", "speed_m_s")

    def __init__(
        self,
        track: Track,
        reference: ReferenceTrajectory,
        plant: Plant,
        params: TensorDictBase,
        *,
        dt_s: float = 0.1,
        horizon: int = 40,
        off_track_margin_m: float = 1.0,
        max_steps: int | None = None,
        laps: int = 1,
        initial_speed_m_s: float | None = None,
        start_s_m: float = 0.0,
        seed: int | None = None,
        device: str | torch.device = "cpu",
        row_track: Sequence[int] | None = None,
        compile_observation: bool = False,
    ):
        if params.batch_dims != 1:
            raise ValueError(f"params must have batch_size [B], got {tuple(params.batch_size)}")
        super().__init__(device=device, batch_size=params.batch_size)
        self.tracks = list(track) if isinstance(track, (list, tuple)) else [track]
        self.references = list(reference) if isinstance(reference, (list, tuple)) else [reference]
        if len(self.references) != len(self.tracks):
            raise ValueError(f"got {len(self.tracks)} tracks and {len(self.references)} references; one each")
        B = params.batch_size[0]
        rows = torch.zeros(B, dtype=torch.int64) if row_track is None else torch.as_tensor(list(row_track), dtype=torch.int64)
        if rows.shape != (B,) or (B and (int(rows.min()) < 0 or int(rows.max()) >= len(self.tracks))):
            raise ValueError(f"row_track must give each of the {B} rows an index into the {len(self.tracks)} tracks, "
                             f"got {list(row_track) if row_track is not None else None}")
        #: [B] the track of each row; rows of one track are stepped together (``_by_track``)
        self.row_track = rows.to(device)
        self._groups = [(i, torch.nonzero(rows == i).reshape(-1).to(device)) for i in range(len(self.tracks))
                        if bool((rows == i).any())]
        self.plant = plant
        self.default_params = params.clone().to(self.device)
        #: the perturbation kinds of this env's rows (``params["perturb"]``), in the order they act
        self.perturbations = kinds_in(self.default_params)
        self._dynamics_kinds = [c for c in self.perturbations if c.channel == "dynamics"]
        self._observation_kinds = [c for c in self.perturbations if c.channel == "observation"]
        self._action_kinds = [c for c in self.perturbations if c.channel == "action"]
        self.dt_s = float(dt_s)
        self.horizon = int(horizon)
        self.off_track_margin_m = float(off_track_margin_m)
        self.laps = int(laps)
        #: [B] lap length of each row's track (m)
        self.lap_length_m = torch.tensor([self.tracks[int(i)].length_m for i in rows], dtype=self.dtype, device=device)
        slowest = max(self.references[i].reference_lap_time_s for i, _ in self._groups) if self._groups else 0.0
        self.max_steps = int(max_steps) if max_steps is not None else int(
            3 * slowest * self.laps / self.dt_s) + 100
        self.initial_speed_m_s = initial_speed_m_s
        self.start_s_m = float(start_s_m)
        # the episode's limits as tensors: a compiled step takes them as inputs, so another max_steps,
        # start or margin reuses the compiled graph (python numbers would be baked into it). [1], not
        # 0-d: dynamo reads a 0-d input as a Python number and traces the step a second time
        self._lap_end_m = self.start_s_m + self.laps * self.lap_length_m
        self._max_steps = torch.tensor([self.max_steps], dtype=torch.int64, device=device)
        self._off_track_margin_m = torch.tensor([self.off_track_margin_m], dtype=self.dtype, device=device)
        self._memory_template = self._initial_memory(self.default_params)
        # (not ``compile``: EnvBase takes that keyword for torch.compile of the whole step_and_maybe_reset)
        self.observation_compiled = bool(compile_observation)
        #: ``_measure_math`` (eager) or its compiled version: the only place the geometry runs
        self._measure = self._measure_math
        #: a ``traceable`` plant's step and the observation as one compiled graph (None: separate calls)
        self._fused = None
        self._plant_keys = frozenset(plant.param_keys)
        if self.observation_compiled:
            from glc_torchrl.compiling import MaybeCompiled

            self._build_lookup_tables()

            key, source_of = self._compile_key()
            self._measure = MaybeCompiled(self._measure_math, self._measure_math, "env observation",
                                          cache_key=key, source_of=source_of)
            if plant.traceable and not plant.needs_observation:
                self._fused = MaybeCompiled(self._transition_math, self._transition_math, "env step",
                                            cache_key=key, source_of=source_of)
        self._make_spec()
        self._generator = torch.Generator(device="cpu")
        self._set_seed(seed)

    def _build_lookup_tables(self) -> None:
        """Builds the tracks' and references' lazily made lookup tables (the Frenet search's padded
        vertex tables and the like) by one eager observation of the start, before anything is traced:
        a compiled function guards on them, so it is traced, saved and loaded with them in place
        whatever ran before it in the process (traced without them, its file failed to load in a
        process that had them, and the other way round, and the step compiled again)."""
        B = self.batch_size[0]
        zeros = torch.zeros(B, dtype=self.dtype, device=self.device)
        start = zeros + self.start_s_m
        self._measure_math(zeros, zeros, zeros, zeros, zeros, *self._body(self.default_params), start)
        self._reference_ahead(start)

    def _compile_key(self) -> tuple[str, tuple]:
        """What the compiled step depends on beyond its inputs (``MaybeCompiled``'s ``cache_key`` and
        ``source_of``): a second process with an equal key loads the compiled functions from disk
        instead of tracing them again. The settings the trace bakes in (batch, t_s, horizon, laps,
        rows per track), the tracks, references, plant and perturbation kinds (their numbers and
        tensors, ``structure_digest``), and the source of ``envs`` besides ``glc_torchrl``'s."""
        from glc_torchrl.compiling import structure_digest

        import envs

        groups = [(i, idx.tolist()) for i, idx in self._groups]
        digest = structure_digest(self.tracks, self.references, self.plant, self.perturbations, groups,
                                  sorted(self._plant_keys))
        key = repr((type(self).__qualname__, tuple(self.batch_size), self.dt_s, self.horizon, self.laps,
                    str(self.device), digest))
        return key, (self, self.plant, *self.perturbations, envs)

    @property
    def compile_s(self) -> float:
        """Seconds this env has spent compiling so far (the first call of each compiled function,
        ``compile_observation``); 0 when nothing compiled."""
        return float(sum(getattr(f, "compile_s", None) or 0.0 for f in (self._fused, self._measure)))

    # ------------------------------------------------------------------ specs
    def _make_spec(self) -> None:
        B = self.batch_size
        f64 = dict(dtype=self.dtype, device=self.device)
        scalar = lambda: Unbounded(shape=B, **f64)  # noqa: E731
        def composite_like(td: TensorDictBase) -> Composite:
            return Composite({k: composite_like(v) if isinstance(v, TensorDictBase)
                              else Unbounded(shape=v.shape, dtype=v.dtype, device=self.device) for k, v in td.items()},
                             shape=B, device=self.device)

        extra = {}
        if self.perturbations:
            # per kind its weight w(t) at the observation's time, and the memory of action kinds
            extra["perturb_weight"] = Composite({c.kind: scalar() for c in self.perturbations}, shape=B,
                                                device=self.device)
        if self._memory_template is not None:
            extra["perturb_memory"] = composite_like(self._memory_template)
        self.observation_spec = Composite(
            pose=Unbounded(shape=(*B, 3), **f64),  # x_m, y_m, heading_rad at the centre of the wheelbase
            speed_m_s=scalar(),
            yaw_rate_rad_s=scalar(),
            steer_applied_rad=scalar(),
            prev_steer_cmd_rad=scalar(),
            wheels_xy_m=Unbounded(shape=(*B, 4, 2), **f64),
            wheels_heading_rad=Unbounded(shape=(*B, 4), **f64),
            wheels_sd_m=Unbounded(shape=(*B, 4, 2), **f64),  # (s_w - s, d_w - d) per wheel
            frenet_s_m=scalar(),
            lateral_error_m=scalar(),
            heading_error_rad=scalar(),
            front_lateral_error_m=scalar(),
            front_heading_error_rad=scalar(),
            curvature_1_m=scalar(),
            ref_speed_m_s=scalar(),
            ref_window=Unbounded(shape=(*B, self.horizon, len(REF_COLUMNS)), **f64),
            desired=Unbounded(shape=(*B, len(REF_COLUMNS)), **f64),
            progress_s_m=scalar(),
            t_s=scalar(),
            step_count=Unbounded(shape=B, dtype=torch.int64, device=self.device),
            terminated_reason=Unbounded(shape=B, dtype=torch.int64, device=self.device),
            lap_completed=Binary(n=1, shape=(*B, 1), dtype=torch.bool, device=self.device),
            plant_state=Unbounded(shape=(*B, self.plant.state_dim), **f64),
            **extra,
            shape=B,
            device=self.device,
        )
        if self._observation_kinds:  # the true values of the observed keys, specified as those are
            self.observation_spec["truth"] = Composite({k: self.observation_spec[k].clone() for k in TRUTH_KEYS},
                                                       shape=B, device=self.device)
        # The physical parameters are an input the env reads, not something a step produces: TorchRL's
        # state spec. A step does not write them into "next"; step_mdp carries the root's forward
        # (a third fewer leaves per frame for step_mdp and the Collector); reset returns them.
        self.state_spec = Composite(params=composite_like(self.default_params), shape=B, device=self.device)
        self.action_spec = Composite(
            steer_cmd_rad=Bounded(-STEER_LIMIT_RAD, STEER_LIMIT_RAD, shape=B, **f64),
            throttle=Bounded(0.0, 1.0, shape=B, **f64),
            brake=Bounded(0.0, 1.0, shape=B, **f64),
            shape=B,
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(*B, 1), **f64)
        self.done_spec = Composite(
            done=Binary(n=1, shape=(*B, 1), dtype=torch.bool, device=self.device),
            terminated=Binary(n=1, shape=(*B, 1), dtype=torch.bool, device=self.device),
            truncated=Binary(n=1, shape=(*B, 1), dtype=torch.bool, device=self.device),
            shape=B,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(int(seed) if seed is not None else torch.seed() % (2**63))

    # ------------------------------------------------------------------ reset
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        # Fresh values for every row; TorchRL's reset keeps the rows whose "_reset" is False.
        B = self.batch_size[0]
        if tensordict is not None and "params" in tensordict.keys():
            # The caller's params (e.g. a perturbation edit) are the start condition.
            params = tensordict.get("params").clone()
            if [c.kind for c in kinds_in(params)] != [c.kind for c in self.perturbations]:
                raise PerturbationError(
                    f"reset params hold the perturbation kinds {[c.kind for c in kinds_in(params)]}, the env was "
                    f"built for {[c.kind for c in self.perturbations]}; build an env for those rows")
        else:
            params = self.default_params.clone()
        s0 = torch.full((B,), self.start_s_m, dtype=self.dtype, device=self.device)
        start = self._by_track(lambda track, ref, s: {**track.sample(s), "v": ref.speed(s)}, s0)
        pose = torch.stack([start["x_m"], start["y_m"], start["heading_rad"]], dim=-1)
        if self.initial_speed_m_s is None:
            speed = start["v"]
        else:
            speed = torch.full((B,), float(self.initial_speed_m_s), dtype=self.dtype, device=self.device)
        zeros = torch.zeros(B, dtype=self.dtype, device=self.device)
        state = self.plant.initial_state(pose, speed, self._plant_params(params, zeros))
        # Progress is the unwrapped arc length, from the start's s: the reference waypoints are laid
        # out from s = 0 over more than two laps, so a start anywhere on the lap has them ahead.
        progress = s0.clone()
        steps = torch.zeros(B, dtype=torch.int64, device=self.device)
        start_end = {"reason": torch.zeros(B, dtype=torch.int64, device=self.device)}
        # one tensor each: TorchRL may write a done flag in place
        start_end.update({k: torch.zeros(B, 1, dtype=torch.bool, device=self.device)
                          for k in ("lap_completed", "terminated", "truncated", "done")})
        out = self._observe(state, params, progress, zeros, steps, zeros, start_end, self._initial_memory(params),
                            prev_s=s0)
        out.set("params", params)
        return out

    # ------------------------------------------------------------------ step
    def _step(self, td: TensorDictBase) -> TensorDictBase:
        # the root's entries in one pass (a dict of them costs about what two gets do)
        root = dict(td.items())
        params = root.get("params")
        if params is None:
            raise KeyError("TrackEnv.step: the TensorDict has no 'params' (a state key the step reads but does "
                           "not write into 'next'); step the root that torchrl.envs.utils.step_mdp makes of the "
                           "last step, not td['next']")
        state = root["plant_state"]
        step_count = root["step_count"]
        # one [B, 3] command: [B] entries from a policy may be views of any stride, a new stride recompiles
        command = torch.stack([root["steer_cmd_rad"], root["throttle"], root["brake"]], dim=-1)
        kind_p = {c.kind: dict(self._kind_params(params, c.kind).items()) for c in self.perturbations}
        memory = self._memory_dicts(root.get("perturb_memory"))
        # the dynamics channel: the plant's parameters at the step's time and at the observation's
        plant_params = obs_params = params
        if self._dynamics_kinds:
            plant_params = self._plant_params(params, step_count.to(self.dtype) * self.dt_s)
            obs_params = self._observed_params(params, step_count + 1)
        body = self._body(params)
        prev_s = true_values(td).get("frenet_s_m")
        progress_prev = root["progress_s_m"]
        t_prev = root["t_s"]
        if self._fused is not None:
            plant_inputs = self._plant_inputs(plant_params)
            obs_inputs = plant_inputs if obs_params is plant_params else self._plant_inputs(obs_params)
            out = self._fused(state.reshape(-1), command.reshape(-1), step_count, t_prev, kind_p, memory,
                              plant_inputs, obs_inputs, *body, progress_prev, prev_s)
        else:
            if self.plant.needs_observation:
                plant_step = lambda s, a, p: self.plant.step(s, a, p, self.dt_s, observation=td)  # noqa: E731
            else:
                plant_step = lambda s, a, p: self.plant.step(s, a, p, self.dt_s)  # noqa: E731
            out = self._transition(plant_step, self._measure, state, command, step_count, t_prev, kind_p, memory,
                                   plant_params, obs_params, body, progress_prev, prev_s)
        new_state, o, true, progress, ahead, end, steer_cmd, steps, t, new_memory, weights = out
        return self._assemble(new_state, o, true, progress, ahead, params, t, steps, steer_cmd, body, end,
                              self._memory_td(new_memory), weights)

    def _transition(self, plant_step, measure, state, command, step_count, t_prev, kind_p, memory, plant_params,
                    obs_params, body, progress_prev, prev_s):
        """One step's tensor maths, the command [B, 3] to the termination: the action channel,
        ``plant_step(state, action, plant_params)``, the finite check, the true observation
        (``measure``), the termination and the kinds' weights. Both paths of ``_step`` run it."""
        steps, steer_cmd, action, new_memory = self._action_math(command, step_count, kind_p, memory)
        new_state, finite = self._keep_finite(plant_step(state, action, plant_params), state)
        o, true, progress, ahead = self._true_observation(new_state, obs_params, body, progress_prev, prev_s, measure)
        end = self._termination(progress, true, finite, steps)
        # only what ``_assemble`` reads (the half widths are the termination's): each output of the
        # compiled step costs microseconds a call
        o = {k: o[k] for k in self.plant_keys_seen + (self.plant_keys_measured if self._observation_kinds else ())}
        true = {k: v for k, v in true.items() if k not in ("width_left_m", "width_right_m")}
        return (new_state, o, true, progress, ahead, end, steer_cmd, steps, t_prev + self.dt_s, new_memory,
                self._weights(kind_p, steps))

    def _transition_math(self, state, command, step_count, t_prev, kind_p, memory, plant_inputs, obs_inputs,
                         wheelbase, track_front, track_rear, progress_prev, prev_s):
        """``_transition`` for a ``traceable`` plant (``plant.step_tensors``, ``_measure_math``), which
        ``compile_observation`` runs as one compiled graph (``_fused``). Tensors and dicts of tensors in
        and out, ``state`` and ``command`` flattened."""
        B = self.batch_size[0]
        plant_step = lambda s, a, p: self.plant.step_tensors(s, a, p, self.dt_s)  # noqa: E731
        return self._transition(plant_step, self._measure_math, state.view(B, -1), command.view(B, 3), step_count,
                                t_prev, kind_p, memory, plant_inputs, obs_inputs, (wheelbase, track_front, track_rear),
                                progress_prev, prev_s)

    def _keep_finite(self, new_state, state):
        # A non-finite plant state ends the episode; its rows keep the last finite state so the
        # TensorDict stays usable and nothing computed before is lost.
        finite = self.plant.is_finite(new_state)
        return torch.where(finite.unsqueeze(-1), new_state, state), finite

    def _termination(self, progress, true, finite, steps) -> dict:
        """Lap done, off track (|d| past the half width on its side plus the margin), non-finite,
        truncated; the ``terminated_reason`` code and the reward -d^2. The flags [B, 1], as the
        TensorDict holds them (``reason`` [B])."""
        lap_done = progress >= self._lap_end_m
        d = true["lateral_error_m"]
        half_width = torch.where(d >= 0, true["width_left_m"], true["width_right_m"])
        off_track = d.abs() > half_width + self._off_track_margin_m
        non_finite = ~finite
        terminated = lap_done | off_track | non_finite
        truncated = (steps >= self._max_steps) & ~terminated
        reason = torch.where(truncated, MAX_STEPS, torch.zeros_like(steps) + RUNNING)
        reason = torch.where(lap_done, LAP_COMPLETED, reason)
        reason = torch.where(off_track, OFF_TRACK, reason)
        reason = torch.where(non_finite, NON_FINITE, reason)
        return {"lap_completed": lap_done.unsqueeze(-1), "terminated": terminated.unsqueeze(-1),
                "truncated": truncated.unsqueeze(-1), "done": (terminated | truncated).unsqueeze(-1),
                "reason": reason, "reward": -(d * d).unsqueeze(-1)}

    # ------------------------------------------------------------------ perturbation channels
    def _kind_params(self, params: TensorDictBase, kind: str) -> TensorDictBase:
        return params.get((PERTURB_KEY, kind))

    def _initial_memory(self, params: TensorDictBase) -> TensorDictBase | None:
        mem = {}
        for c in self._action_kinds:
            m = c.initial_memory(self._kind_params(params, c.kind), self.dt_s)
            if m:
                mem[c.kind] = m
        out = self._memory_td(mem)
        template = getattr(self, "_memory_template", None)
        if template is not None and any(out.get(k).shape != template.get(k).shape
                                        for k in template.keys(True, True)):
            raise PerturbationError("reset params need a longer perturbation memory (e.g. a longer actuator "
                                    "delay) than the env was built for; build the env with those params")
        return out

    def _action_math(self, command, step_count, kind_p, memory):
        """The command [B, 3] (steer, throttle, brake) clamped to the action spec's bounds, then the
        action channel at the step's time, ``step_count`` t_s. Returns the step's number, the clamped
        steering command, the plant's action [B, 3] and the action kinds' new memory."""
        command = command.to(self.dtype)
        steer_cmd = command[:, 0].clamp(-STEER_LIMIT_RAD, STEER_LIMIT_RAD)
        throttle = command[:, 1].clamp(0.0, 1.0)
        brake = command[:, 2].clamp(0.0, 1.0)
        steer, new_memory = self._steer_path(steer_cmd, kind_p, step_count.to(self.dtype) * self.dt_s, memory)
        return step_count + 1, steer_cmd, torch.stack([steer, throttle, brake], dim=-1), new_memory

    def _steer_path(self, steer_cmd, kind_p, t_s, memory):
        """Action channel: the kinds act on the steering command in their ``order``. ``kind_p`` and
        ``memory``: per kind a dict of [B, ...] tensors; returns the passed command and the new memory."""
        new_memory = {}
        for c in self._action_kinds:
            p = kind_p[c.kind]
            steer_cmd, mem = c.apply(steer_cmd, p, weight(p, t_s), dict(memory.get(c.kind, {})), self.dt_s)
            if mem:
                new_memory[c.kind] = mem
        return steer_cmd, new_memory

    def _act(self, steer_cmd, params, t_s, memory):
        """``_steer_path`` on TensorDicts: ``params`` and ``memory`` (None or ``perturb_memory``) in,
        the passed command and the new ``perturb_memory`` (None without action memory) out."""
        kind_p = {c.kind: self._kind_params(params, c.kind) for c in self._action_kinds}
        steer, new_memory = self._steer_path(steer_cmd, kind_p, t_s, self._memory_dicts(memory))
        return steer, self._memory_td(new_memory)

    @staticmethod
    def _memory_dicts(memory: TensorDictBase | None) -> dict:
        return {} if memory is None else {k: dict(memory.get(k).items()) for k in memory.keys()}

    def _memory_td(self, memory: dict) -> TensorDictBase | None:
        """``perturb_memory`` of the action kinds' memory dicts; None without any (no kind keeps one)."""
        if not memory:
            return None
        B = self.batch_size
        return TensorDict({k: TensorDict(v, batch_size=B, device=self.device) for k, v in memory.items()},
                          batch_size=B, device=self.device)

    def _weights(self, kind_p: dict, steps: torch.Tensor) -> dict:
        """Per kind its weight w(t) at the observation's time, step ``steps`` times t_s."""
        t = steps.to(self.dtype) * self.dt_s
        return {kind: weight(p, t) for kind, p in kind_p.items()}

    def _observed_params(self, params, steps):
        """The plant's parameters at the observation's time, step ``steps`` times t_s."""
        return self._plant_params(params, steps.to(self.dtype) * self.dt_s) if self._dynamics_kinds else params

    def _plant_params(self, params, t_s):
        """Dynamics channel: the parameters the plant sees at ``t_s`` (the controller keeps ``params``)."""
        kinds = self._dynamics_kinds
        if not kinds:
            return params
        plant_params = params.clone()
        for c in kinds:
            p = self._kind_params(params, c.kind)
            c.apply(plant_params, p, weight(p, t_s))
        return plant_params

    # ------------------------------------------------------------------ helpers
    def _by_track(self, fn: Callable, *rows: torch.Tensor) -> dict:
        """``fn(track, reference, *rows)`` (a dict of row-first tensors) for every row on its own track:
        one call for the rows of each track, merged back into batch order."""
        if len(self._groups) == 1:
            i, _ = self._groups[0]
            return fn(self.tracks[i], self.references[i], *rows)
        out: dict = {}
        for i, idx in self._groups:
            part = fn(self.tracks[i], self.references[i], *[r.index_select(0, idx) for r in rows])
            for k, v in part.items():
                if k not in out:
                    out[k] = v.new_empty((self.batch_size[0], *v.shape[1:]))
                out[k].index_copy_(0, idx, v)
        return out

    def _geometry(self, x, y, psi, wheelbase, track_front, track_rear, prev_s) -> dict:
        """Frenet coordinates of CW, the front axle and the four wheels of cars at (x, y, psi), each
        on its row's track, and what the track and the reference say at CW's s."""
        zero = torch.zeros_like(wheelbase)
        # Points projected together: CW, front axle, FL, FR, RL, RR.
        cw_axle = torch.stack([torch.stack([zero, zero], dim=-1), torch.stack([0.5 * wheelbase, zero], dim=-1)], dim=-2)
        offsets = torch.cat([cw_axle, wheel_offsets_body(wheelbase, track_front, track_rear)], dim=-2)
        pts = body_points_world(x, y, psi, offsets)  # [B, 6, 2]
        g = self._by_track(self._project, pts, x, y, prev_s)
        half_lap = 0.5 * self.lap_length_m.unsqueeze(-1)
        ds_w = torch.remainder(g["s_w"] - g["s_cw"].unsqueeze(-1) + half_lap, 2 * half_lap) - half_lap
        g["wheels_sd"] = torch.stack([ds_w, g["d_w"] - g["d_cw"].unsqueeze(-1)], dim=-1)
        g["pts"] = pts
        return g

    @staticmethod
    def _project(track: Track, reference: ReferenceTrajectory, pts, x, y, prev_s) -> dict:
        # CW is searched in a window around its last s (a car moves a few metres per step); the
        # other five points are rigid offsets of CW, so their foot points lie next to
        # s_cw + (offset . path tangent) and only need the exact local projection.
        s_cw, d_cw, h_cw = project(track, pts[:, 0], prev_s, window_m=15.0)
        along = (pts[:, 1:, 0] - x.unsqueeze(-1)) * torch.cos(h_cw).unsqueeze(-1) \
            + (pts[:, 1:, 1] - y.unsqueeze(-1)) * torch.sin(h_cw).unsqueeze(-1)
        s_o, d_o, h_o = project_near(track, pts[:, 1:], s_cw.unsqueeze(-1) + along)
        at_s = track.sample(s_cw)
        return {"s_cw": s_cw, "d_cw": d_cw, "d_front": d_o[:, 0], "s_w": s_o[:, 1:], "d_w": d_o[:, 1:],
                "ref_heading": torch.cat([h_cw.unsqueeze(-1), h_o[:, :1]], dim=-1),
                "curvature_1_m": at_s["curvature_1_m"], "width_left_m": at_s["width_left_m"],
                "width_right_m": at_s["width_right_m"], "ref_speed_m_s": reference.speed(s_cw)}

    def _reference_ahead(self, progress: torch.Tensor) -> dict:
        horizon = self.horizon
        return self._by_track(lambda track, ref, p: dict(zip(("ref_window", "desired"), ref.ahead(p, horizon))),
                              progress)

    def _measure_math(self, x, y, psi, speed, steer_applied, wheelbase, track_front, track_rear, prev_s) -> dict:
        """The observed keys of ``MEASURED_KEYS`` for cars at (x, y, psi, speed) with the applied
        steering angle, and the track half widths (``width_left_m`` / ``width_right_m``) at their s.
        Tensors in, tensors out (``compile_observation=True`` runs it through torch.compile)."""
        g = self._geometry(x, y, psi, wheelbase, track_front, track_rear, prev_s)
        wheel_heading = psi.unsqueeze(-1) + torch.stack(
            [steer_applied, steer_applied, torch.zeros_like(psi), torch.zeros_like(psi)], dim=-1)
        return {
            "pose": torch.stack([x, y, psi], dim=-1),
            "speed_m_s": speed,
            "wheels_xy_m": g["pts"][:, 2:],
            "wheels_heading_rad": wheel_heading,
            "wheels_sd_m": g["wheels_sd"],
            "frenet_s_m": g["s_cw"],
            "lateral_error_m": g["d_cw"],
            "heading_error_rad": wrap_angle(psi - g["ref_heading"][:, 0]),
            "front_lateral_error_m": g["d_front"],
            "front_heading_error_rad": wrap_angle(psi - g["ref_heading"][:, 1]),
            "curvature_1_m": g["curvature_1_m"],
            "ref_speed_m_s": g["ref_speed_m_s"],
            "width_left_m": g["width_left_m"],
            "width_right_m": g["width_right_m"],
        }

    def _plant_inputs(self, params) -> dict:
        # only what the plant reads (its step and observe): each input of a compiled graph costs
        # about a microsecond a call
        return {k: v for k, v in params.items() if k in self._plant_keys}

    def _body(self, params) -> tuple:
        return params.get("wheelbase_m"), params.get("track_front_m"), params.get("track_rear_m")

    def _true_observation(self, state, obs_params, body, progress_prev, prev_s, measure):
        """The plant's outputs ``o``, the true observed quantities (``measure``: ``_measure_math`` or
        its compiled version) with the track half widths, the unwrapped progress and the reference
        ahead of it. Tensors in, tensors out."""
        o = self.plant.observe(state, obs_params)
        true = measure(o["x_m"], o["y_m"], o["heading_rad"], o["speed_m_s"], o["steer_rad"], *body, prev_s)
        # Unwrapped progress: the change of s is taken modulo the lap (|ds| << L per step).
        half_lap = 0.5 * self.lap_length_m
        ds = torch.remainder(true["frenet_s_m"] - prev_s + half_lap, self.lap_length_m) - half_lap
        progress = progress_prev + ds
        return o, true, progress, self._reference_ahead(progress)

    def _observe(self, state, params, progress_prev, t, steps, steer_cmd, end, memory, *, prev_s):
        """The observation of cars in plant ``state`` (reset's; a step runs the same parts)."""
        obs_params = self._observed_params(params, steps)
        body = self._body(params)
        o, true, progress, ahead = self._true_observation(state, obs_params, body, progress_prev, prev_s,
                                                          self._measure)
        return self._assemble(state, o, true, progress, ahead, params, t, steps, steer_cmd, body, end, memory)

    def _assemble(self, state, o, true, progress, ahead, params, t, steps, steer_cmd, body, end,
                  memory, weights: dict | None = None) -> TensorDictBase:
        """Everything a controller sees: the true observation, or where an observation perturbation
        acts, the one computed from the measured pose and speed, and then the true values under ``truth``;
        the termination entries of ``end`` (``_termination``) and the action kinds' ``memory``."""
        seen = {k: v for k, v in true.items() if k not in ("width_left_m", "width_right_m")}
        if weights is None:
            weights = self._weights({c.kind: self._kind_params(params, c.kind) for c in self.perturbations}, steps)
        if self._observation_kinds:
            measured = {k: o[k] for k in self.plant_keys_measured}
            for c in self._observation_kinds:
                measured = c.apply(measured, self._kind_params(params, c.kind), weights[c.kind], self._generator)
            seen = self._measure(measured["x_m"], measured["y_m"], measured["heading_rad"], measured["speed_m_s"],
                                 o["steer_rad"], *body, true["frenet_s_m"])
            for k in ("width_left_m", "width_right_m"):
                seen.pop(k)

        data = {
            **seen,
            "yaw_rate_rad_s": o["yaw_rate_rad_s"],
            "steer_applied_rad": o["steer_rad"],
            "prev_steer_cmd_rad": steer_cmd,
            **ahead,
            "progress_s_m": progress,
            "t_s": t,
            "step_count": steps,
            "terminated_reason": end["reason"],
            "lap_completed": end["lap_completed"],
            "plant_state": state,
            "terminated": end["terminated"], "truncated": end["truncated"], "done": end["done"],
        }
        if self._observation_kinds:
            data["truth"] = TensorDict({k: true[k] for k in TRUTH_KEYS}, batch_size=self.batch_size, device=self.device)
        if "reward" in end:
            data["reward"] = end["reward"]
        if weights:
            data["perturb_weight"] = TensorDict(weights, batch_size=self.batch_size, device=self.device)
        if memory is not None:
            data["perturb_memory"] = memory
        return TensorDict(data, batch_size=self.batch_size, device=self.device)
