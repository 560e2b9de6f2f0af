"""A lateral policy that learns while it drives, and the dithered Stanley used to pre-train it.

``OnlineLearningPolicy`` wraps the GLC's policy and its ``OnlineGLCLearner`` (one learner per env
row): the run's loop calls it like any policy; ``launch/run.py`` calls ``online_update(batch)`` after
every batch of one frame per env (``needs_every_step``; ``OneFrameDriver``), so each transition updates the
GVM then the GLC before the next command. ``run_stats()`` feeds results.json (``gvm.position_rmse_m`` — the
one-step position error of the GVM's prediction made *before* the transition was learned from, as
the paper's Table IV — and the inference / update timings).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from glc_torchrl.controllers.stanley import make_stanley
from glc_torchrl.controllers.timing import TimedModule


class OnlineLearningPolicy(TimedModule):
    """The GLC policy of an ``OnlineGLCLearner`` (E learners, env row e -> learner e) that learns.

    ``online_update(batch)`` steps each learner on its env's transition; a row whose episode has
    ended (``("next", "done")``) stops learning from then on (``freeze_done_rows``), as a one-env
    run stops at its done, so every row's learner sees what the separate run would. The wrapped
    policy's call times (``times_s``) are the GLC inference times. ``run_stats()``: the GVM's
    one-step error over all rows and per row (``gvm.rows``), the settings and the timings.
    """

    needs_every_step = True

    def __init__(self, module: TensorDictModuleBase, learner, *, online: bool = True,
                 settings: dict | None = None, freeze_done_rows: bool = True):
        super().__init__(module)
        self.learner = learner
        self.online = bool(online)
        self.settings = dict(settings or {})  # the resolved variant, reported in results.json
        self.freeze_done_rows = bool(freeze_done_rows)
        E = learner.E
        self.active = torch.ones(E, dtype=torch.bool)
        self.updates: list[dict] = []
        self._rows_rmse: list[list[float]] = [[] for _ in range(E)]
        self._rows_prior: list[list[float]] = [[] for _ in range(E)]
        self._rows_updates = [0] * E
        self._rows_gvm_steps = [0] * E

    def online_update(self, batch: TensorDictBase) -> None:
        if not self.online or not bool(self.active.any()):
            return
        all_on = bool(self.active.all())
        out = self.learner.update(batch, row_mask=None if all_on else self.active)
        self.updates.append({"update_ms": out["update_ms"]})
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

        E = self.learner.E
        infer_ms = np.asarray(self.times_s) * 1e3
        rows = [{"position_rmse_m": rms(self._rows_rmse[e]), "prior_position_rmse_m": rms(self._rows_prior[e]),
                 "updates": self._rows_updates[e], "gvm_steps": self._rows_gvm_steps[e]} for e in range(E)]
        compiled = {k: {"compile_s": c.compile_s, "failed": None if c.failed is None else type(c.failed).__name__}
                    for k, c in self.learner.compiled.items()}
        return {
            "glc": {**self.settings, "learners": E, "compiled": compiled or None},
            "gvm": {"position_rmse_m": rms([v for r in self._rows_rmse for v in r]),
                    "prior_position_rmse_m": rms([v for r in self._rows_prior for v in r]),
                    "updates": len(self.updates), "gvm_steps": int(sum(self._rows_gvm_steps)), "rows": rows},
            "timing": {"glc_inference_ms_p50": float(np.median(infer_ms)) if infer_ms.size else None,
                       "online_update_ms_p50": p50("update_ms")},
        }


class DitheredStanley(TensorDictModuleBase):
    """Stanley plus a sine on the steer (amplitude rad, period s): diverse, on-track manoeuvres for
    pre-training (the paper drives 'predetermined, diverse' inputs)."""

    def __init__(self, amp_rad: float = 0.1, period_s: float = 3.0):
        super().__init__()
        self.stanley = make_stanley()
        self.in_keys = list(self.stanley.in_keys) + ["t_s"]
        self.out_keys = ["steer_cmd_rad"]
        self.amp_rad, self.period_s = float(amp_rad), float(period_s)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self.stanley(td)
        dither = self.amp_rad * torch.sin(2 * math.pi * td.get("t_s") / self.period_s)
        td.set("steer_cmd_rad", (td.get("steer_cmd_rad") + dither).clamp(-1.0, 1.0))
        return td
