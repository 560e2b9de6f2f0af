"""What a perturbation is: a schema (a frozen dataclass), a timeline and a channel that is its mechanism.

A kind of perturbation is a subclass of :class:`Perturbation` in a file of its own in this package
(found on import, ``envs/perturbations/__init__.py``), registered with :func:`register`:

- its fields are its settings (the CLI's ``perturb.<field>=...``); each declares its range (``in_range``), and an
  out-of-range value is refused, naming the field;
- ``onset_s`` / ``ramp_s`` / ``end_s`` (simulated seconds from the start) give its weight
  ``w(t)`` in [0, 1]: 0 before the onset, rising linearly over the ramp, 0 again from ``end_s``;
- ``values()`` are the per-row numbers it stores in the parameter TensorDict,
  ``td["params", "perturb", <kind>, <name>]`` ([B] float64 each), so one batch holds rows of
  several conditions (a row without the kind holds its neutral values, weight 0 for ever);
- ``apply`` is the mechanism, called by ``TrackEnv`` for its channel:

  - ``action``: ``apply(steer_rad, p, w, memory, dt_s) -> (steer_rad, memory)`` between the
    command and the plant (``memory``: the kind's per-row state, ``initial_memory``);
  - ``dynamics``: ``apply(plant_params, p, w)`` edits, in place, a copy of the parameters that
    only the plant reads; the controller keeps seeing the nominal ones in ``td["params"]``;
  - ``observation``: ``apply(measured, p, w, generator) -> measured`` on what the sensors report
    (``x_m``, ``y_m``, ``heading_rad``, ``speed_m_s``); the env derives the controller's Frenet and
    wheel observations from the measured pose, the metrics from the true one (``td["truth"]``).

``p`` is the kind's sub-TensorDict of the batch's parameters and ``w`` its weight per row.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping, Optional, Sequence

import torch
from tensordict import TensorDict, TensorDictBase

from glc_torchrl.validation import in_range, range_errors

__all__ = ["Perturbation", "PerturbationError", "KINDS", "CHANNELS", "register", "get_kind", "weight",
           "write_rows", "kinds_in", "check_applies", "PERTURB_KEY"]

CHANNELS = ("action", "dynamics", "observation")
#: key of the perturbations' sub-TensorDict in ``td["params"]``
PERTURB_KEY = "perturb"
#: the timeline's settings, common to every kind
TIMING = ("onset_s", "ramp_s", "end_s")
#: kind name -> class
KINDS: dict[str, type["Perturbation"]] = {}


class PerturbationError(ValueError):
    """A perturbation that cannot be built or applied; the message names it and what is wrong."""


@dataclass(frozen=True)
class Perturbation:
    """Base of every kind; see the module docstring. Times in simulated seconds from the start."""

    kind: ClassVar[str] = ""
    channel: ClassVar[str] = ""
    description: ClassVar[str] = ""
    #: ``dynamics``: the plant parameters it edits; refused on a plant that reads none of them
    plant_keys: ClassVar[tuple[str, ...]] = ()
    #: ``action``: position along the steering path (command -> delay -> rate limit -> offset)
    order: ClassVar[int] = 0

    onset_s: float = in_range(0.0, "[0, inf)", "s")
    ramp_s: float = in_range(0.0, "[0, inf)", "s")
    end_s: Optional[float] = in_range(None, "(0, inf)", "s")  # None: to the end of the run

    def __post_init__(self) -> None:
        errors = range_errors(self, type(self), prefix=f"perturbation {self.kind}: ")
        if not errors and self.end_s is not None and self.end_s <= self.onset_s:
            errors.append(f"perturbation {self.kind}: end_s = {self.end_s!r} must be after onset_s = "
                          f"{self.onset_s} (or null: to the end of the run)")
        if errors:
            raise PerturbationError("; ".join(errors))

    # ------------------------------------------------------------------ a kind overrides these
    def values(self) -> dict[str, float]:
        """The kind's own per-row numbers (default: its settings; the timing is added by ``stored``)."""
        return {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self) if f.name not in TIMING}

    @classmethod
    def initial_memory(cls, p: TensorDictBase, dt_s: float) -> dict[str, torch.Tensor]:
        """``action`` kinds with state: their per-row memory at reset (``p``: the batch's values)."""
        return {}

    # ------------------------------------------------------------------ common
    def stored(self) -> dict[str, float]:
        """Everything a row stores: ``values()`` and the timeline."""
        return {**self.values(), "onset_s": float(self.onset_s), "ramp_s": float(self.ramp_s),
                "end_s": math.inf if self.end_s is None else float(self.end_s)}

    @classmethod
    def neutral(cls) -> dict[str, float]:
        """What a row without this kind stores: the defaults, never switched on."""
        return {**cls().stored(), "onset_s": math.inf}

    @classmethod
    def settings(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any]) -> "Perturbation":
        """The kind built from a config mapping; unknown settings and bad types are refused by name."""
        known = cls.settings()
        unknown = [k for k in settings if k not in known]
        if unknown:
            raise PerturbationError(f"perturbation {cls.kind}: unknown setting(s) {', '.join(map(repr, unknown))}; "
                                    f"its settings: {', '.join(known)}")
        kw = {}
        for k, v in settings.items():
            if v is None:
                kw[k] = None
                continue
            try:
                kw[k] = float(v)
            except (TypeError, ValueError):
                raise PerturbationError(f"perturbation {cls.kind}: {k} = {v!r} is not a number") from None
        return cls(**kw)

    def label(self) -> str:
        """``kind`` with its settings and the timing that differs from the start-to-end default, e.g.
        ``friction(scale=0.6,onset_s=150)``."""
        default = type(self)()
        own = [f"{f.name}={_fmt(getattr(self, f.name))}" for f in dataclasses.fields(self) if f.name not in TIMING]
        timing = [f"{n}={_fmt(getattr(self, n))}" for n in TIMING if getattr(self, n) != getattr(default, n)]
        return f"{self.kind}({','.join(own + timing)})" if own + timing else self.kind

    def describe(self) -> dict[str, Any]:
        """For results.json: kind, channel and every setting."""
        return {"kind": self.kind, "channel": self.channel, **dataclasses.asdict(self)}


def _fmt(v) -> str:
    return "null" if v is None else f"{v:g}"


def register(cls: type[Perturbation]) -> type[Perturbation]:
    """Class decorator: make ``cls`` a kind (``perturb=<kind>`` on the command line)."""
    if not cls.kind:
        raise PerturbationError(f"{cls.__name__}: a perturbation kind needs a name (kind = '...')")
    if cls.channel not in CHANNELS:
        raise PerturbationError(f"perturbation {cls.kind}: unknown channel {cls.channel!r}; channels: "
                                f"{', '.join(CHANNELS)}")
    if cls.channel == "dynamics" and not cls.plant_keys:
        raise PerturbationError(f"perturbation {cls.kind}: a dynamics perturbation declares the plant_keys it edits")
    KINDS[cls.kind] = cls
    return cls


def get_kind(name: str) -> type[Perturbation]:
    try:
        return KINDS[name]
    except KeyError:
        raise PerturbationError(f"unknown perturbation kind {name!r}; kinds: {', '.join(sorted(KINDS))}") from None


def weight(p: TensorDictBase, t_s: torch.Tensor) -> torch.Tensor:
    """[B] weight in [0, 1] of the kind whose per-row values are ``p`` at times ``t_s`` [B]."""
    onset, ramp, end = p.get("onset_s"), p.get("ramp_s"), p.get("end_s")
    rising = torch.where(ramp > 0, ((t_s - onset) / ramp.clamp_min(1e-300)).clamp(0.0, 1.0),
                         (t_s >= onset).to(t_s.dtype))
    return torch.where((t_s >= onset) & (t_s < end), rising, torch.zeros_like(rising))


def write_rows(params: TensorDictBase, rows: Sequence[Sequence[Perturbation]]) -> TensorDictBase:
    """Store, in place, ``rows[i]`` (row i's perturbations) in ``params["perturb"]``: every kind that
    any row has gets a sub-TensorDict, with neutral values in the rows without it. A row may hold a
    kind once. Kinds already stored (by an earlier call) are kept."""
    B = params.batch_size[0]
    if len(rows) != B:
        raise PerturbationError(f"got perturbations for {len(rows)} rows, the batch has {B}")
    for i, row in enumerate(rows):
        kinds = [q.kind for q in row]
        dup = sorted({k for k in kinds if kinds.count(k) > 1})
        if dup:
            raise PerturbationError(f"row {i}: perturbation kind(s) {', '.join(dup)} given more than once; "
                                    "a row holds each kind once")
    dtype, device = torch.float64, params.device
    if not any(rows):
        return params
    if PERTURB_KEY not in params.keys():
        params.set(PERTURB_KEY, TensorDict({}, batch_size=params.batch_size, device=device))
    store = params.get(PERTURB_KEY)
    for kind in dict.fromkeys(q.kind for row in rows for q in row):
        cls = KINDS[kind]
        by_row = [next((q for q in row if q.kind == kind), None) for row in rows]
        neutral = cls.neutral()
        table = {k: [(q.stored()[k] if q is not None else neutral[k]) for q in by_row] for k in neutral}
        store.set(kind, TensorDict({k: torch.tensor(v, dtype=dtype, device=device) for k, v in table.items()},
                                   batch_size=params.batch_size, device=device))
    return params


def kinds_in(params: TensorDictBase) -> list[type[Perturbation]]:
    """The kinds stored in ``params`` (channel order, then ``order``)."""
    if PERTURB_KEY not in params.keys():
        return []
    found = [get_kind(k) for k in params.get(PERTURB_KEY).keys()]
    return sorted(found, key=lambda c: (CHANNELS.index(c.channel), c.order, c.kind))


def check_applies(perturbations: Sequence[Perturbation], plant_name: str, plant_param_keys: Sequence[str]) -> None:
    """PerturbationError if a ``dynamics`` perturbation edits only parameters the plant never reads
    (its results would be labelled with it and equal no perturbation). ``action`` and
    ``observation`` perturbations act in the env, so every plant feels them."""
    for q in perturbations:
        if q.channel == "dynamics" and not set(q.plant_keys) & set(plant_param_keys):
            raise PerturbationError(
                f"perturb {q.label()} ({q.description}; edits {', '.join(q.plant_keys)}) has no effect on "
                f"plant={plant_name}, which does not read {', '.join(q.plant_keys)}; use a plant that models it "
                "(dynamic or commonroad_mb)")
