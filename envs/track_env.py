"""TorchRL env: a batch of B cars on one track, each following the time-parameterised reference.

The env is stateless in TorchRL's sense: everything a step needs (plant state, unwrapped progress,
step count, the previous command, the physical parameters ``params``) travels in the TensorDict,
so a perturbation is an edit of ``td["params", ...]`` and partial resets only rewrite their rows.
See ARCHITECTURE.md for the key contract and the data flow of one step.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from envs.plants.base import Plant
from glc_torchrl.reference import REF_COLUMNS, ReferenceTrajectory
from glc_torchrl.models.bicycle import STEER_LIMIT_RAD
from glc_torchrl.tracks import Track, project, project_near, wrap_angle

#: ``td["terminated_reason"]`` codes.
TERMINATION_REASONS = ("running", "lap_completed", "off_track", "non_finite", "max_steps")
RUNNING, LAP_COMPLETED, OFF_TRACK, NON_FINITE, MAX_STEPS = range(5)

#: Parameters the env itself reads (the plant reads the vehicle ones); filled with 0 if absent.
ENV_PARAM_KEYS = ("steer_offset_rad", "pose_noise_std_m", "heading_noise_std_rad")

#: Order of the four wheel nodes in ``wheels_xy_m`` / ``wheels_sd_m``.
WHEEL_ORDER = ("front_left", "front_right", "rear_left", "rear_right")


def ensure_env_params(params: TensorDictBase) -> TensorDictBase:
    for key in ENV_PARAM_KEYS:
        if key not in params.keys():
            params.set(key, torch.zeros(params.batch_size, dtype=params.get("wheelbase_m").dtype,
                                        device=params.device))
    return params


class TrackEnv(EnvBase):
    """B cars on ``track`` driven by a ``plant``, observed in the paper's terms.

    Args:
        track: the closed centre line.
        reference: the time-parameterised reference (``glc_torchrl.reference.build_reference``).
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
    """

    batch_locked = True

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
    ):
        if params.batch_dims != 1:
            raise ValueError(f"params must have batch_size [B], got {tuple(params.batch_size)}")
        super().__init__(device=device, batch_size=params.batch_size)
        self.track = track
        self.reference = reference
        self.plant = plant
        self.dtype = torch.float64
        self.default_params = ensure_env_params(params.clone()).to(self.device)
        self.dt_s = float(dt_s)
        self.horizon = int(horizon)
        self.off_track_margin_m = float(off_track_margin_m)
        self.laps = int(laps)
        self.lap_length_m = float(track.length_m)
        self.max_steps = int(max_steps) if max_steps is not None else int(
            3 * reference.reference_lap_time_s * self.laps / self.dt_s) + 100
        self.initial_speed_m_s = initial_speed_m_s
        self.start_s_m = float(start_s_m)
        self._make_spec()
        self._generator = torch.Generator(device="cpu")
        self._set_seed(seed)

    # ------------------------------------------------------------------ specs
    def _make_spec(self) -> None:
        B = self.batch_size
        f64 = dict(dtype=self.dtype, device=self.device)
        scalar = lambda: Unbounded(shape=B, **f64)  # noqa: E731
        param_spec = Composite(
            {k: Unbounded(shape=B, dtype=v.dtype, device=self.device) for k, v in self.default_params.items()},
            shape=B, device=self.device,
        )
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
            params=param_spec,
            shape=B,
            device=self.device,
        )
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
            params = ensure_env_params(tensordict.get("params").clone())
        else:
            params = self.default_params.clone()
        s0 = torch.full((B,), self.start_s_m, dtype=self.dtype, device=self.device)
        ref = self.track.sample(s0)
        pose = torch.stack([ref["x_m"], ref["y_m"], ref["heading_rad"]], dim=-1)
        if self.initial_speed_m_s is None:
            speed = self.reference.speed(s0)
        else:
            speed = torch.full((B,), float(self.initial_speed_m_s), dtype=self.dtype, device=self.device)
        state = self.plant.initial_state(pose, speed, params)
        # Progress is the unwrapped arc length, from the start's s: the reference waypoints are laid
        # out from s = 0 over more than two laps, so a start anywhere on the lap has them ahead.
        progress = s0.clone()
        zeros = torch.zeros(B, dtype=self.dtype, device=self.device)
        steps = torch.zeros(B, dtype=torch.int64, device=self.device)
        out, _ = self._observe(state, params, progress, zeros, steps, zeros, prev_s=s0)
        no = torch.zeros(B, dtype=torch.bool, device=self.device)
        out.update(self._done_entries(no, no))
        return out

    # ------------------------------------------------------------------ step
    def _step(self, td: TensorDictBase) -> TensorDictBase:
        B = self.batch_size[0]
        params = td.get("params")
        state = td.get("plant_state")
        steps = td.get("step_count") + 1
        steer_cmd = td.get("steer_cmd_rad").to(self.dtype).clamp(-STEER_LIMIT_RAD, STEER_LIMIT_RAD)
        throttle = td.get("throttle").to(self.dtype).clamp(0.0, 1.0)
        brake = td.get("brake").to(self.dtype).clamp(0.0, 1.0)
        # Action channel: the misalignment offset acts between the command and the plant (D1).
        action = torch.stack([steer_cmd + params.get("steer_offset_rad"), throttle, brake], dim=-1)
        if self.plant.needs_observation:
            new_state = self.plant.step(state, action, params, self.dt_s, observation=td)
        else:
            new_state = self.plant.step(state, action, params, self.dt_s)

        finite = self.plant.is_finite(new_state)
        # A non-finite plant state ends the episode; its rows keep the last finite state so the
        # TensorDict stays usable and nothing computed before is lost.
        new_state = torch.where(finite.unsqueeze(-1), new_state, state)
        prev_s = td.get("frenet_s_m")
        t = td.get("t_s") + self.dt_s
        obs, (width_left, width_right) = self._observe(new_state, params, td.get("progress_s_m"), t, steps,
                                                       steer_cmd, prev_s=prev_s)

        lap_done = obs.get("progress_s_m") >= self.start_s_m + self.laps * self.lap_length_m
        d = obs.get("lateral_error_m")
        half_width = torch.where(d >= 0, width_left, width_right)
        off_track = d.abs() > half_width + self.off_track_margin_m
        non_finite = ~finite
        terminated = lap_done | off_track | non_finite
        truncated = (steps >= self.max_steps) & ~terminated
        reason = torch.full((B,), RUNNING, dtype=torch.int64, device=self.device)
        reason = torch.where(truncated, MAX_STEPS, reason)
        reason = torch.where(lap_done, LAP_COMPLETED, reason)
        reason = torch.where(off_track, OFF_TRACK, reason)
        reason = torch.where(non_finite, NON_FINITE, reason)
        obs.set("terminated_reason", reason)
        obs.set("lap_completed", lap_done.unsqueeze(-1))
        obs.set("reward", -(d * d).unsqueeze(-1))
        obs.update(self._done_entries(terminated, truncated))
        return obs

    # ------------------------------------------------------------------ helpers
    def _done_entries(self, terminated: torch.Tensor, truncated: torch.Tensor) -> dict:
        return {
            "terminated": terminated.unsqueeze(-1),
            "truncated": truncated.unsqueeze(-1),
            "done": (terminated | truncated).unsqueeze(-1),
        }

    def _observe(self, state, params, progress_prev, t, steps, steer_cmd, *, prev_s):
        """Everything a controller sees, computed from the plant state.

        Returns the observation TensorDict and the track half widths (left, right) at the car's s.
        """
        B = self.batch_size[0]
        o = self.plant.observe(state, params)
        x, y, psi = o["x_m"], o["y_m"], o["heading_rad"]
        c, s_ = torch.cos(psi), torch.sin(psi)
        half_l = 0.5 * params.get("wheelbase_m")
        half_tf = 0.5 * params.get("track_front_m")
        half_tr = 0.5 * params.get("track_rear_m")
        # Points projected together: CW, front axle, FL, FR, RL, RR.
        lon = torch.stack([torch.zeros_like(half_l), half_l, half_l, half_l, -half_l, -half_l], dim=-1)
        lat = torch.stack([torch.zeros_like(half_l), torch.zeros_like(half_l), half_tf, -half_tf, half_tr, -half_tr], dim=-1)
        px = x.unsqueeze(-1) + lon * c.unsqueeze(-1) - lat * s_.unsqueeze(-1)
        py = y.unsqueeze(-1) + lon * s_.unsqueeze(-1) + lat * c.unsqueeze(-1)
        pts = torch.stack([px, py], dim=-1)  # [B, 6, 2]
        # CW is searched in a window around its last s (a car moves a few metres per step); the
        # other five points are rigid offsets of CW, so their foot points lie next to
        # s_cw + (offset . path tangent) and only need the exact local projection.
        s_cw, d_cw, h_cw = project(self.track, pts[:, 0], prev_s, window_m=15.0)
        along = (pts[:, 1:, 0] - x.unsqueeze(-1)) * torch.cos(h_cw).unsqueeze(-1) \
            + (pts[:, 1:, 1] - y.unsqueeze(-1)) * torch.sin(h_cw).unsqueeze(-1)
        s_o, d_o, h_o = project_near(self.track, pts[:, 1:], s_cw.unsqueeze(-1) + along)
        s_all = torch.cat([s_cw.unsqueeze(-1), s_o], dim=-1)
        d_all = torch.cat([d_cw.unsqueeze(-1), d_o], dim=-1)
        ref_heading = torch.cat([h_cw.unsqueeze(-1), h_o], dim=-1)

        # Unwrapped progress: the change of s is taken modulo the lap (|ds| << L per step).
        half_lap = 0.5 * self.lap_length_m
        ds = torch.remainder(s_cw - prev_s + half_lap, self.lap_length_m) - half_lap
        progress = progress_prev + ds

        # Observation channel: noisy pose for the controller only (metrics use the true d).
        noise_xy = params.get("pose_noise_std_m")
        noise_psi = params.get("heading_noise_std_rad")
        if bool((noise_xy > 0).any() or (noise_psi > 0).any()):
            g = torch.randn((B, 3), generator=self._generator, dtype=self.dtype).to(self.device)
            obs_pose = torch.stack([x + noise_xy * g[:, 0], y + noise_xy * g[:, 1], psi + noise_psi * g[:, 2]], -1)
        else:
            obs_pose = torch.stack([x, y, psi], dim=-1)

        steer_applied = o["steer_rad"]
        wheel_heading = psi.unsqueeze(-1) + torch.stack(
            [steer_applied, steer_applied, torch.zeros_like(psi), torch.zeros_like(psi)], dim=-1)
        ds_w = torch.remainder(s_all[:, 2:] - s_cw.unsqueeze(-1) + half_lap, self.lap_length_m) - half_lap
        wheels_sd = torch.stack([ds_w, d_all[:, 2:] - d_cw.unsqueeze(-1)], dim=-1)
        at_s = self.track.sample(s_cw)

        obs = TensorDict(
            {
                "pose": obs_pose,
                "speed_m_s": o["speed_m_s"],
                "yaw_rate_rad_s": o["yaw_rate_rad_s"],
                "steer_applied_rad": steer_applied,
                "prev_steer_cmd_rad": steer_cmd,
                "wheels_xy_m": pts[:, 2:],
                "wheels_heading_rad": wheel_heading,
                "wheels_sd_m": wheels_sd,
                "frenet_s_m": s_cw,
                "lateral_error_m": d_cw,
                "heading_error_rad": wrap_angle(psi - ref_heading[:, 0]),
                "front_lateral_error_m": d_all[:, 1],
                "front_heading_error_rad": wrap_angle(psi - ref_heading[:, 1]),
                "curvature_1_m": at_s["curvature_1_m"],
                "ref_speed_m_s": self.reference.speed(s_cw),
                "ref_window": self.reference.window(progress, self.horizon),
                "desired": self.reference.desired_point(progress),
                "progress_s_m": progress,
                "t_s": t,
                "step_count": steps,
                "terminated_reason": torch.zeros(B, dtype=torch.int64, device=self.device),
                "lap_completed": torch.zeros(B, 1, dtype=torch.bool, device=self.device),
                "plant_state": state,
                "params": params,
            },
            batch_size=self.batch_size,
            device=self.device,
        )
        return obs, (at_s["width_left_m"], at_s["width_right_m"])
