"""The GLC as a controller: its named variants and its policy (a TensorDictModule over the env's keys).

The network is ``glc_torchrl.models.glc.GraphLateralController``; its online learner (GVM + GLC,
Sec. IV, E >= 1 learners) is ``glc_torchrl.learning.OnlineGLCLearner``; ``make_glc_policy(learner)``
steers with the learner's current weights (env row e by learner e when it holds E > 1 learners).
``glc_torchrl.controllers.online.OnlineLearningPolicy`` adds the online updates for the Collector.
"""
from __future__ import annotations

from typing import Any

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from glc_torchrl.learning import OnlineGLCLearner
from glc_torchrl.models.glc import GraphLateralController, hardtanh2

__all__ = [
    "GraphLateralController",
    "hardtanh2",
    "make_glc_policy",
    "GLCPolicy",
    "GLC_IN_KEYS",
    "GLC_OUT_KEYS",
    "GLC_VARIANTS",
    "LATER_SETTING_DEFAULTS",
    "FEEDFORWARDS",
    "OnlineGLCLearner",
    "resolve_variant",
]

#: env keys the GLC policy reads (ARCHITECTURE.md key contract)
GLC_IN_KEYS = [
    "wheels_sd_m", "speed_m_s", "heading_error_rad", "prev_steer_cmd_rad", "lateral_error_m", "progress_s_m",
    "pose", "desired", "ref_window", ("params", "wheelbase_m"), ("params", "mass_kg"), ("params", "drag_coef"),
    ("params", "frontal_area_m2"), ("params", "max_brake_decel_m_s2"), ("params", "track_front_m"),
    ("params", "track_rear_m"),
]
GLC_OUT_KEYS = ["steer_cmd_rad"]


#: variant settings added after checkpoints and results existed, with the value that reproduces the
#: older behaviour (every preset's): at that value they stay out of the checkpoint hash (older files
#: stay valid), and a results.json without them reads as that value
LATER_SETTING_DEFAULTS: dict[str, Any] = {"steer_rate_limit_rad_s": 0.0, "horizon_loss": "end", "rate_reduce": "mean",
                                          "feedforward": "none", "feedforward_steps": 0.0, "steer_filter_s": 0.0,
                                          "preview_steps": ()}
#: the command's feedforward (``controller.feedforward``; models/glc.py)
FEEDFORWARDS = ("none", "curvature")

#: named presets of the GLC's open choices (``controller.variant``); see ARCHITECTURE.md
GLC_VARIANTS: dict[str, dict[str, Any]] = {
    # the paper as printed: x-y error to Algorithm 1's point, multiplicative Gamma only
    "paper": dict(error="xy", desired="algorithm1", lookahead_steps=1.0, horizon_steps=1, rate_weight=0.0,
                  gvm_bias=False, gvm_frame="global", **LATER_SETTING_DEFAULTS),
    # the paper with the error projected on the path normal
    "lateral": dict(error="lateral", desired="algorithm1", lookahead_steps=1.0, horizon_steps=1, rate_weight=0.0,
                    gvm_bias=False, gvm_frame="global", **LATER_SETTING_DEFAULTS),
    # ours: smooth desired point H*v*t_s ahead reached by an H-step GVM rollout, steering-rate term,
    # additive GVM bias, GVM correction in the car's frame
    # (H = 3, weight 3e-3: chosen on full laps of the evaluation tracks, see docs/design_record.md)
    "improved": dict(error="lateral", desired="lookahead", lookahead_steps=3.0, horizon_steps=3, rate_weight=3.0e-3,
                     gvm_bias=True, gvm_frame="body", **LATER_SETTING_DEFAULTS),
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
    out["preview_steps"] = tuple(float(n) for n in out["preview_steps"])  # a list from a config or a results.json
    return out


class GLCPolicy(TensorDictModuleBase):
    """``steer_cmd_rad`` (the env's dtype) from ``GLC_IN_KEYS`` with ``learner``'s current GLC weights
    (no gradient). Batch [B]: B = 1 learner's rows, or B = E learners (row e -> learner e)."""

    def __init__(self, learner: OnlineGLCLearner):
        super().__init__()
        self.learner = learner
        self.in_keys = list(GLC_IN_KEYS)
        self.out_keys = list(GLC_OUT_KEYS)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        dtype = tensordict.get("speed_m_s").dtype
        tensordict.set("steer_cmd_rad", self.learner.steer(tensordict).to(dtype))
        return tensordict


def make_glc_policy(learner: OnlineGLCLearner) -> GLCPolicy:
    """The GLC as a policy module (in_keys ``GLC_IN_KEYS``, out_keys ``["steer_cmd_rad"]``); compose
    with a PID (``controllers.compose``)."""
    return GLCPolicy(learner)
