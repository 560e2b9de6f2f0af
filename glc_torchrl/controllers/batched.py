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

**Engine** (``_Engine``; also ``OnlineGLCLearner.update``'s fast path, E = 1, and the call of
``make_glc_policy`` on a GLC that such a learner trains): plain tensors, no TensorDict in the hot
path, no autograd, Adam on ONE storage tensor per network. At batch 1 a step is a few hundred
tiny ops, so their number, not their arithmetic, is the cost; hence:

- Parameters live in the fused layout of ``NetPlan.to_fused`` (``[E, P']``: the G2O's per-layer
  blocks, then the MLP; entries that hold no parameter are 0 and stay 0), so the network's blocks
  are views and its gradient needs no scatter. For the single learner the module's
  ``nn.Parameter`` s are strided views into that storage, and its torch Adam's ``exp_avg`` /
  ``exp_avg_sq`` / ``step`` views into moments of the same layout (``_AliasedNet``): module,
  optimiser (``pretrain``, checkpoints) and engine read and write the same memory.
- Networks run through ``G2O``'s fused layout (``models/g2o.py``, ``FusedG2OLayout``: a few large
  ops per layer; ``G2O.forward`` itself runs it, so the policy and the learner compute the same
  numbers) and the MLP with the kernels of ``nn.Linear``; their backward is written by hand
  (``FusedG2OLayout.backward``, ``NetPlan.mlp_bwd``). So is the head after them (``_HandHead``:
  Gamma, b -> the GVM's ``apply_correction`` in its frame -> the Euler rollout of the bicycle prior -> the
  losses of objectives.py), whose forward is checked bit for bit against the model's once;
  ``_Engine(manual=False)`` runs autograd through everything (the cross-check), and a GVM whose
  head ``_HandHead`` does not mirror keeps autograd for the head.
- Graph inputs are built in the fused layout directly (``_GraphInputs``, checked once against
  graphs.py's builders): edge features depend only on the car's geometry and t_s and are built
  once; G_m's wheel nodes are G_c's current nodes; the GLC step's G_m differs from the GVM step's
  only in the steer node.
- The update reuses the policy call's Y_d, G_c and GLC forward of the very same observation
  (``_PolicyCache``: compared value by value, invalid once the GLC's storage changed), in the
  batched policy (``record_policy_graph``) and, for the single learner, in ``make_glc_policy``'s
  call (``fast_policy_forward``).
- Rows with a non-finite input (the rows ``GVMLoss`` / ``GLCLoss`` leave out) or masked rows are
  replaced by zeros before the forward (so their gradient is exactly 0) and left out of their
  learner's mean; a learner with no valid row (or gated by its own epsilon) gets no Adam step: its
  weights, moments and step count do not change.
- Adam is torch.optim.Adam's default (single-tensor) maths operation for operation (lerp_, mul_,
  addcmul_, sqrt, division by the float32 bias correction, add eps, addcdiv), with one step count
  per learner; when every learner steps with the same count it is literally the same calls.

These make a step about 1.5x faster than the engine with autograd through the head and gathered
parameters, with the same numbers bit for bit (float64 sums of the head's backward in another
order than autograd's did not change a float32 gradient in our runs; a tie could flip one ulp).

**Compiled step** (opt-in, ``CompiledStep``: ``compile_online_step(learner)``,
``BatchedOnlineGLCLearner(..., compile=True)``): the step as two inductor graphs (GVM step, GLC
step, each with its Adam step) and the policy's forward as a third, in generated C++; the same
maths to float rounding, several times faster again at batch 1; falls back to this engine with a
warning where compiling fails.
"""
from __future__ import annotations

import copy
import math
import operator
import time
import weakref
from typing import Any, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torch.nn import functional as F
from torch.utils._pytree import tree_flatten, tree_unflatten

from glc_torchrl.controllers.glc import GLC_IN_KEYS, GLC_OUT_KEYS, GraphLateralController, OnlineGLCLearner
from glc_torchrl.controllers.timing import TimedModule
from glc_torchrl.models.bicycle import RHO_AIR_KG_M3, kinematic_bicycle_derivative, throttle_to_accel
from glc_torchrl.models.g2o import G2O
from glc_torchrl.models.graphs import (
    _SIGN_X,
    _SIGN_Y,
    DESIRED_MODES,
    GVM_NODE_ORDER,
    _current_wheel_features,
    desired_from_td,
    glc_graph_inputs,
    gvm_graph_inputs,
)
from glc_torchrl.models.gvm import BICYCLE_PARAM_KEYS, GraphVehicleModel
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
            self.frame = getattr(module, "frame", "global")
            #: the model's correction rule is GraphVehicleModel's own (``_HandHead`` mirrors it)
            self.standard_apply = type(module).apply_correction is GraphVehicleModel.apply_correction
            # chi_dot from (Gamma, b, f, theta): the model's own rule (its ``frame``), else Gamma f + b
            self.apply = getattr(module, "apply_correction", None)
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
            if g is None:
                parts.append(torch.zeros(E, int(np.prod(shape)), dtype=dtype))
            else:  # only the bias blocks' gradient is broadcast over their slots
                parts.append((g if g.shape[1:] == shape else g.expand(E, *shape)).reshape(E, -1))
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


class _Obs:
    """The observation tensors the GLC reads (``GLC_IN_KEYS``) as ``[N]`` rows, N = E * R
    (learner-major), and Y_d: what the policy and the update share."""

    #: compared value by value to reuse a policy call's work (``_PolicyCache``)
    KEYS = ("pose", "speed", "wheels_sd", "heading_error", "prev_steer", "lateral_error", "progress", "desired_raw")
    GEOMETRY = ("wheelbase_m", "track_front_m", "track_rear_m")

    E: int
    R: int
    N: int
    ref_window: Tensor | None
    params: dict[str, Tensor]

    @classmethod
    def from_values(cls, v: dict[str, Tensor], E: int, desired_mode: str, t_s: float,
                    lookahead_steps: float) -> "_Obs":
        """From the policy's inputs (``GLC_IN_KEYS`` by their last name)."""
        speed = v["speed_m_s"]
        N = speed.numel()
        if N % E:
            raise ValueError(f"{N} env rows do not split over {E} learners")
        nd = speed.dim()
        r = lambda k: v[k].reshape(N, *v[k].shape[nd:])  # noqa: E731
        o = cls.__new__(cls)
        o.E, o.R, o.N = E, N // E, N
        o.pose, o.speed, o.wheels_sd = r("pose"), r("speed_m_s"), r("wheels_sd_m")
        o.heading_error, o.prev_steer = r("heading_error_rad"), r("prev_steer_cmd_rad")
        o.lateral_error, o.progress, o.desired_raw = r("lateral_error_m"), r("progress_s_m"), r("desired")
        o.ref_window = r("ref_window") if desired_mode == "lookahead" else None
        o.params = {k: r(k) for k in cls.GEOMETRY}
        o.desired_mode, o.t_s, o.lookahead_steps = desired_mode, float(t_s), float(lookahead_steps)
        o.desired = o.desired_point()
        return o

    def desired_point(self) -> Tensor:
        return desired_from_td({"desired": self.desired_raw, "ref_window": self.ref_window,
                                "progress_s_m": self.progress, "speed_m_s": self.speed},
                               self.desired_mode, self.t_s, self.lookahead_steps)

    def settings(self) -> tuple:
        """What Y_d and G_c depend on besides the tensors."""
        return self.desired_mode, self.t_s, self.lookahead_steps

    def er(self, t: Tensor) -> Tensor:
        return t.view(self.E, self.R, *t.shape[1:])


class _Rows(_Obs):
    """The tensors of a transition batch as ``[N]`` rows, N = E * R (learner-major).

    ``cache``: a policy call's ``_PolicyCache``; kept (``self.cache``) only where it was made from
    this very observation, with these Y_d settings and the current weights in ``glc_storage``.
    ``batch`` may also be a plain nested dict of the same entries (``_read_batch``; then with
    ``batch_shape``): the compiled step builds its rows inside the graph from one."""

    def __init__(self, batch: TensorDictBase | dict, E: int, desired_mode: str, t_s: float, lookahead_steps: float,
                 row_mask: Tensor | None = None, cache: "_PolicyCache | None" = None,
                 glc_storage: Tensor | None = None, batch_shape: Sequence[int] | None = None):
        bs = batch.batch_size if batch_shape is None else torch.Size(batch_shape)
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
        self.params = {k: rows(params.get(k)) for k in (*self.GEOMETRY, *BICYCLE_PARAM_KEYS[1:])}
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
        self.cache = cache if cache is not None and cache.matches(self, glc_storage) else None
        if self.cache is not None:  # the policy's call on this very observation computed it
            self.desired = self.cache.obs.desired
        else:
            self.desired = self.desired_point()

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
        out.cache = None
        return out

    def bicycle_params(self) -> dict[str, Tensor]:
        return {k: self.er(self.params[k]) for k in BICYCLE_PARAM_KEYS}


class _PolicyCache:
    """What a policy call computed for an observation (Y_d, G_c's nodes and the GLC forward with
    what its by-hand backward needs): the update of that very transition reuses it instead of
    computing it again. Valid only for the same observation (compared value by value), the same
    Y_d settings and unchanged GLC weights: ``storage`` is the tensor the weights live in and its
    in-place version counter moves with every Adam step, ``copy_``, optimiser step or load into it
    or into any of its views (the module's aliased parameters)."""

    def __init__(self, storage: Tensor, obs: _Obs, X: Tensor, delta: Tensor, aux: tuple):
        self.storage, self.version = storage, storage._version
        self.obs, self.X, self.delta, self.aux = obs, X, delta, aux

    def matches(self, rows: _Rows, storage: Tensor | None) -> bool:
        o = self.obs
        if (storage is not self.storage or storage._version != self.version or o.settings() != rows.settings()
                or self.delta.shape != (rows.E, rows.R)):
            return False
        if not all(torch.equal(getattr(o, k), getattr(rows, k)) for k in o.KEYS):
            return False
        if rows.ref_window is not None and not torch.equal(o.ref_window, rows.ref_window):
            return False
        return all(torch.equal(o.params[k], rows.params[k]) for k in o.GEOMETRY)


def _glc_inputs(rows: _Obs, t_s: float, spec) -> tuple[dict, dict]:
    ref_heading = rows.pose[:, 2] - rows.heading_error
    p = rows.params
    return glc_graph_inputs(rows.wheels_sd, rows.speed, rows.heading_error, rows.prev_steer, rows.lateral_error,
                            rows.progress, ref_heading, rows.desired, p["wheelbase_m"], p["track_front_m"],
                            p["track_rear_m"], t_s, spec=spec, dtype=_F32)


def _gvm_inputs(rows: _Obs, steer: Tensor, t_s: float) -> tuple[dict, dict]:
    p = rows.params
    return gvm_graph_inputs(rows.wheels_sd, rows.speed, rows.heading_error, rows.prev_steer, steer, rows.throttle,
                            p["wheelbase_m"], p["track_front_m"], p["track_rear_m"], t_s, dtype=_F32)


class _GraphInputs:
    """G_m's and G_c's inputs directly in the fused layout (``X [E, R, T, n, F]``, ``Eall``), in a
    fraction of the ops of graphs.py's builders + ``FusedG2OLayout.nodes`` / ``.edges``:

    - edge features depend only on the car's geometry and t_s (wheel distances, t_s, both constant
      over a run): built with graphs.py's builder once and reused while the geometry's values and
      t_s are the same;
    - G_c's node features are ``glc_graph_inputs``' expressions without its edges, cast once;
    - G_m's wheel nodes ARE G_c's current nodes (both ``_current_wheel_features``), so a policy
      call's G_c gives them; its actuator nodes (steer, throttle) are the only part that differs
      between the GVM step and the GLC step.

    The first build of each kind is compared with graphs.py's bit for bit (graphs.py stays the
    definition): a difference raises, naming what to update here."""

    def __init__(self, gvm_plan: "NetPlan", glc_plan: "NetPlan", glc_spec):
        self.gp, self.cp, self.glc_spec = gvm_plan, glc_plan, glc_spec
        gz, cz = gvm_plan.fz, glc_plan.fz
        self.t_wheel, self.t_act = gz.types.index("wheel"), gz.types.index("actuator")
        self.t_cur, self.t_des = cz.types.index("current"), cz.types.index("desired")
        self._edges: dict[str, tuple | None] = {"gvm": None, "glc": None, "both": None}
        self._checked: set[str] = set()
        self._signs: dict[torch.dtype, tuple[Tensor, Tensor]] = {}

    # -------------------------------------------------------------- edges (constant)
    def edges(self, which: str, obs: _Obs, t_s: float) -> Tensor | None:
        """``Eall [E, R, n_e, D]`` of G_m (``which="gvm"``) or G_c (``"glc"``) for ``obs``' geometry."""
        return self.edges_of(which, obs.params, obs.E, obs.R, t_s)

    def edges_of(self, which: str, geometry: dict[str, Tensor], E: int, R: int, t_s: float) -> Tensor | None:
        """``edges`` from the geometry rows ``{wheelbase_m, track_front_m, track_rear_m: [N]}``
        (``which="both"``: the pair (G_m's, G_c's), one comparison)."""
        geo = [geometry[k] for k in _Obs.GEOMETRY]
        hit = self._edges[which]
        if (hit is not None and hit[0] == (E, R, float(t_s))
                and all(torch.equal(a, b) for a, b in zip(hit[1], geo))):
            return hit[2]
        if which == "both":
            value = (self.edges_of("gvm", geometry, E, R, t_s), self.edges_of("glc", geometry, E, R, t_s))
            self._edges[which] = ((E, R, float(t_s)), [t.clone() for t in geo], value)
            return value
        wb, tf, tr = geo
        N = wb.shape[0]
        z = wb.new_zeros(N)  # the node inputs do not enter the edge features
        if which == "gvm":
            ea = gvm_graph_inputs(wb.new_zeros(N, 4, 2), z, z, z, z, z, wb, tf, tr, t_s, dtype=_F32)[1]
            value = self.gp.edges(ea, E, R)
        else:
            ea = glc_graph_inputs(wb.new_zeros(N, 4, 2), z, z, z, z, z, z, wb.new_zeros(N, 6), wb, tf, tr, t_s,
                                  spec=self.glc_spec, dtype=_F32)[1]
            value = self.cp.edges(ea, E, R)
        self._edges[which] = ((E, R, float(t_s)), [t.clone() for t in geo], value)
        return value

    # -------------------------------------------------------------- nodes
    def glc_nodes(self, obs: _Obs, check: bool = True) -> Tensor:
        """G_c's nodes ``[E, R, T, n, F]`` float32 (``glc_graph_inputs``' x; ``check=False``: without
        the one-time comparison, for a traced graph)."""
        p = obs.params
        dt = obs.speed.dtype
        if dt not in self._signs:
            self._signs[dt] = (torch.tensor(_SIGN_X, dtype=dt), torch.tensor(_SIGN_Y, dtype=dt))
        sx, sy = self._signs[dt]
        ref_heading = obs.pose[:, 2] - obs.heading_error
        d = obs.desired
        track = torch.stack([p["track_front_m"], p["track_front_m"], p["track_rear_m"], p["track_rear_m"]], dim=-1)
        ds = (d[..., 5] - obs.progress).unsqueeze(-1) + sx * (0.5 * p["wheelbase_m"]).unsqueeze(-1)
        dd = (-obs.lateral_error).unsqueeze(-1) + sy * 0.5 * track
        theta = wrap_angle_t(d[..., 2] - ref_heading).unsqueeze(-1).expand_as(ds)
        x = {"current": _current_wheel_features(obs.wheels_sd, obs.speed, obs.heading_error, obs.prev_steer).to(_F32),
             "desired": torch.stack([ds, dd, theta], dim=-1).to(_F32)}
        X = self.cp.nodes(x, obs.E, obs.R)
        if check and "glc" not in self._checked:
            ref = self.cp.nodes(_glc_inputs(obs, obs.t_s, self.glc_spec)[0], obs.E, obs.R)
            if not torch.equal(ref, X):
                raise RuntimeError("glc_graph_inputs' node features changed: update _GraphInputs.glc_nodes")
            self._checked.add("glc")
        return X

    def wheel_nodes(self, obs: _Obs, cache: _PolicyCache | None = None) -> Tensor:
        """G_m's wheel nodes ``[E, R, n, F]`` float32: the policy's G_c current nodes where ``cache``
        is given (made from this observation), else ``_current_wheel_features``."""
        if cache is not None:
            return cache.X[:, :, self.t_cur]
        w = _current_wheel_features(obs.wheels_sd, obs.speed, obs.heading_error, obs.prev_steer).to(_F32)
        pad_f, pad_n = self.gp.fz.layers[0].F - w.shape[-1], self.gp.fz.n - w.shape[-2]
        if pad_f or pad_n:
            w = F.pad(w, (0, pad_f, 0, pad_n))
        return w.view(obs.E, obs.R, *w.shape[1:])

    def gvm_nodes(self, wheels: Tensor, steer: Tensor, throttle: Tensor, obs: _Obs | None = None) -> Tensor:
        """G_m's nodes ``[E, R, T, n, F]`` float32 from its wheel nodes and the actuators [N]
        (``obs``: the rows, for the one-time comparison with ``gvm_graph_inputs``)."""
        E, R, n, Fm = wheels.shape
        act = torch.stack([steer, throttle], dim=-1).to(_F32).view(E, R, 2, 1)
        act = F.pad(act, (0, Fm - 1, 0, n - 2))
        slabs = (wheels, act) if self.t_wheel < self.t_act else (act, wheels)
        X = torch.stack(slabs, dim=2)
        if "gvm" not in self._checked and obs is not None:
            ref = self.gp.nodes(_gvm_inputs(obs, steer, obs.t_s)[0], E, R)
            if not torch.equal(ref, X):
                raise RuntimeError("gvm_graph_inputs' node features changed: update _GraphInputs.gvm_nodes")
            self._checked.add("gvm")
        return X


def _smooth_l1(e: Tensor) -> Tensor:
    return F.smooth_l1_loss(e, torch.zeros_like(e), beta=1.0, reduction="none")


def _smooth_l1_bwd(d: Tensor, e: Tensor) -> Tensor:
    """d/de of ``_smooth_l1(e)`` (beta 1) times ``d``: aten's ``smooth_l1_loss_backward`` with a zero
    target (``e * d`` inside |e| <= 1, ``sign(e) * d`` outside), the same numbers."""
    return e.clamp(-1.0, 1.0) * d


# ----------------------------------------------------------------------------------------------
# The head after the networks (Gamma, b -> the GVM's Euler rollout), its backward by hand
# ----------------------------------------------------------------------------------------------


def _bicycle_held(steer: Tensor, throttle: Tensor, brake: Tensor, p: dict) -> tuple:
    """The terms of ``kinematic_bicycle_rhs`` that do not depend on the state: over the GVM's
    rollout the actuators and the car's parameters are held, so they are computed once."""
    tan_d = torch.tan(steer)
    beta = torch.atan(0.5 * tan_d)
    drag = (0.5 * RHO_AIR_KG_M3) * p["drag_coef"] * p["frontal_area_m2"]  # f_drag = drag * v * v
    return (tan_d, beta, torch.cos(beta), p["wheelbase_m"], drag, p["mass_kg"], throttle_to_accel(throttle),
            brake * p["max_brake_decel_m_s2"])


def _bicycle_fwd(X: Tensor, held: tuple) -> tuple[Tensor, tuple, tuple]:
    """``kinematic_bicycle_derivative(X, steer, throttle, p, brake)`` (``kinematic_bicycle_rhs``'s
    ops in its order, so the same numbers; ``_HandHead`` checks) with the held terms of
    ``_bicycle_held``: (f [..., 4], its components, what ``_bicycle_bwd`` needs)."""
    theta, v = X[..., 2], X[..., 3]
    tan_d, beta, cos_b, L, drag, mass, accel, brake = held
    hdg = theta + beta
    cos_h, sin_h = torch.cos(hdg), torch.sin(hdg)
    fc = (v * cos_h, v * sin_h, v * tan_d * cos_b / L, accel - drag * v * v / mass - brake)
    return torch.stack(fc, dim=-1), fc, (v, cos_h, sin_h, fc[0], fc[1])


class _BicycleBwdHeld:
    """The state-free factors of ``_bicycle_bwd`` (computed once per rollout)."""

    def __init__(self, held: tuple):
        tan_d, beta, cos_b, L, drag, mass, _, _ = held
        self.tan_d, self.cos_b, self.L, self.mass = tan_d, cos_b, L, mass
        self.sin_b = torch.sin(beta)
        self.d_theta_dot_dv = tan_d * cos_b / L
        self.two_drag = 2.0 * drag
        self.d_beta_d_tan = 0.5 / (1.0 + (0.5 * tan_d) ** 2)
        self.d_tan_d_steer = 1.0 + tan_d * tan_d


def _bicycle_bwd(saved: tuple, df: Sequence[Tensor], k: _BicycleBwdHeld) -> tuple[Tensor, Tensor, Tensor]:
    """(d theta, d v, d steer) from the components of d f (x and y do not enter the prior)."""
    v, cos_h, sin_h, fx, fy = saved
    df0, df1, df2, df3 = df
    d_hdg = fx * df1 - fy * df0  # d/dh (v cos h, v sin h) = (-v sin h, v cos h)
    dv = cos_h * df0 + sin_h * df1 + k.d_theta_dot_dv * df2 - k.two_drag * v / k.mass * df3
    d_beta = d_hdg - v * k.tan_d * k.sin_b / k.L * df2
    d_tan = v * k.cos_b / k.L * df2 + d_beta * k.d_beta_d_tan
    return d_hdg, dv, d_tan * k.d_tan_d_steer


class _Correction:
    """The GVM's correction (Gamma, b; float64) held over a rollout, applied as the model's
    ``GraphVehicleModel.apply_correction`` (its ops in its order, element by element; ``_HandHead`` checks)
    and differentiated by hand. The body frame works on the components (Gamma's and b's taken once
    per rollout, not at every step)."""

    def __init__(self, frame: str, g: Tensor, b: Tensor | None):
        self.frame, self.g, self.b = frame, g, b
        if frame == "body":
            self.gc = g.unbind(-1)
            self.bc = None if b is None else b.unbind(-1)

    def fwd(self, f: Tensor, fc: Sequence[Tensor], theta: Tensor) -> tuple[Tensor, tuple]:
        """chi [..., 4] from the prior's f (and its components ``fc``) at heading theta, and what
        ``bwd`` needs."""
        if self.frame == "global":
            chi = self.g * f
            return (chi if self.b is None else chi + self.b), (f, None)
        g0, g1, g2, g3 = self.gc
        fx, fy, fth, fv = fc
        c, s = torch.cos(theta), torch.sin(theta)
        lon0 = c * fx + s * fy
        lat0 = -s * fx + c * fy
        r_th, r_v = g2 * fth, g3 * fv
        lon, lat = g0 * lon0, g1 * lat0
        if self.bc is not None:
            b0, b1, b2, b3 = self.bc
            lon, lat, r_th, r_v = lon + b0, lat + b1, r_th + b2, r_v + b3
        chi = torch.stack([c * lon - s * lat, s * lon + c * lat, r_th, r_v], dim=-1)
        return chi, (fc, (c, s, lon0, lat0, lon, lat))

    def bwd(self, saved: tuple, dchi: Tensor, need_inputs: bool
            ) -> tuple[Tensor, Tensor, tuple | None, Tensor | None]:
        """(d g, d b, the components of d f, d theta) from d chi (d b = the gradient of the bias,
        whether the model has one or not; d f, d theta only with ``need_inputs``, d theta None in
        the global frame)."""
        fc, body = saved
        if body is None:
            f = fc
            return dchi * f, dchi, ((dchi * self.g).unbind(-1) if need_inputs else None), None
        fx, fy, fth, fv = fc
        c, s, lon0, lat0, lon, lat = body
        dcx, dcy, dc_th, dc_v = dchi.unbind(-1)
        dlon = c * dcx + s * dcy
        dlat = c * dcy - s * dcx
        dg = torch.stack([dlon * lon0, dlat * lat0, dc_th * fth, dc_v * fv], dim=-1)
        db = torch.stack([dlon, dlat, dc_th, dc_v], dim=-1)
        if not need_inputs:
            return dg, db, None, None
        g0, g1, g2, g3 = self.gc
        dlon0, dlat0 = dlon * g0, dlat * g1
        df = (c * dlon0 - s * dlat0, s * dlon0 + c * dlat0, dc_th * g2, dc_v * g3)
        dc = dlon0 * fx + dlat0 * fy + dcx * lon + dcy * lat
        ds = dlon0 * fy - dlat0 * fx + dcy * lon - dcx * lat
        return dg, db, df, c * ds - s * dc


class _HandHead:
    """The GVM's head after MLP_m -- Gamma = 1 + out, b, the model's ``apply_correction`` (its ``frame``),
    ``steps`` Euler steps of the bicycle prior with the actuators and the correction held -- and
    its backward by hand, for the GVM's ``"global"`` and ``"body"`` frames.

    Why by hand: autograd's engine costs a few microseconds per node, and this head is ~100 tiny
    float64 ops per step (about a third of an online step at batch 1). The forward is the same ops
    as the model's (checked bit for bit once, at construction, against ``kinematic_bicycle_derivative``
    and the model's ``apply_correction``); the backward is the chain rule of those ops (the same maths;
    float64 sums in another order than autograd's, then cast to float32 like autograd's). A model
    whose ``apply_correction`` or prior differs (``supported`` False) keeps autograd (``_Engine``)."""

    def __init__(self, gvm_plan: "NetPlan"):
        self.gp = gvm_plan
        self.frame = gvm_plan.frame
        self.supported = gvm_plan.standard_apply and self.frame in ("global", "body") and self._same_as_model()

    def _same_as_model(self) -> bool:
        gen = torch.Generator().manual_seed(0)
        r = lambda *s: torch.randn(*s, generator=gen, dtype=_F64)  # noqa: E731
        X, g, b = r(3, 2, 4), 1.0 + 0.1 * r(3, 2, 4), r(3, 2, 4)
        steer, thr, brk = 0.3 * r(3, 2), r(3, 2).abs(), r(3, 2).abs()
        p = {k: 1.0 + r(3, 2).abs() for k in BICYCLE_PARAM_KEYS}
        f, fc, _ = _bicycle_fwd(X, _bicycle_held(steer, thr, brk, p))
        if not torch.equal(f, kinematic_bicycle_derivative(X, steer, thr, p, brk)):
            return False
        return all(torch.equal(_Correction(self.frame, g, bb).fwd(f, fc, X[..., 2])[0],
                               self.gp.apply(g, bb, f, X[..., 2])) for bb in (None, b))

    def fwd(self, out: Tensor, state: Tensor, steer: Tensor, throttle: Tensor, brake: Tensor, params: dict,
            t_s: float, steps: int = 1) -> tuple[Tensor, Tensor, tuple]:
        """(X_hat [E, R, 4] in state's dtype, f_bicycle at X_k, what ``bwd`` needs) from MLP_m's
        output ``out [E, R, 4 | 8]`` (``_Engine.gvm_head``'s numbers); ``t_s`` in s."""
        dt = state.dtype
        gamma = 1.0 + out[..., :4]
        steer, throttle, brake = steer.to(dt), throttle.to(dt), brake.to(dt)
        g = gamma.to(dt)
        b = out[..., 4:].to(dt) if self.gp.bias else None
        held = _bicycle_held(steer, throttle, brake, params)
        corr = _Correction(self.frame, g, b)
        Xk, saved, f0 = state, [], None
        for _ in range(int(steps)):
            f, fc, s_b = _bicycle_fwd(Xk, held)
            f0 = f if f0 is None else f0
            chi, s_a = corr.fwd(f, fc, Xk[..., 2])
            saved.append((s_b, s_a))
            Xk = Xk + chi * t_s
        return Xk, f0, (corr, held, float(t_s), saved)

    def bwd(self, saved: tuple, d_X: Tensor, need_steer: bool) -> tuple[Tensor, Tensor | None]:
        """(d out [E, R, 4 | 8] float32, d steer [E, R] float64 or None) from d X_hat ``[E, R, 4]``."""
        corr, held, t_s, steps = saved
        dg = db = d_steer = None
        k = _BicycleBwdHeld(held) if need_steer or len(steps) > 1 else None
        lam = d_X  # d loss / d X_{j+1}
        for j in reversed(range(len(steps))):
            s_b, s_a = steps[j]
            dchi = lam * t_s
            chain = j > 0  # X_j is itself a prediction: its theta and v carry the gradient back
            dg_j, db_j, df, d_theta_apply = corr.bwd(s_a, dchi, need_steer or chain)
            dg = dg_j if dg is None else dg + dg_j
            db = db_j if db is None else db + db_j
            if df is None:
                continue
            d_theta, dv, ds = _bicycle_bwd(s_b, df, k)
            d_steer = ds if d_steer is None else d_steer + ds
            if chain:
                if d_theta_apply is not None:
                    d_theta = d_theta + d_theta_apply
                zero = torch.zeros_like(dv)
                lam = lam + torch.stack([zero, zero, d_theta, dv], dim=-1)
        d_out = torch.cat([dg, db], dim=-1) if self.gp.bias else dg
        return d_out.to(_F32), (d_steer if need_steer else None)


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
            neg_ss = torch.tensor([-(lr / (1 - _BETA1 ** s)) if o else 0.0 for s, o in zip(steps, on)], dtype=_F64)
            bc2s = torch.tensor([(1 - _BETA2 ** s) ** 0.5 if o else 1.0 for s, o in zip(steps, on)], dtype=_F64)
            _adam_where_(p, g, st.m, st.v, neg_ss, bc2s, torch.tensor(on))
    st.steps = steps


def _adam_where_(p: Tensor, g: Tensor, m: Tensor, v: Tensor, neg_step_size: Tensor, bc2_sqrt: Tensor,
                 on: Tensor) -> None:
    """Adam's step (the formula of torch's, ``addcdiv``'s order) on the learners ``on [E]`` of
    ``p, m, v [E, P]``, the others' entries kept exactly; ``neg_step_size = -lr / (1 - beta1^t)``
    and ``bc2_sqrt = sqrt(1 - beta2^t)`` per learner ``[E]`` (float64, cast like python scalars)."""
    E = p.shape[0]
    sel = on.view(E, 1)
    m_new = m.lerp(g, 1 - _BETA1)
    v_new = v.mul(_BETA2).addcmul_(g, g, value=1 - _BETA2)
    denom = (v_new.sqrt() / bc2_sqrt.to(p.dtype).view(E, 1)).add_(_EPS)
    p.copy_(torch.where(sel, p + (neg_step_size.to(p.dtype).view(E, 1) * m_new) / denom, p))
    m.copy_(torch.where(sel, m_new, m))
    v.copy_(torch.where(sel, v_new, v))


class _Engine:
    """One online step (GVM step, then GLC step through the updated GVM) for E learners.

    ``manual=True`` (default): no autograd graph; the networks (``FusedG2OLayout.backward``,
    ``NetPlan.mlp_bwd``) and the head after them (``_HandHead``) are differentiated by hand
    (``_step_by_hand``); where ``_HandHead`` does not mirror the GVM's head, autograd differentiates
    the head only, through the model's own ``apply_correction`` (``_step_autograd_head``). ``manual=False``:
    autograd through everything (the reference for the tests; the same numbers to float rounding).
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
        self.inputs = _GraphInputs(gvm_plan, glc_plan, glc_spec)
        #: the head after the networks by hand (else autograd differentiates it)
        self.head = _HandHead(gvm_plan)
        #: parameters (and Adam's moments) kept in the fused layout (``NetPlan.to_fused``): blocks are
        #: views, no gather; False: module order (gathered into blocks at every use)
        self.fused_storage = False
        self._views: dict[int, tuple[Tensor, dict[str, Tensor]]] = {}  # ``keep_views``

    def _blocks(self, plan: NetPlan, flat: Tensor) -> dict[str, Tensor]:
        if self.fused_storage:
            hit = self._views.get(id(flat))
            return hit[1] if hit is not None and hit[0] is flat else plan.split(flat)
        return plan.blocks(flat)

    def keep_views(self, plan: NetPlan, storage: Tensor) -> None:
        """Make the block views of a fused-layout ``storage`` that lives as long as its learner (its
        values change in place, the tensor is never replaced) once, instead of at every use."""
        self._views[id(storage)] = (storage, plan.split(storage))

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
        after its networks (Gamma = 1 + out, b, the model's ``apply_correction``, ``steps`` Euler steps with the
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
        """One online step of every learner on its rows; per-learner tensors [E] and the wall times."""
        kw = dict(lr_gvm=lr_gvm, lr_glc=lr_glc, gvm_epsilon=gvm_epsilon, train_gvm=train_gvm, train_glc=train_glc)
        if self.manual and self.head.supported:
            return self._step_by_hand(rows, gvm_flat, glc_flat, gvm_adam, glc_adam, **kw)
        return self._step_autograd_head(rows, gvm_flat, glc_flat, gvm_adam, glc_adam, **kw)

    @staticmethod
    def _result(loss_m, loss_c, rmse, prior_rmse, pos_err, steer_mean, stepped_m, stepped_c, n_m, n_c, t0, t1, t2):
        return {
            "loss_gvm": loss_m, "loss_glc": loss_c,
            "gvm_position_rmse_m": rmse, "prior_position_rmse_m": prior_rmse,
            "glc_position_error_m": pos_err, "glc_steer_mean_rad": steer_mean,
            "gvm_updated": stepped_m if isinstance(stepped_m, Tensor) else torch.tensor(stepped_m),
            "glc_updated": stepped_c if isinstance(stepped_c, Tensor) else torch.tensor(stepped_c),
            "num_valid_gvm": n_m, "num_valid_glc": n_c,
            "gvm_update_ms": 1e3 * (t1 - t0), "glc_update_ms": 1e3 * (t2 - t1),
        }

    @staticmethod
    def _gvm_stats(e: Tensor, okm: Tensor, n_m: Tensor, Xs: Tensor, Xn: Tensor, f: Tensor, t_s: float,
                   gvm_epsilon: Tensor | float) -> tuple[Tensor, Tensor, Tensor]:
        """(one-step position RMSE [E], the bare prior's [E], the gate [E] bool) of the GVM step."""
        okf = okm.to(_F64)
        nm = n_m.to(_F64)
        rmse = torch.sqrt(((e[..., :2] ** 2).sum(-1) * okf).sum(1) / nm).to(_F32)  # NaN when n = 0
        prior = Xs + f * t_s
        ep = Xn[..., :2] - prior[..., :2]
        prior_rmse = torch.sqrt(((ep ** 2).sum(-1) * okf).sum(1) / nm).to(_F32)
        gate = (n_m > 0) & (rmse.to(_F64) > gvm_epsilon)
        return rmse, prior_rmse, gate

    # -------------------------------------------------------------- the losses by hand
    def gvm_loss(self, blocks: dict, Xm: Tensor, Em: Tensor | None, rows: _Rows, ok: Tensor | None, n: Tensor
                 ) -> tuple[Tensor, Tensor, Tensor, tuple]:
        """GVMLoss per learner on G_m ``Xm``: (loss [E] float32, e [E, R, 4] float64, f_bicycle at X_k,
        what ``gvm_grad`` needs). ``ok`` [E, R]: the valid rows (None: all), ``n`` [E] their count."""
        out, net = self.gvm_out(blocks, Xm, Em, keep=True)
        X_hat, f, head = self.head.fwd(out, rows.er(rows.X), rows.er(rows.steer), rows.er(rows.throttle),
                                       rows.er(rows.brake), rows.bicycle_params(), self.t_s)
        e = rows.er(rows.X_next) - X_hat
        e = torch.cat([e[..., :2], wrap_angle_t(e[..., 2:3]), e[..., 3:]], dim=-1)
        e32 = e.to(_F32)
        sl = _smooth_l1(e32)
        if ok is not None:
            sl = torch.where(ok.unsqueeze(-1), sl, torch.zeros((), dtype=_F32))
        den = (4 * n.clamp_min(1)).to(_F32)
        return sl.sum((1, 2)) / den, e, f, (net, head, e32, den, ok)

    def gvm_grad(self, saved: tuple) -> Tensor:
        """d loss / d the GVM's storage ``[E, P]`` (the sum of the learners' losses)."""
        net, head, e32, den, ok = saved
        E = den.shape[0]
        d_sl = (1.0 / den).view(E, 1, 1).expand_as(e32)
        if ok is not None:
            d_sl = torch.where(ok.unsqueeze(-1), d_sl, torch.zeros((), dtype=_F32))
        # e = X_{k+1} - X_hat (the heading wrap's derivative is 1)
        d_out, _ = self.head.bwd(head, -_smooth_l1_bwd(d_sl, e32).to(_F64), need_steer=False)
        return self._grad(self.gp, self.gvm_bwd(net, d_out, need_dX=False, need_params=True)[1], E)

    def glc_loss(self, gvm_blocks: dict, delta: Tensor, wheels: Tensor, Eg: Tensor | None, rows: _Rows,
                 ok: Tensor | None, n: Tensor) -> tuple[Tensor, Tensor, tuple]:
        """GLCLoss per learner for delta [E, R] float32 (the GLC's output on G_c), through the GVM with
        ``gvm_blocks`` on G_m (``wheels``: its wheel nodes, ``Eg`` its edges): (loss [E] float32,
        e_c [E, R, 1 | 2] float32, what ``glc_grad`` needs)."""
        delta64 = delta.to(_F64)
        Xg = self.inputs.gvm_nodes(wheels, delta64.reshape(-1), rows.throttle)
        out, net = self.gvm_out(gvm_blocks, Xg, Eg, keep=True)
        X_hat, _, head = self.head.fwd(out, rows.er(rows.X), delta64, rows.er(rows.throttle), rows.er(rows.brake),
                                       rows.bicycle_params(), self.t_s, self.horizon_steps)
        des = rows.er(rows.desired)
        ec = des[..., :2] - X_hat[..., :2]
        normal = None
        if self.error == "lateral":
            psi = des[..., 2]
            normal = (-torch.sin(psi), torch.cos(psi))  # the path normal at Y_d
            ec = (normal[0] * ec[..., 0] + normal[1] * ec[..., 1]).unsqueeze(-1)
        ec32 = ec.to(_F32)
        slc = _smooth_l1(ec32)
        if ok is not None:
            slc = torch.where(ok.unsqueeze(-1), slc, torch.zeros((), dtype=_F32))
        nc1 = n.clamp_min(1).to(_F32)
        den = ec32.shape[-1] * nc1
        loss = slc.sum((1, 2)) / den
        rate32 = None
        if self.rate_weight > 0.0:
            rate32 = ((delta64 - rows.er(rows.prev_steer)) / self.t_s).to(_F32)
            slr = _smooth_l1(rate32)
            if ok is not None:
                slr = torch.where(ok, slr, torch.zeros((), dtype=_F32))
            loss = loss + self.rate_weight * (slr.sum(1) / nc1)
        return loss, ec32, (net, head, ec32, den, nc1, normal, rate32, ok)

    def glc_grad(self, saved: tuple, glc_cache: tuple) -> Tensor:
        """d loss / d the GLC's storage ``[E, P]``; ``glc_cache``: ``glc_fwd``'s (the GLC's forward)."""
        net, head, ec32, den, nc1, normal, rate32, ok = saved
        E = den.shape[0]
        d_slc = (1.0 / den).view(E, 1, 1).expand_as(ec32)
        if ok is not None:
            d_slc = torch.where(ok.unsqueeze(-1), d_slc, torch.zeros((), dtype=_F32))
        d_ec = _smooth_l1_bwd(d_slc, ec32).to(_F64)
        if normal is not None:
            d_ec = torch.stack([normal[0] * d_ec[..., 0], normal[1] * d_ec[..., 0]], dim=-1)
        d_out, d_delta = self.head.bwd(head, F.pad(-d_ec, (0, 2)), need_steer=True)  # d X_hat: x, y only
        if rate32 is not None:
            d_slr = (torch.full_like(nc1, self.rate_weight) / nc1).view(E, 1).expand_as(rate32)
            if ok is not None:
                d_slr = torch.where(ok, d_slr, torch.zeros((), dtype=_F32))
            d_delta = d_delta + _smooth_l1_bwd(d_slr, rate32).to(_F64) / self.t_s
        dX, _ = self.gvm_bwd(net, d_out, need_dX=True, need_params=False)
        d_steer = dX[:, :, self.t_act, 0, 0].to(_F64)  # the steer actuator node
        return self._grad(self.cp, self.glc_bwd(glc_cache, (d_delta + d_steer).to(_F32)), E)

    def _step_by_hand(self, rows: _Rows, gvm_flat: Tensor, glc_flat: Tensor, gvm_adam: _AdamState,
                      glc_adam: _AdamState, *, lr_gvm: float, lr_glc: float, gvm_epsilon: Tensor | float,
                      train_gvm: bool, train_glc: bool) -> dict[str, Any]:
        """``step`` without autograd: networks and head differentiated by hand (``_HandHead``)."""
        E, R = rows.E, rows.R
        gi = self.inputs
        t0 = time.perf_counter()
        with torch.no_grad():
            ok_m, ok_c = rows.valid("gvm"), rows.valid("glc")
            all_m, all_c = (bool(x) for x in torch.stack([ok_m.all(), ok_c.all()]).tolist())
            cache = rows.cache if all_c else None  # the policy's G_c and GLC forward of this observation
            # ---- GVM: e_m = X_{k+1} - X_hat_{k+1}
            rm = rows if all_m else rows.sanitized(ok_m)
            okm = ok_m.view(E, R)
            n_m = okm.sum(1)  # [E]
            wheels_m = gi.wheel_nodes(rm, cache if rm is rows else None)
            Xm = gi.gvm_nodes(wheels_m, rm.steer, rm.throttle, rm)
            Em = gi.edges("gvm", rm, self.t_s)
            loss_m, e, f, saved_m = self.gvm_loss(self._blocks(self.gp, gvm_flat), Xm, Em, rm,
                                                  None if all_m else okm, n_m)
            rmse, prior_rmse, gate = self._gvm_stats(e, okm, n_m, rm.er(rm.X), rm.er(rm.X_next), f, self.t_s,
                                                     gvm_epsilon)
            stepped_m = [bool(x) for x in gate.tolist()] if train_gvm else [False] * E
            if any(stepped_m):
                adam_step_(gvm_flat, self.gvm_grad(saved_m), gvm_adam, None if all(stepped_m) else stepped_m, lr_gvm)
            t1 = time.perf_counter()
            # ---- GLC: e_c = Y_d - D X_hat_{k+1}(GLC(G_c), updated GVM with its weights detached)
            rc = rows if all_c else rows.sanitized(ok_c)
            okc = ok_c.view(E, R)
            n_c = okc.sum(1)
            if cache is not None:
                delta, cache_c = cache.delta, cache.aux
            else:
                Xc, Ec = gi.glc_nodes(rc), gi.edges("glc", rc, self.t_s)
                delta, cache_c = self.glc_fwd(self._blocks(self.cp, glc_flat), Xc, Ec)  # [E, R] float32
            if rc is rm:  # same rows: G_m's wheel nodes and edges are those of the GVM step
                wheels_c, Eg = wheels_m, Em
            else:
                wheels_c, Eg = gi.wheel_nodes(rc, cache if rc is rows else None), gi.edges("gvm", rc, self.t_s)
            loss_c, ec32, saved_c = self.glc_loss(self._blocks(self.gp, gvm_flat), delta, wheels_c, Eg, rc,
                                                  None if all_c else okc, n_c)
            stepped_c = [bool(x) for x in (n_c > 0).tolist()] if train_glc else [False] * E
            if any(stepped_c):
                adam_step_(glc_flat, self.glc_grad(saved_c, cache_c), glc_adam,
                           None if all(stepped_c) else stepped_c, lr_glc)
            okcf = okc.to(_F32)
            ncf = n_c.to(_F32)
            pos_err = (ec32.norm(dim=-1) * okcf).sum(1) / ncf
            steer_mean = (delta * okcf).sum(1) / ncf
        t2 = time.perf_counter()
        return self._result(loss_m, loss_c, rmse, prior_rmse, pos_err, steer_mean, stepped_m, stepped_c, n_m, n_c,
                            t0, t1, t2)

    def _step_autograd_head(self, rows: _Rows, gvm_flat: Tensor, glc_flat: Tensor, gvm_adam: _AdamState,
                            glc_adam: _AdamState, *, lr_gvm: float, lr_glc: float, gvm_epsilon: Tensor | float,
                            train_gvm: bool, train_glc: bool) -> dict[str, Any]:
        """``step`` with autograd through the head (``manual``) or everything (``manual=False``)."""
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
            rmse, prior_rmse, gate = self._gvm_stats(e.detach(), okm, n_m, Xs, Xn, f.detach(), self.t_s, gvm_epsilon)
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
        return self._result(loss_m.detach(), loss_c.detach(), rmse, prior_rmse, pos_err, steer_mean, stepped_m,
                            stepped_c, n_m, n_c, t0, t1, t2)


# ----------------------------------------------------------------------------------------------
# The online step and the policy's forward as torch.compile graphs (opt-in)
# ----------------------------------------------------------------------------------------------

#: the transition entries ``_Rows`` reads (``_read_batch``), key paths in a fixed order
_ROW_PATHS: tuple = (
    "pose", "speed_m_s", "wheels_sd_m", "heading_error_rad", "prev_steer_cmd_rad", "lateral_error_m", "progress_s_m",
    "desired", "steer_cmd_rad", "throttle", "brake", *(("params", k) for k in (*_Obs.GEOMETRY, *BICYCLE_PARAM_KEYS[1:])),
    ("next", "pose"), ("next", "speed_m_s"))
#: where the geometry entries are in ``_ROW_PATHS``
_GEOMETRY_AT = {k: _ROW_PATHS.index(("params", k)) for k in _Obs.GEOMETRY}
#: the policy's inputs (``GLC_IN_KEYS`` by their last name) in ``_GLCPolicyModule``'s order
_POLICY_NAMES = tuple(k if isinstance(k, str) else k[-1] for k in GLC_IN_KEYS)


def _read_batch(batch: TensorDictBase, desired_mode: str) -> tuple[tuple, list[Tensor]]:
    """The entries of a transition batch ``_Rows`` reads: (their key paths, the tensors, contiguous)
    -- the compiled step's input (a compiled graph takes tensors, not a TensorDict)."""
    paths = _ROW_PATHS + (("ref_window",) if desired_mode == "lookahead" else ())
    out = _read_plain(batch, paths)
    if out is None:
        g = batch.get
        params, nxt = g("params"), g("next")
        out = [(g(k) if isinstance(k, str) else (params if k[0] == "params" else nxt).get(k[1])) for k in paths]
    mask = batch.get(("collector", "mask"), None)
    if mask is not None:
        paths, out = paths + (("collector", "mask"),), out + [mask]
    return paths, [t.contiguous() for t in out]


def _read_plain(batch: TensorDictBase, paths: tuple) -> list[Tensor] | None:
    """``paths`` of a plain TensorDict (nested plain TensorDicts, dense tensors) straight from its
    dicts: ``get`` per key is most of ``_read_batch``'s time at batch 1. None for anything else
    (lazy stacks, a missing key, ...): the caller then reads with ``get``."""
    if type(batch) is not TensorDict:
        return None
    d = batch._tensordict
    params, nxt = d.get("params"), d.get("next")
    if type(params) is not TensorDict or type(nxt) is not TensorDict:
        return None
    pd, nd = params._tensordict, nxt._tensordict
    try:
        out = [d[k] if isinstance(k, str) else (pd if k[0] == "params" else nd)[k[1]] for k in paths]
    except KeyError:
        return None
    return out if all(type(t) is Tensor for t in out) else None


def _batch_dict(paths: tuple, tensors: Sequence[Tensor]) -> dict:
    """``_read_batch``'s tensors as the nested dict ``_Rows`` reads."""
    out: dict[Any, Any] = {"params": {}, "next": {}}
    for k, t in zip(paths, tensors):
        if isinstance(k, str):
            out[k] = t
        elif k[0] in ("params", "next"):
            out[k[0]][k[1]] = t
        else:
            out[k] = t
    return out


def _compiled_gvm_phase(eng: "_Engine", cfg: tuple, ts: list[Tensor]) -> tuple[Tensor, ...]:
    """The GVM step of ``_Engine._step_by_hand`` without data-dependent control flow (always the
    masked forms; Adam applied where the gate is open): traced into one graph. ``ts``: the batch
    (``_read_batch``), [row_mask], the GVM's storage, Adam's moments, Adam's bias terms of this
    step ``[2, E]`` float64 (``CompiledStep._adam_terms``), epsilon [E], [G_m's edges]. Mutates the storage and
    the moments."""
    paths, bs, E, has_row_mask, train, has_edges = cfg
    nb = len(paths)
    rest = ts[nb:]
    row_mask = rest.pop(0) if has_row_mask else None
    gvm_p, gvm_m, gvm_v, terms, eps = rest[:5]
    Em = rest[5] if has_edges else None
    rows = _Rows(_batch_dict(paths, ts[:nb]), E, eng.desired, eng.t_s, eng.lookahead_steps, row_mask,
                 batch_shape=bs)
    ok = rows.valid("gvm")
    rm = rows.sanitized(ok)
    okm = ok.view(E, rows.R)
    n = okm.sum(1)
    Xm = eng.inputs.gvm_nodes(eng.inputs.wheel_nodes(rm), rm.steer, rm.throttle)
    loss, e, f, saved = eng.gvm_loss(eng._blocks(eng.gp, gvm_p), Xm, Em, rm, okm, n)
    rmse, prior_rmse, gate = eng._gvm_stats(e, okm, n, rm.er(rm.X), rm.er(rm.X_next), f, eng.t_s, eps)
    gate = gate & train
    _adam_where_(gvm_p, eng.gvm_grad(saved), gvm_m, gvm_v, terms[0], terms[1], gate)
    return loss, rmse, prior_rmse, gate, n, _summary(loss, rmse, prior_rmse, gate)


def _compiled_glc_phase(eng: "_Engine", cfg: tuple, ts: list[Tensor], policy: tuple | None = None
                        ) -> tuple[Tensor, ...]:
    """The GLC step of ``_Engine._step_by_hand`` (G_c and the GLC forward computed here) without
    data-dependent control flow, through the GVM in the given storage (already updated). ``ts``:
    the batch, [row_mask], the GVM's storage, the GLC's storage, Adam's moments, Adam's bias terms,
    [G_m's edges], [G_c's edges]. Mutates the GLC's storage and moments.

    ``policy``: the layout of a recording policy graph (``_compiled_policy``) for the variant that
    reuses its call (its outputs follow in ``ts``) instead of computing Y_d, G_c and the GLC
    forward again, as the eager step reuses ``_PolicyCache``. Valid only where the policy saw this
    very observation and every row is valid (the eager reuse's conditions; the caller checked the
    weights and settings): the graph checks both and reports it in its summary's last row, with
    the Adam step gated off where it fails (the caller then runs the plain variant; the gated step
    writes back the old values exactly)."""
    paths, bs, E, has_row_mask, train, has_edges = cfg[:6]
    nb = len(paths)
    rest = ts[nb:]
    row_mask = rest.pop(0) if has_row_mask else None
    gvm_p, glc_p, glc_m, glc_v, terms = rest[:5]
    Em, Ec = (rest[5], rest[6]) if has_edges else (None, None)
    bd = _batch_dict(paths, ts[:nb])
    rows = _Rows(bd, E, eng.desired, eng.t_s, eng.lookahead_steps, row_mask, batch_shape=bs)
    use = None
    if policy is None:
        ok = rows.valid("glc")
        rc = rows.sanitized(ok)
        Xc = eng.inputs.glc_nodes(rc, check=False)
        delta, glc_cache = eng.glc_fwd(eng._blocks(eng.cp, glc_p), Xc, Ec)
        wheels = eng.inputs.wheel_nodes(rc)
    else:  # the recorded policy call's: its observation, Y_d and GLC forward (``_compiled_policy``)
        names, spec, where, zshape = policy
        delta, packs = rest[7 if has_edges else 5], rest[8 if has_edges else 6:]
        vals = _unpack(packs, where)
        obs = dict(zip(names, vals))
        saved, inputs, w2, rows.desired = tree_unflatten(vals[len(names):], spec)
        ok = rows.valid("glc")
        use = _same_observation(bd, obs, rows.N) & ok.all()
        rc = rows  # every row valid where ``use`` holds: sanitizing would change nothing
        glc_cache = (saved, inputs, zshape, w2, eng._blocks(eng.cp, glc_p), Ec)
        wheels = saved[0][0][:, :, eng.inputs.t_cur]  # G_c's nodes (the first layer's input): G_m's wheels
    okc = ok.view(E, rows.R)
    n = okc.sum(1)
    loss, ec32, saved_c = eng.glc_loss(eng._blocks(eng.gp, gvm_p), delta, wheels, Em, rc, okc, n)
    on = (n > 0) & train
    if use is not None:
        on = on & use
    _adam_where_(glc_p, eng.glc_grad(saved_c, glc_cache), glc_m, glc_v, terms[0], terms[1], on)
    okcf = okc.to(_F32)
    ncf = n.to(_F32)
    pos_err = (ec32.norm(dim=-1) * okcf).sum(1) / ncf
    steer_mean = (delta * okcf).sum(1) / ncf
    if use is None:
        return loss, pos_err, steer_mean, on, n, _summary(loss, pos_err, on)
    return loss, pos_err, steer_mean, on, n, _summary(loss, pos_err, on, use.expand(E))


def _summary(*rows: Tensor) -> Tensor:
    """``[len(rows), E]`` float64 of per-learner results (float32 / bool: exact in float64): the
    host reads them with one ``tolist`` (a ``float()`` per result costs more than the rest)."""
    return torch.stack([r.to(_F64) for r in rows])


def _same_observation(bd: dict, obs: dict[str, Tensor], N: int) -> Tensor:
    """0-d bool: the policy's inputs ``obs`` are the batch's (``_batch_dict``) value for value, as
    ``_PolicyCache.matches`` compares them (NaN never equals; other shapes or dtypes: False)."""
    same = torch.ones((), dtype=torch.bool)
    for k, a in obs.items():
        b = bd["params"][k] if k in _Obs.GEOMETRY else bd[k]
        if a.dtype != b.dtype or a.numel() != b.numel() or a.numel() % N:
            return torch.zeros((), dtype=torch.bool)
        same = same & (a.reshape(N, -1) == b.reshape(N, -1)).all()
    return same


def _pack(ts: Sequence[Tensor]) -> tuple[list[Tensor], tuple]:
    """``ts`` as one flat tensor per dtype, and where each one is in them (``_unpack``): a graph's
    output per tensor costs an allocation, a free and wrapper work per call, a few copied KB less."""
    dtypes = sorted({t.dtype for t in ts}, key=str)
    parts: list[list[Tensor]] = [[] for _ in dtypes]
    offsets = [0] * len(dtypes)
    where = []
    for t in ts:
        i = dtypes.index(t.dtype)
        where.append((i, offsets[i], tuple(t.shape)))
        parts[i].append(t.reshape(-1))
        offsets[i] += t.numel()
    return [torch.cat(p) for p in parts], tuple(where)


def _unpack(packs: Sequence[Tensor], where: tuple) -> list[Tensor]:
    return [packs[i][o:o + math.prod(shape)].view(shape) for i, o, shape in where]


def _compiled_policy(eng: "_Engine", cfg: tuple, ts: list[Tensor], layout: list | None = None) -> tuple[Tensor, ...]:
    """delta [E, R] float32 of the GLC in the given storage on the policy's inputs (``_policy_forward``).

    ``layout`` (a list, filled at trace time): also record what the GLC step reuses (the
    ``_compiled_glc_phase`` variant with ``policy``): the observation it compares, Y_d and
    ``glc_fwd``'s intermediates, packed (``_pack``); ``layout`` gets how to unpack them."""
    E, desired, t_s, lookahead_steps, has_edges = cfg[:5]
    v = dict(zip(_POLICY_NAMES, ts))
    glc_p = ts[len(_POLICY_NAMES)]
    Ec = ts[len(_POLICY_NAMES) + 1] if has_edges else None
    obs = _Obs.from_values(v, E, desired, t_s, lookahead_steps)
    blocks, X = eng._blocks(eng.cp, glc_p), eng.inputs.glc_nodes(obs, check=False)
    if layout is None:
        return (eng.glc_delta(blocks, X, Ec),)
    delta, (saved, inputs, zshape, w2, _, _) = eng.glc_fwd(blocks, X, Ec)
    names = [k for k in _POLICY_NAMES if k != "ref_window" or desired == "lookahead"]  # what Y_d read
    leaves, spec = tree_flatten((saved, inputs, w2, obs.desired))
    packs, where = _pack([v[k] for k in names] + leaves)
    layout.append((tuple(names), spec, where, tuple(zshape)))
    return (delta, *packs)


#: inductor options of the compiled step (``CompiledStep``): the C++ wrapper calls the kernels
#: without a python frame each
COMPILE_OPTIONS: dict[str, Any] = {"cpp_wrapper": True}

#: matrix products of at most this many multiply-adds are written as a broadcast product and a
#: sum (``_small_matmul_pass``), which inductor fuses into its C++ loops: at batch 1 every one of
#: the ~50 products of a step is that small, and an extern call of aten's GEMM for each costs more
#: than its arithmetic. Larger ones (many learners) keep the GEMM.
_SMALL_MM_MACS = 1 << 16
_SMALL_MM_PASS = None


def _small_matmul_pass():
    """inductor's post-grad pass (``post_grad_custom_post_pass``) that writes the small ``bmm`` /
    ``mm`` / ``addmm`` as a broadcast product and a sum, their inputs realized: what inductor's own
    ``decompose_mm_pass`` does, whose CPU thresholds (batch 1 only) are fixed when it is imported.
    The same maths, float rounding (the sum runs in another order than the GEMM's); the three
    graphs ran 15-25% faster with it. Made at the first compile (it imports inductor)."""
    global _SMALL_MM_PASS
    if _SMALL_MM_PASS is not None:
        return _SMALL_MM_PASS
    from torch._inductor.custom_graph_pass import CustomGraphPass
    from torch._inductor.pattern_matcher import Arg, CallFunction, PatternMatcherPass, register_graph_pattern

    aten = torch.ops.aten
    patterns = PatternMatcherPass(pass_name="glc_small_matmul")

    def replace(match, repl, args, macs: int) -> None:
        if macs <= _SMALL_MM_MACS:
            match.replace_by_example(repl, args)
            for n in args:  # read from memory in the loops, not recomputed there
                n.meta["inductor_realize_to_strides"] = True

    @register_graph_pattern(CallFunction(aten.bmm, Arg(), Arg()), pass_dict=patterns)
    def _bmm(match, a, b):
        (B, M, K), N = a.meta["val"].shape, b.meta["val"].shape[2]
        replace(match, lambda x, y: torch.sum(x[:, :, :, None] * y[:, None, :, :], dim=-2), [a, b],
                B * M * K * N)

    @register_graph_pattern(CallFunction(aten.mm, Arg(), Arg()), pass_dict=patterns)
    def _mm(match, a, b):
        (M, K), N = a.meta["val"].shape, b.meta["val"].shape[1]
        replace(match, lambda x, y: torch.sum(x[:, :, None] * y[None, :, :], dim=-2), [a, b], M * K * N)

    @register_graph_pattern(CallFunction(aten.addmm, Arg(), Arg(), Arg()), pass_dict=patterns)
    def _addmm(match, c, a, b):
        (M, K), N = a.meta["val"].shape, b.meta["val"].shape[1]
        replace(match, lambda z, x, y: torch.sum(x[:, :, None] * y[None, :, :], dim=-2) + z, [c, a, b], M * K * N)

    class _Pass(CustomGraphPass):
        def __call__(self, graph) -> None:
            patterns.apply(graph)

        def uuid(self) -> str:  # inductor's disk cache key
            return f"glc_small_matmul-1-{_SMALL_MM_MACS}"

    _SMALL_MM_PASS = _Pass()
    return _SMALL_MM_PASS


class CompiledStep:
    """An ``_Engine``'s online step (two graphs: the GVM step and the GLC step, each with its Adam
    step) and the policy's GLC forward, compiled by inductor (on CPU it generates C++, so it needs
    a C++ compiler). Opt-in: ``compile_online_step(learner)`` for an ``OnlineGLCLearner``,
    ``compile=True`` for ``BatchedOnlineGLCLearner`` / ``BatchedOnlineLearningPolicy.from_learner``.

    Why: at batch 1 an eager step is ~600 tiny ops whose dispatch dominates; compiled they are a
    few dozen fused C++ loops and small GEMMs per graph. The maths is the eager step's (the same
    functions, traced), with every data-dependent branch in its masked form (a row or a learner
    left out contributes exact zeros; a gated Adam step keeps the old entries): results equal the
    eager engine's to float rounding (inductor fuses and reorders float ops), not bit for bit, and
    are deterministic on CPU for a given number of threads. A policy call that records (the single
    learner's, and the batched one's under ``record_policy_graph``) also returns Y_d and the GLC
    forward's intermediates, and the step's GLC graph takes them instead of computing them again
    where the eager step would reuse its ``_PolicyCache`` (``_compiled_glc_phase``).

    How: each function is traced once per input signature with ``make_fx`` (on fake tensors,
    nothing runs) and compiled with inductor's ``compile_fx`` -- what ``torch.compile`` does after
    its python frontend, without that frontend's per-call guard evaluation (50-100 us per call on
    these graphs, a tenth of the step). The signature (shapes and dtypes of the inputs, all made
    contiguous, and every python setting the trace read: E, t_s, lr, the loss settings...) keys
    the compiled graphs, so a change traces and compiles again. Compiling happens before anything
    runs, so a failure (e.g. no C++ compiler) changes nothing: it warns once and the caller runs
    the eager engine from then on (``failed``). ``compile_s``: seconds spent compiling per graph
    (inductor caches kernels on disk: a second process compiles faster)."""

    def __init__(self, engine: "_Engine"):
        self.engine = engine
        self.failed: BaseException | None = None
        self.compile_s: dict[str, float] = {}
        self._graphs: dict[tuple, Any] = {}
        #: the recording policy graphs' layouts (``_compiled_policy``), by (cfg, signature)
        self._layouts: dict[tuple, tuple] = {}
        #: the last policy call's ``_PolicyRecord`` (``policy(record=True)``), taken by ``step``
        self._record: _PolicyRecord | None = None
        #: the last step's results of ``_INFO_KEYS`` as python floats, one per learner
        self.floats: dict[str, list[float]] = {}
        #: steps whose GLC graph took the policy call's forward (``_compiled_glc_phase`` with ``policy``)
        self.reuses = 0
        if not (engine.manual and engine.head.supported):  # the traced step is the by-hand one
            self._fail(UnsupportedNetwork("the compiled step needs the by-hand head (_HandHead.supported)"))

    def _fail(self, exc: BaseException) -> None:
        import warnings

        self.failed = exc
        warnings.warn(f"glc: compiling the online step failed ({type(exc).__name__}: {exc}); running the "
                      "eager engine instead (the same maths)", RuntimeWarning, stacklevel=4)

    def _graph(self, name: str, fn, cfg: tuple, tensors: list[Tensor], signature: tuple | None = None):
        """The compiled ``fn(engine, cfg, tensors)`` for this signature (compiled now if new), None
        if compiling failed. ``signature``: the inputs' shapes and dtypes where the caller knows
        them cheaper (the batch's; the engine's own tensors follow from E), else computed here."""
        eng = self.engine
        if signature is None:
            signature = tuple([(t.shape, t.dtype) for t in tensors])
        key = (name, cfg, eng.t_s, eng.error, eng.desired, eng.lookahead_steps, eng.rate_weight, eng.horizon_steps,
               torch.get_num_threads(), signature)  # inductor's kernels are generated for the thread count
        g = self._graphs.get(key)
        if g is not None or self.failed is not None:
            return g
        t0 = time.perf_counter()
        try:
            from torch._inductor import config as inductor_config
            from torch._inductor.compile_fx import compile_fx
            from torch.fx.experimental.proxy_tensor import make_fx

            with torch.no_grad():
                gm = make_fx(lambda *ts: fn(eng, cfg, list(ts)), tracing_mode="fake",
                             _allow_non_fake_inputs=True)(*tensors)
                with inductor_config.patch({"post_grad_custom_post_pass": _small_matmul_pass(), **COMPILE_OPTIONS}):
                    g = compile_fx(gm, list(tensors))
        except Exception as exc:  # noqa: BLE001 -- any failure to compile: the eager engine from now on
            self._fail(exc)
            return None
        self._graphs[key] = g
        self.compile_s[name] = self.compile_s.get(name, 0.0) + time.perf_counter() - t0
        return g

    def _adam_terms(self, steps: Sequence[Sequence[int]], lrs: Sequence[float], E: int) -> tuple[Tensor, Tensor]:
        """``[2, E]`` float64 per network (its learners' step counts, its lr): Adam's
        ``-lr / (1 - beta1^t)`` and ``sqrt(1 - beta2^t)`` at t = step + 1 of each learner, in python
        doubles as ``adam_step_`` (computed here once: inside a compiled loop the powers would be
        evaluated per element). Written into one buffer kept across steps through a numpy view:
        building a tensor from python lists each step cost more than the rest of the bookkeeping."""
        buf = self.__dict__.get("_terms")
        if buf is None or buf[0].shape[-1] != E:
            t = torch.zeros(2, 2, E, dtype=_F64)
            buf = self._terms = (t, t.numpy(), t.unbind(0))
        _, a, views = buf
        for i, (st, lr) in enumerate(zip(steps, lrs)):
            a[i, 0] = [-(lr / (1 - _BETA1 ** (s + 1))) for s in st]
            a[i, 1] = [(1 - _BETA2 ** (s + 1)) ** 0.5 for s in st]
        return views

    def _all_learners(self, E: int) -> Tensor:
        if getattr(self, "_ones", None) is None or self._ones.shape[0] != E:
            self._ones = torch.ones(E, dtype=torch.bool)
        return self._ones

    def _epsilon(self, gvm_epsilon: Tensor | float, E: int) -> Tensor:
        """The gate's epsilon as ``[E]`` float64 (the last one kept while the value is the same)."""
        key = (E, float(gvm_epsilon)) if not isinstance(gvm_epsilon, Tensor) else None
        if key is not None and key == getattr(self, "_eps_key", None):
            return self._eps
        eps = torch.as_tensor(gvm_epsilon, dtype=_F64).reshape(-1).expand(E).contiguous()
        self._eps_key, self._eps = key, eps
        return eps

    def policy(self, v: dict[str, Tensor], E: int, desired: str, t_s: float, lookahead_steps: float,
               glc_p: Tensor, record: bool = False) -> Tensor | None:
        """delta [E, R] (``_policy_forward`` compiled), None if compiling failed. ``record``: keep
        what the next ``step`` on this observation reuses (``_PolicyRecord``)."""
        self._record = None
        if self.failed is not None:
            return None
        eng = self.engine
        N = v["speed_m_s"].numel()
        with torch.no_grad():
            if "glc" not in eng.inputs._checked:  # the one-time comparison with graphs.py, eager
                eng.inputs.glc_nodes(_Obs.from_values(v, E, desired, t_s, lookahead_steps))
            Ec = eng.inputs.edges_of("glc", {k: v[k].reshape(N) for k in _Obs.GEOMETRY}, E, N // E, t_s)
            ts = [v[k].contiguous() for k in _POLICY_NAMES] + [glc_p] + ([] if Ec is None else [Ec])
            cfg = (E, desired, float(t_s), float(lookahead_steps), Ec is not None, bool(record))
            sig = tuple([(t.shape, t.dtype) for t in ts])
            if not record:
                g = self._graph("policy", _compiled_policy, cfg, ts, sig)
                return None if g is None else g(*ts)[0]
            layout: list = []
            g = self._graph("policy", lambda e, c, t: _compiled_policy(e, c, t, layout), cfg, ts, sig)
            if g is None:
                return None
            if layout:  # traced just now
                self._layouts[(cfg, sig)] = layout[0]
            out = g(*ts)
            self._record = _PolicyRecord(glc_p, (desired, float(t_s), float(lookahead_steps)), E, N, (cfg, sig),
                                         self._layouts[(cfg, sig)], out)
            return out[0]

    def step(self, batch: TensorDictBase, E: int, gvm_p: Tensor, glc_p: Tensor, gvm_adam: _AdamState,
             glc_adam: _AdamState, *, lr_gvm: float, lr_glc: float, gvm_epsilon: Tensor | float, train_gvm: bool,
             train_glc: bool, row_mask: Tensor | None = None) -> dict[str, Any] | None:
        """``_Engine.step`` on ``batch`` compiled (the same result dict, plus
        ``reused_policy_forward``); None if compiling failed (nothing changed: run the eager step)."""
        rec, self._record = self._record, None
        if self.failed is not None:
            return None
        eng = self.engine
        t0 = time.perf_counter()
        with torch.no_grad():
            paths, bt = _read_batch(batch, eng.desired)
            bs = tuple(batch.batch_size)
            N = math.prod(bs)
            R = N // E
            geo = {k: bt[_GEOMETRY_AT[k]].reshape(N) for k in _Obs.GEOMETRY}
            Em, Ec = eng.inputs.edges_of("both", geo, E, R, eng.t_s)
            if not eng.inputs._checked >= {"glc", "gvm"}:  # the one-time comparison with graphs.py, eager
                rows = _Rows(batch, E, eng.desired, eng.t_s, eng.lookahead_steps, row_mask)
                eng.inputs.glc_nodes(rows)
                eng.inputs.gvm_nodes(eng.inputs.wheel_nodes(rows), rows.steer, rows.throttle, rows)
            # the policy call's forward is reused where the eager step's would be (the graph checks the
            # observation and the rows); a learner sitting out (row_mask) would fail that check
            reuse = (rec is not None and row_mask is None and rec.storage is glc_p and rec.version == glc_p._version
                     and rec.E == E and rec.N == N and rec.settings == (eng.desired, eng.t_s, eng.lookahead_steps))
            # one graph whether or not some learners sit out (no recompile mid-run)
            extra = [self._all_learners(E) if row_mask is None else row_mask.reshape(E).to(torch.bool).contiguous()]
            edges = Em is not None and Ec is not None
            terms_m, terms_c = self._adam_terms((gvm_adam.steps, glc_adam.steps), (lr_gvm, lr_glc), E)
            eps = self._epsilon(gvm_epsilon, E)
            ts_m = [*bt, *extra, gvm_p, gvm_adam.m, gvm_adam.v, terms_m, eps, *([Em] if edges else [])]
            ts_c = [*bt, *extra, gvm_p, glc_p, glc_adam.m, glc_adam.v, terms_c, *([Em, Ec] if edges else [])]
            n_graphs = len(self._graphs)
            sig = (tuple([(t.shape, t.dtype) for t in bt]), gvm_p.shape, glc_p.shape)
            cfg_m = (paths, bs, E, True, bool(train_gvm), edges)
            cfg_c = (paths, bs, E, True, bool(train_glc), edges)
            g_m = self._graph("gvm_step", _compiled_gvm_phase, cfg_m, ts_m, sig)
            g_c = self._graph("glc_step", _compiled_glc_phase, cfg_c, ts_c, sig)  # also the fallback of g_r
            g_r = None
            if reuse and g_c is not None:
                ts_r = [*ts_c, *rec.outputs]
                g_r = self._graph("glc_step", lambda e, c, t: _compiled_glc_phase(e, c, t, rec.layout),
                                  cfg_c + (rec.key,), ts_r, sig)
            if g_m is None or g_c is None or (reuse and g_r is None):
                return None
            if len(self._graphs) != n_graphs:
                t0 = time.perf_counter()  # the step's time, not the compile's
            loss_m, rmse, prior_rmse, gate_m, n_m, sum_m = g_m(*ts_m)
            sm = sum_m.tolist()
            t1 = time.perf_counter()
            reused = False
            if g_r is not None:
                loss_c, pos_err, steer_mean, gate_c, n_c, sum_c = g_r(*ts_r)
                sc = sum_c.tolist()
                reused = bool(sc[3][0])
                self.reuses += reused
            if not reused:  # nothing (valid) recorded: G_c and the GLC forward in the graph
                loss_c, pos_err, steer_mean, gate_c, n_c, sum_c = g_c(*ts_c)
                sc = sum_c.tolist()
        gvm_adam.steps = [s + int(o) for s, o in zip(gvm_adam.steps, sm[3])]
        glc_adam.steps = [s + int(o) for s, o in zip(glc_adam.steps, sc[2])]
        t2 = time.perf_counter()
        self.floats = {"loss_gvm": sm[0], "loss_glc": sc[0], "gvm_position_rmse_m": sm[1],  # _INFO_KEYS' order
                       "prior_position_rmse_m": sm[2], "glc_position_error_m": sc[1], "gvm_updated": sm[3],
                       "glc_updated": sc[2]}
        out = eng._result(loss_m, loss_c, rmse, prior_rmse, pos_err, steer_mean, gate_m, gate_c, n_m, n_c,
                          t0, t1, t2)
        out["reused_policy_forward"] = reused
        return out


class _PolicyRecord:
    """A compiled policy call (``CompiledStep.policy`` with ``record``) for the next step to reuse:
    the GLC's storage and its version at the call (any later write into the weights moves it),
    the Y_d settings, E and N, the policy graph's key, layout and outputs."""

    __slots__ = ("storage", "version", "settings", "E", "N", "key", "layout", "outputs")

    def __init__(self, storage: Tensor, settings: tuple, E: int, N: int, key: tuple, layout: tuple,
                 outputs: list[Tensor]):
        self.storage, self.version, self.settings = storage, storage._version, settings
        self.E, self.N, self.key, self.layout, self.outputs = E, N, key, layout, outputs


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
    if len(g["params"]) != len(params) or not all(map(operator.is_, g["params"], params)):
        raise UnsupportedNetwork("optimiser does not hold exactly the network's parameters")
    return g


def _adam_settings(g: dict) -> tuple:
    """The settings of an Adam param group that ``_check_adam`` checks, but the lr and the params."""
    return (tuple(g["betas"]), g["eps"], g["weight_decay"], g["amsgrad"], g["maximize"],
            g.get("decoupled_weight_decay", False), g.get("differentiable", False), g.get("capturable", False))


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


def _affine_strides(pos: np.ndarray) -> tuple[int, tuple[int, ...]] | None:
    """(storage offset, strides) such that ``as_strided`` of a 1-D tensor reads ``pos`` (an array of
    positions in the parameter's shape), None where no (non-negative) strides do."""
    base = int(pos.reshape(-1)[0])
    strides = []
    for i, n in enumerate(pos.shape):
        unit = [0] * pos.ndim
        unit[i] = 1 if n > 1 else 0
        strides.append(int(pos[tuple(unit)]) - base if n > 1 else 1)
    if any(st < 0 for st in strides):
        return None
    grid = np.indices(pos.shape).reshape(pos.ndim, -1)
    if not np.array_equal(base + np.asarray(strides) @ grid, pos.reshape(-1)):
        return None
    return base, tuple(strides)


class _AliasedNet:
    """A module's parameters as views into one storage tensor ``flat [1, P']``, and its torch Adam's
    state (exp_avg, exp_avg_sq) as views into moments of the same layout: the module, torch's
    optimiser (``pretrain``, checkpoints) and the engine all read and write the same memory.

    The layout is the engine's fused one (``NetPlan.to_fused``; ``fused`` True) where every
    parameter is a strided view of it -- the source / destination / skip weights are transposed
    slices of a layer's weight block, the rest contiguous runs -- so the engine's blocks are views
    and its gradient needs no scatter; else (``fused`` False) the modules' ``named_parameters``
    order, gathered into blocks at every use. The entries of the fused layout that hold no
    parameter are 0 and stay 0 (their gradient is exactly 0, so Adam keeps them)."""

    def __init__(self, module: nn.Module, opt: torch.optim.Adam, fused: bool = True):
        self.module, self.opt = module, opt
        self.plan = NetPlan(module)
        self.params = list(module.parameters())
        flat = torch.cat([p.detach().reshape(-1) for p in self.params]).view(1, -1)
        views = self.fused_views(self.plan, self.params)
        self.fused = bool(fused) and views is not None
        if self.fused:
            self.flat = self.plan.to_fused(flat).clone()
            self.layout = [(tuple(p.shape), st, off) for p, (off, st) in zip(self.params, views)]
        else:
            self.flat = flat.clone()
            self.layout = [(tuple(p.shape), tuple(torch.empty(p.shape).stride()), int(a))
                           for p, a in zip(self.params, self.plan.offsets)]
        self._alias_params()
        self.m = torch.zeros_like(self.flat)
        self.v = torch.zeros_like(self.flat)
        self.state_obj = None
        self.bind_optimizer()

    @staticmethod
    def fused_views(plan: NetPlan, params: Sequence[Tensor]) -> list[tuple[int, tuple[int, ...]]] | None:
        """Every parameter's (offset, strides) in the fused layout, None where one is not a strided view."""
        inv = plan.inv_index.numpy()
        views = [_affine_strides(inv[a:a + n].reshape(p.shape)) for p, a, n in zip(params, plan.offsets, plan.numels)]
        return None if any(v is None for v in views) else views

    def view(self, storage: Tensor, i: int) -> Tensor:
        """Parameter i's entries of ``storage`` (``flat``, ``m`` or ``v``) in the parameter's shape."""
        shape, strides, off = self.layout[i]
        return storage.as_strided(shape, strides, off)

    def _alias_params(self) -> None:
        for i, p in enumerate(self.params):
            p.data = self.view(self.flat, i)
        self.ptrs = [p.data_ptr() for p in self.params]

    def bind_optimizer(self) -> None:
        from torch.optim.optimizer import _get_scalar_dtype

        m, v, step = _adam_state_of(self.opt, self.params)
        with torch.no_grad():
            for i, (mi, vi) in enumerate(zip(m.split(self.plan.numels), v.split(self.plan.numels))):
                self.view(self.m, i).copy_(mi.view(self.layout[i][0]))
                self.view(self.v, i).copy_(vi.view(self.layout[i][0]))
        # one step tensor per parameter as torch keeps them, all views of one [n_params] tensor
        self.steps = torch.full((len(self.params),), float(step), dtype=_get_scalar_dtype())
        for i, p in enumerate(self.params):
            self.opt.state[p] = {"step": self.steps[i], "exp_avg": self.view(self.m, i),
                                 "exp_avg_sq": self.view(self.v, i)}
        self.state_obj = self.opt.state
        self.entries = [self.opt.state[p] for p in self.params]

    def ensure(self) -> None:
        """Re-alias what someone replaced (``param.data = ...``, ``opt.load_state_dict``)."""
        if not self.aliased():
            with torch.no_grad():
                for i, p in enumerate(self.params):
                    self.view(self.flat, i).copy_(p.detach())
            self._alias_params()
        st = self.opt.state  # torch's Adam never replaces a parameter's state dict; load_state_dict
        # replaces the whole state; a deep copy has its own (no longer aliased) tensors
        if (st is not self.state_obj or len(st) != len(self.entries)
                or self.entries[0]["exp_avg"].untyped_storage().data_ptr() != self.m.untyped_storage().data_ptr()):
            self.bind_optimizer()

    def aliased(self) -> bool:
        """The module's parameters are still the views of ``flat`` (nobody replaced ``.data``)."""
        return list(map(Tensor.data_ptr, self.params)) == self.ptrs  # map: a fifth faster than a listcomp

    def adam(self) -> _AdamState:
        # the step counts read once per change (torch's Adam increments them in place, which bumps
        # the version counter): a per-step tolist would be a tenth of the compiled step's overhead
        hit = self.__dict__.get("_adam_hit")
        if hit is not None and hit[0] == self.steps._version and hit[1] is self.steps:
            return _AdamState(self.m, self.v, [hit[2]])
        s = self.steps.tolist()
        if min(s) != max(s):  # torch's optimiser stepped some parameters only
            raise UnsupportedNetwork("parameters of one network have different Adam step counts")
        self._adam_hit = (self.steps._version, self.steps, int(s[0]))
        return _AdamState(self.m, self.v, [int(s[0])])

    def stepped(self) -> None:
        hit = self.__dict__.get("_adam_hit")
        self.steps.add_(1.0)
        if hit is not None and hit[1] is self.steps:
            self._adam_hit = (self.steps._version, self.steps, hit[2] + 1)

    def lr(self) -> float:
        # the full check (``_check_adam``) once per param group object and settings; then the lr
        opt = self.opt
        pgs = opt.param_groups
        g = pgs[0] if len(pgs) == 1 else None
        hit = self.__dict__.get("_lr_hit")
        if (g is not None and hit is not None and hit[0] is g and hit[1] is g["params"] and len(g["params"]) == hit[2]
                and hit[3] == _adam_settings(g)):
            lr = g["lr"]
            if not isinstance(lr, Tensor):
                return float(lr)
        g = _check_adam(opt, self.params)
        self._lr_hit = (g, g["params"], len(g["params"]), _adam_settings(g))
        return float(g["lr"])


class _FastState:
    def __init__(self, learner: OnlineGLCLearner):
        # one engine, one layout: the fused one where both networks' parameters are views of it
        fused = all(_AliasedNet.fused_views(NetPlan(m), list(m.parameters())) is not None
                    for m in (learner.gvm, learner.glc))
        self.gvm = _AliasedNet(learner.gvm, learner.opt_gvm, fused)
        self.glc = _AliasedNet(learner.glc, learner.opt_glc, fused)
        loss = learner.glc_loss
        self.engine = _Engine(self.gvm.plan, self.glc.plan, learner.glc.spec, learner.t_s, error=loss.error,
                              desired=loss.desired, lookahead_steps=loss.lookahead_steps,
                              rate_weight=loss.rate_weight)
        self.engine.fused_storage = self.gvm.fused
        if self.gvm.fused:
            self.engine.keep_views(self.gvm.plan, self.gvm.flat)
            self.engine.keep_views(self.glc.plan, self.glc.flat)
        #: what the last policy call on ``learner.glc`` computed (``fast_policy_forward``)
        self.policy_cache: _PolicyCache | None = None
        #: the compiled step and policy forward (``compile_online_step``), None: eager
        self.compiled: CompiledStep | None = None

    def matches(self, learner: OnlineGLCLearner) -> bool:
        """Still the learner's networks and optimisers (``make_glc_learner`` replaces the optimisers
        after pre-training)."""
        return (self.gvm.module is learner.gvm and self.glc.module is learner.glc
                and self.gvm.opt is learner.opt_gvm and self.glc.opt is learner.opt_glc)


#: GLC module -> (a weak reference to) the fast state of the learner that trains it, so that
#: ``make_glc_policy``'s call finds that learner's aliased weights (keyed by the module object: a
#: copy of the module is not registered; weak both ways, so nothing here keeps either alive)
_FAST_STATES: "weakref.WeakKeyDictionary[nn.Module, weakref.ref]" = weakref.WeakKeyDictionary()


def fast_policy_forward(glc: nn.Module, v: dict[str, Tensor], t_s: float, desired: str,
                        lookahead_steps: float) -> Tensor | None:
    """``make_glc_policy``'s call (``_GLCPolicyModule``) on the engine of the ``OnlineGLCLearner``
    that trains ``glc``: delta ``[*batch]`` float32, the same numbers as the module (the same fused
    G2O and MLP kernels, weights read from the learner's flat storage without a gather), with the
    forward recorded for that learner's next ``update`` of this observation. None where no learner
    has run a fast update on ``glc`` yet (the first call of a run) or its parameters are no longer
    the aliased ones: the caller then runs the module. ``v``: the policy's inputs by their last name."""
    ref = _FAST_STATES.get(glc)
    st = None if ref is None else ref()
    if st is None or st.glc.module is not glc or not st.glc.aliased():
        return None
    eng = st.engine
    if st.compiled is not None:
        delta = st.compiled.policy(v, 1, desired, t_s, lookahead_steps, st.glc.flat, record=True)
        if delta is not None:
            return delta.reshape(v["speed_m_s"].shape)
    with torch.no_grad():
        obs = _Obs.from_values(v, 1, desired, t_s, lookahead_steps)
        delta, st.policy_cache = _policy_forward(eng, eng._blocks(st.glc.plan, st.glc.flat), st.glc.flat, obs, True)
    return delta.reshape(v["speed_m_s"].shape)


def compile_online_step(learner: OnlineGLCLearner, enabled: bool = True) -> None:
    """Opt in (``enabled``) or out of the compiled online step (``CompiledStep``) for ``learner``'s
    ``update`` and for ``make_glc_policy``'s calls on ``learner.glc``: torch.compile (inductor) of
    the fast engine, the same maths to float rounding; falls back to the eager engine with a
    warning where compiling fails. The first update compiles (tens of seconds; its time is in
    ``learner._fast_state.compiled.compile_s``). Where a config's ``controller.compile`` plugs in:
    ``envs/builders.py``'s ``_make_glc_lateral``, after ``make_glc_learner``."""
    learner.__dict__["_compile_online_step"] = bool(enabled)
    st = learner.__dict__.get("_fast_state")
    if st is not None and not enabled:
        st.compiled = None


_INFO_KEYS = ("loss_gvm", "loss_glc", "gvm_position_rmse_m", "prior_position_rmse_m", "glc_position_error_m",
              "gvm_updated", "glc_updated")


def fast_online_update(learner: OnlineGLCLearner, batch: TensorDictBase) -> dict[str, Any] | None:
    """``OnlineGLCLearner.update`` on the engine (E = 1); None where it does not apply (the caller
    then runs the LossModule path). Reuses the forward of the policy call on this observation
    (``fast_policy_forward``) where there was one."""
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
    ref = _FAST_STATES.get(learner.glc)
    if ref is None or ref() is not st:
        _FAST_STATES[learner.glc] = weakref.ref(st)
    eng = st.engine
    eng.t_s, eng.error, eng.desired = float(learner.t_s), loss.error, loss.desired
    eng.lookahead_steps, eng.rate_weight = float(loss.lookahead_steps), float(loss.rate_weight)
    eng.horizon_steps = int(getattr(loss, "horizon_steps", 1))
    if learner.__dict__.get("_compile_online_step", False) and st.compiled is None:
        st.compiled = CompiledStep(eng)
    t0 = time.perf_counter()
    cache, st.policy_cache = st.policy_cache, None
    kw = dict(lr_gvm=lr_gvm, lr_glc=lr_glc, gvm_epsilon=float(learner.gvm_epsilon), train_gvm=learner.train_gvm,
              train_glc=learner.train_glc)
    out = None if st.compiled is None else st.compiled.step(batch, 1, st.gvm.flat, st.glc.flat, a_m, a_c, **kw)
    if out is not None:
        info = {k: x[0] for k, x in st.compiled.floats.items()}
    else:
        rows = _Rows(batch, 1, loss.desired, learner.t_s, loss.lookahead_steps, cache=cache, glc_storage=st.glc.flat)
        out = eng.step(rows, st.gvm.flat, st.glc.flat, a_m, a_c, **kw)
        info = {k: float(out[k]) for k in _INFO_KEYS}
    gvm_stepped, glc_stepped = bool(info.pop("gvm_updated")), bool(info.pop("glc_updated"))
    if gvm_stepped:
        st.gvm.stepped()
        learner.num_gvm_steps += 1
    if glc_stepped:
        st.glc.stepped()
    learner.num_updates += 1
    total_ms = 1e3 * (time.perf_counter() - t0)
    return {
        **info,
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
    ``compile``: run the step and the policy's forward compiled (``CompiledStep``; the same maths
    to float rounding, falls back to the eager engine with a warning where compiling fails).
    """

    def __init__(self, gvm: GraphVehicleModel, glc: GraphLateralController, E: int, t_s: float = 0.1, *,
                 lr_gvm: float = 1e-3, lr_glc: float = 1e-3, gvm_epsilon: float | Sequence[float] = 0.0,
                 train_gvm: bool = True, train_glc: bool = True, block_gvm_grads: bool = True,
                 glc_error: str = "xy", desired: str = "algorithm1", lookahead_steps: float = 1.0,
                 rate_weight: float = 0.0, horizon_steps: int = 1, compile: bool = False):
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
        self.engine.keep_views(self.gvm_plan, self._gvm)
        self.engine.keep_views(self.glc_plan, self._glc)
        self.gvm_adam = _AdamState(torch.zeros_like(self._gvm), torch.zeros_like(self._gvm), [0] * self.E)
        self.glc_adam = _AdamState(torch.zeros_like(self._glc), torch.zeros_like(self._glc), [0] * self.E)
        self.num_updates = 0
        self.num_gvm_steps = torch.zeros(self.E, dtype=torch.int64)
        #: bumped at every GLC step (a policy cache of older weights is stale)
        self.glc_version = 0
        #: the policy records its GLC forward for the update to reuse (set by BatchedOnlineLearningPolicy)
        self.record_policy_graph = False
        self._policy_cache: _PolicyCache | None = None
        #: the compiled step and policy forward (``CompiledStep``, made at the first use), opt-in
        self.compile = bool(compile)
        self.compiled: CompiledStep | None = None

    def _compiled(self) -> "CompiledStep | None":
        """The compiled step where ``compile`` is on and compiling has not failed, else None."""
        if not self.compile:
            return None
        if self.compiled is None:
            self.compiled = CompiledStep(self.engine)
        return None if self.compiled.failed is not None else self.compiled

    @classmethod
    def from_learner(cls, learner: OnlineGLCLearner, E: int, compile: bool = False) -> "BatchedOnlineGLCLearner":
        """E copies of ``learner`` (its current weights, Adam moments and step counts, learning rates,
        gate and loss settings): each then learns on its own row. ``compile``: see the class."""
        loss = learner.glc_loss
        gp, cp = list(learner.gvm.parameters()), list(learner.glc.parameters())
        lr_gvm = float(_check_adam(learner.opt_gvm, gp)["lr"])
        lr_glc = float(_check_adam(learner.opt_glc, cp)["lr"])
        out = cls(learner.gvm, learner.glc, E, learner.t_s, lr_gvm=lr_gvm, lr_glc=lr_glc,
                  gvm_epsilon=learner.gvm_epsilon, train_gvm=learner.train_gvm, train_glc=learner.train_glc,
                  block_gvm_grads=loss.block_gvm_grads, glc_error=loss.error, desired=loss.desired,
                  lookahead_steps=loss.lookahead_steps, rate_weight=loss.rate_weight,
                  horizon_steps=int(getattr(loss, "horizon_steps", 1)), compile=compile)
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
        kw = dict(lr_gvm=self.lr_gvm, lr_glc=self.lr_glc, gvm_epsilon=self.gvm_epsilon, train_gvm=self.train_gvm,
                  train_glc=self.train_glc)
        compiled = self._compiled()
        out = None if compiled is None else compiled.step(batch, self.E, self._gvm, self._glc, self.gvm_adam,
                                                          self.glc_adam, row_mask=row_mask, **kw)
        if out is None:
            rows = _Rows(batch, self.E, self.desired, self.t_s, self.lookahead_steps, row_mask, cache, self._glc)
            out = self.engine.step(rows, self._gvm, self._glc, self.gvm_adam, self.glc_adam, **kw)
            out["reused_policy_forward"] = rows.cache is not None
        if bool(out["glc_updated"].any()):
            self.glc_version += 1
        self.num_updates += 1
        self.num_gvm_steps += out["gvm_updated"].to(torch.int64)
        return out

    def steer(self, td: TensorDictBase | dict) -> Tensor:
        """delta [N] (float32) of every env row (learner-major) under no_grad."""
        return _batched_delta(self, {k if isinstance(k, str) else k[-1]: td[k] for k in GLC_IN_KEYS})


def _policy_forward(eng: _Engine, blocks: dict[str, Tensor], storage: Tensor, obs: _Obs, record: bool
                    ) -> tuple[Tensor, _PolicyCache | None]:
    """delta [E, R] float32 of the GLC with ``blocks`` (the weights in ``storage``) on ``obs``, and
    with ``record`` the ``_PolicyCache`` the update of this observation can reuse (the same numbers:
    ``glc_fwd`` only keeps its intermediates). Call under no_grad."""
    X = eng.inputs.glc_nodes(obs)
    Eall = eng.inputs.edges("glc", obs, obs.t_s)
    if not (record and eng.manual):
        return eng.glc_delta(blocks, X, Eall), None
    delta, aux = eng.glc_fwd(blocks, X, Eall)
    return delta, _PolicyCache(storage, obs, X, delta, aux)


def _batched_delta(learner: BatchedOnlineGLCLearner, v: dict[str, Tensor], record: bool = False) -> Tensor:
    learner._sync_engine()
    compiled = learner._compiled()
    if compiled is not None:
        delta = compiled.policy(v, learner.E, learner.desired, learner.t_s, learner.lookahead_steps, learner._glc,
                                record=record)
        if delta is not None:
            learner._policy_cache = None
            return delta.reshape(v["speed_m_s"].shape)
    with torch.no_grad():
        obs = _Obs.from_values(v, learner.E, learner.desired, learner.t_s, learner.lookahead_steps)
        delta, learner._policy_cache = _policy_forward(learner.engine, learner.glc_plan.split(learner._glc),
                                                       learner._glc, obs, record)
    return delta.reshape(v["speed_m_s"].shape)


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
    def from_learner(cls, learner: OnlineGLCLearner, E: int, compile: bool = False,
                     **kw) -> "BatchedOnlineLearningPolicy":
        """E learners from ``learner`` (``BatchedOnlineGLCLearner.from_learner``, ``compile`` there)."""
        b = BatchedOnlineGLCLearner.from_learner(learner, E, compile=compile)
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
