"""A lateral policy that learns while it drives, and the dithered Stanley used to pre-train it.

``OnlineLearningPolicy`` wraps the GLC's TensorDictModule and its ``OnlineGLCLearner``: the
Collector calls it like any policy; ``launch/run.py`` calls ``online_update(batch)`` after every
Collector batch of one frame per env (``needs_every_step``), so each transition updates the GVM then
the GLC before the next command. ``run_stats()`` feeds results.json (``gvm.position_rmse_m`` — the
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
    """The wrapped policy's call times (``times_s``) are the GLC inference times."""

    needs_every_step = True

    def __init__(self, module: TensorDictModuleBase, learner, *, online: bool = True,
                 settings: dict | None = None):
        super().__init__(module)
        self.learner = learner
        self.online = bool(online)
        self.settings = dict(settings or {})  # the resolved variant, reported in results.json
        self.updates: list[dict] = []

    def online_update(self, batch: TensorDictBase) -> None:
        if self.online:
            self.updates.append(self.learner.update(batch))

    def run_stats(self) -> dict:
        def p50(key):
            vals = [u[key] for u in self.updates]
            return float(np.median(vals)) if vals else None

        def rms(key):
            vals = [u[key] for u in self.updates if math.isfinite(u[key])]
            return float(np.sqrt(np.mean(np.square(vals)))) if vals else None

        infer_ms = np.asarray(self.times_s) * 1e3
        return {
            "glc": dict(self.settings),
            "gvm": {"position_rmse_m": rms("gvm_position_rmse_m"),
                    "prior_position_rmse_m": rms("prior_position_rmse_m"),
                    "updates": len(self.updates),
                    "gvm_steps": int(getattr(self.learner, "num_gvm_steps", 0))},
            "timing": {"glc_inference_ms_p50": float(np.median(infer_ms)) if infer_ms.size else None,
                       "glc_update_ms_p50": p50("glc_update_ms"),
                       "gvm_update_ms_p50": p50("gvm_update_ms")},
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
