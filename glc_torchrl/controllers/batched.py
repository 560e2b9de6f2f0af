"""E independent online GLC learners in one process, and the fast engine behind every online step.

``BatchedOnlineGLCLearner`` holds E = B copies of an ``OnlineGLCLearner`` (GVM + GLC + both Adam
optimisers), each with its OWN weights and optimiser state, stacked along a leading [E] dimension.
Row e of the Collector's transition batch [E] (or [E, T]) is env e's transition, and learner e is
stepped on its own row only: the same as E separate ``OnlineGLCLearner`` runs (B = 1 each) -- for
E <= 8 bit for bit (tests/test_batched_glc.py), above that to float32 rounding (one ``baddbmm``
per MLP layer instead of E ``F.linear``). ``make_batched_glc_policy`` is the policy (env row e
steered by learner e's GLC) and ``BatchedOnlineLearningPolicy`` the run-loop wrapper
(``online_update`` / ``run_stats``, as ``OnlineLearningPolicy``); ``envs/builders.py`` uses them for
``controller=glc`` with ``run.batch_size`` > 1.

**Engine** (``_Engine``; also ``OnlineGLCLearner.update``'s fast path, E = 1): plain tensors, no
TensorDict in the hot path, networks differentiated by hand, Adam on ONE flat tensor per network.

- Parameters of a network live in a flat ``[E, P]`` tensor in the module's ``named_parameters``
  order (learner e's weights are ``flat[e]``; Adam's moments have the layout of torch's). For the
  single learner the module's ``nn.Parameter`` s, and its torch Adam's ``exp_avg`` /
  ``exp_avg_sq`` / ``step``, are views into flat tensors (``_AliasedNet``): module, optimiser
  (``pretrain``, checkpoints) and engine read and write the same memory.
- Networks run through ``G2O``'s fused layout (``models/g2o.py``, ``FusedG2OLayout``: a few large
  ops per layer; ``G2O.forward`` itself runs it, so the policy and the learner compute the same
  numbers) and the MLP with the kernels of ``nn.Linear``. Their backward is written by hand
  (``FusedG2OLayout.backward``, ``NetPlan.mlp_bwd``: no autograd graph over ~140 small ops);
  autograd differentiates only the head after them (Gamma, b -> the model's own ``_apply`` and
  Euler rollout -> the loss of objectives.py) and its gradient enters the hand-written part.
  ``_Engine(manual=False)`` runs autograd through everything (the cross-check).
- The GLC step's G_m reuses the GVM step's wheel nodes and edge features (only the steer node
  changes); in the batched policy path the update reuses the policy call's Y_d and GLC forward of
  the very same observation (``_PolicyCache``, compared value by value, invalidated by a GLC step).
- Rows with a non-finite input (the rows ``GVMLoss`` / ``GLCLoss`` leave out) or masked rows are
  replaced by zeros before the forward (so their gradient is exactly 0) and left out of their
  learner's mean; a learner with no valid row (or gated by its own epsilon) gets no Adam step: its
  weights, moments and step count do not change.
- Adam is torch.optim.Adam's default (single-tensor) maths operation for operation (lerp_, mul_,
  addcmul_, sqrt, division by the float32 bias correction, add eps, addcdiv), with one step count
  per learner; when every learner steps with the same count it is literally the same calls.
"""
from __future__ import annotations

import copy
import math
import time
from typing import Any, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torch.nn import functional as F

from glc_torchrl.controllers.glc import GLC_IN_KEYS, GLC_OUT_KEYS, GraphLateralController, OnlineGLCLearner
from glc_torchrl.controllers.timing import TimedModule
from glc_torchrl.models.bicycle import kinematic_bicycle_derivative
from glc_torchrl.models.g2o import G2O
from glc_torchrl.models.graphs import DESIRED_MODES, GVM_NODE_ORDER, desired_from_td, glc_graph_inputs, gvm_graph_inputs
from glc_torchrl.models.gvm import GraphVehicleModel
from glc_torchrl.objectives import STEER_LIMIT_RAD, wrap_angle_t

__all__ = [
    "BatchedOnlineGLCLearner",
    "BatchedOnlineLearningPolicy",
    "make_batched_glc_policy",
    "NetPlan",
    "UnsupportedNetwork",
]

_F32, _F64 = torch.float32, torch.float64
_BETA1, _BETA2, _EPS = 0.9, 0.999, 1e-8
#: the bicycle prior's parameter keys (GraphVehicleModel reads them from ``params``)
_BICYCLE_KEYS = ("wheelbase_m", "mass_kg", "drag_coef", "frontal_area_m2", "max_brake_decel_m_s2")


class UnsupportedNetwork(ValueError):
    """The network's structure is outside what the fused engine handles (callers fall back)."""


# ----------------------------------------------------------------------------------------------
# Static plans: where every fused-layout entry comes from, and the constant graph structure
# ----------------------------------------------------------------------------------------------


#: up to this many learners the MLP runs per learner through F.linear, bitwise the modules'
#: nn.Linear (one batched baddbmm rounds differently for some shapes: torch's bmm takes a naive
#: loop below 400 multiply-adds per item, BLAS takes other kernels than addmm for thin outputs);
#: above it one baddbmm per layer (the same maths, float rounding)
_LOOP_MAX_E = 8


class NetPlan:
    """The fused layout of one GVM / GLC network: its G2O's ``FusedG2OLayout`` and its MLP head,
    gathered from the network's flat parameters ``[E, P]`` (``named_parameters`` order)."""

    def __init__(self, module: nn.Module):
        if isinstance(module, GraphVehicleModel):
            self.kind = "gvm"
        elif isinstance(module, GraphLateralController):
            self.kind = "glc"
        else:
            raise UnsupportedNetwork(f"no fused plan for {type(module).__name__}")
        g2o: G2O = module.g2o
        fz = g2o._fused
        if fz is None:
            raise UnsupportedNetwork("the G2O has no fused layout")
        self.fz = fz
        self.consts = fz.consts(_F32)
        named = list(module.named_parameters())
        self.names = [k for k, _ in named]
        self.shapes = [tuple(p.shape) for _, p in named]
        self.numels = [p.numel() for _, p in named]
        self.offsets = [int(x) for x in np.cumsum([0] + self.numels[:-1])]
        self.P = int(sum(self.numels))
        off = dict(zip(self.names, self.offsets))
        # G2O-local positions -> network positions (the G2O's zero slot -> the network's)
        local = np.concatenate([off["g2o." + k] + np.arange(int(np.prod(dict(g2o.named_parameters())[k].shape)))
                                for k in fz.param_names])
        g2o_idx = np.where(fz.block_index == fz.P, self.P, local[np.minimum(fz.block_index, fz.P - 1)])
        idx = [g2o_idx]
        self.block_names = list(fz.block_names)
        self.block_shapes = list(fz.block_shapes)
        self.mlp: list[tuple[str, str, int, int]] = []
        kinds = [type(m) for m in module.mlp]
        if kinds != [nn.Linear if k % 2 == 0 else nn.ReLU for k in range(len(kinds))]:
            raise UnsupportedNetwork("MLP is not Linear(+ReLU) layers")
        for j, (i, lin) in enumerate((i, m) for i, m in enumerate(module.mlp) if isinstance(m, nn.Linear)):
            for key, shape in ((f"mlpW{j}", (lin.out_features, lin.in_features)), (f"mlpb{j}", (lin.out_features,))):
                name = f"mlp.{i}.weight" if key.startswith("mlpW") else f"mlp.{i}.bias"
                idx.append(off[name] + np.arange(int(np.prod(shape))))
                self.block_names.append(key)
                self.block_shapes.append(shape)
            self.mlp.append((f"mlpW{j}", f"mlpb{j}", lin.in_features, lin.out_features))
        self.block_sizes = [int(np.prod(s)) for s in self.block_shapes]
        pad = np.concatenate(idx).astype(np.int64)
        self.pad_index = torch.from_numpy(pad)
        real = np.flatnonzero(pad < self.P)
        if not np.array_equal(np.sort(pad[real]), np.arange(self.P)):
            raise UnsupportedNetwork("fused layout does not hold every parameter exactly once")
        inv = np.empty(self.P, dtype=np.int64)
        inv[pad[real]] = real
        self.inv_index = torch.from_numpy(inv)  # flat position -> its place in the fused layout
        self.phantom = torch.from_numpy(pad == self.P)  # fused entries that hold no parameter
        self.M = g2o.out_dim
        types = fz.types
        if self.kind == "gvm":
            self.bias = bool(module.bias)
            # chi_dot from (Gamma, b, f, theta): the model's own rule (its ``frame``), else Gamma f + b
            self.apply = getattr(module, "_apply", None)
            self.head_nodes = torch.tensor([types.index(t) * fz.n + i for t in GVM_NODE_ORDER
                                            for i in range(g2o.spec.num_nodes(t))])
        else:
            self.t_cur, self.t_des = types.index("current"), types.index("desired")

    def flatten(self, module: nn.Module) -> Tensor:
        """The module's parameters as one flat [P] tensor (a copy)."""
        return torch.cat([p.detach().reshape(-1) for p in module.parameters()])

    def blocks(self, flat: Tensor) -> dict[str, Tensor]:
        """Fused blocks ``{name: [E, *shape]}`` from the flat parameters ``[E, P]`` (differentiable)."""
        E = flat.shape[0]
        eng = torch.cat([flat, flat.new_zeros(E, 1)], dim=1).index_select(1, self.pad_index)
        return {k: part.view(E, *s) for k, s, part in
                zip(self.block_names, self.block_shapes, eng.split(self.block_sizes, dim=1))}

    def leaf_blocks(self, flat: Tensor) -> tuple[dict[str, Tensor], list[Tensor]]:
        """The blocks as autograd leaves (``grad_flat`` maps their gradients back), so the gather
        and its views stay out of the backward graph."""
        with torch.no_grad():
            b = self.blocks(flat)
        leaves = [v.detach().requires_grad_(True) for v in b.values()]
        return dict(zip(b.keys(), leaves)), leaves

    def grad_flat(self, grads: Sequence[Tensor | None], leaves: Sequence[Tensor]) -> Tensor:
        """d loss / d flat ``[E, P]`` from the gradients of ``leaf_blocks``' leaves."""
        E = leaves[0].shape[0]
        g = torch.cat([(torch.zeros_like(x) if gi is None else gi).reshape(E, -1) for gi, x in zip(grads, leaves)],
                      dim=1)
        return g.index_select(1, self.inv_index)

    def nodes(self, x: dict[str, Tensor], E: int, R: int) -> Tensor:
        return self.fz.nodes(x, E, R)

    def edges(self, edge_attr: dict, E: int, R: int) -> Tensor | None:
        return self.fz.edges(edge_attr, E, R)

    def g2o(self, b: dict[str, Tensor], X: Tensor, Eall: Tensor | None) -> Tensor:
        """``[E, R, T, n, F]`` -> phi ``[E, R, T, n, M]``."""
        return self.fz.run(b, X, Eall, self.consts)

    def mlp_head(self, b: dict[str, Tensor], z: Tensor) -> Tensor:
        """MLP on ``[E, R, in]`` -> ``[E, R, out]``, per learner the same kernels as nn.Linear."""
        return self.mlp_fwd(b, z)[0]

    def mlp_fwd(self, b: dict[str, Tensor], z: Tensor) -> tuple[Tensor, list[Tensor]]:
        """``mlp_head`` and the input of every Linear (what ``mlp_bwd`` needs)."""
        E = z.shape[0]
        last = len(self.mlp) - 1
        inputs = []
        for j, (wk, bk, fin, fout) in enumerate(self.mlp):
            inputs.append(z)
            W, bb = b[wk], b[bk]
            if E == 1:
                z = F.linear(z[0], W[0], bb[0]).unsqueeze(0)
            elif E <= _LOOP_MAX_E:
                z = torch.stack([F.linear(z[e], W[e], bb[e]) for e in range(E)])
            else:
                z = torch.baddbmm(bb.unsqueeze(1), z, W.transpose(1, 2))
            if j < last:
                z = torch.relu(z)
        return z, inputs

    def mlp_bwd(self, b: dict[str, Tensor], inputs: list[Tensor], d: Tensor, need_params: bool = True
                ) -> tuple[Tensor, dict[str, Tensor]]:
        """By-hand backward of ``mlp_fwd`` from d out ``[E, R, out]``: (d input, {block: gradient})."""
        grads: dict[str, Tensor] = {}
        last = len(self.mlp) - 1
        for j in reversed(range(len(self.mlp))):
            wk, bk, _, _ = self.mlp[j]
            if j < last:
                d = torch.ops.aten.threshold_backward(d, inputs[j + 1], 0)  # the ReLU after layer j
            if need_params:
                grads[wk] = torch.bmm(d.transpose(1, 2), inputs[j])
                grads[bk] = d.sum(1)
            d = torch.bmm(d, b[wk])
        return d, grads

    # -------------------------------------------------------------- the fused storage
    def to_fused(self, flat: Tensor) -> Tensor:
        """``[E, P]`` (module order) -> ``[E, P_fused]`` (the blocks, 0 where no parameter is)."""
        with torch.no_grad():
            return torch.cat([flat, flat.new_zeros(flat.shape[0], 1)], dim=1).index_select(1, self.pad_index)

    def to_module(self, fused: Tensor) -> Tensor:
        """``[E, P_fused]`` -> ``[E, P]`` (module order)."""
        return fused.index_select(1, self.inv_index)

    def split(self, fused: Tensor) -> dict[str, Tensor]:
        """Blocks ``{name: [E, *shape]}`` as views of a fused-storage tensor (no gather)."""
        E = fused.shape[0]
        return {k: part.view(E, *s) for k, s, part in
                zip(self.block_names, self.block_shapes, fused.split(self.block_sizes, dim=1))}

    def grad_fused(self, grads: dict[str, Tensor], E: int, dtype: torch.dtype = _F32) -> Tensor:
        """d loss / d fused storage ``[E, P_fused]``: exactly 0 where no parameter is (so Adam keeps
        those entries at 0), the real entries equal to ``grad_flat_dict``'s."""
        parts = []
        for k, shape in zip(self.block_names, self.block_shapes):
            g = grads.get(k)
            parts.append(torch.zeros(E, int(np.prod(shape)), dtype=dtype) if g is None
                         else g.expand(E, *shape).reshape(E, -1))
        return torch.cat(parts, dim=1).masked_fill_(self.phantom, 0.0)

    def grad_flat_dict(self, grads: dict[str, Tensor], E: int, dtype: torch.dtype = _F32) -> Tensor:
        """d loss / d flat ``[E, P]`` from block gradients (missing blocks: zero; broadcast ones expanded)."""
        parts = []
        for k, shape in zip(self.block_names, self.block_shapes):
            g = grads.get(k)
            parts.append(torch.zeros(E, int(np.prod(shape)), dtype=dtype) if g is None
                         else g.expand(E, *shape).reshape(E, -1))
        return torch.cat(parts, dim=1).index_select(1, self.inv_index)


# ----------------------------------------------------------------------------------------------
# The transition batch as plain row tensors
# ----------------------------------------------------------------------------------------------


class _Rows:
    """The tensors of a transition batch as ``[N]`` rows, N = E * R (learner-major)."""

    def __init__(self, batch: TensorDictBase, E: int, desired_mode: str, t_s: float, lookahead_steps: float,
                 row_mask: Tensor | None = None, cache: "_PolicyCache | None" = None):
        bs = batch.batch_size
        N = int(bs.numel())
        if N % E:
            raise ValueError(f"batch of {N} transitions does not split over {E} learners")
        self.E, self.R, self.N = E, N // E, N
        nd = len(bs)
        g = batch.get

        def rows(t: Tensor) -> Tensor:
            return t.reshape(N, *t.shape[nd:])

        self.pose = rows(g("pose"))
        self.speed = rows(g("speed_m_s"))
        self.wheels_sd = rows(g("wheels_sd_m"))
        self.heading_error = rows(g("heading_error_rad"))
        self.prev_steer = rows(g("prev_steer_cmd_rad"))
        self.lateral_error = rows(g("lateral_error_m"))
        self.progress = rows(g("progress_s_m"))
        self.desired_raw = rows(g("desired"))
        self.ref_window = rows(g("ref_window")) if desired_mode == "lookahead" else None
        self.steer = rows(g("steer_cmd_rad")).clamp(-STEER_LIMIT_RAD, STEER_LIMIT_RAD)
        self.throttle = rows(g("throttle")).clamp(0.0, 1.0)
        self.brake = rows(g("brake")).clamp(0.0, 1.0)
        params = g("params")
        self.params = {k: rows(params.get(k)) for k in ("wheelbase_m", "track_front_m", "track_rear_m",
                                                        *_BICYCLE_KEYS[1:])}
        nxt = g("next")
        self.pose_next = rows(nxt.get("pose"))
        self.speed_next = rows(nxt.get("speed_m_s"))
        mask = batch.get(("collector", "mask"), None)
        m = None if mask is None else rows(mask).reshape(N).bool()
        if row_mask is not None:
            rm = row_mask.reshape(E, 1).expand(E, self.R).reshape(N).bool()
            m = rm if m is None else m & rm
        self.mask = m
        self.desired_mode, self.t_s, self.lookahead_steps = desired_mode, float(t_s), float(lookahead_steps)
        self.X = torch.cat([self.pose, self.speed.unsqueeze(-1)], dim=-1)  # state_from_td
        self.X_next = torch.cat([self.pose_next, self.speed_next.unsqueeze(-1)], dim=-1)
        self.cache = cache if cache is not None and cache.matches(self) else None
        if self.cache is not None:  # the policy's call on this very observation computed it
            self.desired = self.cache.desired
        else:
            self.desired = desired_from_td({"desired": self.desired_raw, "ref_window": self.ref_window,
                                            "progress_s_m": self.progress, "speed_m_s": self.speed},
                                           desired_mode, t_s, lookahead_steps)

    def valid(self, which: str) -> Tensor:
        """[N] bool: the rows GVMLoss / GLCLoss keep (``_valid`` there)."""
        if which == "gvm":
            cat = torch.cat([self.X, self.X_next, self.steer.unsqueeze(-1), self.throttle.unsqueeze(-1),
                             self.brake.unsqueeze(-1), self.wheels_sd.reshape(self.N, -1)], dim=-1)
        else:
            cat = torch.cat([self.X, self.desired, self.throttle.unsqueeze(-1), self.brake.unsqueeze(-1),
                             self.wheels_sd.reshape(self.N, -1)], dim=-1)
        ok = torch.isfinite(cat).all(-1)
        return ok if self.mask is None else ok & self.mask

    def sanitized(self, ok: Tensor) -> "_Rows":
        """A copy whose rows outside ``ok`` are all zeros (finite forward, zero gradient)."""
        out = copy.copy(self)
        for k in ("pose", "speed", "wheels_sd", "heading_error", "prev_steer", "lateral_error", "progress",
                  "steer", "throttle", "brake", "pose_next", "speed_next", "X", "X_next", "desired"):
            v = getattr(self, k)
            shape = (self.N,) + (1,) * (v.dim() - 1)
            setattr(out, k, torch.where(ok.view(shape), v, torch.zeros((), dtype=v.dtype)))
        return out

    def er(self, t: Tensor) -> Tensor:
        return t.view(self.E, self.R, *t.shape[1:])

    def bicycle_params(self) -> dict[str, Tensor]:
        return {k: self.er(self.params[k]) for k in _BICYCLE_KEYS}


class _PolicyCache:
    """What the batched policy computed for an observation (G_c, Y_d and the GLC forward with its
    autograd graph): the update of that very transition reuses it instead of computing it again.
    Valid only for the same observation (compared value by value) and unchanged GLC weights."""

    KEYS = ("pose", "speed", "wheels_sd", "heading_error", "prev_steer", "lateral_error", "progress", "desired_raw")

    def __init__(self, owner, version: int, values: dict[str, Tensor], desired: Tensor, delta: Tensor, aux: tuple):
        self.owner, self.version = owner, version
        self.values, self.desired, self.delta, self.aux = values, desired, delta, aux

    def matches(self, rows: "_Rows") -> bool:
        if self.owner.glc_version != self.version or self.delta.shape != (rows.E, rows.R):
            return False
        v = self.values
        if not all(torch.equal(v[k], getattr(rows, k)) for k in self.KEYS):
            return False
        if rows.ref_window is not None and not torch.equal(v["ref_window"], rows.ref_window):
            return False
        return all(torch.equal(v[k], rows.params[k]) for k in ("wheelbase_m", "track_front_m", "track_rear_m"))


def _glc_inputs(rows: _Rows, t_s: float, spec) -> tuple[dict, dict]:
    ref_heading = rows.pose[:, 2] - rows.heading_error
    p = rows.params
    return glc_graph_inputs(rows.wheels_sd, rows.speed, rows.heading_error, rows.prev_steer, rows.lateral_error,
                            rows.progress, ref_heading, rows.desired, p["wheelbase_m"], p["track_front_m"],
                            p["track_rear_m"], t_s, spec=spec, dtype=_F32)


def _gvm_inputs(rows: _Rows, steer: Tensor, t_s: float) -> tuple[dict, dict]:
    p = rows.params
    return gvm_graph_inputs(rows.wheels_sd, rows.speed, rows.heading_error, rows.prev_steer, steer, rows.throttle,
                            p["wheelbase_m"], p["track_front_m"], p["track_rear_m"], t_s, dtype=_F32)


def _smooth_l1(e: Tensor) -> Tensor:
    return F.smooth_l1_loss(e, torch.zeros_like(e), beta=1.0, reduction="none")


# ----------------------------------------------------------------------------------------------
# The engine: E learners (E = 1 for OnlineGLCLearner's fast path)
# ----------------------------------------------------------------------------------------------


class _AdamState:
    """Adam moments [E, P] and per-learner step counts of one network."""

    def __init__(self, m: Tensor, v: Tensor, steps: Sequence[int]):
        self.m, self.v = m, v
        self.steps = [int(s) for s in steps]


def adam_step_(p: Tensor, g: Tensor, st: _AdamState, mask: Sequence[bool] | None, lr: float) -> None:
    """torch.optim.Adam's default step (betas 0.9/0.999, eps 1e-8, bias correction) on ``p [E, P]``
    for the learners in ``mask`` (None: all); the others' weights, moments and steps are untouched.
    Up to ``_LOOP_MAX_E`` learners the single-tensor maths op for op (bitwise torch's default);
    above, torch's fused kernel (``torch._fused_adam_``, one pass over memory; the same formula,
    float rounding)."""
    E = p.shape[0]
    on = [True] * E if mask is None else [bool(x) for x in mask]
    if not any(on):
        return
    steps = [s + 1 if o else s for s, o in zip(st.steps, on)]
    with torch.no_grad():
        if E > _LOOP_MAX_E:  # torch's fused CPU kernel, one pass, one step count per row (float rounding)
            rows = [e for e in range(E) if on[e]]
            step_t = torch.tensor([float(steps[e]) for e in rows]).unbind(0)
            if len(rows) == E:
                lists = [t.unbind(0) for t in (p, g, st.m, st.v)]
            else:
                lists = [[r for e, r in enumerate(t.unbind(0)) if on[e]] for t in (p, g, st.m, st.v)]
            torch._fused_adam_(*lists, [], list(step_t), lr=lr, beta1=_BETA1, beta2=_BETA2, weight_decay=0.0,
                               eps=_EPS, amsgrad=False, maximize=False)
        elif all(on) and len(set(steps)) == 1:  # literally torch's single-tensor Adam
            s = steps[0]
            st.m.lerp_(g, 1 - _BETA1)
            st.v.mul_(_BETA2).addcmul_(g, g, value=1 - _BETA2)
            step_size = lr / (1 - _BETA1 ** s)
            bc2_sqrt = (1 - _BETA2 ** s) ** 0.5
            denom = (st.v.sqrt() / bc2_sqrt).add_(_EPS)
            p.addcdiv_(st.m, denom, value=-step_size)
        else:
            sel = torch.tensor(on).view(E, 1)
            m_new = st.m.lerp(g, 1 - _BETA1)
            v_new = st.v.mul(_BETA2).addcmul_(g, g, value=1 - _BETA2)
            neg_ss = torch.tensor([-(lr / (1 - _BETA1 ** s)) if o else 0.0 for s, o in zip(steps, on)],
                                  dtype=_F64).to(p.dtype).view(E, 1)
            bc2s = torch.tensor([(1 - _BETA2 ** s) ** 0.5 if o else 1.0 for s, o in zip(steps, on)],
                                dtype=_F64).to(p.dtype).view(E, 1)
            denom = (v_new.sqrt() / bc2s).add_(_EPS)
            p.copy_(torch.where(sel, p + (neg_ss * m_new) / denom, p))
            st.m.copy_(torch.where(sel, m_new, st.m))
            st.v.copy_(torch.where(sel, v_new, st.v))
    st.steps = steps


class _Engine:
    """One online step (GVM step, then GLC step through the updated GVM) for E learners.

    ``manual=True`` (default): the networks run without an autograd graph and are differentiated by
    hand (``FusedG2OLayout.backward``, ``NetPlan.mlp_bwd``); autograd only differentiates the small
    head after the networks (Gamma, b -> the GVM rollout -> the loss), so the model's own ``_apply``
    (its ``frame``) and the losses stay the ones of objectives.py. ``manual=False``: autograd
    through everything (the reference for the tests; the same numbers to float rounding).
    """

    def __init__(self, gvm_plan: NetPlan, glc_plan: NetPlan, glc_spec, t_s: float, *, error: str, desired: str,
                 lookahead_steps: float, rate_weight: float, horizon_steps: int = 1, manual: bool = True):
        if error not in ("xy", "lateral"):
            raise ValueError(f"error must be 'xy' or 'lateral', got {error!r}")
        if desired not in DESIRED_MODES:
            raise ValueError(f"desired must be one of {DESIRED_MODES}, got {desired!r}")
        self.gp, self.cp, self.glc_spec = gvm_plan, glc_plan, glc_spec
        self.t_s = float(t_s)
        self.error, self.desired, self.lookahead_steps = error, desired, float(lookahead_steps)
        self.rate_weight = float(rate_weight)
        self.horizon_steps = int(horizon_steps)
        self.manual = bool(manual)
        self.t_act = gvm_plan.fz.types.index("actuator")
        #: parameters (and Adam's moments) kept in the fused layout (``NetPlan.to_fused``): blocks are
        #: views, no gather; False: module order (``OnlineGLCLearner``'s aliased parameters)
        self.fused_storage = False

    def _blocks(self, plan: NetPlan, flat: Tensor) -> dict[str, Tensor]:
        return plan.split(flat) if self.fused_storage else plan.blocks(flat)

    def _grad(self, plan: NetPlan, grads: dict[str, Tensor], E: int) -> Tensor:
        return plan.grad_fused(grads, E) if self.fused_storage else plan.grad_flat_dict(grads, E)

    # -------------------------------------------------------------- networks
    def glc_fwd(self, blocks: dict, X: Tensor, Eall: Tensor | None) -> tuple[Tensor, tuple]:
        """delta [E, R] float32 in [-1, 1], and what ``glc_bwd`` needs."""
        cp = self.cp
        Z, saved = cp.fz.run_saved(blocks, X, Eall, cp.consts)
        E, R = Z.shape[:2]
        z = (Z[:, :, cp.t_des] - Z[:, :, cp.t_cur]).reshape(E, R, -1)
        out, inputs = cp.mlp_fwd(blocks, z)
        w2 = 2.0 * out.squeeze(-1)
        return torch.clamp(w2, -1.0, 1.0), (saved, inputs, Z.shape, w2, blocks, Eall)

    def glc_bwd(self, cache: tuple, d_delta: Tensor) -> dict[str, Tensor]:
        cp = self.cp
        saved, inputs, zshape, w2, blocks, Eall = cache
        d_w2 = torch.where((w2 >= -1.0) & (w2 <= 1.0), d_delta, torch.zeros((), dtype=d_delta.dtype))  # clamp
        d_z, grads = cp.mlp_bwd(blocks, inputs, (d_w2 * 2.0).unsqueeze(-1))
        E, R = d_z.shape[:2]
        dZ = d_z.new_zeros(zshape)
        dZ[:, :, cp.t_des] = d_z.view(E, R, cp.fz.n, cp.M)
        dZ[:, :, cp.t_cur] = -d_z.view(E, R, cp.fz.n, cp.M)
        grads.update(cp.fz.backward(blocks, Eall, cp.consts, saved, dZ)[1])
        return grads

    def glc_delta(self, blocks: dict, X: Tensor, Eall: Tensor | None) -> Tensor:
        """delta [E, R] float32 in [-1, 1] (differentiable through ``blocks`` with autograd)."""
        cp = self.cp
        Z = cp.g2o(blocks, X, Eall)
        E, R = Z.shape[:2]
        z = (Z[:, :, cp.t_des] - Z[:, :, cp.t_cur]).reshape(E, R, -1)
        return torch.clamp(2.0 * cp.mlp_head(blocks, z).squeeze(-1), -1.0, 1.0)

    def gvm_out(self, blocks: dict, X: Tensor, Eall: Tensor | None, keep: bool = False):
        """MLP_m's output [E, R, 4 | 8] (and, ``keep``, what ``gvm_bwd`` needs)."""
        gp = self.gp
        if keep:
            Z, saved = gp.fz.run_saved(blocks, X, Eall, gp.consts)
        else:
            Z, saved = gp.g2o(blocks, X, Eall), None
        E, R = Z.shape[:2]
        h = Z.reshape(E, R, -1, gp.M).index_select(2, gp.head_nodes).reshape(E, R, -1)
        if not keep:
            return gp.mlp_head(blocks, h)
        out, inputs = gp.mlp_fwd(blocks, h)
        return out, (saved, inputs, Z.shape, blocks, Eall)

    def gvm_bwd(self, cache: tuple, d_out: Tensor, *, need_dX: bool, need_params: bool):
        gp = self.gp
        saved, inputs, zshape, blocks, Eall = cache
        d_h, grads = gp.mlp_bwd(blocks, inputs, d_out, need_params)
        E, R = d_h.shape[:2]
        dZ = d_h.new_zeros(E, R, zshape[2] * zshape[3], gp.M).index_add_(2, gp.head_nodes,
                                                                          d_h.view(E, R, -1, gp.M))
        dX, g = gp.fz.backward(blocks, Eall, gp.consts, saved, dZ.view(zshape), need_dX=need_dX,
                               need_params=need_params)
        grads.update(g)
        return dX, grads

    def gvm_head(self, out: Tensor, state: Tensor, steer: Tensor, throttle: Tensor, brake: Tensor, params: dict,
                 steps: int = 1) -> tuple[Tensor, Tensor]:
        """(X_hat [E, R, 4] float64, f_bicycle at X_k) from MLP_m's output: ``GraphVehicleModel.forward``
        after its networks (Gamma = 1 + out, b, the model's ``_apply``, ``steps`` Euler steps with the
        actuators and the correction held)."""
        gp = self.gp
        gamma = 1.0 + out[..., :4]
        steer, throttle, brake = steer.to(state.dtype), throttle.to(state.dtype), brake.to(state.dtype)
        g = gamma.to(state.dtype)
        b = out[..., 4:].to(state.dtype) if gp.bias else None
        Xk, f0 = state, None
        for _ in range(int(steps)):
            f = kinematic_bicycle_derivative(Xk, steer, throttle, params, brake)
            f0 = f if f0 is None else f0
            if gp.apply is not None:
                chi = gp.apply(g, b, f, Xk[..., 2])
            else:
                chi = g * f if b is None else g * f + b
            Xk = Xk + chi * self.t_s
        return Xk, f0

    def gvm_predict(self, blocks: dict, X: Tensor, Eall: Tensor | None, state: Tensor, steer: Tensor,
                    throttle: Tensor, brake: Tensor, params: dict, steps: int = 1) -> tuple[Tensor, Tensor]:
        """(X_hat [E, R, 4] float64, f_bicycle at X_k [E, R, 4])."""
        return self.gvm_head(self.gvm_out(blocks, X, Eall), state, steer, throttle, brake, params, steps)

    def _actuators(self, rows: _Rows, steer: Tensor, x_ref: dict) -> Tensor:
        """G_m's actuator nodes [N, 2, 1] for another steer (``gvm_graph_inputs``' ``actuator``); checked
        once against ``gvm_graph_inputs`` (graphs.py stays the definition)."""
        act = torch.stack([steer, rows.throttle], dim=-1).unsqueeze(-1).to(_F32)
        if not getattr(self, "_actuators_checked", False):
            ref = _gvm_inputs(rows, rows.steer, self.t_s)[0]["actuator"]
            mine = torch.stack([rows.steer, rows.throttle], dim=-1).unsqueeze(-1).to(_F32)
            if not (torch.equal(ref, mine) and torch.equal(ref, x_ref["actuator"])):
                raise RuntimeError("gvm_graph_inputs' actuator nodes changed: update _Engine._actuators")
            self._actuators_checked = True
        return act

    # -------------------------------------------------------------- the step
    def step(self, rows: _Rows, gvm_flat: Tensor, glc_flat: Tensor, gvm_adam: _AdamState, glc_adam: _AdamState, *,
             lr_gvm: float, lr_glc: float, gvm_epsilon: Tensor | float, train_gvm: bool, train_glc: bool,
             ) -> dict[str, Any]:
        E, R = rows.E, rows.R
        manual = self.manual
        t0 = time.perf_counter()
        # ---- GVM: e_m = X_{k+1} - X_hat_{k+1}
        ok_m = rows.valid("gvm")
        ok_c = rows.valid("glc")
        all_m, all_c = bool(ok_m.all()), bool(ok_c.all())
        rm = rows if all_m else rows.sanitized(ok_m)
        x_m, ea_m = _gvm_inputs(rm, rm.steer, self.t_s)
        Xm = self.gp.nodes(x_m, E, R)
        Em = self.gp.edges(ea_m, E, R)
        params_m = rm.bicycle_params()
        Xs, Xn = rm.er(rm.X), rm.er(rm.X_next)
        with torch.enable_grad():
            if manual:
                with torch.no_grad():
                    out_m, cache_m = self.gvm_out(self._blocks(self.gp, gvm_flat), Xm, Em, keep=True)
                leaf_m = [out_m.requires_grad_(True)]
            else:
                if self.fused_storage:
                    raise NotImplementedError("manual=False needs module-order storage")
                gvm_b, leaf_m = self.gp.leaf_blocks(gvm_flat)
                out_m = self.gvm_out(gvm_b, Xm, Em)
            X_hat, f = self.gvm_head(out_m, Xs, rm.er(rm.steer), rm.er(rm.throttle), rm.er(rm.brake), params_m)
            e = Xn - X_hat
            e = torch.cat([e[..., :2], wrap_angle_t(e[..., 2:3]), e[..., 3:]], dim=-1)
            okm = ok_m.view(E, R)
            n_m = okm.sum(1)  # [E]
            sl = _smooth_l1(e.to(_F32))
            if not all_m:
                sl = torch.where(okm.unsqueeze(-1), sl, torch.zeros((), dtype=_F32))
            loss_m = sl.sum((1, 2)) / (4 * n_m.clamp_min(1)).to(_F32)  # [E]
        with torch.no_grad():
            okf = okm.to(_F64)
            nm = n_m.to(_F64)
            ed = e.detach()
            rmse = torch.sqrt(((ed[..., :2] ** 2).sum(-1) * okf).sum(1) / nm).to(_F32)  # NaN when n = 0
            prior = Xs + f.detach() * self.t_s
            ep = Xn[..., :2] - prior[..., :2]
            prior_rmse = torch.sqrt(((ep ** 2).sum(-1) * okf).sum(1) / nm).to(_F32)
            gate = (n_m > 0) & (rmse.to(_F64) > gvm_epsilon)
        stepped_m = [bool(x) for x in gate.tolist()] if train_gvm else [False] * E
        if any(stepped_m):
            g = torch.autograd.grad(loss_m.sum(), leaf_m, allow_unused=True)
            with torch.no_grad():
                if manual:
                    g_m = self._grad(self.gp, self.gvm_bwd(cache_m, g[0], need_dX=False, need_params=True)[1], E)
                else:
                    g_m = self.gp.grad_flat(g, leaf_m)
            adam_step_(gvm_flat, g_m, gvm_adam, None if all(stepped_m) else stepped_m, lr_gvm)
        t1 = time.perf_counter()
        # ---- GLC: e_c = Y_d - D X_hat_{k+1}(GLC(G_c), updated GVM with its weights detached)
        rc = rows if all_c else rows.sanitized(ok_c)
        cache = rows.cache if (all_c and manual) else None
        if cache is None:
            x_c, ea_c = _glc_inputs(rc, self.t_s, self.glc_spec)
            Xc = self.cp.nodes(x_c, E, R)
            Ec = self.cp.edges(ea_c, E, R)
        with torch.no_grad():
            gvm_blocks = self._blocks(self.gp, gvm_flat)  # the just-updated GVM, no gradient to it
        with torch.enable_grad():
            if cache is not None:  # the policy's forward of this observation with these weights
                delta, cache_c = cache.delta, cache.aux
            elif manual:
                with torch.no_grad():
                    delta, cache_c = self.glc_fwd(self._blocks(self.cp, glc_flat), Xc, Ec)
            else:
                glc_b, glc_leaves = self.cp.leaf_blocks(glc_flat)
                delta = self.glc_delta(glc_b, Xc, Ec)  # [E, R] float32
            delta64 = delta.to(_F64)
            if manual:
                delta64 = delta64.requires_grad_(True)
            if rc is rm:  # same rows: the wheel nodes and the edges of G_m are those of the GVM step
                x_g = dict(x_m, actuator=self._actuators(rc, delta64.detach().reshape(-1) if manual
                                                         else delta64.reshape(-1), x_m))
                Eg, params_c = Em, params_m
            else:
                x_g, ea_g = _gvm_inputs(rc, delta64.detach().reshape(-1) if manual else delta64.reshape(-1), self.t_s)
                Eg, params_c = self.gp.edges(ea_g, E, R), rc.bicycle_params()
            Xg = self.gp.nodes(x_g, E, R)
            if manual:
                with torch.no_grad():
                    out_g, cache_g = self.gvm_out(gvm_blocks, Xg, Eg, keep=True)
                out_g.requires_grad_(True)
            else:
                out_g = self.gvm_out(gvm_blocks, Xg, Eg)
            X_hat_c, _ = self.gvm_head(out_g, rc.er(rc.X), delta64, rc.er(rc.throttle), rc.er(rc.brake), params_c,
                                       self.horizon_steps)
            des = rc.er(rc.desired)
            ec = des[..., :2] - X_hat_c[..., :2]
            if self.error == "lateral":
                psi = des[..., 2]
                ec = (-torch.sin(psi) * ec[..., 0] + torch.cos(psi) * ec[..., 1]).unsqueeze(-1)
            ec = ec.to(_F32)
            okc = ok_c.view(E, R)
            n_c = okc.sum(1)
            slc = _smooth_l1(ec)
            if not all_c:
                slc = torch.where(okc.unsqueeze(-1), slc, torch.zeros((), dtype=_F32))
            nc1 = n_c.clamp_min(1).to(_F32)
            loss_c = slc.sum((1, 2)) / (ec.shape[-1] * nc1)
            if self.rate_weight > 0.0:
                rate = ((delta64 - rc.er(rc.prev_steer)) / self.t_s).to(_F32)
                slr = _smooth_l1(rate)
                if not all_c:
                    slr = torch.where(okc, slr, torch.zeros((), dtype=_F32))
                loss_c = loss_c + self.rate_weight * (slr.sum(1) / nc1)
        stepped_c = [bool(x) for x in (n_c > 0).tolist()] if train_glc else [False] * E
        if any(stepped_c):
            if manual:
                d_out, d_delta64 = torch.autograd.grad(loss_c.sum(), [out_g, delta64], allow_unused=True)
                with torch.no_grad():
                    dX, _ = self.gvm_bwd(cache_g, d_out, need_dX=True, need_params=False)
                    d_steer = dX[:, :, self.t_act, 0, 0].to(_F64)  # the steer actuator node
                    d_delta = (d_steer if d_delta64 is None else d_delta64 + d_steer).to(_F32)
                    g_c = self._grad(self.cp, self.glc_bwd(cache_c, d_delta), E)
            else:
                g_c = self.cp.grad_flat(torch.autograd.grad(loss_c.sum(), glc_leaves, allow_unused=True), glc_leaves)
            adam_step_(glc_flat, g_c, glc_adam, None if all(stepped_c) else stepped_c, lr_glc)
        with torch.no_grad():
            okcf = okc.to(_F32)
            ncf = n_c.to(_F32)
            pos_err = (ec.detach().norm(dim=-1) * okcf).sum(1) / ncf
            steer_mean = (delta.detach() * okcf).sum(1) / ncf
        t2 = time.perf_counter()
        return {
            "loss_gvm": loss_m.detach(), "loss_glc": loss_c.detach(),
            "gvm_position_rmse_m": rmse, "prior_position_rmse_m": prior_rmse,
            "glc_position_error_m": pos_err, "glc_steer_mean_rad": steer_mean,
            "gvm_updated": torch.tensor(stepped_m), "glc_updated": torch.tensor(stepped_c),
            "num_valid_gvm": n_m, "num_valid_glc": n_c,
            "gvm_update_ms": 1e3 * (t1 - t0), "glc_update_ms": 1e3 * (t2 - t1),
        }


# ----------------------------------------------------------------------------------------------
# torch.optim.Adam <-> flat state
# ----------------------------------------------------------------------------------------------


def _check_adam(opt: torch.optim.Optimizer, params: Sequence[Tensor]) -> dict:
    """The one param group of a default-maths torch Adam over exactly ``params``; raises otherwise."""
    if not isinstance(opt, torch.optim.Adam) or len(opt.param_groups) != 1:
        raise UnsupportedNetwork("optimiser is not a single-group torch.optim.Adam")
    g = opt.param_groups[0]
    if (tuple(g["betas"]) != (_BETA1, _BETA2) or g["eps"] != _EPS or g["weight_decay"] != 0 or g["amsgrad"]
            or g["maximize"] or g.get("decoupled_weight_decay", False) or g.get("differentiable", False)
            or g.get("capturable", False) or isinstance(g["lr"], Tensor)):
        raise UnsupportedNetwork("Adam settings other than the defaults (betas 0.9/0.999, eps 1e-8)")
    if len(g["params"]) != len(params) or any(a is not b for a, b in zip(g["params"], params)):
        raise UnsupportedNetwork("optimiser does not hold exactly the network's parameters")
    return g


def _adam_state_of(opt: torch.optim.Adam, params: Sequence[Tensor]) -> tuple[Tensor, Tensor, int]:
    """(exp_avg [P], exp_avg_sq [P], step) of ``opt`` in ``params`` order (zeros, 0 before any step)."""
    _check_adam(opt, params)
    ms, vs, steps = [], [], set()
    for p in params:
        s = opt.state.get(p)
        if s:
            ms.append(s["exp_avg"].detach().reshape(-1))
            vs.append(s["exp_avg_sq"].detach().reshape(-1))
            steps.add(int(float(s["step"])))
        else:
            ms.append(torch.zeros(p.numel(), dtype=p.dtype))
            vs.append(torch.zeros(p.numel(), dtype=p.dtype))
            steps.add(0)
    if len(steps) != 1:
        raise UnsupportedNetwork("parameters of one network have different Adam step counts")
    return torch.cat(ms), torch.cat(vs), steps.pop()


class _AliasedNet:
    """A module's parameters as views into one flat ``[1, P]`` tensor, and its torch Adam's state
    (exp_avg, exp_avg_sq) as views into flat moments: the module, torch's optimiser (``pretrain``,
    checkpoints) and the flat fast path all read and write the same memory."""

    def __init__(self, module: nn.Module, opt: torch.optim.Adam):
        self.module, self.opt = module, opt
        self.plan = NetPlan(module)
        self.params = list(module.parameters())
        self.flat = torch.cat([p.detach().reshape(-1) for p in self.params]).view(1, -1).clone()
        self.slices = [(int(a), int(a) + n) for a, n in zip(self.plan.offsets, self.plan.numels)]
        for p, (a, b) in zip(self.params, self.slices):
            p.data = self.flat[0, a:b].view(p.shape)
        self.ptrs = [p.data_ptr() for p in self.params]
        self.m = torch.zeros_like(self.flat)
        self.v = torch.zeros_like(self.flat)
        self.state_obj = None
        self.bind_optimizer()

    def bind_optimizer(self) -> None:
        from torch.optim.optimizer import _get_scalar_dtype

        m, v, step = _adam_state_of(self.opt, self.params)
        self.m[0].copy_(m)
        self.v[0].copy_(v)
        # one step tensor per parameter as torch keeps them, all views of one [n_params] tensor
        self.steps = torch.full((len(self.params),), float(step), dtype=_get_scalar_dtype())
        for i, (p, (a, b)) in enumerate(zip(self.params, self.slices)):
            self.opt.state[p] = {"step": self.steps[i], "exp_avg": self.m[0, a:b].view(p.shape),
                                 "exp_avg_sq": self.v[0, a:b].view(p.shape)}
        self.state_obj = self.opt.state
        self.entries = [self.opt.state[p] for p in self.params]

    def ensure(self) -> None:
        """Re-alias what someone replaced (``param.data = ...``, ``opt.load_state_dict``)."""
        if any(p.data_ptr() != q for p, q in zip(self.params, self.ptrs)):
            with torch.no_grad():
                for p, (a, b) in zip(self.params, self.slices):
                    self.flat[0, a:b].copy_(p.detach().reshape(-1))
                    p.data = self.flat[0, a:b].view(p.shape)
            self.ptrs = [p.data_ptr() for p in self.params]
        st = self.opt.state  # torch's Adam never replaces a parameter's state dict; load_state_dict
        # replaces the whole state; a deep copy has its own (no longer aliased) tensors
        if (st is not self.state_obj or len(st) != len(self.entries)
                or self.entries[0]["exp_avg"].data_ptr() != self.m.data_ptr()):
            self.bind_optimizer()

    def adam(self) -> _AdamState:
        s = self.steps.tolist()
        if min(s) != max(s):  # torch's optimiser stepped some parameters only
            raise UnsupportedNetwork("parameters of one network have different Adam step counts")
        return _AdamState(self.m, self.v, [int(s[0])])

    def stepped(self) -> None:
        self.steps.add_(1.0)

    def lr(self) -> float:
        return float(_check_adam(self.opt, self.params)["lr"])


class _FastState:
    def __init__(self, learner: OnlineGLCLearner):
        self.gvm = _AliasedNet(learner.gvm, learner.opt_gvm)
        self.glc = _AliasedNet(learner.glc, learner.opt_glc)
        loss = learner.glc_loss
        self.engine = _Engine(self.gvm.plan, self.glc.plan, learner.glc.spec, learner.t_s, error=loss.error,
                              desired=loss.desired, lookahead_steps=loss.lookahead_steps,
                              rate_weight=loss.rate_weight)

    def matches(self, learner: OnlineGLCLearner) -> bool:
        """Still the learner's networks and optimisers (``make_glc_learner`` replaces the optimisers
        after pre-training)."""
        return (self.gvm.module is learner.gvm and self.glc.module is learner.glc
                and self.gvm.opt is learner.opt_gvm and self.glc.opt is learner.opt_glc)


def fast_online_update(learner: OnlineGLCLearner, batch: TensorDictBase) -> dict[str, Any] | None:
    """``OnlineGLCLearner.update`` on the engine (E = 1); None where it does not apply (the caller
    then runs the LossModule path)."""
    loss = learner.glc_loss
    if not loss.block_gvm_grads or loss.beta != 1.0 or learner.gvm_loss.beta != 1.0:
        return None
    st = learner.__dict__.get("_fast_state")
    try:
        if st is None or not st.matches(learner):
            st = learner._fast_state = _FastState(learner)
        st.gvm.ensure()
        st.glc.ensure()
        lr_gvm, lr_glc = st.gvm.lr(), st.glc.lr()
        a_m, a_c = st.gvm.adam(), st.glc.adam()
    except UnsupportedNetwork:
        learner._fast_state = None
        learner.fast = False
        return None
    eng = st.engine
    eng.t_s, eng.error, eng.desired = float(learner.t_s), loss.error, loss.desired
    eng.lookahead_steps, eng.rate_weight = float(loss.lookahead_steps), float(loss.rate_weight)
    eng.horizon_steps = int(getattr(loss, "horizon_steps", 1))
    t0 = time.perf_counter()
    rows = _Rows(batch, 1, loss.desired, learner.t_s, loss.lookahead_steps)
    out = eng.step(rows, st.gvm.flat, st.glc.flat, a_m, a_c, lr_gvm=lr_gvm, lr_glc=lr_glc,
                   gvm_epsilon=float(learner.gvm_epsilon), train_gvm=learner.train_gvm, train_glc=learner.train_glc)
    gvm_stepped, glc_stepped = bool(out["gvm_updated"][0]), bool(out["glc_updated"][0])
    if gvm_stepped:
        st.gvm.stepped()
        learner.num_gvm_steps += 1
    if glc_stepped:
        st.glc.stepped()
    learner.num_updates += 1
    total_ms = 1e3 * (time.perf_counter() - t0)
    return {
        "loss_gvm": float(out["loss_gvm"][0]),
        "loss_glc": float(out["loss_glc"][0]),
        "gvm_position_rmse_m": float(out["gvm_position_rmse_m"][0]),
        "prior_position_rmse_m": float(out["prior_position_rmse_m"][0]),
        "glc_position_error_m": float(out["glc_position_error_m"][0]),
        "gvm_updated": gvm_stepped,
        "gvm_update_ms": total_ms - out["glc_update_ms"],  # includes reading the batch
        "glc_update_ms": out["glc_update_ms"],
    }


# ----------------------------------------------------------------------------------------------
# B independent learners
# ----------------------------------------------------------------------------------------------


class BatchedOnlineGLCLearner:
    """E independent ``OnlineGLCLearner`` s with stacked weights; ``update(batch)`` steps learner e
    on row e of the batch only (one GVM step, then one GLC step through its just-updated GVM).

    Args are those of ``OnlineGLCLearner`` (``gvm``, ``glc`` are the template every copy starts
    from; they are not modified), plus ``E``. ``gvm_epsilon``: a float or E floats (each learner's
    gate compares its own one-step RMSE with its own epsilon). Only ``block_gvm_grads=True`` (the
    GLC step never moves the GVM). Weights: ``gvm_params`` / ``glc_params`` ``[E, P]`` in the
    modules' ``named_parameters`` order (copies; stored in the fused layout), ``adam_state(net)`` its
    Adam moments and step counts, ``learner_modules(e)`` / ``to_learner(e)`` learner e as modules.
    """

    def __init__(self, gvm: GraphVehicleModel, glc: GraphLateralController, E: int, t_s: float = 0.1, *,
                 lr_gvm: float = 1e-3, lr_glc: float = 1e-3, gvm_epsilon: float | Sequence[float] = 0.0,
                 train_gvm: bool = True, train_glc: bool = True, block_gvm_grads: bool = True,
                 glc_error: str = "xy", desired: str = "algorithm1", lookahead_steps: float = 1.0,
                 rate_weight: float = 0.0, horizon_steps: int = 1):
        if E < 1:
            raise ValueError("E must be >= 1")
        if not block_gvm_grads:
            raise NotImplementedError("BatchedOnlineGLCLearner: only block_gvm_grads=True")
        if not (math.isfinite(rate_weight) and rate_weight >= 0.0):
            raise ValueError(f"rate_weight must be finite and >= 0, got {rate_weight!r}")
        self.E = int(E)
        self.gvm_template, self.glc_template = copy.deepcopy(gvm), copy.deepcopy(glc)
        self.gvm_plan, self.glc_plan = NetPlan(gvm), NetPlan(glc)
        self.t_s = float(t_s)
        self.lr_gvm, self.lr_glc = float(lr_gvm), float(lr_glc)
        eps = torch.as_tensor(gvm_epsilon, dtype=_F64).reshape(-1)
        self.gvm_epsilon = eps.expand(self.E).clone() if eps.numel() == 1 else eps
        if self.gvm_epsilon.numel() != self.E:
            raise ValueError(f"gvm_epsilon: need 1 or {self.E} values, got {eps.numel()}")
        self.train_gvm, self.train_glc = bool(train_gvm), bool(train_glc)
        self.block_gvm_grads = True
        self.glc_error, self.desired = glc_error, desired
        self.lookahead_steps, self.rate_weight = float(lookahead_steps), float(rate_weight)
        if int(horizon_steps) < 1:
            raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps!r}")
        self.horizon_steps = int(horizon_steps)
        self.engine = _Engine(self.gvm_plan, self.glc_plan, glc.spec, self.t_s, error=glc_error, desired=desired,
                              lookahead_steps=self.lookahead_steps, rate_weight=self.rate_weight,
                              horizon_steps=self.horizon_steps)
        self.engine.fused_storage = True
        # weights and Adam's moments live in the fused layout (NetPlan.to_fused); gvm_params /
        # glc_params / adam_state() give them in the modules' order
        self._gvm = self.gvm_plan.to_fused(self.gvm_plan.flatten(gvm).unsqueeze(0).repeat(self.E, 1))
        self._glc = self.glc_plan.to_fused(self.glc_plan.flatten(glc).unsqueeze(0).repeat(self.E, 1))
        self.gvm_adam = _AdamState(torch.zeros_like(self._gvm), torch.zeros_like(self._gvm), [0] * self.E)
        self.glc_adam = _AdamState(torch.zeros_like(self._glc), torch.zeros_like(self._glc), [0] * self.E)
        self.num_updates = 0
        self.num_gvm_steps = torch.zeros(self.E, dtype=torch.int64)
        #: bumped at every GLC step (a policy cache of older weights is stale)
        self.glc_version = 0
        #: the policy records its GLC forward for the update to reuse (set by BatchedOnlineLearningPolicy)
        self.record_policy_graph = False
        self._policy_cache: _PolicyCache | None = None

    @classmethod
    def from_learner(cls, learner: OnlineGLCLearner, E: int) -> "BatchedOnlineGLCLearner":
        """E copies of ``learner`` (its current weights, Adam moments and step counts, learning rates,
        gate and loss settings): each then learns on its own row."""
        loss = learner.glc_loss
        gp, cp = list(learner.gvm.parameters()), list(learner.glc.parameters())
        lr_gvm = float(_check_adam(learner.opt_gvm, gp)["lr"])
        lr_glc = float(_check_adam(learner.opt_glc, cp)["lr"])
        out = cls(learner.gvm, learner.glc, E, learner.t_s, lr_gvm=lr_gvm, lr_glc=lr_glc,
                  gvm_epsilon=learner.gvm_epsilon, train_gvm=learner.train_gvm, train_glc=learner.train_glc,
                  block_gvm_grads=loss.block_gvm_grads, glc_error=loss.error, desired=loss.desired,
                  lookahead_steps=loss.lookahead_steps, rate_weight=loss.rate_weight,
                  horizon_steps=int(getattr(loss, "horizon_steps", 1)))
        for opt, params, st, plan in ((learner.opt_gvm, gp, out.gvm_adam, out.gvm_plan),
                                      (learner.opt_glc, cp, out.glc_adam, out.glc_plan)):
            m, v, step = _adam_state_of(opt, params)
            st.m.copy_(plan.to_fused(m.unsqueeze(0)).expand_as(st.m))
            st.v.copy_(plan.to_fused(v.unsqueeze(0)).expand_as(st.v))
            st.steps = [step] * E
        return out

    # -------------------------------------------------------------- weights in module order
    @property
    def gvm_params(self) -> Tensor:
        """The E GVMs' weights ``[E, P]`` in ``named_parameters`` order (a copy; assign to set)."""
        return self.gvm_plan.to_module(self._gvm)

    @gvm_params.setter
    def gvm_params(self, flat: Tensor) -> None:
        self._gvm.copy_(self.gvm_plan.to_fused(flat.reshape(self.E, -1)))

    @property
    def glc_params(self) -> Tensor:
        """The E GLCs' weights ``[E, P]`` in ``named_parameters`` order (a copy; assign to set)."""
        return self.glc_plan.to_module(self._glc)

    @glc_params.setter
    def glc_params(self, flat: Tensor) -> None:
        self._glc.copy_(self.glc_plan.to_fused(flat.reshape(self.E, -1)))

    def adam_state(self, net: str) -> tuple[Tensor, Tensor, list[int]]:
        """(exp_avg [E, P], exp_avg_sq [E, P], step counts) of ``net`` ("gvm" | "glc"), module order."""
        st, plan = (self.gvm_adam, self.gvm_plan) if net == "gvm" else (self.glc_adam, self.glc_plan)
        return plan.to_module(st.m), plan.to_module(st.v), list(st.steps)

    # -------------------------------------------------------------- access
    def learner_modules(self, e: int) -> tuple[GraphVehicleModel, GraphLateralController]:
        """Learner e's networks as fresh modules (copies of its current weights)."""
        gvm, glc = copy.deepcopy(self.gvm_template), copy.deepcopy(self.glc_template)
        for mod, flat in ((gvm, self.gvm_plan.to_module(self._gvm[e:e + 1])[0]),
                          (glc, self.glc_plan.to_module(self._glc[e:e + 1])[0])):
            with torch.no_grad():
                for p, part in zip(mod.parameters(), flat.split([q.numel() for q in mod.parameters()])):
                    p.copy_(part.view(p.shape))
        return gvm, glc

    def to_learner(self, e: int) -> OnlineGLCLearner:
        """Learner e as an ``OnlineGLCLearner`` (weights, Adam state, settings; e.g. to checkpoint it)."""
        gvm, glc = self.learner_modules(e)
        out = OnlineGLCLearner(gvm, glc, self.t_s, lr_gvm=self.lr_gvm, lr_glc=self.lr_glc,
                               gvm_epsilon=float(self.gvm_epsilon[e]), train_gvm=self.train_gvm,
                               train_glc=self.train_glc, glc_error=self.glc_error, desired=self.desired,
                               lookahead_steps=self.lookahead_steps, rate_weight=self.rate_weight,
                               **({"horizon_steps": self.horizon_steps} if self.horizon_steps != 1 else {}))
        from torch.optim.optimizer import _get_scalar_dtype

        for opt, mod, st, plan in ((out.opt_gvm, gvm, self.gvm_adam, self.gvm_plan),
                                   (out.opt_glc, glc, self.glc_adam, self.glc_plan)):
            if st.steps[e] == 0:
                continue
            ms = plan.to_module(st.m[e:e + 1])[0].split([p.numel() for p in mod.parameters()])
            vs = plan.to_module(st.v[e:e + 1])[0].split([p.numel() for p in mod.parameters()])
            for p, m, v in zip(mod.parameters(), ms, vs):
                opt.state[p] = {"step": torch.tensor(float(st.steps[e]), dtype=_get_scalar_dtype()),
                                "exp_avg": m.view(p.shape).clone(), "exp_avg_sq": v.view(p.shape).clone()}
        out.num_updates = self.num_updates
        out.num_gvm_steps = int(self.num_gvm_steps[e])
        return out

    def _sync_engine(self) -> None:
        eng = self.engine
        eng.t_s, eng.error, eng.desired = self.t_s, self.glc_error, self.desired
        eng.lookahead_steps, eng.rate_weight = self.lookahead_steps, self.rate_weight
        eng.horizon_steps = self.horizon_steps

    # -------------------------------------------------------------- learning
    def update(self, batch: TensorDictBase, row_mask: Tensor | None = None) -> dict[str, Any]:
        """One online step per learner on its own rows of ``batch`` ([E], [E, T] or [E*R] learner-major).

        ``row_mask`` [E] bool: learners to leave out entirely (e.g. envs whose episode ended).
        Returns per-learner tensors [E] (the keys of ``OnlineGLCLearner.update``, plus
        ``glc_updated``, ``num_valid_gvm``, ``num_valid_glc``) and the wall times of the whole
        batched GVM / GLC step in ms (floats).
        """
        self._sync_engine()
        cache, self._policy_cache = self._policy_cache, None
        rows = _Rows(batch, self.E, self.desired, self.t_s, self.lookahead_steps, row_mask, cache)
        out = self.engine.step(rows, self._gvm, self._glc, self.gvm_adam, self.glc_adam,
                               lr_gvm=self.lr_gvm, lr_glc=self.lr_glc, gvm_epsilon=self.gvm_epsilon,
                               train_gvm=self.train_gvm, train_glc=self.train_glc)
        out["reused_policy_forward"] = rows.cache is not None
        if bool(out["glc_updated"].any()):
            self.glc_version += 1
        self.num_updates += 1
        self.num_gvm_steps += out["gvm_updated"].to(torch.int64)
        return out

    def steer(self, td: TensorDictBase | dict) -> Tensor:
        """delta [N] (float32) of every env row (learner-major) under no_grad."""
        return _batched_delta(self, {k if isinstance(k, str) else k[-1]: td[k] for k in GLC_IN_KEYS})


def _batched_delta(learner: BatchedOnlineGLCLearner, v: dict[str, Tensor], record: bool = False) -> Tensor:
    speed = v["speed_m_s"]
    N = speed.numel()
    E = learner.E
    if N % E:
        raise ValueError(f"{N} env rows do not split over {E} learners")
    R = N // E
    eng = learner.engine
    learner._sync_engine()
    with torch.no_grad():
        r = lambda k: v[k].reshape(N, *v[k].shape[speed.dim():])  # noqa: E731
        vals = {"pose": r("pose"), "speed": r("speed_m_s"), "wheels_sd": r("wheels_sd_m"),
                "heading_error": r("heading_error_rad"), "prev_steer": r("prev_steer_cmd_rad"),
                "lateral_error": r("lateral_error_m"), "progress": r("progress_s_m"), "desired_raw": r("desired"),
                "ref_window": r("ref_window"), "wheelbase_m": r("wheelbase_m"), "track_front_m": r("track_front_m"),
                "track_rear_m": r("track_rear_m")}
        he, prog, sp = vals["heading_error"], vals["progress"], vals["speed"]
        y_d = desired_from_td({"desired": vals["desired_raw"], "ref_window": vals["ref_window"], "progress_s_m": prog,
                               "speed_m_s": sp}, learner.desired, learner.t_s, learner.lookahead_steps)
        x, ea = glc_graph_inputs(vals["wheels_sd"], sp, he, vals["prev_steer"], vals["lateral_error"], prog,
                                 vals["pose"][:, 2] - he, y_d, vals["wheelbase_m"], vals["track_front_m"],
                                 vals["track_rear_m"], learner.t_s, spec=learner.glc_template.spec, dtype=_F32)
        cp = learner.glc_plan
        X, Eall = cp.nodes(x, E, R), cp.edges(ea, E, R)
        if not (record and eng.manual):
            learner._policy_cache = None
            return eng.glc_delta(cp.split(learner._glc), X, Eall).reshape(speed.shape)
        delta, aux = eng.glc_fwd(cp.split(learner._glc), X, Eall)  # the same numbers, intermediates kept
    learner._policy_cache = _PolicyCache(learner, learner.glc_version, vals, y_d, delta, aux)
    return delta.reshape(speed.shape)


class _BatchedGLCPolicyModule(nn.Module):
    """Env tensors (GLC_IN_KEYS) -> steer_cmd_rad: env row e steered by learner e's GLC."""

    def __init__(self, learner: BatchedOnlineGLCLearner):
        super().__init__()
        self.learner = learner
        self.names = [k if isinstance(k, str) else k[-1] for k in GLC_IN_KEYS]

    def forward(self, *args: Tensor) -> Tensor:
        v = dict(zip(self.names, args))
        return _batched_delta(self.learner, v, self.learner.record_policy_graph).to(v["speed_m_s"].dtype)


def make_batched_glc_policy(learner: BatchedOnlineGLCLearner) -> TensorDictModule:
    """The batched GLC as a TensorDictModule (in_keys ``GLC_IN_KEYS``, out_keys ``["steer_cmd_rad"]``),
    batch [E] (env row e -> learner e); reads the learner's current weights at every call."""
    return TensorDictModule(_BatchedGLCPolicyModule(learner), in_keys=list(GLC_IN_KEYS), out_keys=list(GLC_OUT_KEYS))


class BatchedOnlineLearningPolicy(TimedModule):
    """``OnlineLearningPolicy`` for E envs with E independent learners.

    ``online_update(batch)`` steps each learner on its env's transition; a row whose episode has
    ended (``("next", "done")``) stops learning from then on (``freeze_done_rows``), as a B = 1 run
    stops at its done, so every row's learner sees what the separate run would. ``run_stats()``:
    the sections of ``OnlineLearningPolicy.run_stats`` with the aggregate over rows, plus
    ``gvm.rows`` (per-row position RMSE, prior RMSE, updates, GVM steps).
    """

    needs_every_step = True

    def __init__(self, module, learner: BatchedOnlineGLCLearner, *, online: bool = True,
                 settings: dict | None = None, freeze_done_rows: bool = True):
        super().__init__(module)
        self.learner = learner
        self.online = bool(online)
        self.settings = dict(settings or {})
        self.freeze_done_rows = bool(freeze_done_rows)
        learner.record_policy_graph = self.online  # the update reuses the policy's GLC forward
        self.active = torch.ones(learner.E, dtype=torch.bool)
        self.updates: list[dict] = []
        self._rows_rmse: list[list[float]] = [[] for _ in range(learner.E)]
        self._rows_prior: list[list[float]] = [[] for _ in range(learner.E)]
        self._rows_updates = [0] * learner.E
        self._rows_gvm_steps = [0] * learner.E

    @classmethod
    def from_learner(cls, learner: OnlineGLCLearner, E: int, **kw) -> "BatchedOnlineLearningPolicy":
        b = BatchedOnlineGLCLearner.from_learner(learner, E)
        return cls(make_batched_glc_policy(b), b, **kw)

    def online_update(self, batch: TensorDictBase) -> None:
        if not self.online or not bool(self.active.any()):
            return
        all_on = bool(self.active.all())
        out = self.learner.update(batch, row_mask=None if all_on else self.active)
        self.updates.append({"gvm_update_ms": out["gvm_update_ms"], "glc_update_ms": out["glc_update_ms"]})
        rmse, prior = out["gvm_position_rmse_m"].tolist(), out["prior_position_rmse_m"].tolist()
        stepped = out["gvm_updated"].tolist()
        for e, on in enumerate(self.active.tolist()):
            if on:
                self._rows_rmse[e].append(rmse[e])
                self._rows_prior[e].append(prior[e])
                self._rows_updates[e] += 1
                self._rows_gvm_steps[e] += int(stepped[e])
        if self.freeze_done_rows:
            done = batch.get(("next", "done"), None)
            if done is not None:
                self.active &= ~done.reshape(self.learner.E, -1).any(-1)

    def run_stats(self) -> dict:
        def rms(vals):
            vals = [v for v in vals if math.isfinite(v)]
            return float(np.sqrt(np.mean(np.square(vals)))) if vals else None

        def p50(key):
            vals = [u[key] for u in self.updates]
            return float(np.median(vals)) if vals else None

        infer_ms = np.asarray(self.times_s) * 1e3
        rows = [{"position_rmse_m": rms(self._rows_rmse[e]), "prior_position_rmse_m": rms(self._rows_prior[e]),
                 "updates": self._rows_updates[e], "gvm_steps": self._rows_gvm_steps[e]} for e in range(self.learner.E)]
        return {
            "glc": {**self.settings, "learners": self.learner.E},
            "gvm": {"position_rmse_m": rms([v for r in self._rows_rmse for v in r]),
                    "prior_position_rmse_m": rms([v for r in self._rows_prior for v in r]),
                    "updates": len(self.updates), "gvm_steps": int(sum(self._rows_gvm_steps)), "rows": rows},
            "timing": {"glc_inference_ms_p50": float(np.median(infer_ms)) if infer_ms.size else None,
                       "glc_update_ms_p50": p50("glc_update_ms"), "gvm_update_ms_p50": p50("gvm_update_ms")},
        }
