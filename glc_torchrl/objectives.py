"""TorchRL LossModules of the paper's online learning (Sec. III-A e_m, Sec. III-B e_c, Sec. IV).

Both read a transition TensorDict as a TorchRL Collector (or ``env.rollout``) produces it, any
batch shape (flattened inside): the observation at step k at the root (``pose``, ``speed_m_s``,
``wheels_sd_m``, ``heading_error_rad``, ``prev_steer_cmd_rad``, ``lateral_error_m``,
``progress_s_m``, ``desired``, ``params``), the action of step k (``steer_cmd_rad``, ``throttle``,
``brake``) and the observation at k+1 under ``"next"`` (``pose``, ``speed_m_s``).

Loss: SmoothL1 with beta = 1 (the paper's definition: 0.5 e^2 for |e| < 1, |e| - 0.5 otherwise),
mean over the valid rows and the error components. Rows with a non-finite input or target are
left out (a ``("collector", "mask")`` entry, when present, also masks padded steps).

- ``GVMLoss``: e_m = X_{k+1} - X_hat_{k+1}, X = (x, y, theta, v), the heading component wrapped to
  (-pi, pi]. The GVM gets the COMMANDED steer (``steer_cmd_rad``, clipped to 1 rad as the env
  does): the env adds D1's ``params.steer_offset_rad`` after the policy, and the GVM must learn its
  effect; it never reads that key.
- ``GLCLoss``: delta_k = GLC(G_c at k); X_hat_{k+1} = GVM(X_k, delta_k, measured throttle/brake);
  e_c = Y_d - D X_hat_{k+1}, Y_d = ``desired[..., :2]`` (Algorithm 1's point, x, y): ``error="xy"``,
  the paper's. ``error="lateral"`` (ours) keeps only the component of e_c along the path normal at
  Y_d, ``n = (-sin psi_d, cos psi_d)``. Why: Algorithm 1's Y_d is the first waypoint past s, i.e.
  0 to v t_s ahead while the car travels about v t_s per step, so the car mostly OVERSHOOTS Y_d
  longitudinally; the one-step position depends on delta only through the slip angle beta
  (x_dot = v cos(theta + beta)), and the longitudinal part of e_c is reduced by steering HARD either
  way (cos beta < 1). On the stadium test that term drove the GLC into saturation and off the
  track within 2 s (with and without pre-training); the lateral reading completed the lap (see
  tests/test_glc.py). By default
  (``block_gvm_grads=True``) the GVM runs with DETACHED parameters (``torch.func.functional_call``),
  so the loss's gradient reaches G2O_c and MLP_c only, through the GVM's inputs (its actuator node
  and the bicycle prior), and never leaves a ``.grad`` on a GVM parameter (the paper: the error is
  backpropagated into G2O_c and MLP_c).
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torch.nn import functional as F
from torchrl.objectives import LossModule

from glc_torchrl.models.graphs import (  # noqa: F401  (wrap_angle_t re-exported)
    DESIRED_MODES, desired_from_td, glc_inputs_from_td, gvm_inputs_from_td, wrap_angle_t,
)
from glc_torchrl.models.bicycle import STEER_LIMIT_RAD  # noqa: F401  (re-exported)
from glc_torchrl.models.gvm import GraphVehicleModel

__all__ = ["GVMLoss", "GLCLoss", "smooth_l1", "state_from_td", "wrap_angle_t"]


def smooth_l1(e: Tensor, beta: float = 1.0) -> Tensor:
    """Mean SmoothL1 of an error tensor (the paper's loss, beta = 1)."""
    return F.smooth_l1_loss(e, torch.zeros_like(e), beta=beta, reduction="mean")


def state_from_td(td: TensorDictBase) -> Tensor:
    """X = (x, y, theta, v) at CW: ``[*, 4]`` from ``pose`` and ``speed_m_s``."""
    return torch.cat([td["pose"], td["speed_m_s"].unsqueeze(-1)], dim=-1)


def _flat(td: TensorDictBase) -> TensorDictBase:
    return td.reshape(-1) if td.batch_dims != 1 else td


def _valid(td: TensorDictBase, *tensors: Tensor) -> Tensor:
    ok = torch.ones(td.batch_size[0], dtype=torch.bool, device=td.device)
    for t in tensors:
        ok = ok & torch.isfinite(t.reshape(t.shape[0], -1)).all(-1)
    if ("collector", "mask") in td.keys(include_nested=True):
        ok = ok & td["collector", "mask"].reshape(-1).bool()
    return ok


def _actions(td: TensorDictBase) -> tuple[Tensor, Tensor, Tensor]:
    steer = td["steer_cmd_rad"].clamp(-STEER_LIMIT_RAD, STEER_LIMIT_RAD)
    throttle = td["throttle"].clamp(0.0, 1.0)
    brake = td["brake"].clamp(0.0, 1.0)
    return steer, throttle, brake


class GVMLoss(LossModule):
    """e_m of Sec. III-A. ``forward(td) -> TensorDict(loss_gvm, position_rmse_m, ...)``.

    Outputs (scalars): ``loss_gvm`` (differentiable), and, detached: ``position_rmse_m`` (one-step
    CW position error of the GVM, the paper's Table IV figure), ``prior_position_rmse_m`` (the bare
    bicycle's, same transitions), ``heading_rmse_rad``, ``speed_rmse_m_s``, ``num_valid``.
    """

    def __init__(self, gvm: GraphVehicleModel, t_s: float = 0.1, beta: float = 1.0):
        super().__init__()
        self.gvm = gvm
        self.t_s = float(t_s)
        self.beta = float(beta)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = _flat(tensordict)
        steer, throttle, brake = _actions(td)
        X = state_from_td(td)
        X_next = state_from_td(td["next"])
        ok = _valid(td, X, X_next, steer, throttle, brake, td["wheels_sd_m"])
        if not bool(ok.all()):
            td, steer, throttle, brake, X, X_next = td[ok], steer[ok], throttle[ok], brake[ok], X[ok], X_next[ok]
        params = td["params"]
        x, ea = gvm_inputs_from_td(td, steer, throttle, self.t_s, dtype=torch.float32)
        X_hat, _ = self.gvm(x, ea, X, steer, throttle, brake, params, self.t_s)
        e = X_next - X_hat
        e = torch.cat([e[..., :2], wrap_angle_t(e[..., 2:3]), e[..., 3:]], dim=-1)
        n = e.shape[0]
        loss = smooth_l1(e.to(torch.float32), self.beta) if n else X_hat.sum().float() * 0.0
        with torch.no_grad():
            prior = GraphVehicleModel.prior(X, steer, throttle, brake, params, self.t_s)
            ep = X_next[..., :2] - prior[..., :2]
            rmse = lambda v: torch.sqrt((v * v).sum(-1).mean()) if n else torch.tensor(math.nan)  # noqa: E731
            out = TensorDict(
                {
                    "position_rmse_m": rmse(e[..., :2].detach()).float(),
                    "prior_position_rmse_m": rmse(ep).float(),
                    "heading_rmse_rad": rmse(e[..., 2:3].detach()).float(),
                    "speed_rmse_m_s": rmse(e[..., 3:].detach()).float(),
                    "num_valid": torch.tensor(n),
                },
                batch_size=[],
            )
        out.set("loss_gvm", loss)
        return out


class GLCLoss(LossModule):
    """e_c of Sec. III-B. ``forward(td) -> TensorDict(loss_glc, position_error_m, steer_mean_rad)``.

    ``position_error_m``: mean |Y_d - D X_hat_{k+1}| (detached).
    """

    def __init__(self, glc, gvm: GraphVehicleModel, t_s: float = 0.1, beta: float = 1.0,
                 block_gvm_grads: bool = True, error: str = "xy", desired: str = "algorithm1",
                 lookahead_steps: float = 1.0, rate_weight: float = 0.0, horizon_steps: int = 1):
        super().__init__()
        if error not in ("xy", "lateral"):
            raise ValueError(f"GLCLoss: error must be 'xy' or 'lateral', got {error!r}")
        if desired not in DESIRED_MODES:
            raise ValueError(f"GLCLoss: desired must be one of {DESIRED_MODES}, got {desired!r}")
        if not (math.isfinite(rate_weight) and rate_weight >= 0.0):
            raise ValueError(f"GLCLoss: rate_weight must be finite and >= 0, got {rate_weight!r}")
        self.error = error
        self.desired = desired
        self.lookahead_steps = float(lookahead_steps)
        self.rate_weight = float(rate_weight)
        if int(horizon_steps) < 1:
            raise ValueError(f"GLCLoss: horizon_steps must be >= 1, got {horizon_steps!r}")
        self.horizon_steps = int(horizon_steps)
        self.glc = glc
        self.gvm = gvm
        self.t_s = float(t_s)
        self.beta = float(beta)
        self.block_gvm_grads = bool(block_gvm_grads)

    def _gvm(self, *args):
        if not self.block_gvm_grads:
            return self.gvm(*args)
        detached = {k: v.detach() for k, v in self.gvm.named_parameters()}
        return torch.func.functional_call(self.gvm, detached, args)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = _flat(tensordict)
        _, throttle, brake = _actions(td)
        X = state_from_td(td)
        desired = desired_from_td(td, self.desired, self.t_s, self.lookahead_steps)
        Y_d = desired[..., :2]
        ok = _valid(td, X, desired, throttle, brake, td["wheels_sd_m"])
        if not bool(ok.all()):
            td, throttle, brake, X, desired = td[ok], throttle[ok], brake[ok], X[ok], desired[ok]
            Y_d = desired[..., :2]
        xc, eac = glc_inputs_from_td(td, self.t_s, spec=self.glc.spec, dtype=torch.float32, desired=desired)
        delta = self.glc(xc, eac).to(X.dtype)  # [B], in [-1, 1]
        x, ea = gvm_inputs_from_td(td, delta, throttle, self.t_s, dtype=torch.float32)
        X_hat, _ = self._gvm(x, ea, X, delta, throttle, brake, td["params"], self.t_s, self.horizon_steps)
        e = Y_d - X_hat[..., :2]
        if self.error == "lateral":
            psi = desired[..., 2]
            e = (-torch.sin(psi) * e[..., 0] + torch.cos(psi) * e[..., 1]).unsqueeze(-1)
        e = e.to(torch.float32)
        n = e.shape[0]
        loss = smooth_l1(e, self.beta) if n else delta.sum().float() * 0.0
        if self.rate_weight > 0.0 and n:
            # steering-rate term (ours): SmoothL1 of the command's rate (rad/s) against the last command
            rate = ((delta - td["prev_steer_cmd_rad"].to(delta.dtype)) / self.t_s).to(torch.float32)
            loss = loss + self.rate_weight * smooth_l1(rate.unsqueeze(-1), self.beta)
        with torch.no_grad():
            out = TensorDict(
                {
                    "position_error_m": e.norm(dim=-1).mean() if n else torch.tensor(math.nan),
                    "steer_mean_rad": delta.detach().float().mean() if n else torch.tensor(math.nan),
                    "num_valid": torch.tensor(n),
                },
                batch_size=[],
            )
        out.set("loss_glc", loss)
        return out
