"""``torch.optim``'s Adam over the ``[E, P]`` weights of E learners, with learners that skip a step.

Adam is element-wise, so E learners' Adams are one Adam whose parameters are the E rows of the
stacked ``[E, P]`` weights. Each row has its own moments and its own step count (Adam's bias
correction depends on it), held stacked: ``exp_avg`` / ``exp_avg_sq`` ``[E, P]``, ``step`` ``[E]``.
A learner that skips an update (its epsilon gate, no valid row, an ended episode) keeps its weights,
moments and count as they were.

The update is ``torch.optim.adam.adam``, torch.optim's functional Adam (the maths ``torch.optim.Adam``
runs):

- eagerly, on the rows that step (the fused CPU/CUDA kernel, the one ``torch.optim.Adam(fused=True)``
  runs: the same numbers as that optimiser);
- inside ``torch.compile`` (``torch.compiler.is_compiling()``), on the whole ``[E, P]`` tensors at
  once with the step counts as ``[E, 1]`` (each row's bias correction broadcast over its row), then
  the rows that skip are put back with ``torch.where``: which learners step is data (the GVM's
  gate), and a graph cannot choose its inputs by data. ``torch.optim.Adam.step`` itself breaks a
  graph on purpose, so the online step calls the functional form, which compiles into the step's
  graph. Both forms are tested against E ``torch.optim.Adam`` optimisers.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torch.optim.adam import adam

__all__ = ["StackedAdam", "adam_step_", "BETAS", "EPS", "ROW_STATE", "ADAM_GRAPH_OPTIONS"]

#: torch.optim.Adam's defaults
BETAS, EPS = (0.9, 0.999), 1e-8
#: inductor options for a compiled graph that runs ``adam_step_``: realize a pointwise value once it
#: has more than 8 ops (inductor's CPU default: 50). Adam's per-row bias correction (``1 - beta **
#: step``, the step size, their square root: [E, 1]) is otherwise computed again inside the [E, P]
#: update loop, two ``powf`` calls per 8 weights: a toy Adam of [64, 20000] took 6.2 ms a step,
#: 0.92 ms with this (docs/design_record.md)
ADAM_GRAPH_OPTIONS = {"realize_opcount_threshold": 8}
#: the per-learner state a step reads and writes (``StackedAdam.state`` also holds ``lr``)
ROW_STATE = ("exp_avg", "exp_avg_sq", "step")


class StackedAdam:
    """Adam (torch.optim's, ``lr``, default betas / eps) of the rows of ``weights`` [E, P].

    ``weights`` is updated in place. ``state`` holds the tensors a step reads and writes (passed
    into compiled graphs as inputs): ``exp_avg``, ``exp_avg_sq`` [E, P], ``step`` [E] (float32, as
    torch.optim keeps it) and ``lr`` (a [1] float64 tensor: a compiled graph reads it as data, so a
    new rate needs no new graph. Not 0-d: dynamo reads a 0-d float64 input as a Python number, and
    the step's graph then had to be traced a second time with the rate fixed as a constant).
    """

    def __init__(self, weights: Tensor, lr: float):
        if weights.dim() != 2:
            raise ValueError(f"StackedAdam: weights must be [E, P], got shape {tuple(weights.shape)}")
        self.weights = weights
        self.lr = float(lr)
        E = weights.shape[0]
        self.state: dict[str, Tensor] = {
            "exp_avg": torch.zeros_like(weights), "exp_avg_sq": torch.zeros_like(weights),
            "step": torch.zeros(E, dtype=torch.float32, device=weights.device),
            "lr": torch.tensor([self.lr], dtype=torch.float64, device=weights.device)}

    def step(self, grad: Tensor, active: Tensor) -> None:
        """One Adam step of the learners where ``active`` [E] (bool) is True, with ``grad`` [E, P]."""
        adam_step_(self.weights, grad, self.state, active)

    @property
    def steps(self) -> Tensor:
        """[E] int64: the Adam steps each learner has taken."""
        return self.state["step"].to(torch.int64)

    def moments(self) -> tuple[Tensor, Tensor]:
        """(exp_avg, exp_avg_sq) [E, P] (copies; zeros for a learner that has not stepped)."""
        return self.state["exp_avg"].clone(), self.state["exp_avg_sq"].clone()

    def state_dict(self) -> dict[str, Any]:
        """``{"lr", "adam"}``, ``adam`` in ``torch.optim.Adam.state_dict``'s layout (row e is parameter
        e; a row that has not stepped has no entry, as in torch.optim)."""
        group = {"lr": self.lr, "betas": BETAS, "eps": EPS, "weight_decay": 0.0, "amsgrad": False,
                 "params": list(range(self.weights.shape[0]))}
        rows = {e: {k: self.state[k][e].clone() for k in ROW_STATE}
                for e in range(self.weights.shape[0]) if float(self.state["step"][e]) > 0}
        return {"lr": self.lr, "adam": {"state": rows, "param_groups": [group]}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.lr = float(state["lr"])
        self.state["lr"].fill_(self.lr)
        rows = state["adam"]["state"]
        with torch.no_grad():
            for k in ROW_STATE:
                self.state[k].zero_()
                for e, row in rows.items():
                    self.state[k][int(e)] = torch.as_tensor(row[k])


def adam_step_(weights: Tensor, grad: Tensor, state: dict[str, Tensor], active: Tensor) -> None:
    """In place: one Adam step (``torch.optim.adam.adam``) of the rows of ``weights`` [E, P] where
    ``active`` [E] is True, with ``grad`` [E, P] and the ``StackedAdam.state`` tensors ``state``.
    Eagerly the active rows step (fused kernel); inside torch.compile every row steps and the
    inactive ones are put back (no data-dependent choice of rows; eagerly torch.optim reads a step
    count as one number, so that form runs only in a graph)."""
    grad = grad.detach().to(weights.dtype)
    m, v, step = (state[k] for k in ROW_STATE)
    kw = dict(amsgrad=False, beta1=BETAS[0], beta2=BETAS[1], weight_decay=0.0, eps=EPS, maximize=False)
    if not torch.compiler.is_compiling():
        on = [e for e, a in enumerate(active.reshape(-1).tolist()) if a]
        if on:
            fused = weights.device.type in ("cpu", "cuda")
            adam(*([t[e] for e in on] for t in (weights, grad, m, v)), [], [step[e] for e in on], fused=fused,
                 foreach=False if not fused else None, lr=float(state["lr"]), **kw)
        return
    # Inside a graph: one Adam of the whole [E, P] tensors, each row's own step count broadcast
    # over its weights ([E, 1]: the bias corrections are per row), then the skipping rows put back.
    # Row views as E parameters would be the literal form, but a graph that mutates E views of
    # one input copies the whole input per view (E^2 work: 0.9 s a step at E = 64).
    # capturable=True: the rate and the bias corrections stay tensors (the default form turns the
    # step size into a Python number, a value the graph would have to be specialised on).
    stepped = (weights, m, v, step)
    before = [t.clone() for t in stepped]
    adam([weights], [grad], [m], [v], [], [step.unsqueeze(1)], foreach=False, capturable=True, lr=state["lr"], **kw)
    keep = active.reshape(-1)
    for t, b in zip(stepped, before):
        t.copy_(torch.where(keep.reshape(-1, *[1] * (t.dim() - 1)), t, b))
