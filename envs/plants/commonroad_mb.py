"""``commonroad_mb``: CommonRoad's multi-body model (``vehiclemodels.vehicle_dynamics_mb``) as a plant.

State ``[B, 29]``: CommonRoad's MB state (x, y at the CoG, steer, vx, yaw, yaw rate, roll/pitch,
vy, sprung/unsprung heave, four wheel speeds, compliant-joint deflections; see ``init_mb``).
``observe`` returns the pose at the centre of the wheelbase. numpy/scipy float64, one python loop
over the rows (slow: this plant is the high-fidelity check, not the training simulator).

Inputs. The MB model takes steering velocity and longitudinal acceleration; ours are mapped so the
plant behaves like the torch plants' actuator and drivetrain:

- steering velocity = clip((clip(cmd, +-steer_max) - steer) / max(tau, 0.02 s), +-steer_rate_max):
  a P-controller that is the first-order lag ``steer_time_constant_s`` with the rate limit;
- acceleration = min(a(T), max_drive_force_n / m) - 0.5 rho Cd A vx^2 / m - c_rr g - brake
  max_brake_decel, with the paper's throttle map a(T) = 6.5 T^2 + 0.6 T + 0.08. The negative part
  fades linearly to 0 below vx = 0.3 m/s (the model has no static friction: braking at rest would
  otherwise reverse the car), and vx >= 0 after each step. Standstill hold: a step that starts below
  0.3 m/s with a non-positive net acceleration sets the car at rest (vx, vy, yaw rate, wheel speeds
  0; pose kept) and only moves the steering: near rest the MB model creeps and chatters at its
  kinematic switch, which makes LSODA crawl. Wheel lock: where a wheel's spin derivative is negative
  it is scaled by clip(omega / 0.5 rad/s, 0, 1) (CommonRoad's hard clamp at omega = 0 chatters under
  hard braking); a row that still needs more than 50k rhs evaluations in a step becomes NaN.

Parameters. Each row's ``VehicleParams``-like values are mapped onto the CommonRoad set
``parameters_vehicle{commonroad_id}`` (bmw_320i = 2 for the paper's cars): lf/lr (a, b), I_z,
track, wheel radius and h_cg are ours; masses (total, sprung, unsprung), suspension and tire vertical
stiffness/damping, pitch/roll inertias are the base set's scaled by m / m_base (so natural
frequencies and static deflections are kept); the Pacejka peak coefficients p_dy1 / p_dx1 are scaled
by mu / p_dy1_base (D2 halves the peak here too); steering limits and the drive/brake split come from
our parameters; CommonRoad's longitudinal limits (a_max 11.5 m/s^2 and its power-like limit above
v_switch) are kept. The mapped object is cached per distinct parameter row.

Integration: ``scipy.integrate.solve_ivp`` LSODA (rtol 1e-6, atol 1e-6) over each step: the
wheel-spin and tire-compliance states are stiff (eigenvalues of -100 to -4000 1/s), so fixed-step
RK4 would need sub-millisecond steps. CommonRoad's MB switches to a kinematic model for |vx| < 0.1
m/s; it starts from rest and from speed (tests check both).
"""
from __future__ import annotations

import copy
import math

import numpy as np
import torch

from envs.plants.base import Plant

__all__ = ["CommonRoadMBPlant", "mb_parameters"]

G_M_S2 = 9.81
RHO_AIR_KG_M3 = 1.225
V_FADE_M_S = 0.3
OMEGA_LOCK_RAD_S = 0.5  # wheel speed below which a braking wheel torque fades (smooth lock)
MAX_RHS_EVALS = 50_000  # per row and step: beyond, the row becomes NaN (the env ends it) instead of hanging
V_STOP_M_S = 0.3  # below this speed a non-positive net acceleration holds the car at rest
TAU_MIN_S = 0.02

_KEYS = ("mass_kg", "yaw_inertia_kg_m2", "lf_m", "lr_m", "h_cg_m", "track_front_m", "track_rear_m",
         "wheel_radius_m", "drag_coef", "frontal_area_m2", "rolling_resistance", "steer_max_rad",
         "steer_rate_max_rad_s", "steer_time_constant_s", "mu", "max_brake_decel_m_s2", "max_drive_force_n",
         "drive_split_front", "brake_split_front")
_BASE_CACHE: dict[int, object] = {}


def _base(vehicle_id: int):
    if vehicle_id not in _BASE_CACHE:
        from vehiclemodels.vehicle_parameters import setup_vehicle_parameters

        _BASE_CACHE[vehicle_id] = setup_vehicle_parameters(vehicle_id=vehicle_id)
    return _BASE_CACHE[vehicle_id]


def mb_parameters(row: dict[str, float], vehicle_id: int = 2):
    """CommonRoad MB parameter object for one parameter row (dict of ``_KEYS``); see module doc."""
    b = _base(vehicle_id)
    p = copy.deepcopy(b)
    k = row["mass_kg"] / b.m
    p.m, p.m_s, p.m_uf, p.m_ur = b.m * k, b.m_s * k, b.m_uf * k, b.m_ur * k
    p.a, p.b = row["lf_m"], row["lr_m"]
    p.I_z = row["yaw_inertia_kg_m2"]
    p.I_y_s = b.I_y_s * k * ((p.a + p.b) / (b.a + b.b)) ** 2
    p.I_Phi_s = b.I_Phi_s * k * (0.5 * (row["track_front_m"] + row["track_rear_m"]) / (0.5 * (b.T_f + b.T_r))) ** 2
    p.I_uf, p.I_ur = b.I_uf * k, b.I_ur * k
    for name in ("K_sf", "K_sdf", "K_sr", "K_sdr", "K_zt", "K_ras", "K_rad", "K_tsf", "K_tsr"):
        setattr(p, name, getattr(b, name) * k)
    p.K_lt = b.K_lt / k
    p.T_f, p.T_r = row["track_front_m"], row["track_rear_m"]
    p.h_s = row["h_cg_m"] + (b.h_s - b.h_cg)
    p.h_cg = row["h_cg_m"]
    p.R_w = row["wheel_radius_m"]
    p.T_se = row["drive_split_front"]
    p.T_sb = row["brake_split_front"]
    p.steering.max, p.steering.min = row["steer_max_rad"], -row["steer_max_rad"]
    p.steering.v_max, p.steering.v_min = row["steer_rate_max_rad_s"], -row["steer_rate_max_rad_s"]
    s = row["mu"] / b.tire.p_dy1
    p.tire.p_dy1 = b.tire.p_dy1 * s
    p.tire.p_dx1 = b.tire.p_dx1 * s
    return p


class CommonRoadMBPlant(Plant):
    """CommonRoad multi-body plant; see the module docstring.

    Args:
        vehicle_id: CommonRoad parameter set to map every row onto; ``None`` (default): each row's
            ``commonroad_id`` parameter (2 = bmw_320i for the paper's cars), 2 if absent.
        rtol, atol: LSODA tolerances.
        substeps, compile: accepted for interface uniformity; ignored (LSODA is adaptive).
    """

    name = "commonroad_mb"
    param_keys = _KEYS
    state_dim = 29
    state_names = ("x_m", "y_m", "steer_rad", "vx_m_s", "yaw_rad", "yaw_rate_rad_s", "roll_rad",
                   "roll_rate_rad_s", "pitch_rad", "pitch_rate_rad_s", "vy_m_s", "z_m", "vz_m_s",
                   "roll_front_rad", "roll_rate_front_rad_s", "vy_front_m_s", "z_front_m", "vz_front_m_s",
                   "roll_rear_rad", "roll_rate_rear_rad_s", "vy_rear_m_s", "z_rear_m", "vz_rear_m_s",
                   "omega_lf_rad_s", "omega_rf_rad_s", "omega_lr_rad_s", "omega_rr_rad_s",
                   "delta_y_front_m", "delta_y_rear_m")

    def __init__(self, vehicle_id: int | None = None, rtol: float = 1e-6, atol: float = 1e-6,
                 substeps: int = 0, compile: bool | None = None):
        self.vehicle_id = vehicle_id
        self.rtol, self.atol = float(rtol), float(atol)
        self._cache: dict[tuple, object] = {}

    # -- helpers -----------------------------------------------------------------------------------
    def _rows(self, params):
        cols = {k: params.get(k).detach().cpu().double().tolist() for k in _KEYS}
        ids = (params.get("commonroad_id").tolist() if (self.vehicle_id is None and "commonroad_id" in params.keys())
               else None)
        n = params.batch_size[0]
        out = []
        for i in range(n):
            row = {k: cols[k][i] for k in _KEYS}
            vid = int(ids[i]) if ids is not None else (self.vehicle_id or 2)
            key = (vid, *row.values())
            if key not in self._cache:
                self._cache[key] = mb_parameters(row, vid)
            out.append((row, self._cache[key]))
        return out

    # -- interface ---------------------------------------------------------------------------------
    def initial_state(self, pose, speed_m_s, params):
        from vehiclemodels.init_mb import init_mb

        out = []
        for (row, p), (x, y, psi), v in zip(self._rows(params), pose.tolist(), speed_m_s.tolist()):
            d = 0.5 * (row["lf_m"] - row["lr_m"])
            out.append(init_mb([x - d * math.cos(psi), y - d * math.sin(psi), 0.0, v, psi, 0.0, 0.0], p))
        return torch.tensor(out, dtype=pose.dtype, device=pose.device).reshape(-1, self.state_dim)

    def step(self, state, action, params, dt_s):
        from scipy.integrate import solve_ivp
        from vehiclemodels.vehicle_dynamics_mb import vehicle_dynamics_mb

        out = []
        for (row, p), s, a in zip(self._rows(params), state.tolist(), action.expand(state.shape[0], 3).tolist()):
            if not all(map(math.isfinite, s)) or any(map(math.isnan, a)):  # +-inf commands just saturate
                out.append([math.nan] * self.state_dim)
                continue
            smax = row["steer_max_rad"]
            cmd = min(max(a[0], -smax), smax)
            thr = min(max(a[1], 0.0), 1.0)
            brk = min(max(a[2], 0.0), 1.0)
            m = row["mass_kg"]
            a_drive = min(6.5 * thr * thr + 0.6 * thr + 0.08, row["max_drive_force_n"] / m)
            a_const_neg = row["rolling_resistance"] * G_M_S2 + brk * row["max_brake_decel_m_s2"]
            c_drag = 0.5 * RHO_AIR_KG_M3 * row["drag_coef"] * row["frontal_area_m2"] / m
            gain = 1.0 / max(row["steer_time_constant_s"], TAU_MIN_S)
            rate = row["steer_rate_max_rad_s"]

            if s[3] < V_STOP_M_S and a_drive - a_const_neg - c_drag * s[3] * s[3] <= 0.0:
                # standstill hold (static friction): the model would creep or chatter at its
                # kinematic switch; the car stops, only the steering moves.
                x = list(s)
                for i in (3, 5, 10, 15, 20, 23, 24, 25, 26):
                    x[i] = 0.0
                h = float(dt_s) / 10
                for _ in range(10):
                    x[2] += h * min(max((cmd - x[2]) * gain, -rate), rate)
                out.append(x)
                continue

            counter = [0]

            def rhs(t, x, p=p, cmd=cmd, a_drive=a_drive, a_const_neg=a_const_neg, c_drag=c_drag, gain=gain, rate=rate, counter=counter):
                vx = x[3]
                u0 = min(max((cmd - x[2]) * gain, -rate), rate)
                neg = a_const_neg + c_drag * vx * abs(vx)
                fade = min(max(vx / V_FADE_M_S, 0.0), 1.0)  # no braking below rest
                f = vehicle_dynamics_mb(list(x), [u0, a_drive - neg * fade], p)
                # wheel lock: a decelerating wheel torque fades as the wheel speed nears 0 (smooth,
                # where CommonRoad's hard "no negative spin" switch makes the solver chatter)
                for i in (23, 24, 25, 26):
                    if f[i] < 0.0:
                        f[i] *= min(max(x[i] / OMEGA_LOCK_RAD_S, 0.0), 1.0)
                counter[0] += 1
                if counter[0] > MAX_RHS_EVALS:
                    raise FloatingPointError("commonroad_mb: too many rhs evaluations in one step")
                return f

            try:
                sol = solve_ivp(rhs, (0.0, float(dt_s)), np.asarray(s), method="LSODA", rtol=self.rtol, atol=self.atol)
                if sol.status < 0:
                    raise ValueError(sol.message)
                x = sol.y[:, -1].tolist()
            except (ValueError, OverflowError, ZeroDivisionError, FloatingPointError):
                x = [math.nan] * self.state_dim
            x[3] = max(x[3], 0.0) if math.isfinite(x[3]) else x[3]
            for i in range(23, 27):  # CommonRoad forbids negative wheel spin inside its rhs
                if math.isfinite(x[i]):
                    x[i] = max(x[i], 0.0)
            out.append(x)
        return torch.tensor(out, dtype=state.dtype, device=state.device).reshape(state.shape)

    def observe(self, state, params):
        lf = params.get("lf_m").to(state.dtype)
        lr = params.get("lr_m").to(state.dtype)
        d = 0.5 * (lf - lr)
        psi, vx, vy, r = state[:, 4], state[:, 3], state[:, 10], state[:, 5]
        vy_cw = vy + d * r
        return {"x_m": state[:, 0] + d * torch.cos(psi), "y_m": state[:, 1] + d * torch.sin(psi),
                "heading_rad": psi, "speed_m_s": torch.sqrt(vx * vx + vy_cw * vy_cw), "yaw_rate_rad_s": r,
                "steer_rad": state[:, 2]}
