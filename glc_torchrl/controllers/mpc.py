"""Linear time-varying MPC on the kinematic bicycle, steering only (the paper's baseline, V-B-1).

Prediction model: Eq. (1) from :mod:`glc_torchrl.models.bicycle` (``kinematic_bicycle_rhs`` with
``casadi_ops()``), states (x, y, theta) at CW, input the road-wheel angle delta, discretised at
``dt_s`` with RK4 (or Euler). Speed is not a decision: over the horizon it is a known schedule,

    v_k = v_ref,k + (v_meas - v_ref,0) exp(-k dt / speed_blend_tau_s),

the measured speed relaxing onto the reference profile as the PID (which owns throttle and brake,
the measured disturbance of the paper) brings it there.

Linearisation (LTV): each step the operating point is the previous optimal steering sequence
shifted by one step (its last move repeated), rolled out through the nonlinear model from the
measured state; on the first step of an episode it is the reference (feed-forward steering from the
reference curvature). The prediction Y(U) over the horizon is differentiated with CasADi
(``jacobian`` of the rollout of the very Eq. (1) function): Y ~ Ybar + J (U - Ubar), J [2p, p] being
exactly the chained products of the per-step A_k, B_k of the LTV model. The states are thereby
eliminated: a *condensed* QP in the p steering moves only,

    min  sum_{k=1}^{p-1} ||Y_k - R_k||^2_Q + ||Y_p - R_p||^2_Qf + sum_k r_steer delta_k^2
         + sum_k r_rate (delta_k - delta_{k-1})^2
    s.t. |delta_k| <= steer_limit,  |delta_k - delta_{k-1}| <= steer_rate_limit * dt
         (delta_{-1} = the previous command),

built once per row with ``casadi.conic`` (fixed sparsity: dense H, bidiagonal A), only its numbers
updated each step, warm started from the shifted previous solution.

Reference R_k: the position of the reference path at the arc length the prediction reaches after
k steps (``reference_sampling="arc_length"``, default), or at time k dt along the time-parameterised
reference (``"time"``); both interpolate ``ref_window``. The reference heading is unwrapped against
the car's heading before any use (the cost itself is on position only, so wrap never enters it).

Offset-free option (``disturbance_model="steer_offset"``, ours, not the paper's; the controller
``mpc_offset_free``): the textbook remedy for a steady offset, an integrating input disturbance in the
prediction model, estimated online. The model steers with ``delta + d`` (the road wheels see the
command plus an unknown constant ``d``, which is D1's mechanism); ``d`` is estimated from the
measured yaw change over the last step, inverted through Eq. (1) (its yaw rate does not depend on the
state, so the inversion is exact for the kinematic model at constant speed):

    d_raw  = feedforward_steer(dtheta / (v_mean dt), L) - mean(delta_{k-1}, ..., delta_{k-N})
    d_hat <- d_hat + (dt / disturbance_tau_s) (d_raw - d_hat)

with N = ``disturbance_command_steps`` (2): the yaw change of a step answers the commands of the
last steps, not only the last one (the actuator's lag and the tyres' and the body's dynamics), so it
is compared with their mean. With N = 1 the residual is that lag while the command moves: on
``commonroad_mb`` (yaw weights about 0.31 / 0.22 / 0.53 on the last three commands) it is in phase
with the command's swing, and the estimate kept a slow limit cycle going on the straights (+-0.008
rad of command on a 600 m straight without perturbation, the paper's MPC +-0.002; N = 2 +-0.002).
N = 2 was chosen on procedural circuits (docs/design_record.md). The estimate is updated on each
step that qualifies: mean speed at least 1 m/s; lateral acceleration
``v_mean |dtheta| / dt`` at most ``disturbance_max_lat_accel_m_s2`` (where the tyres slip, Eq. (1)'s
inversion reads the slip as an offset: on low friction that estimate fed on itself and left the
track); and a steady command, ``|delta_{k-1} - delta_{k-2}|`` and ``|delta_{k-2} - delta_{k-3}|`` at
most ``disturbance_max_steer_rate_rad_s * dt`` (the inversion is a steady-state relation: the yaw
follows the road wheels over one to two steps, through the actuator's lag and the tyres' and the
body's dynamics; on ``commonroad_mb`` a moving wheel read as offset fed the MPC's own ringing until
it ran at the rate limit under D1). ``|d_hat|`` is clipped to ``disturbance_limit_rad``. The gain is
the steady-state gain of a Kalman filter for a random-walk ``d`` seen through white noise. (A
diffuse prior, gain 1/n over the first steps, converged faster but read the plant's steering lag as
offset and oscillated at the rate limit at the start of a D1 lap: docs/design_record.md.) The
prediction rolls out ``U + d_hat`` and the steering penalty is on the road-wheel angle ``U + d_hat``,
so on a straight the optimum is ``U = -d_hat`` with no residual offset; bounds and the rate limit
stay on the command.
Under other mismatch (understeer on low friction) ``d_hat`` acts as slow integral action on the
heading residual.

Failure: an exception, a non-success status or a non-finite solution counts as a solver failure,
is logged, and the command falls back to the previous solution shifted by one step, then (once that
is used up or absent) to straight ahead (0 rad, approached within the rate limit). The run never
crashes. ``run_stats()`` reports failures, fallbacks, iterations and solve times for results.json.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from glc_torchrl.models.bicycle import casadi_ops, euler_step, kinematic_bicycle_rhs, rk4_step
from glc_torchrl.reference import REF_CURVATURE, REF_HEADING, REF_S, REF_SPEED, REF_X, REF_Y

log = logging.getLogger(__name__)

MPC_IN_KEYS = ["pose", "speed_m_s", "prev_steer_cmd_rad", "ref_window", "step_count", ("params", "wheelbase_m")]
MPC_OUT_KEYS = ["steer_cmd_rad"]

#: config name -> (casadi conic plugin, how to check it loads, default options)
_SOLVERS: dict[str, tuple[str, str, dict]] = {
    "osqp": ("osqp", "osqp", {"osqp": {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6, "polish": False,
                                       "max_iter": 4000},
                              "warm_start_primal": True, "warm_start_dual": True}),
    "hpipm": ("hpipm", "hpipm", {"hpipm": {"iter_max": 100, "warm_start": 1}}),
    "qpoases": ("qpoases", "qpoases", {"printLevel": "none", "sparse": False}),
    "ipopt": ("nlpsol", "nlpsol:ipopt", {"nlpsol": "ipopt", "nlpsol_options": {
        "ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.tol": 1e-9}}),
    # Extra plugins of this casadi build, for comparison.
    "daqp": ("daqp", "daqp", {}),
    "proxqp": ("proxqp", "proxqp", {}),
}
SOLVER_NAMES = tuple(_SOLVERS)
#: casadi plugins that are not offered, and why (a clear error where a config names one)
WITHDRAWN_SOLVERS: dict[str, str] = {
    "qrqp": ("casadi 3.8.2's qrqp active-set method stops with 'Failed to calculate search direction' "
             "on this condensed QP (14 to 15 of 41 lateral offsets in [-2.5, 2.5] m on a circle, with max_iter, "
             "constr_viol_tol, dual_inf_tol or min_lam changed, warm or cold started; the other solvers: 0)"),
}
#: plugins whose zero-copy buffered call returns stale solutions in casadi 3.8.2 (checked in tests).
_DIRECT_CALL_SOLVERS = frozenset({"hpipm"})
REFERENCE_SAMPLINGS = ("arc_length", "time")
#: none: the paper's MPC; steer_offset: offset-free MPC with an estimated steering offset (module doc)
DISTURBANCE_MODELS = ("none", "steer_offset")
#: below this mean speed (m/s) over a step the yaw change says too little about the steering
_ESTIMATE_MIN_SPEED_M_S = 1.0
INTEGRATORS = ("rk4", "euler")


def solver_available(name: str) -> bool:
    """Whether the casadi plugin behind the config name ``name`` loads in this casadi build."""
    import casadi as ca

    if name not in _SOLVERS:
        return False
    check = _SOLVERS[name][1]
    try:
        if check.startswith("nlpsol:"):
            return bool(ca.has_conic("nlpsol") and ca.has_nlpsol(check.split(":", 1)[1]))
        return bool(ca.has_conic(check))
    except Exception:  # noqa: BLE001 - a plugin that fails to load is "not available"
        return False


def available_solvers() -> list[str]:
    return [n for n in SOLVER_NAMES if solver_available(n)]


def check_solver(name: str) -> None:
    """A clear error for an unknown or unavailable solver name."""
    if name in WITHDRAWN_SOLVERS:
        raise ValueError(f"mpc: solver {name!r} is not offered: {WITHDRAWN_SOLVERS[name]}; "
                         f"valid solvers: {', '.join(SOLVER_NAMES)} (available here: {', '.join(available_solvers())})")
    if name not in _SOLVERS:
        raise ValueError(f"mpc: unknown solver {name!r}; valid solvers: {', '.join(SOLVER_NAMES)} "
                         f"(available here: {', '.join(available_solvers())})")
    if not solver_available(name):
        raise ValueError(f"mpc: solver {name!r} is not available in this casadi build "
                         f"(available here: {', '.join(available_solvers())})")


def make_qp_solver(name: str, horizon: int, options: dict | None = None):
    """The condensed QP of one MPC row as a ``casadi.conic`` Function with fixed sparsity.

    Variables: the ``horizon`` steering moves; H dense [p, p]; A = the first-difference matrix
    (row 0 is delta_0 alone, so its bounds carry the previous command).
    """
    import casadi as ca

    check_solver(name)
    plugin, _, defaults = _SOLVERS[name]
    p = int(horizon)
    opts = _merge(defaults, dict(options or {}))
    opts.setdefault("error_on_fail", False)
    if name == "hpipm":  # one dense stage: HPIPM's OCP structure with N = 1, no states
        opts.update(N=1, nx=[0, 0], nu=[p, 0], ng=[p, 0])
    a_sp = ca.DM(difference_matrix(p)).sparsity()
    return ca.conic(f"mpc_qp_{name}", plugin, {"h": ca.Sparsity.dense(p, p), "a": a_sp}, opts)


def _merge(base: dict, over: dict) -> dict:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def difference_matrix(p: int) -> np.ndarray:
    """D with (D u)_0 = u_0 and (D u)_k = u_k - u_{k-1}."""
    return np.eye(p) - np.eye(p, k=-1)


_ROLLOUT_CACHE: dict[tuple, Any] = {}


def make_rollout(horizon: int, dt_s: float, integrator: str = "rk4", substeps: int = 1):
    """CasADi Function ``(z0[3], U[p], V[p], L) -> (Y[2p], J[2p, p] dense, theta[p])``.

    Y stacks the predicted CW positions (x_1, y_1, ..., x_p, y_p) of Eq. (1) (``kinematic_bicycle_rhs``
    on casadi symbols) under steering U and speed schedule V; J = dY/dU is the condensed LTV
    prediction matrix of the linearisation along that rollout, built by the recursion
    J_k = A_k J_{k-1} + B_k e_k^T with A_k, B_k the casadi jacobians of one discrete step (the same
    numbers as ``jacobian(Y, U)``, a tenth of the operations).
    """
    key = (int(horizon), float(dt_s), integrator, int(substeps))
    if key in _ROLLOUT_CACHE:
        return _ROLLOUT_CACHE[key]
    import casadi as ca

    if integrator not in INTEGRATORS:
        raise ValueError(f"mpc: unknown integrator {integrator!r}; valid: {', '.join(INTEGRATORS)}")
    ops = casadi_ops()
    p = int(horizon)

    def f(z, delta, v, wheelbase):
        # Speed is a known schedule here (v_dot of Eq. 1 is not part of the lateral model).
        xd, yd, thd, _ = kinematic_bicycle_rhs(z[0], z[1], z[2], v, delta, 0.0, 0.0, wheelbase,
                                               1.0, 0.0, 0.0, 0.0, ops=ops)
        return ca.vertcat(xd, yd, thd)

    step = rk4_step if integrator == "rk4" else euler_step
    h = float(dt_s) / int(substeps)
    z, u, v, wb = ca.SX.sym("z", 3), ca.SX.sym("u"), ca.SX.sym("v"), ca.SX.sym("L")
    zn = z
    for _ in range(int(substeps)):
        zn = step(f, zn, u, v, wb, dt=h)
    one_step = ca.Function("mpc_step", [z, u, v, wb], [zn, ca.jacobian(zn, z), ca.jacobian(zn, u)])

    z0, U, V, L = ca.SX.sym("z0", 3), ca.SX.sym("U", p), ca.SX.sym("V", p), ca.SX.sym("L")
    zk = z0
    J = ca.SX(3, p)
    ys, jrows, ths = [], [], []
    for k in range(p):
        zk, A, B = one_step(zk, U[k], V[k], L)
        J = ca.mtimes(A, J)
        J[:, k] = J[:, k] + B
        ys.append(zk[0:2])
        jrows.append(J[0:2, :])
        ths.append(zk[2])
    fn = ca.Function("mpc_rollout", [z0, U, V, L], [ca.vertcat(*ys), ca.densify(ca.vertcat(*jrows)), ca.vertcat(*ths)],
                     ["z0", "U", "V", "L"], ["Y", "J", "theta"])
    _ROLLOUT_CACHE[key] = fn
    return fn


class _Buffered:
    """Zero-copy calls of a casadi Function (``Function.buffer()``) on preallocated numpy arrays.

    Converting numpy arrays to casadi DMs costs ~0.1 ms for a 40 x 40 matrix; binding buffers once
    makes a call cost what the solver costs. ``args``/``res``: name -> float64 array (column-major
    nonzeros of that port; the arrays are owned here and updated in place by the caller).
    """

    def __init__(self, fn, direct: bool = False):
        self.fn = fn
        self.direct = bool(direct)
        self.args: dict[str, np.ndarray] = {}
        self.res: dict[str, np.ndarray] = {}
        self._shapes: dict[str, tuple] = {}
        if not self.direct:
            self.buf, self._eval = fn.buffer()
        for i, name in enumerate(fn.name_in()):
            n = fn.nnz_in(i)
            if n == 0:
                continue
            self.args[name] = np.zeros(n)
            self._shapes[name] = (fn.size1_in(i), fn.size2_in(i))
            if not self.direct:
                self.buf.set_arg(i, memoryview(self.args[name]))
        for i, name in enumerate(fn.name_out()):
            self.res[name] = np.zeros(fn.nnz_out(i))
            if not self.direct:
                self.buf.set_res(i, memoryview(self.res[name]))

    def __call__(self) -> int:
        if self.direct:  # the ordinary (converting) call; for plugins that misbehave with buffers
            out = self.fn(**{k: v.reshape(self._shapes[k], order="F") for k, v in self.args.items()})
            for k, v in out.items():
                if k in self.res:
                    self.res[k][:] = np.asarray(v.nonzeros())
            return 0
        self._eval()
        return int(self.buf.ret())

    def stats(self) -> dict:
        return self.fn.stats() if self.direct else self.buf.stats()


def feedforward_steer(curvature_1_m: np.ndarray, wheelbase_m: float) -> np.ndarray:
    """Steer that makes CW follow curvature kappa in Eq. (1): kappa L = tan d cos(atan(tan d / 2))."""
    kl = np.clip(curvature_1_m * wheelbase_m, -1.9, 1.9)
    return np.arctan(kl / np.sqrt(1.0 - 0.25 * kl * kl))


def unwrap_against(angles: np.ndarray, anchor: float) -> np.ndarray:
    """Unwrap a sequence of angles and shift it by 2 pi k so that its first is within pi of anchor."""
    two_pi = 2.0 * math.pi
    jumps = np.round(np.diff(angles) / two_pi)
    a = angles.copy()
    a[1:] -= two_pi * np.cumsum(jumps)
    return a + two_pi * round((anchor - a[0]) / two_pi)


@dataclass
class _RowState:
    solver: Any
    u_prev_sol: np.ndarray | None = None  # last optimal (or fallback) steering sequence
    lam_x: np.ndarray | None = None
    lam_a: np.ndarray | None = None
    shifts_left: int = 0  # fallback shifts still available in u_prev_sol
    disturbance_rad: float = 0.0  # d_hat, the estimated steering offset (disturbance_model="steer_offset")
    last_pose: np.ndarray | None = None  # pose and speed of the previous step, for the estimate
    last_speed: float = 0.0
    past_cmds: tuple[float, ...] = ()  # the commands of the steps before the last (oldest first)


@dataclass
class MPCStats:
    solves: int = 0
    solver_failures: int = 0
    fallbacks: int = 0  # steps whose command came from a fallback (shifted or straight)
    fallbacks_straight: int = 0
    solve_times_s: list = field(default_factory=list)  # the QP solver call alone
    step_times_s: list = field(default_factory=list)  # one row's whole MPC step (linearise, condense, solve)
    iterations: list = field(default_factory=list)


class MPCController(nn.Module):
    """LTV-MPC (steering only) on the kinematic bicycle; one casadi QP solver per batch row."""

    def __init__(self, *, horizon: int = 40, dt_s: float = 0.1, q_pos: float = 2.5, qf_pos: float = 3.5,
                 r_steer: float = 1.0, r_rate: float = 1.0, steer_limit_rad: float = 1.0,
                 steer_rate_limit_rad_s: float = 0.5, solver: str = "qpoases", solver_options: dict | None = None,
                 warm_start: bool = True, integrator: str = "rk4", substeps: int = 1,
                 speed_blend_tau_s: float = 1.0, reference_sampling: str = "arc_length",
                 disturbance_model: str = "none", disturbance_tau_s: float = 1.0,
                 disturbance_limit_rad: float = 0.2, disturbance_max_lat_accel_m_s2: float = 2.0,
                 disturbance_max_steer_rate_rad_s: float = 0.1, disturbance_command_steps: int = 2,
                 log_failures: int = 20):
        super().__init__()
        if horizon < 2:
            raise ValueError(f"mpc: horizon must be >= 2, got {horizon}")
        if dt_s <= 0 or steer_limit_rad <= 0 or steer_rate_limit_rad_s <= 0:
            raise ValueError("mpc: dt_s, steer_limit_rad and steer_rate_limit_rad_s must be > 0")
        if min(q_pos, qf_pos, r_steer, r_rate) < 0:
            raise ValueError("mpc: weights must be >= 0")
        if reference_sampling not in REFERENCE_SAMPLINGS:
            raise ValueError(f"mpc: unknown reference_sampling {reference_sampling!r}; "
                             f"valid: {', '.join(REFERENCE_SAMPLINGS)}")
        if substeps < 1:
            raise ValueError(f"mpc: substeps must be >= 1, got {substeps}")
        if disturbance_model not in DISTURBANCE_MODELS:
            raise ValueError(f"mpc: unknown disturbance_model {disturbance_model!r}; "
                             f"valid: {', '.join(DISTURBANCE_MODELS)}")
        if not (disturbance_tau_s > 0 and disturbance_limit_rad >= 0 and disturbance_max_lat_accel_m_s2 > 0
                and disturbance_max_steer_rate_rad_s > 0):
            raise ValueError("mpc: disturbance_tau_s, disturbance_max_lat_accel_m_s2 and "
                             "disturbance_max_steer_rate_rad_s must be > 0, disturbance_limit_rad >= 0")
        if int(disturbance_command_steps) != disturbance_command_steps or disturbance_command_steps < 1:
            raise ValueError(f"mpc: disturbance_command_steps must be an integer >= 1, got {disturbance_command_steps!r}")
        check_solver(solver)
        self.p = int(horizon)
        self.dt_s = float(dt_s)
        self.steer_limit = float(steer_limit_rad)
        self.rate_step = float(steer_rate_limit_rad_s) * self.dt_s
        self.solver_name = solver
        self.solver_options = dict(solver_options or {})
        self.warm_start = bool(warm_start)
        self.speed_blend_tau_s = float(speed_blend_tau_s)
        self.reference_sampling = reference_sampling
        self.log_failures = int(log_failures)
        self.disturbance_model = disturbance_model
        self.disturbance_tau_s = float(disturbance_tau_s)
        self.disturbance_limit_rad = float(disturbance_limit_rad)
        self.disturbance_max_lat_accel_m_s2 = float(disturbance_max_lat_accel_m_s2)
        self.disturbance_max_steer_step_rad = float(disturbance_max_steer_rate_rad_s) * self.dt_s
        self.disturbance_command_steps = int(disturbance_command_steps)
        # commands kept per row: the two before the last (the steady-command gate) and the N - 1 before
        # the last that the comparison averages
        self._past_cmds_kept = max(2, self.disturbance_command_steps - 1)
        self._r_steer = float(r_steer)
        self.rollout = make_rollout(self.p, self.dt_s, integrator, substeps)
        p = self.p
        w = np.full(2 * p, float(q_pos))
        w[-2:] = float(qf_pos)
        self._w = w
        D = difference_matrix(p)
        self._D = D
        import casadi as ca

        self._a_nz = np.asarray(ca.DM(D).nonzeros(), dtype=float)  # same sparsity as make_qp_solver's A
        self._roll = _Buffered(self.rollout)
        self._h_const = 2.0 * (float(r_steer) * np.eye(p) + float(r_rate) * D.T @ D)
        self._g_prev = -2.0 * float(r_rate) * D.T[:, 0]  # times u_prev
        self._decay = np.exp(-np.arange(p) * self.dt_s / self.speed_blend_tau_s) if self.speed_blend_tau_s > 0 \
            else np.zeros(p)
        self._rows: list[_RowState] = []
        self.stats_ = MPCStats()
        make_qp_solver(solver, p, self.solver_options)  # fail at construction, not at the first step

    # ------------------------------------------------------------------ bookkeeping
    def reset(self) -> None:
        self._rows = []
        self.stats_ = MPCStats()

    def _row(self, i: int) -> _RowState:
        while len(self._rows) <= i:
            # casadi 3.8.2's hpipm ignores changed data under Function.buffer(): ordinary calls there.
            qp = _Buffered(make_qp_solver(self.solver_name, self.p, self.solver_options),
                           direct=self.solver_name in _DIRECT_CALL_SOLVERS)
            qp.args["a"][:] = self._a_nz
            qp.args["lbx"][:] = -self.steer_limit
            qp.args["ubx"][:] = self.steer_limit
            self._rows.append(_RowState(solver=qp))
        return self._rows[i]

    def stats(self) -> dict:
        st = self.stats_
        it = [i for i in st.iterations if i is not None and i >= 0]
        return {
            "solver": self.solver_name,
            "solves": st.solves,
            "solver_failures": st.solver_failures,
            "fallbacks": st.fallbacks,
            "fallbacks_straight": st.fallbacks_straight,
            "iterations_p50": float(np.median(it)) if it else None,
            "iterations_max": int(max(it)) if it else None,
            "disturbance_model": self.disturbance_model,
            "disturbance_rad": self.disturbances() if self.disturbance_model != "none" else None,
        }

    def run_stats(self) -> dict:
        """For results.json: ``{"mpc": {...}, "timing": {"mpc_solve_ms_p50", ...}}``."""
        def pct(xs, q):
            return float(1e3 * np.percentile(xs, q)) if len(xs) else None

        st = self.stats_
        return {
            "mpc": self.stats(),
            "timing": {"mpc_solve_ms_p50": pct(st.solve_times_s, 50), "mpc_solve_ms_p99": pct(st.solve_times_s, 99),
                       "mpc_step_ms_p50": pct(st.step_times_s, 50), "mpc_step_ms_p99": pct(st.step_times_s, 99)},
        }

    # ------------------------------------------------------------------ one step
    def forward(self, pose: torch.Tensor, speed_m_s: torch.Tensor, prev_steer_cmd_rad: torch.Tensor,
                ref_window: torch.Tensor, step_count: torch.Tensor, wheelbase_m: torch.Tensor) -> torch.Tensor:
        pose_np = pose.detach().cpu().double().numpy()
        v_np = speed_m_s.detach().cpu().double().numpy()
        prev_np = prev_steer_cmd_rad.detach().cpu().double().numpy()
        ref_np = ref_window.detach().cpu().double().numpy()
        steps_np = step_count.detach().cpu().numpy()
        wb_np = wheelbase_m.detach().cpu().double().numpy()
        B = pose_np.shape[0]
        out = np.empty(B)
        for i in range(B):
            t0 = time.perf_counter()
            row = self._row(i)
            if int(steps_np[i]) == 0:  # new episode: no previous solution to shift, no estimate
                row.u_prev_sol, row.lam_x, row.lam_a, row.shifts_left = None, None, None, 0
                row.disturbance_rad, row.last_pose, row.past_cmds = 0.0, None, ()
            elif self.disturbance_model == "steer_offset":
                self.estimate_disturbance(row, pose_np[i], float(v_np[i]), float(prev_np[i]), float(wb_np[i]))
            out[i] = self.solve_row(row, pose_np[i], float(v_np[i]), float(prev_np[i]), ref_np[i], float(wb_np[i]))
            row.last_pose, row.last_speed = pose_np[i].copy(), float(v_np[i])
            self.stats_.step_times_s.append(time.perf_counter() - t0)
        return torch.as_tensor(out, dtype=pose.dtype, device=pose.device)

    def estimate_disturbance(self, row: _RowState, pose: np.ndarray, v: float, u_prev: float,
                             wheelbase_m: float) -> None:
        """Update ``row.disturbance_rad`` from the yaw change since the previous step (module doc)."""
        past, row.past_cmds = row.past_cmds, (row.past_cmds + (u_prev,))[-self._past_cmds_kept:]
        if row.last_pose is None or not (np.isfinite(pose).all() and math.isfinite(v) and math.isfinite(u_prev)):
            return
        if len(past) < self._past_cmds_kept or max(abs(u_prev - past[-1]), abs(past[-1] - past[-2])) \
                > self.disturbance_max_steer_step_rad:
            return  # the wheels or the yaw still follow a change of the command
        v_mean = 0.5 * (v + row.last_speed)
        if v_mean < _ESTIMATE_MIN_SPEED_M_S:
            return
        dtheta = math.remainder(float(pose[2] - row.last_pose[2]), 2.0 * math.pi)
        if v_mean * abs(dtheta) / self.dt_s > self.disturbance_max_lat_accel_m_s2:
            return
        steer_seen = float(feedforward_steer(np.asarray(dtheta / (v_mean * self.dt_s)), wheelbase_m))
        n_before = self.disturbance_command_steps - 1  # the commands it answers: u_prev and these
        steer_cmd = (u_prev + sum(past[len(past) - n_before:])) / self.disturbance_command_steps
        gain = min(1.0, self.dt_s / self.disturbance_tau_s)
        d = row.disturbance_rad + gain * (steer_seen - steer_cmd - row.disturbance_rad)
        row.disturbance_rad = float(np.clip(d, -self.disturbance_limit_rad, self.disturbance_limit_rad))

    def disturbances(self) -> list[float]:
        """The current steering-offset estimate of each row (rad; 0 without a disturbance model)."""
        return [r.disturbance_rad for r in self._rows]

    def reference_points(self, pose: np.ndarray, v0: float, ref: np.ndarray, wheelbase_m: float):
        """Speed schedule V[p] and the reference R[2p] (x_1, y_1, ...), kappa[p] at the prediction steps."""
        p, dt = self.p, self.dt_s
        n = ref.shape[0]
        if n < 2:
            raise ValueError("mpc: ref_window needs at least 2 waypoints")
        heading = unwrap_against(ref[:, REF_HEADING], float(pose[2]))
        # Arc length of the car along the window (projection onto the first waypoint's tangent).
        c0, s0 = math.cos(heading[0]), math.sin(heading[0])
        s_car = ref[0, REF_S] - ((ref[0, REF_X] - pose[0]) * c0 + (ref[0, REF_Y] - pose[1]) * s0)
        k = np.arange(p)
        v_ref = ref[np.minimum(k, n - 1), REF_SPEED]
        V = np.maximum(v_ref + (v0 - ref[0, REF_SPEED]) * self._decay, 0.0)
        # Window extended by one point at each end along its end headings (extrapolation).
        big = 1e3
        s_col = np.concatenate([[ref[0, REF_S] - big], ref[:, REF_S], [ref[-1, REF_S] + big]])
        x_col = np.concatenate([[ref[0, REF_X] - big * c0], ref[:, REF_X],
                                [ref[-1, REF_X] + big * math.cos(heading[-1])]])
        y_col = np.concatenate([[ref[0, REF_Y] - big * s0], ref[:, REF_Y],
                                [ref[-1, REF_Y] + big * math.sin(heading[-1])]])
        kap_col = np.concatenate([[ref[0, REF_CURVATURE]], ref[:, REF_CURVATURE], [ref[-1, REF_CURVATURE]]])
        if self.reference_sampling == "arc_length":
            q = s_car + np.cumsum(V) * dt  # arc length reached after k+1 steps
        else:  # time: waypoint j is at time tau0 + j dt, step k+1 at (k+1) dt -> fractional index
            tau0 = float(np.clip((ref[0, REF_S] - s_car) / max(ref[0, REF_SPEED], 0.1), 0.0, dt))
            idx = (k + 1) - tau0 / dt
            q = np.interp(idx, np.arange(n, dtype=float), ref[:, REF_S])
            beyond = idx > n - 1
            q[beyond] = ref[-1, REF_S] + (idx[beyond] - (n - 1)) * ref[-1, REF_SPEED] * dt
        R = np.empty(2 * p)
        R[0::2] = np.interp(q, s_col, x_col)
        R[1::2] = np.interp(q, s_col, y_col)
        kappa = np.interp(q, s_col, kap_col)
        return V, R, kappa

    def solve_row(self, row: _RowState, pose: np.ndarray, v0: float, u_prev: float, ref: np.ndarray,
                  wheelbase_m: float) -> float:
        """One MPC step of one row: the steering command (rad)."""
        p = self.p
        st = self.stats_
        u_prev = float(np.clip(u_prev, -self.steer_limit, self.steer_limit)) if math.isfinite(u_prev) else 0.0
        d = row.disturbance_rad  # 0 unless disturbance_model="steer_offset"
        try:
            if not (np.isfinite(pose).all() and math.isfinite(v0) and np.isfinite(ref).all()):
                raise FloatingPointError("non-finite observation")
            V, R, kappa = self.reference_points(pose, v0, ref, wheelbase_m)
            # Operating point: the previous optimum shifted one step, else the reference feed-forward.
            if row.u_prev_sol is not None:
                ubar = np.concatenate([row.u_prev_sol[1:], row.u_prev_sol[-1:]])
            else:
                ubar = np.clip(feedforward_steer(kappa, wheelbase_m) - d, -self.steer_limit, self.steer_limit)
            rb = self._roll
            rb.args["z0"][:] = pose[:3]
            rb.args["U"][:] = ubar + d  # the road-wheel angles of the model: command + offset
            rb.args["V"][:] = V
            rb.args["L"][0] = wheelbase_m
            if rb() != 0:
                raise RuntimeError("rollout evaluation failed")
            Ybar = rb.res["Y"]
            J = rb.res["J"].reshape(2 * p, p, order="F")
            # Condensed QP in U: Y = J U + (Ybar - J ubar).
            r0 = Ybar - J @ ubar - R
            JW = J.T * self._w
            H = 2.0 * (JW @ J) + self._h_const
            g = 2.0 * (JW @ r0) + self._g_prev * u_prev
            if d != 0.0:  # r_steer on the road-wheel angle U + d: its linear term
                g = g + 2.0 * self._r_steer * d
            lba = np.full(p, -self.rate_step)
            uba = np.full(p, self.rate_step)
            lba[0] += u_prev
            uba[0] += u_prev
            x0 = ubar if self.warm_start else np.zeros(p)
            # A warm start must itself be feasible-ish: clip to the box.
            x0 = np.clip(x0, -self.steer_limit, self.steer_limit)
            t0 = time.perf_counter()
            u, lam_x, lam_a, iters, ok, status = self._call_solver(row, H, g, lba, uba, x0)
            st.solve_times_s.append(time.perf_counter() - t0)
            st.solves += 1
            st.iterations.append(iters)
            if not ok or u is None or not np.isfinite(u).all():
                raise RuntimeError(f"solver {self.solver_name} failed: {status}")
        except Exception as e:  # noqa: BLE001 - a failed step falls back, the run goes on
            return self._fallback(row, u_prev, e)
        row.u_prev_sol = u
        row.lam_x, row.lam_a = lam_x, lam_a
        row.shifts_left = p - 1
        # Guard the limits exactly (solver tolerances are ~1e-6).
        u0 = float(np.clip(u[0], u_prev - self.rate_step, u_prev + self.rate_step))
        return float(np.clip(u0, -self.steer_limit, self.steer_limit))

    def _call_solver(self, row: _RowState, H, g, lba, uba, x0):
        """Call the row's casadi QP; returns (u, lam_x, lam_a, iterations, ok, status)."""
        qp = row.solver
        a = qp.args
        a["h"][:] = H.ravel(order="F")
        a["g"][:] = g
        a["lba"][:] = lba
        a["uba"][:] = uba
        a["x0"][:] = x0
        if self.warm_start and row.lam_x is not None:
            a["lam_x0"][:-1] = row.lam_x[1:]
            a["lam_x0"][-1] = row.lam_x[-1]
            a["lam_a0"][:-1] = row.lam_a[1:]
            a["lam_a0"][-1] = row.lam_a[-1]
        else:
            a["lam_x0"][:] = 0.0
            a["lam_a0"][:] = 0.0
        ret = qp()
        stats = qp.stats()
        ok = ret == 0 and bool(stats.get("success", False))
        iters = stats.get("iter_count", -1)
        if (iters is None or iters < 0) and isinstance(stats.get("solver_stats"), dict):
            iters = stats["solver_stats"].get("iter_count", -1)
        if iters is not None and iters < 0:
            iters = None
        status = stats.get("return_status", stats.get("unified_return_status"))
        r = qp.res
        return r["x"].copy(), r["lam_x"].copy(), r["lam_a"].copy(), iters, ok, status

    def _fallback(self, row: _RowState, u_prev: float, err: BaseException) -> float:
        st = self.stats_
        st.solver_failures += 1
        st.fallbacks += 1
        if row.u_prev_sol is not None and row.shifts_left > 0:
            row.u_prev_sol = np.concatenate([row.u_prev_sol[1:], row.u_prev_sol[-1:]])
            row.shifts_left -= 1
            target, how = float(row.u_prev_sol[0]), "previous solution shifted"
        else:
            row.u_prev_sol, row.shifts_left = None, 0
            st.fallbacks_straight += 1
            target, how = 0.0, "straight ahead"
        row.lam_x = row.lam_a = None
        n = st.solver_failures
        if n <= self.log_failures or n % 100 == 0:
            log.warning("mpc: solve failed (%s: %s); fallback: %s (failures so far: %d)",
                        type(err).__name__, err, how, n)
        u = float(np.clip(target, u_prev - self.rate_step, u_prev + self.rate_step))
        return float(np.clip(u, -self.steer_limit, self.steer_limit))


def make_mpc(**kwargs) -> TensorDictModule:
    """``MPCController(**kwargs)`` as a TensorDictModule on the env's keys, writing ``steer_cmd_rad``.

    The controller (``module.module``) has ``stats()`` and ``run_stats()`` (found by launch/run.py
    among the policy's submodules).
    """
    return TensorDictModule(MPCController(**kwargs), in_keys=MPC_IN_KEYS, out_keys=MPC_OUT_KEYS)
