"""``torch.optim.Adam`` over the ``[E, P]`` weights of E learners, with learners that skip a step.

Adam is element-wise, so one optimiser over a stacked ``[E, P]`` tensor is E independent Adams, as
long as all of them step together: one ``step`` count per tensor is shared. A learner that skips an
update (its epsilon gate, no valid row, an ended episode) must keep its moments AND its step count
(Adam's bias correction depends on it). ``StackedAdam.step(grad, active)`` therefore keeps a step
count per learner and runs ``torch.optim.Adam.step`` once per group of active learners that share a
count, with the optimiser's ``step`` state set to that count and the weights and moments of every
other learner restored afterwards. In the usual case (all learners step every time) that is one
plain ``Adam.step``.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

__all__ = ["StackedAdam"]


class StackedAdam:
    """Adam (``torch.optim.Adam``, ``lr``, default betas / eps) of the rows of ``weights`` [E, P].

    ``weights`` is updated in place; ``steps`` [E] (int64) counts each learner's own steps.
    """

    def __init__(self, weights: Tensor, lr: float):
        if weights.dim() != 2:
            raise ValueError(f"StackedAdam: weights must be [E, P], got shape {tuple(weights.shape)}")
        self.weights = weights
        self.lr = float(lr)
        # fused: one C++ kernel for the whole update (torch.optim's own; the same maths)
        self.opt = torch.optim.Adam([weights], lr=self.lr, fused=weights.device.type in ("cpu", "cuda"))
        self.steps = torch.zeros(weights.shape[0], dtype=torch.int64)
        self._same_count = True  # every learner has stepped as often as every other

    def _state(self) -> dict[str, Any]:
        return self.opt.state[self.weights]

    def step(self, grad: Tensor, active: Tensor) -> None:
        """One Adam step of the learners where ``active`` [E] (bool) is True, with ``grad`` [E, P]."""
        active = active.to(torch.bool)
        w = self.weights
        if self._same_count and bool(active.all()):  # the usual case: one plain Adam step
            w.grad = grad.detach().to(w.dtype)
            self.opt.step()
            w.grad = None
            self.steps += 1
            return
        if not bool(active.any()):
            return
        self._same_count = False
        w.grad = grad.detach().to(w.dtype)
        counts = self.steps[active].unique()
        for c in counts.tolist():
            members = active & (self.steps == c)
            others = ~members
            keep = bool(others.any())
            st = self._state()
            if keep and st:
                saved = [t[others].clone() for t in (w.detach(), st["exp_avg"], st["exp_avg_sq"])]
            elif keep:
                saved = [w.detach()[others].clone()]
            if st:
                st["step"].fill_(float(c))  # this group's own count (Adam adds one)
            self.opt.step()
            if keep:
                st = self._state()
                with torch.no_grad():
                    w[others] = saved[0]
                    if len(saved) == 3:
                        st["exp_avg"][others] = saved[1]
                        st["exp_avg_sq"][others] = saved[2]
                    else:  # the first step created the moments: zero for the learners that did not step
                        st["exp_avg"][others] = 0.0
                        st["exp_avg_sq"][others] = 0.0
        w.grad = None
        self.steps[active] += 1

    def moments(self) -> tuple[Tensor, Tensor]:
        """(exp_avg, exp_avg_sq) [E, P] (zeros before the first step)."""
        st = self._state()
        if not st:
            z = torch.zeros_like(self.weights)
            return z, z.clone()
        return st["exp_avg"], st["exp_avg_sq"]

    def repeated(self, num_learners: int, weights: Tensor) -> "StackedAdam":
        """An optimiser of ``weights`` [num_learners, P] whose every learner has learner 0's state."""
        new = StackedAdam(weights, self.lr)
        st = self.state_dict()
        adam = st["adam"]
        adam = {**adam, "state": {k: {**s, "exp_avg": s["exp_avg"][:1].repeat(num_learners, 1),
                                      "exp_avg_sq": s["exp_avg_sq"][:1].repeat(num_learners, 1),
                                      "step": s["step"].clone()} for k, s in adam["state"].items()}}
        new.load_state_dict({"lr": self.lr, "steps": st["steps"][:1].repeat(num_learners), "adam": adam})
        return new

    def state_dict(self) -> dict[str, Any]:
        return {"lr": self.lr, "steps": self.steps.clone(), "adam": self.opt.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.lr = float(state["lr"])
        self.opt.load_state_dict(state["adam"])
        for g in self.opt.param_groups:
            g["lr"] = self.lr
        self.steps = state["steps"].clone()
        self._same_count = bool((self.steps == self.steps[0]).all())
