"""Graph-based Lateral Controller (GLC), the paper's Sec. III-B, and its online learner (Sec. IV).

    phi_c   = G2O_c(G_c)                                  (GLC_SPEC: 4 current + 4 desired nodes)
    w       = MLP_c((phi_c^desired)^f - (phi_c^current)^f)   (4 M -> 1)
    delta_k = clamp(2 w, -1, 1)  (rad)

**HardTanh.** The paper prints 1 for w > 1, -1 for w < -1, 2w otherwise, which jumps at |w| = 0.5;
we use the continuous reading ``clamp(2 w, -1, 1)`` (see /work/shared/paper/README.md). Its
gradient is 2 inside |w| < 0.5 and 0 beyond (a saturated output does not learn back by itself;
Adam's momentum and the changing inputs move it out in practice).

**Online learning** (``OnlineGLCLearner.update``, Fig. 3 / Sec. IV): per call one Adam step of the
GVM on e_m (``GVMLoss``; gated by the paper's optional epsilon on the one-step position RMSE,
default 0 = always), then one Adam step of the GLC on e_c (``GLCLoss``, through the just-updated
GVM with its parameters detached: the GLC step never moves the GVM).
"""
from __future__ import annotations

import time
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor, nn

from glc_torchrl.models.g2o import G2O, EdgeType, flatten_nodes
from glc_torchrl.models.graphs import DESIRED_MODES, desired_from_td, glc_graph_inputs, make_glc_spec
from glc_torchrl.models.gvm import GraphVehicleModel, make_mlp
from glc_torchrl.objectives import GLCLoss, GVMLoss

__all__ = [
    "GraphLateralController",
    "hardtanh2",
    "make_glc_policy",
    "GLC_IN_KEYS",
    "GLC_OUT_KEYS",
    "GLC_VARIANTS",
    "OnlineGLCLearner",
    "resolve_variant",
]

#: env keys the GLC policy reads (ARCHITECTURE.md key contract)
GLC_IN_KEYS = [
    "wheels_sd_m", "speed_m_s", "heading_error_rad", "prev_steer_cmd_rad", "lateral_error_m", "progress_s_m",
    "pose", "desired", "ref_window", ("params", "wheelbase_m"), ("params", "track_front_m"),
    ("params", "track_rear_m"),
]
GLC_OUT_KEYS = ["steer_cmd_rad"]


#: named presets of the GLC's open choices (``controller.variant``); see ARCHITECTURE.md
GLC_VARIANTS: dict[str, dict[str, Any]] = {
    # the paper as printed: x-y error to Algorithm 1's point, multiplicative Gamma only
    "paper": dict(error="xy", desired="algorithm1", lookahead_steps=1.0, horizon_steps=1, rate_weight=0.0,
                  gvm_bias=False, gvm_frame="global"),
    # the paper with the error projected on the path normal (session 1's default)
    "lateral": dict(error="lateral", desired="algorithm1", lookahead_steps=1.0, horizon_steps=1, rate_weight=0.0,
                    gvm_bias=False, gvm_frame="global"),
    # ours: smooth desired point H*v*t_s ahead reached by an H-step GVM rollout, steering-rate term,
    # additive GVM bias, GVM correction in the car's frame
    # (H = 3, weight 3e-3: chosen on full laps of the evaluation tracks, see ARCHITECTURE.md)
    "improved": dict(error="lateral", desired="lookahead", lookahead_steps=3.0, horizon_steps=3, rate_weight=3.0e-3,
                     gvm_bias=True, gvm_frame="body"),
}


def resolve_variant(variant: str, **overrides: Any) -> dict[str, Any]:
    """The settings of ``GLC_VARIANTS[variant]`` with every non-None ``overrides`` value applied."""
    if variant not in GLC_VARIANTS:
        raise ValueError(f"glc: unknown variant {variant!r}; valid variants: {', '.join(GLC_VARIANTS)}")
    out = dict(GLC_VARIANTS[variant])
    for k, v in overrides.items():
        if k not in out:
            raise ValueError(f"glc: {k!r} is not a variant setting; settings: {', '.join(out)}")
        if v is not None:
            out[k] = v
    return out


def hardtanh2(w: Tensor) -> Tensor:
    """The continuous reading of the paper's HardTanh: ``clamp(2 w, -1, 1)``."""
    return torch.clamp(2.0 * w, -1.0, 1.0)


class GraphLateralController(nn.Module):
    """GLC: ``forward(x, edge_attr) -> delta [*batch]`` (float32, rad, in [-1, 1]).

    Args:
        hidden_dim, heads, num_layers, out_dim: G2O_c (``out_dim`` = the paper's M_c).
        mlp_hidden, mlp_layers: MLP_c hidden width and number of hidden layers.
        current_to_desired: ``"all"`` (16 edges, default) or ``"same"`` (``make_glc_spec``).
        out_init_scale: the last layer of MLP_c is scaled by this at construction (1 = PyTorch's
            default init; smaller starts the untrained controller near delta = 0).
    """

    def __init__(self, hidden_dim: int = 32, heads: int = 2, num_layers: int = 2, out_dim: int = 16,
                 mlp_hidden: int = 64, mlp_layers: int = 2, current_to_desired: str = "all",
                 out_init_scale: float = 0.1):
        super().__init__()
        self.config = dict(kind="glc", hidden_dim=int(hidden_dim), heads=int(heads), num_layers=int(num_layers),
                           out_dim=int(out_dim), mlp_hidden=int(mlp_hidden), mlp_layers=int(mlp_layers),
                           current_to_desired=str(current_to_desired))
        self.spec = make_glc_spec(current_to_desired)
        self.g2o = G2O(self.spec, hidden_dim, heads, num_layers, out_dim)
        self.mlp = make_mlp(4 * out_dim, mlp_hidden, mlp_layers, 1)
        with torch.no_grad():
            self.mlp[-1].weight.mul_(out_init_scale)
            self.mlp[-1].bias.mul_(out_init_scale)

    def raw(self, x: dict[str, Tensor], edge_attr: dict[EdgeType, Tensor]) -> Tensor:
        """w = MLP_c(phi_desired^f - phi_current^f): ``[*batch]`` before the HardTanh."""
        p = next(self.parameters())
        x = {k: v.to(p.dtype) for k, v in x.items()}
        edge_attr = {k: v.to(p.dtype) for k, v in edge_attr.items()}
        phi = self.g2o(x, edge_attr)
        z = flatten_nodes(phi, ("desired",)) - flatten_nodes(phi, ("current",))
        return self.mlp(z).squeeze(-1)

    def forward(self, x: dict[str, Tensor], edge_attr: dict[EdgeType, Tensor]) -> Tensor:
        return hardtanh2(self.raw(x, edge_attr))


class _GLCPolicyModule(nn.Module):
    """Env tensors (GLC_IN_KEYS) -> steer_cmd_rad (dtype of the env, float64), without gradient."""

    def __init__(self, glc: GraphLateralController, t_s: float, desired: str = "algorithm1",
                 lookahead_steps: float = 1.0):
        super().__init__()
        self.glc = glc
        self.t_s = float(t_s)
        self.desired = desired
        self.lookahead_steps = float(lookahead_steps)

    def forward(self, wheels_sd_m, speed_m_s, heading_error_rad, prev_steer_cmd_rad, lateral_error_m, progress_s_m,
                pose, desired, ref_window, wheelbase_m, track_front_m, track_rear_m) -> Tensor:
        # Once an OnlineGLCLearner has run a fast update on this GLC: its engine (the same numbers,
        # a fraction of the time) records the forward for the learner's update of this observation.
        from glc_torchrl.controllers.batched import fast_policy_forward

        v = {"wheels_sd_m": wheels_sd_m, "speed_m_s": speed_m_s, "heading_error_rad": heading_error_rad,
             "prev_steer_cmd_rad": prev_steer_cmd_rad, "lateral_error_m": lateral_error_m,
             "progress_s_m": progress_s_m, "pose": pose, "desired": desired, "ref_window": ref_window,
             "wheelbase_m": wheelbase_m, "track_front_m": track_front_m, "track_rear_m": track_rear_m}
        fast = fast_policy_forward(self.glc, v, self.t_s, self.desired, self.lookahead_steps)
        if fast is not None:
            return fast.to(speed_m_s.dtype)
        with torch.no_grad():
            ref_heading = pose[..., 2] - heading_error_rad
            y_d = desired_from_td({"desired": desired, "ref_window": ref_window, "progress_s_m": progress_s_m,
                                   "speed_m_s": speed_m_s}, self.desired, self.t_s, self.lookahead_steps)
            x, ea = glc_graph_inputs(wheels_sd_m, speed_m_s, heading_error_rad, prev_steer_cmd_rad, lateral_error_m,
                                     progress_s_m, ref_heading, y_d, wheelbase_m, track_front_m, track_rear_m,
                                     self.t_s, spec=self.glc.spec, dtype=torch.float32)
            return self.glc(x, ea).to(speed_m_s.dtype)


def make_glc_policy(glc: GraphLateralController, t_s: float = 0.1, *, desired: str = "algorithm1",
                    lookahead_steps: float = 1.0) -> TensorDictModule:
    """The GLC as a TensorDictModule (in_keys ``GLC_IN_KEYS``, out_keys ``["steer_cmd_rad"]``).

    Shares ``glc``'s parameters (online updates act on the running policy at once); runs under
    ``no_grad``; batch [B] (the env's). ``desired``/``lookahead_steps``: how Y_d is chosen
    (``graphs.desired_from_td``; must match the learner's ``GLCLoss``). Compose with a PID
    (``controllers.compose``).
    """
    if desired not in DESIRED_MODES:
        raise ValueError(f"glc: unknown desired-point mode {desired!r}; valid: {', '.join(DESIRED_MODES)}")
    return TensorDictModule(_GLCPolicyModule(glc, t_s, desired, lookahead_steps), in_keys=list(GLC_IN_KEYS),
                            out_keys=list(GLC_OUT_KEYS))


class OnlineGLCLearner:
    """GVM + GLC + their Adam optimisers; ``update(batch)`` = one GVM step then one GLC step.

    Args:
        gvm, glc: the two networks (built after ``torch.manual_seed`` for reproducibility).
        t_s: sampling period (s).
        lr_gvm, lr_glc: Adam learning rates.
        gvm_epsilon: the paper's gate: the GVM is stepped only when the batch's one-step position
            RMSE (m) exceeds it (0 = always, the paper's runs).
        train_gvm, train_glc: set False to freeze one (losses are still computed and returned).
        block_gvm_grads, glc_error, desired, lookahead_steps, rate_weight, horizon_steps: passed to
            ``GLCLoss``.
    """

    def __init__(self, gvm: GraphVehicleModel, glc: GraphLateralController, t_s: float = 0.1, *,
                 lr_gvm: float = 1e-3, lr_glc: float = 1e-3, gvm_epsilon: float = 0.0,
                 train_gvm: bool = True, train_glc: bool = True, block_gvm_grads: bool = True,
                 glc_error: str = "xy", desired: str = "algorithm1", lookahead_steps: float = 1.0,
                 rate_weight: float = 0.0, horizon_steps: int = 1):
        self.gvm, self.glc = gvm, glc
        self.t_s = float(t_s)
        self.gvm_epsilon = float(gvm_epsilon)
        self.train_gvm, self.train_glc = bool(train_gvm), bool(train_glc)
        self.gvm_loss = GVMLoss(gvm, t_s)
        self.glc_loss = GLCLoss(glc, gvm, t_s, block_gvm_grads=block_gvm_grads, error=glc_error, desired=desired,
                                lookahead_steps=lookahead_steps, rate_weight=rate_weight,
                                horizon_steps=horizon_steps)
        self.opt_gvm = torch.optim.Adam(gvm.parameters(), lr=lr_gvm)
        self.opt_glc = torch.optim.Adam(glc.parameters(), lr=lr_glc)
        self.num_updates = 0
        self.num_gvm_steps = 0

    #: ``update`` runs on the fused engine of ``controllers/batched.py`` (the same maths as the
    #: LossModules below, to float32 rounding, about 3x faster); False (on an instance): the
    #: LossModule path. Networks or optimiser settings the engine does not cover fall back.
    fast = True

    # ------------------------------------------------------------------ update
    def update(self, batch: TensorDictBase) -> dict[str, Any]:
        """One online step on a transition batch ([B] or [B, T], with "next"). Returns floats."""
        if self.fast:
            from glc_torchrl.controllers.batched import fast_online_update

            fast = fast_online_update(self, batch)
            if fast is not None:
                return fast
        t0 = time.perf_counter()
        out_m = self.gvm_loss(batch)
        err = float(out_m["position_rmse_m"])
        gvm_stepped = self.train_gvm and int(out_m["num_valid"]) > 0 and err > self.gvm_epsilon
        if gvm_stepped:
            self.opt_gvm.zero_grad(set_to_none=True)
            out_m["loss_gvm"].backward()
            self.opt_gvm.step()
            self.num_gvm_steps += 1
        t1 = time.perf_counter()
        out_c = self.glc_loss(batch)
        if self.train_glc and int(out_c["num_valid"]) > 0:
            self.opt_glc.zero_grad(set_to_none=True)
            out_c["loss_glc"].backward()
            self.opt_glc.step()
        t2 = time.perf_counter()
        self.num_updates += 1
        return {
            "loss_gvm": float(out_m["loss_gvm"].detach()),
            "loss_glc": float(out_c["loss_glc"].detach()),
            "gvm_position_rmse_m": err,
            "prior_position_rmse_m": float(out_m["prior_position_rmse_m"]),
            "glc_position_error_m": float(out_c["position_error_m"]),
            "gvm_updated": bool(gvm_stepped),
            "gvm_update_ms": 1e3 * (t1 - t0),
            "glc_update_ms": 1e3 * (t2 - t1),
        }

    def pretrain(self, batch: TensorDictBase, gvm_steps: int = 0, glc_steps: int = 0) -> dict[str, float]:
        """Full-batch fitting on recorded transitions: ``gvm_steps`` Adam steps of the GVM on e_m,
        then ``glc_steps`` of the GLC on e_c through that GVM, with G_c built from the RECORDED
        states. A building block (tests, warm starts); the paper's whole pre-training -- the GVM on
        predetermined manoeuvres, then the GLC in the GVM's closed loop -- is
        ``envs.pretraining.pretrain_learner``. Returns the final losses.
        """
        out: dict[str, float] = {}
        for loss_fn, opt, key, steps in ((self.gvm_loss, self.opt_gvm, "loss_gvm", gvm_steps),
                                         (self.glc_loss, self.opt_glc, "loss_glc", glc_steps)):
            for _ in range(int(steps)):
                loss = loss_fn(batch)[key]
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                out[key] = float(loss.detach())
        return out

    # ------------------------------------------------------------------ checkpoints
    def signature(self) -> dict[str, Any]:
        """Architecture signature stored in checkpoints (the networks' constructor configs)."""
        return {"gvm": dict(self.gvm.config), "glc": dict(self.glc.config)}

    def state_dict(self) -> dict[str, Any]:
        return {
            "signature": self.signature(),
            "gvm": self.gvm.state_dict(),
            "glc": self.glc.state_dict(),
            "opt_gvm": self.opt_gvm.state_dict(),
            "opt_glc": self.opt_glc.state_dict(),
            "num_updates": self.num_updates,
            "num_gvm_steps": self.num_gvm_steps,
        }

    def load_state_dict(self, state: dict[str, Any], load_optimizers: bool = True) -> None:
        """Load a checkpoint; raises ValueError naming every architecture field that differs."""
        sig = state.get("signature")
        if sig is None:
            raise ValueError("checkpoint has no architecture signature")
        mine = self.signature()
        diffs = []
        for net in ("gvm", "glc"):
            a, b = sig.get(net, {}), mine[net]
            for k in sorted(set(a) | set(b)):
                if a.get(k) != b.get(k):
                    diffs.append(f"{net}.{k}: checkpoint {a.get(k)!r} != model {b.get(k)!r}")
        if diffs:
            raise ValueError("checkpoint architecture mismatch: " + "; ".join(diffs))
        self.gvm.load_state_dict(state["gvm"])
        self.glc.load_state_dict(state["glc"])
        if load_optimizers:
            self.opt_gvm.load_state_dict(state["opt_gvm"])
            self.opt_glc.load_state_dict(state["opt_glc"])
        self.num_updates = int(state.get("num_updates", 0))
        self.num_gvm_steps = int(state.get("num_gvm_steps", 0))
