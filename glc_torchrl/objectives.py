"""TorchRL LossModules of the paper's online learning (Sec. III-A e_m, Sec. III-B e_c, Sec. IV).

These are what runs: the online learner (``glc_torchrl.learning.OnlineGLCLearner``) calls them for
each of its learners (``torch.func.functional_call`` + ``vmap`` over stacked weights), and
differentiates them with autograd.

Input: a transition TensorDict as a TorchRL Collector (or ``env.rollout``) produces it, any batch
shape (flattened inside), or the same entries as a nested dict of ``[N, ...]`` tensors
(``read_rows``): the observation at step k at the root (``pose``, ``speed_m_s``, ``wheels_sd_m``,
``heading_error_rad``, ``prev_steer_cmd_rad``, ``lateral_error_m``, ``progress_s_m``, ``desired``,
``ref_window``, ``params``), the action of step k (``steer_cmd_rad``, ``throttle``, ``brake``) and the
observation at k+1 under ``"next"`` (``pose``, ``speed_m_s``). A TensorDict in gives a TensorDict out
(batch size []); a dict in gives a dict out.

Loss: SmoothL1 with beta = 1 (the paper's definition: 0.5 e^2 for |e| < 1, |e| - 0.5 otherwise),
mean over the valid rows and the error components. Rows with a non-finite input or target are
left out (``rows["mask"]``, from a ``("collector", "mask")`` entry when present, also masks padded
steps): they are weighted 0 and their non-finite entries replaced before the networks, so the shapes stay
fixed (one code path for ``vmap`` and ``torch.compile``) and a NaN never reaches a gradient.
``num_valid`` counts the rows used; with none the loss is 0 and the statistics NaN.

- ``GVMLoss``: e_m = X_{k+1} - X_hat_{k+1}, X = (x, y, theta, v), the heading component wrapped to
  (-pi, pi]. The GVM gets the COMMANDED steer (``steer_cmd_rad``, clipped to 1 rad as the env
  does): the env adds D1's steering offset (``envs/perturbations``) after the policy, and the GVM must learn its
  effect; it never reads that key.
- ``GLCLoss``: delta_k = GLC(G_c at k) (``GraphLateralController.command``); X_hat_{k+H} = GVM
  rollout from X_k with delta_k and the measured throttle/brake held (``horizon_steps`` H);
  e_c = Y_d - D X_hat, Y_d = the desired point's (x, y): ``error="xy"``, the paper's.
  ``error="lateral"`` (ours) keeps only the component of e_c along the path normal at Y_d,
  ``n = (-sin psi_d, cos psi_d)``. Why: Algorithm 1's Y_d is the first waypoint past s, i.e.
  0 to v t_s ahead while the car travels about v t_s per step, so the car mostly OVERSHOOTS Y_d
  longitudinally; the one-step position depends on delta only through the slip angle beta
  (x_dot = v cos(theta + beta)), and the longitudinal part of e_c is reduced by steering HARD either
  way (cos beta < 1). On the stadium test that term drove the GLC into saturation and off the
  track within 2 s; the lateral reading completed the lap (tests/test_glc.py). ``rate_weight`` > 0
  (ours) adds that weight times the SmoothL1 of the command's rate (rad/s) against the previous
  command. ``horizon_loss="every_step"`` (ours, with ``desired="lookahead"``): the error is taken at
  every step j = 1..H of the rollout, to the reference point j L / H v t_s ahead (L =
  ``lookahead_steps``), and averaged, instead of at step H alone ("end"): the whole previewed
  path counts, not only where the rollout ends. ``horizon_loss="closed_loop"`` (ours, with
  ``desired="lookahead"``): the rollout does not hold delta_k; the GLC is evaluated again at each
  predicted state (its observation on the reference window, ``graphs.observation_on_window``), the
  GVM with the graph of that state, the error at each step j = 1..H is to the reference at the
  predicted car's own progress, and the rate term averages the rates of the H commands: the GLC
  learns from where its own later commands take the car (the MPC's view of its horizon), not from
  where one held command would. The GVM runs with DETACHED parameters, so the loss's gradient reaches G2O_c and MLP_c
  only, through the GVM's inputs (its actuator node and the bicycle prior), and never leaves a
  ``.grad`` on a GVM parameter (the paper: the error is backpropagated into G2O_c and MLP_c).
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torch.nn import functional as F
from torchrl.objectives import LossModule

from glc_torchrl.models.bicycle import STEER_LIMIT_RAD
from glc_torchrl.models.graphs import (DESIRED_MODES, desired_from_td, gvm_inputs_from_td, observation_on_window,
                                      wrap_angle_t)
from glc_torchrl.models.gvm import BICYCLE_PARAM_KEYS, GraphVehicleModel
from glc_torchrl.reference import interpolate_window

__all__ = ["GVMLoss", "GLCLoss", "GLC_ERRORS", "read_rows", "group_rows", "rows_per_group", "smooth_l1", "state_from_td"]

#: e_c readings (``GLCLoss(error=...)``)
GLC_ERRORS = ("xy", "lateral")

#: observation entries the losses read at the root (and the GLC policy, ``OBSERVATION_KEYS``)
OBSERVATION_KEYS = ("pose", "speed_m_s", "wheels_sd_m", "heading_error_rad", "prev_steer_cmd_rad",
                    "lateral_error_m", "progress_s_m", "desired", "ref_window")
ACTION_KEYS = ("steer_cmd_rad", "throttle", "brake")
NEXT_KEYS = ("pose", "speed_m_s")
#: vehicle parameters the losses read (``td["params", k]``): the bicycle prior's and the graphs'
PARAM_KEYS = tuple(BICYCLE_PARAM_KEYS) + ("track_front_m", "track_rear_m")


def read_rows(td: TensorDictBase, *, transitions: bool = True) -> dict[str, Any]:
    """The entries the losses (``transitions=True``) or the GLC policy (False) read, as a nested
    dict of plain tensors ``[n, ...]`` (``n`` = the batch's rows, flattened row-major; a one-dimensional
    batch's own tensors). Adds ``"mask"`` [n] bool: ``("collector", "mask")`` when present, else all
    True. ``group_rows`` splits them among learners.

    Each level is read in one pass (``items``), and a [B] batch's tensors are not reshaped: at batch 1
    a ``get`` and a ``reshape`` per entry cost about 0.1 ms for the 25 entries, more than the online
    step's whole compiled policy forward, where the grouping is a free view inside the graph."""
    nb = td.batch_dims
    n = td.batch_size.numel()

    def level(entries, keys):
        try:
            if nb == 1:
                return {k: entries[k] for k in keys}
            return {k: entries[k].reshape(n, *entries[k].shape[nb:]) for k in keys}
        except KeyError:
            missing = [k for k in keys if k not in entries]
            raise KeyError(f"read_rows: the batch lacks {missing} (it has {sorted(entries)})") from None

    def sub(name):
        if name not in root:
            raise KeyError(f"read_rows: the batch has no {name!r} entries (it has {sorted(root)})")
        return dict(root[name].items())

    root = dict(td.items())
    keys = OBSERVATION_KEYS + ACTION_KEYS if transitions else OBSERVATION_KEYS
    rows: dict[str, Any] = level(root, keys)
    rows["params"] = level(sub("params"), PARAM_KEYS)
    if transitions:
        rows["next"] = level(sub("next"), NEXT_KEYS)
    mask = td.get(("collector", "mask"), None) if "collector" in root else None
    rows["mask"] = (torch.ones(n, dtype=torch.bool, device=td.device) if mask is None
                    else mask.reshape(n).bool())
    return rows


def rows_per_group(rows: Mapping, groups: int) -> int:
    """How many of ``read_rows``' rows each of ``groups`` learners gets (ValueError if they do not split)."""
    n = rows["mask"].shape[0]
    if n % groups:
        raise ValueError(f"a batch of {n} rows does not split into {groups} learners")
    return n // groups


def group_rows(rows: Mapping, groups: int) -> dict[str, Any]:
    """``read_rows``' rows ``[n, ...]`` as ``[groups, n / groups, ...]``: group g is rows g n / groups
    to (g + 1) n / groups - 1 (with ``groups`` = a batch's first dimension, ``td[g]``)."""
    per_group = rows_per_group(rows, groups)

    def split(x):
        if isinstance(x, Mapping):
            return {k: split(v) for k, v in x.items()}
        return x.reshape(groups, per_group, *x.shape[1:])

    return split(rows)


def _as_rows(x) -> tuple[dict, bool]:
    """(rows [N, ...], came from a TensorDict)."""
    if isinstance(x, TensorDictBase):
        return read_rows(x), True
    return x, False


def _out(terms: dict[str, Tensor], as_td: bool):
    return TensorDict(terms, batch_size=[]) if as_td else terms


def smooth_l1(e: Tensor, beta: float = 1.0) -> Tensor:
    """Mean SmoothL1 of an error tensor (the paper's loss, beta = 1)."""
    return F.smooth_l1_loss(e, torch.zeros_like(e), beta=beta, reduction="mean")


def _masked_smooth_l1(e: Tensor, w: Tensor, n: Tensor, beta: float) -> Tensor:
    """SmoothL1 of ``e [N, C]`` averaged over the rows weighted ``w [N]`` (``n`` of them) and C."""
    per = F.smooth_l1_loss(e, torch.zeros_like(e), beta=beta, reduction="none").sum(-1)
    return (per * w).sum() / (n.clamp_min(1) * e.shape[-1])


def _masked_rms(e: Tensor, w: Tensor, n: Tensor) -> Tensor:
    """sqrt of the mean over the weighted rows of |e|^2 (float32); NaN without a row."""
    ms = ((e * e).sum(-1) * w).sum() / n.clamp_min(1)
    return torch.where(n > 0, ms.sqrt(), torch.full_like(ms, math.nan)).float()


def _masked_mean(v: Tensor, w: Tensor, n: Tensor) -> Tensor:
    """Mean of ``v [N]`` over the rows weighted ``w``; NaN without a row."""
    m = (v * w).sum() / n.clamp_min(1)
    return torch.where(n > 0, m, torch.full_like(m, math.nan))


def state_from_td(td: Mapping) -> Tensor:
    """X = (x, y, theta, v) at CW: ``[*, 4]`` from ``pose`` and ``speed_m_s``."""
    return torch.cat([td["pose"], td["speed_m_s"].unsqueeze(-1)], dim=-1)


def _finite(*tensors: Tensor) -> Tensor:
    """[N] True where every entry of each ``[N, ...]`` tensor is finite."""
    ok = None
    for t in tensors:
        f = torch.isfinite(t).reshape(t.shape[0], -1).all(-1)
        ok = f if ok is None else ok & f
    return ok


def _sanitized(rows: Mapping, fill: float = 0.0) -> dict:
    """The rows with every non-finite floating entry replaced by ``fill`` (vehicle parameters by 1):
    a left-out row then computes finite numbers (weighted 0), so no NaN reaches a gradient."""
    out = {}
    for k, v in rows.items():
        if isinstance(v, Mapping):
            out[k] = _sanitized(v, 1.0 if k == "params" else fill)
        elif v.is_floating_point():
            out[k] = torch.where(torch.isfinite(v), v, torch.full((), fill, dtype=v.dtype))
        else:
            out[k] = v
    return out


def _actions(rows: Mapping) -> tuple[Tensor, Tensor, Tensor]:
    steer = rows["steer_cmd_rad"]
    return (steer.clamp(-STEER_LIMIT_RAD, STEER_LIMIT_RAD), rows["throttle"].clamp(0.0, 1.0),
            rows["brake"].clamp(0.0, 1.0))


class GVMLoss(LossModule):
    """e_m of Sec. III-A. ``forward(rows) -> {loss_gvm, position_rmse_m, ...}``.

    Outputs (scalars): ``loss_gvm`` (differentiable), and, detached: ``position_rmse_m`` (one-step
    CW position error of the GVM, the paper's Table IV figure), ``prior_position_rmse_m`` (the bare
    bicycle's, same transitions), ``heading_rmse_rad``, ``speed_rmse_m_s``, ``num_valid``.
    """

    def __init__(self, gvm: GraphVehicleModel, t_s: float = 0.1, beta: float = 1.0):
        super().__init__()
        self.gvm = gvm
        self.t_s = float(t_s)
        self.beta = float(beta)

    def forward(self, tensordict):
        rows, as_td = _as_rows(tensordict)
        X, X_next = state_from_td(rows), state_from_td(rows["next"])
        steer, throttle, brake = _actions(rows)
        ok = rows["mask"] & _finite(X, X_next, steer, throttle, brake, rows["wheels_sd_m"],
                                    rows["heading_error_rad"], rows["prev_steer_cmd_rad"],
                                    *rows["params"].values())
        rows = _sanitized(rows)
        X, X_next = state_from_td(rows), state_from_td(rows["next"])
        steer, throttle, brake = _actions(rows)
        w, n = ok.to(X.dtype), ok.sum()
        x, ea = gvm_inputs_from_td(rows, steer, throttle, self.t_s, dtype=torch.float32)
        X_hat, _ = self.gvm(x, ea, X, steer, throttle, brake, rows["params"], self.t_s)
        e = X_next - X_hat
        e = torch.cat([e[..., :2], wrap_angle_t(e[..., 2:3]), e[..., 3:]], dim=-1)
        loss = _masked_smooth_l1(e.float(), w.float(), n, self.beta)
        e = e.detach()
        prior = GraphVehicleModel.prior(X, steer, throttle, brake, rows["params"], self.t_s)
        return _out({
            "loss_gvm": loss,
            "position_rmse_m": _masked_rms(e[..., :2], w, n),
            "prior_position_rmse_m": _masked_rms(X_next[..., :2] - prior[..., :2], w, n),
            "heading_rmse_rad": _masked_rms(e[..., 2:3], w, n),
            "speed_rmse_m_s": _masked_rms(e[..., 3:], w, n),
            "num_valid": n,
        }, as_td)


#: where along the GLC loss's GVM rollout the error is taken (``GLCLoss(horizon_loss=)``)
HORIZON_LOSSES = ("end", "every_step", "closed_loop")
#: how the rate term reduces the rollout's H steering rates per row (``GLCLoss(rate_reduce=)``): their
#: mean, or the largest, so one sharp command among H smooth ones is not diluted H-fold
RATE_REDUCTIONS = ("mean", "max")


class GLCLoss(LossModule):
    """e_c of Sec. III-B. ``forward(rows) -> {loss_glc, position_error_m, steer_mean_rad, num_valid}``.

    ``position_error_m``: mean |Y_d - D X_hat| over the valid rows (detached).
    """

    def __init__(self, glc, gvm: GraphVehicleModel, t_s: float = 0.1, beta: float = 1.0, error: str = "xy",
                 desired: str = "algorithm1", lookahead_steps: float = 1.0, rate_weight: float = 0.0,
                 horizon_steps: int = 1, steer_rate_limit_rad_s: float = 0.0, horizon_loss: str = "end",
                 rate_reduce: str = "mean", feedforward_steps: float | None = None, steer_filter_s: float = 0.0):
        super().__init__()
        if error not in GLC_ERRORS:
            raise ValueError(f"GLCLoss: error must be one of {GLC_ERRORS}, got {error!r}")
        if desired not in DESIRED_MODES:
            raise ValueError(f"GLCLoss: desired must be one of {DESIRED_MODES}, got {desired!r}")
        if not (math.isfinite(rate_weight) and rate_weight >= 0.0):
            raise ValueError(f"GLCLoss: rate_weight must be finite and >= 0, got {rate_weight!r}")
        if int(horizon_steps) < 1:
            raise ValueError(f"GLCLoss: horizon_steps must be >= 1, got {horizon_steps!r}")
        if not (math.isfinite(steer_rate_limit_rad_s) and steer_rate_limit_rad_s >= 0.0):
            raise ValueError(f"GLCLoss: steer_rate_limit_rad_s must be finite and >= 0 (0 = off), "
                             f"got {steer_rate_limit_rad_s!r}")
        self.error = error
        self.desired = desired
        self.lookahead_steps = float(lookahead_steps)
        self.rate_weight = float(rate_weight)
        self.horizon_steps = int(horizon_steps)
        if horizon_loss not in HORIZON_LOSSES:
            raise ValueError(f"GLCLoss: horizon_loss must be one of {HORIZON_LOSSES}, got {horizon_loss!r}")
        if horizon_loss in ("every_step", "closed_loop") and desired != "lookahead":
            raise ValueError(f"GLCLoss: horizon_loss={horizon_loss!r} needs desired='lookahead' (a reference point "
                             f"per step of the rollout), got desired={desired!r}")
        self.horizon_loss = horizon_loss
        if rate_reduce not in RATE_REDUCTIONS:
            raise ValueError(f"GLCLoss: rate_reduce must be one of {RATE_REDUCTIONS}, got {rate_reduce!r}")
        self.rate_reduce = rate_reduce
        self.steer_rate_limit_rad_s = float(steer_rate_limit_rad_s)
        if feedforward_steps is not None and not (math.isfinite(feedforward_steps) and feedforward_steps >= 0.0):
            raise ValueError(f"GLCLoss: feedforward_steps must be None (off) or finite and >= 0, got {feedforward_steps!r}")
        self.feedforward_steps = None if feedforward_steps is None else float(feedforward_steps)
        if not (math.isfinite(steer_filter_s) and steer_filter_s >= 0.0):
            raise ValueError(f"GLCLoss: steer_filter_s must be finite and >= 0 (0 = off), got {steer_filter_s!r}")
        self.steer_filter_s = float(steer_filter_s)
        #: ``GraphLateralController.command``'s settings, for the loss's commands and the policy's
        self.command_settings = dict(desired=self.desired, lookahead_steps=self.lookahead_steps,
                                     steer_rate_limit_rad_s=self.steer_rate_limit_rad_s,
                                     feedforward_steps=self.feedforward_steps, steer_filter_s=self.steer_filter_s)
        self.glc = glc
        self.gvm = gvm
        self.t_s = float(t_s)
        self.beta = float(beta)

    def position_error(self, desired: Tensor, X_hat: Tensor) -> Tensor:
        """e_c [N, C] from Y_d [N, 6] and the GVM's prediction X_hat [N, 4] (override for another error)."""
        e = desired[..., :2] - X_hat[..., :2]
        if self.error == "lateral":
            psi = desired[..., 2]
            e = (-torch.sin(psi) * e[..., 0] + torch.cos(psi) * e[..., 1]).unsqueeze(-1)
        return e

    def command(self, rows: Mapping) -> tuple[Tensor, Tensor]:
        """``(delta, Y_d)`` of the GLC at the observation ``rows`` with this loss's settings."""
        return self.glc.command(rows, self.t_s, **self.command_settings)

    def _gvm(self, *args):
        """The GVM with its parameters detached (a call with parameters that need no gradient, as
        the online learner's, is already that)."""
        params = dict(self.gvm.named_parameters())
        if not any(p.requires_grad for p in params.values()):
            return self.gvm(*args)
        return torch.func.functional_call(self.gvm, {k: v.detach() for k, v in params.items()}, args)

    def _closed_loop(self, rows: Mapping, X: Tensor, delta32: Tensor, throttle: Tensor, brake: Tensor
                     ) -> tuple[list[Tensor], list[Tensor]]:
        """The H-step rollout that re-evaluates the GLC at each predicted state
        (``horizon_loss="closed_loop"``): X_{j+1} = GVM(X_j, delta_j) with the GVM's graph read at X_j,
        delta_{j+1} = the GLC's command at ``observation_on_window(X_{j+1})`` (delta_0: at the
        measured observation). Returns the error at each X_{j+1} to the reference at its own progress
        (``position_error``; j = 0..H-1) and the rates (rad/s) of the H commands."""
        obs, state, delta = rows, X, delta32
        prev = rows["prev_steer_cmd_rad"].float()
        errs, rates = [], []
        for j in range(self.horizon_steps):
            rates.append((delta - prev) / self.t_s)
            steer = delta.to(X.dtype)
            x, ea = gvm_inputs_from_td(obs, steer, throttle, self.t_s, dtype=torch.float32)
            state, _ = self._gvm(x, ea, state, steer, throttle, brake, rows["params"], self.t_s)
            obs = observation_on_window(rows, state, steer)
            errs.append(self.position_error(interpolate_window(rows["ref_window"], obs["progress_s_m"]), state).float())
            if j + 1 < self.horizon_steps:
                prev = delta
                delta = self.command(obs)[0]
        return errs, rates

    def forward(self, tensordict):
        rows, as_td = _as_rows(tensordict)
        X = state_from_td(rows)
        _, throttle, brake = _actions(rows)
        ok = rows["mask"] & _finite(X, throttle, brake, rows["desired"], rows["ref_window"], rows["wheels_sd_m"],
                                    rows["heading_error_rad"], rows["prev_steer_cmd_rad"], rows["lateral_error_m"],
                                    rows["progress_s_m"], *rows["params"].values())
        rows = _sanitized(rows)
        X = state_from_td(rows)
        _, throttle, brake = _actions(rows)
        w, n = ok.to(X.dtype), ok.sum()
        delta32, desired = self.command(rows)
        delta = delta32.to(X.dtype)
        wf = w.float()
        if self.horizon_loss == "closed_loop":
            errs, rates = self._closed_loop(rows, X, delta32, throttle, brake)
            loss = sum(_masked_smooth_l1(ej, wf, n, self.beta) for ej in errs) / len(errs)
            e = errs[-1]
        else:  # the command held over the rollout
            rates = [(delta32 - rows["prev_steer_cmd_rad"].float()) / self.t_s]
            x, ea = gvm_inputs_from_td(rows, delta, throttle, self.t_s, dtype=torch.float32)
            if self.horizon_loss == "every_step" and self.horizon_steps > 1:
                H = self.horizon_steps
                path, _ = self._gvm(x, ea, X, delta, throttle, brake, rows["params"], self.t_s, H, True)
                points = [desired_from_td(rows, "lookahead", self.t_s, self.lookahead_steps * j / H)
                          for j in range(1, H)]
                errs = [self.position_error(y, X_j).float() for y, X_j in zip([*points, desired], path)]
                loss = sum(_masked_smooth_l1(ej, wf, n, self.beta) for ej in errs) / H
                e = errs[-1]
            else:
                X_hat, _ = self._gvm(x, ea, X, delta, throttle, brake, rows["params"], self.t_s, self.horizon_steps)
                e = self.position_error(desired, X_hat).float()
                loss = _masked_smooth_l1(e, wf, n, self.beta)
        if self.rate_weight > 0.0:
            if self.rate_reduce == "max":  # per row, the rollout's sharpest command
                rates = [torch.stack(rates).abs().amax(dim=0)]
            loss = loss + self.rate_weight * sum(_masked_smooth_l1(r.unsqueeze(-1), wf, n, self.beta)
                                                 for r in rates) / len(rates)
        return _out({
            "loss_glc": loss,
            "position_error_m": _masked_mean(e.detach().norm(dim=-1), wf, n),
            "steer_mean_rad": _masked_mean(delta32.detach(), wf, n),
            "num_valid": n,
        }, as_td)
