"""E independent online learners of the paper's Sec. IV: GVM then GLC, one Adam step each per transition.

One code path for any E >= 1 (``num_learners``). The weights of the E GVMs and the E GLCs are two
``[E, P]`` tensors (``FlatLayout``); learner e's losses are the LossModules of
``glc_torchrl.objectives`` called with its row of weights (``torch.func.functional_call``); the E
learners are that call under ``torch.func.vmap`` (``over_learners``; one learner: the same call on
its slice); gradients come from autograd (``torch.func.grad``); the optimiser is torch.optim's
Adam over the rows of the stacked weights (``StackedAdam``: E independent Adams, a learner that
skips keeps its moments and step count).

One online step (``update``) for the transitions of step k (learner e reads its own rows):

1. GVM: e_m on the transition, its gradient, one Adam step of the learners whose batch has a valid
   row and whose one-step position RMSE exceeds ``gvm_epsilon`` (the paper's gate, 0 = always);
2. GLC: e_c through the just-updated GVM (its weights detached: the GLC step never moves the GVM),
   its gradient, one Adam step of the learners with a valid row.

Both steps and both Adam updates are one function (``_online_step``), compiled with ``compile=True``
into one graph (the Adam steps are torch.optim's functional Adam, ``StackedAdam``).
``steer(rows)`` is the policy's forward (no gradient), compiled as a graph of its own. Where
compiling fails (no C++ compiler, an unsupported platform) both fall back to the same eager
functions with one warning.
"""
from __future__ import annotations

import copy
import time
from typing import Any, Callable, Mapping, Sequence

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn
from torch.func import functional_call, grad, vmap

from glc_torchrl.compiling import MaybeCompiled, compiler_available
from glc_torchrl.learning.stacked_adam import ADAM_GRAPH_OPTIONS, ROW_STATE, StackedAdam, adam_step_
from glc_torchrl.learning.stacked_weights import FlatLayout
from glc_torchrl.models.glc import GraphLateralController
from glc_torchrl.models.gvm import GraphVehicleModel
from glc_torchrl.objectives import GLCLoss, GVMLoss, group_rows, read_rows, rows_per_group

__all__ = ["OnlineGLCLearner", "NETS", "CHECKPOINT_FORMAT", "compiler_available"]

#: version of ``state_dict``'s layout (part of the automatic checkpoint name, envs/builders.py)
CHECKPOINT_FORMAT = 2


#: the two networks of a learner
NETS = ("gvm", "glc")


def _tree_map(f: Callable, x):
    """``f`` on every tensor of nested dicts / tuples / lists."""
    if isinstance(x, Tensor):
        return f(x)
    if isinstance(x, Mapping):
        return {k: _tree_map(f, v) for k, v in x.items()}
    if isinstance(x, (tuple, list)):
        return type(x)(_tree_map(f, v) for v in x)
    return x


def over_learners(fn: Callable, num_learners: int) -> Callable:
    """``fn`` (one learner's tensors in, out) applied to every learner along dimension 0:
    ``torch.func.vmap(fn)``; with one learner, ``fn`` on the learner's slice (the same function
    without a batching transform: vmap's bookkeeping costs more than the maths at batch 1)."""
    if num_learners > 1:
        return vmap(fn)

    def one(*args):
        return _tree_map(lambda t: t.unsqueeze(0), fn(*_tree_map(lambda t: t[0], args)))

    return one


def _detached(out: dict[str, Tensor]) -> dict[str, Tensor]:
    return {k: v.detach() for k, v in out.items()}


def grads_over_learners(terms: Callable, num_learners: int, in_graph: bool = False) -> Callable:
    """``(w [E, P], *args) -> (gradient [E, P], terms' outputs [E])`` of E learners whose loss is
    ``terms(w_e, *args_e) -> (loss, outputs)``: autograd of the learners' summed loss (they share no
    weight, so that is each learner's own gradient). Eagerly a backward pass through the forward;
    ``in_graph`` (for torch.compile) ``torch.func.grad`` of the same sum, one graph forward and
    backward. Not ``vmap(grad(.))``: torch 2.13's inductor compiles that wrong for E > 1
    (tests/test_online_learner.py compares the gradients); one learner takes ``grad`` of its own loss
    on its slice (the same gradient, a smaller graph than the sum's)."""
    def total(w, *args):
        loss, out = over_learners(terms, num_learners)(w, *args)
        return loss.sum(), _detached(out)

    if not in_graph:
        def eager(w, *args):
            w = w.detach().requires_grad_()
            loss, out = total(w, *args)
            return torch.autograd.grad(loss, w)[0], out

        return eager
    if num_learners == 1:
        return over_learners(grad(terms, has_aux=True), 1)
    return grad(total, has_aux=True)


class _Steer(nn.Module):
    """delta [N] of the GLC for observation rows: ``GraphLateralController.command`` as a forward,
    with the settings of the learner's ``GLCLoss`` (``command_settings``)."""

    def __init__(self, glc: GraphLateralController, t_s: float, settings: Mapping):
        super().__init__()
        self.glc = glc
        self.t_s, self.settings = t_s, dict(settings)

    def forward(self, rows: Mapping) -> Tensor:
        return self.glc.command(rows, self.t_s, **self.settings)[0]


class OnlineGLCLearner:
    """E GVM + GLC pairs that learn online; ``update(batch)`` = one GVM step then one GLC step each.

    Args:
        gvm, glc: the networks every learner starts from (copied; not modified afterwards).
        t_s: sampling period (s).
        num_learners: E. Learner e learns from group e of a batch (``read_rows``: the batch's first
            dimension is the learners' when E > 1; with E = 1 every row is the learner's).
        lr_gvm, lr_glc: Adam learning rates.
        gvm_epsilon: the paper's gate: a learner's GVM is stepped only when its batch's one-step
            position RMSE (m) exceeds it (0 = always, the paper's runs); a float or E floats.
        train_gvm, train_glc: False freezes that network (losses are still computed and returned).
        glc_error, desired, lookahead_steps, rate_weight, horizon_steps, steer_rate_limit_rad_s,
            horizon_loss, rate_reduce, feedforward_steps, steer_filter_s: ``GLCLoss``'s.
        glc_loss: the GLC's LossModule class (a subclass of ``GLCLoss`` for another error, e.g.
            one overriding ``position_error``).
        compile: run the online step and the policy forward through ``torch.compile``.
    """

    def __init__(self, gvm: GraphVehicleModel, glc: GraphLateralController, t_s: float = 0.1, *,
                 num_learners: int = 1, lr_gvm: float = 1e-3, lr_glc: float = 1e-3,
                 gvm_epsilon: float | Sequence[float] = 0.0, train_gvm: bool = True, train_glc: bool = True,
                 glc_error: str = "xy", desired: str = "algorithm1", lookahead_steps: float = 1.0,
                 rate_weight: float = 0.0, horizon_steps: int = 1, steer_rate_limit_rad_s: float = 0.0,
                 horizon_loss: str = "end", rate_reduce: str = "mean", feedforward_steps: float | None = None,
                 steer_filter_s: float = 0.0, glc_loss: type[GLCLoss] = GLCLoss,
                 compile: bool = False):
        if int(num_learners) < 1:
            raise ValueError(f"num_learners must be >= 1, got {num_learners!r}")
        self.E = int(num_learners)
        self.t_s = float(t_s)
        self.settings = dict(glc_error=glc_error, desired=desired, lookahead_steps=float(lookahead_steps),
                             rate_weight=float(rate_weight), horizon_steps=int(horizon_steps),
                             steer_rate_limit_rad_s=float(steer_rate_limit_rad_s), horizon_loss=str(horizon_loss),
                             rate_reduce=str(rate_reduce),
                             feedforward_steps=None if feedforward_steps is None else float(feedforward_steps),
                             steer_filter_s=float(steer_filter_s))
        # skeletons: the learners' weights are ``self.weights``, given to them by functional_call
        # (a G2O's parameters are not even that: it reads its segment, ``FlatLayout``)
        gvm, glc = copy.deepcopy(gvm).requires_grad_(False), copy.deepcopy(glc).requires_grad_(False)
        self.gvm_loss = GVMLoss(gvm, t_s)
        self.glc_loss = glc_loss(glc, gvm, t_s, error=glc_error,
                                 **{k: v for k, v in self.settings.items() if k != "glc_error"})
        self._steer_module = _Steer(glc, self.t_s, self.glc_loss.command_settings)
        self._nets = {"gvm": gvm, "glc": glc}
        self.layout = {k: FlatLayout(m) for k, m in self._nets.items()}
        #: the learners' weights, [E, P] per network (the truth; the modules are skeletons)
        self.weights = {k: self.layout[k].flatten(m).unsqueeze(0).repeat(self.E, 1) for k, m in self._nets.items()}
        self.optimizers = {"gvm": StackedAdam(self.weights["gvm"], lr_gvm),
                           "glc": StackedAdam(self.weights["glc"], lr_glc)}
        eps = torch.as_tensor(gvm_epsilon, dtype=torch.float64).reshape(-1)
        if eps.numel() not in (1, self.E):
            raise ValueError(f"gvm_epsilon: need 1 or {self.E} values, got {eps.numel()}")
        self.gvm_epsilon = eps.expand(self.E).clone()
        self.train_gvm, self.train_glc = bool(train_gvm), bool(train_glc)
        self.num_updates = 0
        self.num_gvm_steps = torch.zeros(self.E, dtype=torch.int64)
        self.compile(bool(compile))

    # ------------------------------------------------------------------ one learner's maths
    def _named(self, net: str, w: Tensor) -> dict[str, Tensor]:
        return self.layout[net].unflatten(w, prefix=f"{net}.")

    def _gvm_terms(self, w_gvm: Tensor, rows: Mapping) -> tuple[Tensor, dict]:
        out = functional_call(self.gvm_loss, self._named("gvm", w_gvm), (rows,), tie_weights=False)
        return out["loss_gvm"], out

    def _glc_terms(self, w_glc: Tensor, w_gvm: Tensor, rows: Mapping) -> tuple[Tensor, dict]:
        out = functional_call(self.glc_loss, {**self._named("glc", w_glc), **self._named("gvm", w_gvm)}, (rows,),
                              tie_weights=False)
        return out["loss_glc"], out

    # ------------------------------------------------------------------ E learners (over_learners)
    def _gvm_grads(self, w_gvm: Tensor, rows: Mapping, in_graph: bool = False) -> tuple[Tensor, dict]:
        return grads_over_learners(self._gvm_terms, self.E, in_graph)(w_gvm, rows)

    def _glc_grads(self, w_glc: Tensor, w_gvm: Tensor, rows: Mapping, in_graph: bool = False) -> tuple[Tensor, dict]:
        return grads_over_learners(self._glc_terms, self.E, in_graph)(w_glc, w_gvm, rows)

    def _online_step(self, w_gvm: Tensor, w_glc: Tensor, adam_gvm: dict, adam_glc: dict, rows: Mapping,
                     gvm_epsilon: Tensor, trained: Tensor, in_graph: bool = False) -> dict[str, Any]:
        """One online step of the E learners, in place on their weights and Adam states: GVM gradient,
        its gated Adam step, GLC gradient through the updated GVM, its Adam step. ``trained`` [2]
        bool: (train_gvm, train_glc). Returns each network's loss terms (``gvm``, ``glc``) and which
        learners stepped (``gvm_updated``, ``glc_updated`` [E]). Compiled as one graph
        (``in_graph``): the rows' grouping, gradients, gates and both Adam steps (``adam_step_``) in
        one call. ``rows``: ``read_rows``' [n, ...]."""
        rows = group_rows(rows, self.E)
        g_m, out_m = self._gvm_grads(w_gvm, rows, in_graph)
        stepped_m = (out_m["num_valid"] > 0) & (out_m["position_rmse_m"].double() > gvm_epsilon) & trained[0]
        adam_step_(w_gvm, g_m, adam_gvm, stepped_m)
        g_c, out_c = self._glc_grads(w_glc, w_gvm, rows, in_graph)
        stepped_c = (out_c["num_valid"] > 0) & trained[1]
        adam_step_(w_glc, g_c, adam_glc, stepped_c)
        return {"gvm": out_m, "glc": out_c, "gvm_updated": stepped_m, "glc_updated": stepped_c}

    def _online_step_in_graph(self, *args) -> dict[str, Any]:
        return self._online_step(*args, in_graph=True)

    def _steer_all(self, w_glc: Tensor, rows: Mapping) -> Tensor:
        """delta [E, N] of the observation rows ``rows`` (``read_rows``' [n, ...], n = E N)."""
        rows = group_rows(rows, self.E)

        def one(w, r):
            return functional_call(self._steer_module, self._named("glc", w), (r,))

        return over_learners(one, self.E)(w_glc, rows)

    def compile(self, enabled: bool = True) -> None:
        """Run ``steer`` and ``update`` through ``torch.compile`` (``enabled=False``: eagerly)."""
        if not enabled:
            self.compiled: dict[str, MaybeCompiled] = {}
            self._fns: dict[str, Callable] = {"steer": self._steer_all, "update": self._online_step}
            return
        # what the compiled graphs depend on beyond their inputs: a second process with the same key
        # (and the same source, shapes, torch and CPU) loads them from disk instead of tracing again
        key = repr((type(self).__qualname__, type(self.glc_loss).__qualname__, self.E, self.t_s,
                    sorted(self.settings.items()), self.signature()))
        source_of = (self, self.gvm_loss, self.glc_loss, *self._nets.values())
        self.compiled = {"steer": MaybeCompiled(self._steer_all, self._steer_all, "GLC policy forward",
                                                cache_key=key, source_of=source_of),
                         "update": MaybeCompiled(self._online_step_in_graph, self._online_step, "online update",
                                                 cache_key=key, source_of=source_of, options=ADAM_GRAPH_OPTIONS)}
        self._fns = dict(self.compiled)

    # ------------------------------------------------------------------ the public steps
    def steer(self, td: TensorDictBase) -> Tensor:
        """delta (float32, rad) of every row of an observation batch, shaped as the batch; no gradient."""
        rows = read_rows(td, transitions=False)
        rows_per_group(rows, self.E)  # here, not in the compiled graph: a shape that fails to trace falls back
        with torch.no_grad():
            delta = self._fns["steer"](self.weights["glc"], rows)
        return delta.reshape(td.batch_size)

    def _rows(self, batch: TensorDictBase, row_mask: Tensor | None) -> dict:
        """``read_rows`` of a transition batch ([n, ...]); ``row_mask`` [E] leaves learners out."""
        rows = read_rows(batch)
        per_learner = rows_per_group(rows, self.E)  # as in ``steer``: before any compiled graph
        if row_mask is not None:
            rows["mask"] = rows["mask"] & row_mask.reshape(self.E).to(torch.bool).repeat_interleave(per_learner)
        return rows

    def update(self, batch: TensorDictBase, row_mask: Tensor | None = None) -> dict[str, Any]:
        """One online step of every learner on its rows of the transition ``batch``.

        ``row_mask`` [E] bool: learners to leave out (e.g. envs whose episode ended). Returns
        per-learner tensors [E] (``loss_gvm``, ``loss_glc``, ``gvm_position_rmse_m``,
        ``prior_position_rmse_m``, ``glc_position_error_m``, ``gvm_updated``, ``glc_updated``) and
        ``update_ms``, the step's wall time (float; reading the batch included).
        """
        t0 = time.perf_counter()
        rows = self._rows(batch, row_mask)
        trained = torch.tensor([self.train_gvm, self.train_glc])
        step = self._fns["update"](self.weights["gvm"], self.weights["glc"], self.optimizers["gvm"].state,
                                   self.optimizers["glc"].state, rows, self.gvm_epsilon, trained)
        out_m, out_c, stepped_m, stepped_c = step["gvm"], step["glc"], step["gvm_updated"], step["glc_updated"]
        self.num_updates += 1
        self.num_gvm_steps.add_(stepped_m)
        return {"loss_gvm": out_m["loss_gvm"].detach(), "loss_glc": out_c["loss_glc"].detach(),
                "gvm_position_rmse_m": out_m["position_rmse_m"], "prior_position_rmse_m": out_m["prior_position_rmse_m"],
                "glc_position_error_m": out_c["position_error_m"], "gvm_updated": stepped_m, "glc_updated": stepped_c,
                "num_valid_gvm": out_m["num_valid"], "num_valid_glc": out_c["num_valid"],
                "update_ms": 1e3 * (time.perf_counter() - t0)}

    def train_step(self, net: str, batch: TensorDictBase) -> dict[str, Tensor]:
        """One Adam step of ``net`` ("gvm" or "glc") on ``batch`` (eager; pre-training's minibatches)."""
        rows = group_rows(self._rows(batch, None), self.E)
        if net == "gvm":
            g, out = self._gvm_grads(self.weights["gvm"], rows)
        elif net == "glc":
            g, out = self._glc_grads(self.weights["glc"], self.weights["gvm"], rows)
        else:
            raise ValueError(f"unknown network {net!r}; networks: {', '.join(NETS)}")
        self.optimizers[net].step(g, out["num_valid"] > 0)
        return out

    def evaluate(self, net: str, batch: TensorDictBase) -> dict[str, Tensor]:
        """The loss terms of ``net`` on ``batch`` per learner ([E] each), without a step or gradient."""
        rows = group_rows(self._rows(batch, None), self.E)
        with torch.no_grad():
            if net == "gvm":
                return over_learners(lambda w, r: self._gvm_terms(w, r)[1], self.E)(self.weights["gvm"], rows)
            if net == "glc":
                return over_learners(lambda wc, wm, r: self._glc_terms(wc, wm, r)[1], self.E)(
                    self.weights["glc"], self.weights["gvm"], rows)
        raise ValueError(f"unknown network {net!r}; networks: {', '.join(NETS)}")

    def reset_optimizer(self, net: str, lr: float) -> None:
        """A fresh Adam at ``lr`` for ``net`` (moments and step counts zero)."""
        self.optimizers[net] = StackedAdam(self.weights[net], lr)

    # ------------------------------------------------------------------ the networks as modules
    def network(self, net: str, e: int = 0) -> nn.Module:
        """Learner e's ``net`` as a module of its own (a copy: changing it changes no learner)."""
        return self.layout[net].load(copy.deepcopy(self._nets[net]), self.weights[net][e]).requires_grad_(True)

    @property
    def gvm(self) -> GraphVehicleModel:
        """Learner 0's GVM (a copy, ``network``)."""
        return self.network("gvm", 0)

    @property
    def glc(self) -> GraphLateralController:
        """Learner 0's GLC (a copy, ``network``)."""
        return self.network("glc", 0)

    def set_network(self, net: str, module: nn.Module, e: int | None = None) -> None:
        """Learner e's (None: every learner's) ``net`` weights from ``module``."""
        flat = self.layout[net].flatten(module)
        with torch.no_grad():
            if e is None:
                self.weights[net].copy_(flat.expand_as(self.weights[net]))
            else:
                self.weights[net][e] = flat

    def replicated(self, num_learners: int, compile: bool | None = None) -> "OnlineGLCLearner":
        """A learner of ``num_learners`` copies of learner 0: its weights, optimiser state and settings."""
        return self.rows([0] * int(num_learners), compile)

    def rows(self, index: Sequence[int], compile: bool | None = None) -> "OnlineGLCLearner":
        """A learner of the learners ``index`` of this one (in that order; repeats allowed): their
        weights, optimiser states, gates and settings. ``rows([e])`` is learner e alone (its
        checkpoint); ``rows([0] * n)`` is ``replicated(n)``."""
        index = [int(e) for e in index]
        if not index or min(index) < 0 or max(index) >= self.E:
            raise ValueError(f"rows: indices must be in [0, {self.E}), got {index}")
        return self._stacked([self], lambda t: t[index], compile)

    @classmethod
    def concat(cls, learners: Sequence["OnlineGLCLearner"], compile: bool | None = None) -> "OnlineGLCLearner":
        """One learner of the learners of ``learners`` in order (same networks' architecture and
        settings, e.g. one per seed): their weights and optimiser states, stacked."""
        first = learners[0]
        for other in learners[1:]:
            if other.signature() != first.signature() or other.settings != first.settings \
                    or type(other.glc_loss) is not type(first.glc_loss):
                raise ValueError("concat: the learners differ in architecture or settings")
        return first._stacked(list(learners), torch.cat, compile)

    def _stacked(self, learners: Sequence["OnlineGLCLearner"], pick: Callable, compile: bool | None
                 ) -> "OnlineGLCLearner":
        """A learner with this one's settings whose per-learner tensors (weights, Adam state, gates,
        counts) are ``pick`` of the learners' (a row selection of one, or a concatenation)."""
        def of(get):
            return pick(get(learners[0])) if len(learners) == 1 else pick([get(x) for x in learners])

        eps = of(lambda x: x.gvm_epsilon)
        new = OnlineGLCLearner(self.gvm, self.glc, self.t_s, num_learners=int(eps.shape[0]),
                               gvm_epsilon=eps.tolist(), train_gvm=self.train_gvm, train_glc=self.train_glc,
                               compile=bool(self.compiled) if compile is None else compile,
                               glc_loss=type(self.glc_loss), **self.settings)
        with torch.no_grad():
            for net in NETS:
                new.weights[net].copy_(of(lambda x: x.weights[net]))
                opt = StackedAdam(new.weights[net], self.optimizers[net].lr)
                for k in ROW_STATE:
                    opt.state[k].copy_(of(lambda x: x.optimizers[net].state[k]))
                new.optimizers[net] = opt
        new.num_updates = self.num_updates
        new.num_gvm_steps = of(lambda x: x.num_gvm_steps).clone()
        return new

    # ------------------------------------------------------------------ checkpoints
    def signature(self) -> dict[str, Any]:
        """Architecture signature stored in checkpoints (the networks' constructor configs)."""
        return {k: dict(m.config) for k, m in self._nets.items()}

    def state_dict(self) -> dict[str, Any]:
        """Learner 0's networks as module state dicts (``gvm``, ``glc``), every learner's weights and
        optimiser state."""
        return {"signature": self.signature(), "gvm": self.gvm.state_dict(), "glc": self.glc.state_dict(),
                "weights": {k: w.clone() for k, w in self.weights.items()},
                "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
                "num_updates": self.num_updates, "num_gvm_steps": self.num_gvm_steps.clone()}

    def load_state_dict(self, state: dict[str, Any], load_optimizers: bool = True) -> None:
        """Load a checkpoint; raises ValueError naming every architecture field that differs. The
        networks of a checkpoint of another number of learners go to every learner."""
        sig = state.get("signature")
        if sig is None:
            raise ValueError("checkpoint has no architecture signature")
        mine = self.signature()
        diffs = []
        for net in NETS:
            a, b = sig.get(net, {}), mine[net]
            for k in sorted(set(a) | set(b)):
                if a.get(k) != b.get(k):
                    diffs.append(f"{net}.{k}: checkpoint {a.get(k)!r} != model {b.get(k)!r}")
        if diffs:
            raise ValueError("checkpoint architecture mismatch: " + "; ".join(diffs))
        weights = state.get("weights")
        same_e = weights is not None and all(weights[k].shape[0] == self.E for k in NETS)
        for net in NETS:
            if same_e:
                with torch.no_grad():
                    self.weights[net].copy_(weights[net])
            else:
                module = copy.deepcopy(self._nets[net])
                module.load_state_dict(state[net])
                self.set_network(net, module)
        if load_optimizers and same_e and "optimizers" in state:
            for net in NETS:
                self.optimizers[net].load_state_dict(state["optimizers"][net])
        self.num_updates = int(state.get("num_updates", 0))
        steps = state.get("num_gvm_steps", 0)
        self.num_gvm_steps = (steps.clone() if same_e and isinstance(steps, Tensor)
                              else torch.zeros(self.E, dtype=torch.int64))

    def __repr__(self) -> str:
        return (f"OnlineGLCLearner(E={self.E}, t_s={self.t_s}, {self.settings}, "
                f"compiled={bool(self.compiled)})")

