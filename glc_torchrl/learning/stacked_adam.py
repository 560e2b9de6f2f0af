"""``torch.optim.Adam`` over the ``[E, P]`` weights of E learners, with learners that skip a step.

Adam is element-wise, so E learners' Adams are one ``torch.optim.Adam`` whose parameters are the E
rows of the stacked ``[E, P]`` weights (views: the optimiser updates the stacked tensor in place).
Each row is a parameter of its own, so each learner has its own moments and its own step count
(Adam's bias correction depends on it), and a learner that skips an update (its epsilon gate, no
valid row, an ended episode) is a row whose ``.grad`` is None: ``torch.optim`` leaves it, its
moments and its count as they were. The fused implementation updates all rows in one kernel.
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
        self.rows = list(weights.detach().unbind(0))  # learner e's parameter: a view of row e
        # fused: one C++ kernel for the whole update (torch.optim's own; the same maths)
        self.opt = torch.optim.Adam(self.rows, lr=self.lr, fused=weights.device.type in ("cpu", "cuda"))

    def step(self, grad: Tensor, active: Tensor) -> None:
        """One Adam step of the learners where ``active`` [E] (bool) is True, with ``grad`` [E, P]."""
        flags = active.reshape(-1).tolist()
        if not any(flags):
            return
        grads = grad.detach().to(self.weights.dtype).unbind(0)
        for row, g, on in zip(self.rows, grads, flags):
            row.grad = g if on else None
        self.opt.step()
        for row in self.rows:
            row.grad = None

    @property
    def steps(self) -> Tensor:
        """[E] int64: the Adam steps each learner has taken."""
        return torch.tensor([int(self.opt.state[r]["step"]) if r in self.opt.state else 0 for r in self.rows],
                            dtype=torch.int64)

    def moments(self) -> tuple[Tensor, Tensor]:
        """(exp_avg, exp_avg_sq) [E, P] (zeros for a learner that has not stepped)."""
        def stacked(key):
            return torch.stack([self.opt.state[r][key] if r in self.opt.state else torch.zeros_like(r)
                                for r in self.rows])

        return stacked("exp_avg"), stacked("exp_avg_sq")

    def repeated(self, num_learners: int, weights: Tensor) -> "StackedAdam":
        """An optimiser of ``weights`` [num_learners, P] whose every learner has learner 0's state."""
        new = StackedAdam(weights, self.lr)
        first = self.opt.state_dict()["state"].get(0)
        if first is not None:
            adam = new.opt.state_dict()
            adam["state"] = {i: {k: v.clone() for k, v in first.items()} for i in range(num_learners)}
            new.opt.load_state_dict(adam)
        return new

    def state_dict(self) -> dict[str, Any]:
        return {"lr": self.lr, "adam": self.opt.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.lr = float(state["lr"])
        self.opt.load_state_dict(state["adam"])
        for g in self.opt.param_groups:
            g["lr"] = self.lr
