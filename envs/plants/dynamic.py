"""``dynamic`` (the default plant): dynamic single-track model with Pacejka tires.

State ``[B, 7]`` at the centre of gravity (CoG): (x_m, y_m, yaw_rad, vx_m_s, vy_m_s, yaw_rate_rad_s,
steer_rad), body-frame velocities; ``observe`` converts the pose to the centre of the wheelbase:
``x_cw = x_cg + (lf - L/2) cos(psi)``, speed is that of the CW point.

Model (per row, parameters from the TensorDict):

- Steering actuator: exact first-order lag ``steer_time_constant_s`` then rate limit
  ``steer_rate_max_rad_s`` per substep, command saturated at ``steer_max_rad``; the applied angle is
  held over the substep.
- Longitudinal: drive force ``min(m a(T), max_drive_force_n)`` with the paper's throttle map
  a(T) = 6.5 T^2 + 0.6 T + 0.08, split ``drive_split_front``; brake force ``brake m
  max_brake_decel_m_s2``, split ``brake_split_front``; aero drag 0.5 rho Cd A vx|vx|; rolling
  resistance c_rr m g. No wheel-spin states (they make the model stiff): the longitudinal tire force
  of an axle is its commanded force, saturated at mu F_z.
- Load transfer (longitudinal, quasi-static): F_zf = m (g lr - a_x h_cg) / L, F_zr = m (g lf + a_x h_cg) / L
  with a_x the commanded tire force over m.
- Lateral tire force (Pacejka magic formula, pure slip) F_y0 = -mu F_z sin(C atan(B a - E (B a -
  atan(B a)))), B = K_y / (C mu), peak mu F_z; combined slip by the friction ellipse
  F_y = F_y0 sqrt(1 - (F_x / (mu F_z))^2). Halving ``mu`` (D2) halves the peak: the car saturates.
  Slip angles a_f = atan((vy + lf r) / vx) - delta, a_r = atan((vy - lr r) / vx), with
  vx >= 0.5 m/s in the denominator.
- Low speed: like CommonRoad's STD, the derivative is blended with a kinematic single-track model
  (at CoG; vy and r relax to their kinematic values with time constant 0.03 s), weight
  w = 0.5 (1 + tanh((vx - 2 m/s) / 0.5 m/s)): pure kinematic below ~1 m/s, dynamic above ~3 m/s.
  This keeps the fixed-step integration stable from standstill (the slip-angle dynamics have
  eigenvalues ~ -215/vx 1/s) and is irrelevant at racing speeds.
- Integration: RK4, substeps of at most 0.025 s (4 per 0.1 s step; |lambda| h <= ~2 < 2.78 at
  the worst speed ~2.7 m/s), vx clamped at 0 after each substep (no reversing).

Performance: the per-step constants (forces, loads, tire peaks) are computed once per step; the
substep loop is ~60 elementwise ops per RK4 stage, on component-major ``[n, B]`` tensors (contiguous
rows). Up to ``MATH_PATH_MAX_B`` (16) rows run on python floats (same maths, ``_common.MATH``).
``compile=True`` (or GLC_COMPILE=1) wraps the batched step in ``torch.compile`` (one fused kernel;
the first call per batch size compiles for ~35-70 s on 2 cores). Measured on the 2-core CPU
(benchmarks/bench_plants.py, ms per 0.1 s step): B=1 0.10 (python floats); B=64 2.1 eager / 0.64
compiled; B=4096 7.2 eager (~570k env-steps/s) / 2.8 compiled (~1.5M env-steps/s).
"""
from __future__ import annotations

import torch

from envs.plants import _common as C
from glc_torchrl.models.bicycle import RHO_AIR_KG_M3, throttle_to_accel

__all__ = ["DynamicPlant", "V_BLEND_M_S", "V_BLEND_WIDTH_M_S", "V_SLIP_MIN_M_S", "TAU_KINEMATIC_S"]

G_M_S2 = 9.81
V_BLEND_M_S = 2.0  # centre of the kinematic -> dynamic blend
V_BLEND_WIDTH_M_S = 0.5
V_SLIP_MIN_M_S = 0.5  # floor of vx in the slip-angle denominator
TAU_KINEMATIC_S = 0.03  # relaxation of vy, r to the kinematic values at low speed
FZ_MIN_FRACTION = 0.02  # axle load floor (fraction of m g): keeps F_x / (mu F_z) finite

_KEYS = ("mass_kg", "yaw_inertia_kg_m2", "lf_m", "lr_m", "h_cg_m", "drag_coef", "frontal_area_m2",
         "rolling_resistance", "steer_max_rad", "steer_rate_max_rad_s", "steer_time_constant_s", "mu",
         "tire_Ky", "tire_Cy", "tire_Ey", "max_brake_decel_m_s2", "max_drive_force_n", "drive_split_front",
         "brake_split_front")


def _constants(ops, cmd_raw, throttle, brake, p, h):
    """Everything that is constant over one env step (inputs are held)."""
    (m, iz, lf, lr, hcg, cd, af, crr, smax, rate, tau, mu, ky, cy, ey, ab, fmax, sf, bf) = p
    wb = lf + lr
    cmd = ops.clamp(cmd_raw, -smax, smax)
    lag_gain = ops.lag_gain(h, tau)
    rate_step = rate * h
    f_drive = ops.minimum(m * throttle_to_accel(throttle), fmax)
    f_brake = brake * (m * ab)
    fxf_cmd = sf * f_drive - bf * f_brake
    fxr_cmd = (1.0 - sf) * f_drive - (1.0 - bf) * f_brake
    ax = (fxf_cmd + fxr_cmd) / m
    fz_min = FZ_MIN_FRACTION * m * G_M_S2
    fzf = ops.clamp_min(m * (G_M_S2 * lr - ax * hcg) / wb, fz_min)
    fzr = ops.clamp_min(m * (G_M_S2 * lf + ax * hcg) / wb, fz_min)
    pkf = mu * fzf
    pkr = mu * fzr
    fxf = ops.clamp(fxf_cmd, -pkf, pkf)
    fxr = ops.clamp(fxr_cmd, -pkr, pkr)
    uf = fxf / pkf
    ur = fxr / pkr
    # friction ellipse: lateral peak left over by the longitudinal force (sign folded in: F = D sin(..))
    df = -pkf * ops.sqrt(ops.clamp_min(1.0 - uf * uf, 0.0))
    dr = -pkr * ops.sqrt(ops.clamp_min(1.0 - ur * ur, 0.0))
    by = ky / (cy * mu)
    fxr_net = fxr - crr * m * G_M_S2
    c_drag = (0.5 * RHO_AIR_KG_M3) * cd * af
    return dict(cmd=cmd, lag_gain=lag_gain, rate_step=rate_step, m_inv=1.0 / m, iz_inv=1.0 / iz, lf=lf, lr=lr,
                wb_inv=1.0 / wb, lr_wb=lr / wb, fxf=fxf, fxr_net=fxr_net, df=df, dr=dr, by=by, cy=cy,
                e1=1.0 - ey, ey=ey, c_drag=c_drag)


def _derivative(ops, x, y, psi, vx, vy, r, steer, cs, sn, tn, k):
    """d/dt (x, y, psi, vx, vy, r) with the applied steer held (cs, sn, tn = its cos, sin, tan)."""
    inv = 1.0 / ops.clamp_min(vx, V_SLIP_MIN_M_S)
    lf, lr, by, cy, e1, ey = k["lf"], k["lr"], k["by"], k["cy"], k["e1"], k["ey"]
    bf = by * (ops.atan((vy + lf * r) * inv) - steer)
    br = by * ops.atan((vy - lr * r) * inv)
    fyf = k["df"] * ops.sin(cy * ops.atan(e1 * bf + ey * ops.atan(bf)))
    fyr = k["dr"] * ops.sin(cy * ops.atan(e1 * br + ey * ops.atan(br)))
    fxf = k["fxf"]
    f_front_y = fxf * sn + fyf * cs
    f_long = fxf * cs + k["fxr_net"] - k["c_drag"] * vx * ops.abs(vx)
    m_inv = k["m_inv"]
    w = 0.5 + 0.5 * ops.tanh((vx - V_BLEND_M_S) * (1.0 / V_BLEND_WIDTH_M_S))
    vx_dot = (f_long - w * fyf * sn) * m_inv + w * r * vy
    vy_dyn = (f_front_y + fyr) * m_inv - r * vx
    r_dyn = (lf * f_front_y - lr * fyr) * k["iz_inv"]
    vxp = ops.clamp_min(vx, 0.0)  # RK4 stages may see vx < 0 while braking to rest: no backwards motion
    v_tan = vxp * tn
    vy_ks = (v_tan * k["lr_wb"] - vy) * (1.0 / TAU_KINEMATIC_S)
    r_ks = (v_tan * k["wb_inv"] - r) * (1.0 / TAU_KINEMATIC_S)
    vy_dot = vy_ks + w * (vy_dyn - vy_ks)
    r_dot = r_ks + w * (r_dyn - r_ks)
    c, s = ops.cos(psi), ops.sin(psi)
    return (vxp * c - vy * s, vxp * s + vy * c, r, vx_dot, vy_dot, r_dot)


class DynamicPlant(C.TorchPlant):
    """Dynamic single-track plant; see the module docstring.

    Args:
        substeps: RK4 substeps per ``step``; 0 = the fewest of at most ``max_substep_s``.
        max_substep_s: default substep bound (s); 0.025 is the stability margin, do not raise it.
        compile: ``torch.compile`` the batched step (None: env var GLC_COMPILE=1).
    """

    name = "dynamic"
    param_keys = _KEYS
    state_dim = 7
    state_names = ("x_m", "y_m", "yaw_rad", "vx_m_s", "vy_m_s", "yaw_rate_rad_s", "steer_rad")

    def __init__(self, substeps: int = 0, max_substep_s: float = 0.025, compile: bool | None = None):
        super().__init__(substeps, max_substep_s, compile)

    @staticmethod
    def _cw_offset(params, dtype):
        lf = params.get("lf_m").to(dtype)
        lr = params.get("lr_m").to(dtype)
        return 0.5 * (lf - lr)  # CW is (lf - L/2) ahead of the CoG

    def initial_state(self, pose, speed_m_s, params):
        d = self._cw_offset(params, pose.dtype)
        psi = pose[:, 2]
        z = torch.zeros_like(speed_m_s)
        return torch.stack([pose[:, 0] - d * torch.cos(psi), pose[:, 1] - d * torch.sin(psi), psi, speed_m_s,
                            z, z, z], dim=-1)

    def _step_columns(self, ops, s, a, p, dt_s, n_sub):
        return _step_columns(ops, s, a, p, dt_s, n_sub)

    def observe(self, state, params):
        d = self._cw_offset(params, state.dtype)
        x, y, psi, vx, vy, r, steer = state.t().contiguous().unbind(0)  # contiguous rows: fast trig
        vy_cw = vy + d * r
        return {"x_m": x + d * torch.cos(psi), "y_m": y + d * torch.sin(psi),
                "heading_rad": psi, "speed_m_s": torch.sqrt(vx * vx + vy_cw * vy_cw), "yaw_rate_rad_s": r,
                "steer_rad": steer}

    def _torch_core(self, state, action, pmat, dt_s: float, n_sub: int):
        """``state [7, B]``, ``action [3, B]``, ``pmat [k, B]`` -> next state ``[7, B]``."""
        ops = C.TORCH
        h = dt_s / n_sub
        k = _constants(ops, action[0], action[1].clamp(0.0, 1.0), action[2].clamp(0.0, 1.0),
                       tuple(pmat.unbind(0)), h)
        s = state[:6]
        steer = state[6]
        for _ in range(n_sub):
            steer = C.steer_actuator(ops, steer, k["cmd"], k["lag_gain"], k["rate_step"])
            cs, sn, tn = torch.cos(steer), torch.sin(steer), torch.tan(steer)

            def f(z, steer=steer, cs=cs, sn=sn, tn=tn):
                return torch.stack(_derivative(ops, *z.unbind(0), steer, cs, sn, tn, k), dim=0)

            s = C.rk4_tensor(f, s, h)
            s[3].clamp_(min=0.0)  # s is a fresh tensor
        return torch.cat([s, steer[None]], dim=0)


def _step_columns(ops, s, a, p, dt_s, n_sub):
    """The same step on the components: python floats for one row (``MATH``) or ``[B]`` tensors."""
    h = dt_s / n_sub
    k = _constants(ops, a[0], ops.clamp(a[1], 0.0, 1.0), ops.clamp(a[2], 0.0, 1.0), p, h)
    z = s[:6]
    steer = s[6]
    for _ in range(n_sub):
        steer = C.steer_actuator(ops, steer, k["cmd"], k["lag_gain"], k["rate_step"])
        cs, sn, tn = ops.cos(steer), ops.sin(steer), ops.tan(steer)
        z = C.rk4_tuple(lambda q: _derivative(ops, *q, steer, cs, sn, tn, k), z, h)
        z[3] = ops.clamp_min(z[3], 0.0)
    return [*z, steer]
