"""Declared valid ranges of numeric config fields, and the check of a composed config against them.

Every numeric field of a structured config (``glc_torchrl.config``, ``SpeedProfileConfig``) is
declared with :func:`in_range`, an interval in the usual notation::

    dt_s: float = in_range(0.1, "(0, 1]", "s")      # 0 < dt_s <= 1
    horizon: int = in_range(40, "[1, 400]")

:func:`check_config` walks a composed config against its schemas and raises one
:class:`ConfigValueError` naming each field, its value and its range, before any work is done
(``envs.run_checks`` calls it right after Hydra composed the config). Non-finite floats (nan, inf)
are out of every range. ``None`` is accepted where the schema's type is ``Optional``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from dataclasses import dataclass, field
from typing import Any, Iterator, Mapping

__all__ = ["Range", "in_range", "field_range", "ConfigValueError", "check_config", "range_errors",
           "numeric_fields"]


class ConfigValueError(ValueError):
    """A config value is outside its declared range (or missing); the message names the field."""


_INTERVAL = re.compile(r"^\s*([\[(])\s*(-?inf|-?[0-9.eE+-]+)\s*,\s*(-?inf|-?[0-9.eE+-]+)\s*([\])])\s*$")


@dataclass(frozen=True)
class Range:
    """A closed / open / half-open interval of the reals; ``text`` is its notation, e.g. ``"(0, 1]"``."""

    text: str
    unit: str = ""

    def __post_init__(self) -> None:
        if not _INTERVAL.match(self.text):
            raise ValueError(f"bad interval {self.text!r}; write it like '(0, 1]' or '[1, inf)'")

    @property
    def bounds(self) -> tuple[float, float, bool, bool]:
        """(lo, hi, lo_closed, hi_closed)."""
        m = _INTERVAL.match(self.text)
        assert m is not None
        return float(m.group(2)), float(m.group(3)), m.group(1) == "[", m.group(4) == "]"

    def contains(self, value: float) -> bool:
        v = float(value)
        if not math.isfinite(v):
            return False
        lo, hi, lo_closed, hi_closed = self.bounds
        return (v >= lo if lo_closed else v > lo) and (v <= hi if hi_closed else v < hi)

    def describe(self) -> str:
        return self.text + (f" {self.unit}" if self.unit else "")

    def error(self, name: str, value: float) -> str:
        """The one-line refusal of ``name = value``."""
        if not math.isfinite(float(value)):
            return f"{name} = {value!r} is not a finite number: must be in {self.describe()}"
        return f"{name} = {value!r} is out of range: must be in {self.describe()}"


def in_range(default: Any, interval: str, unit: str = "") -> Any:
    """A dataclass field with ``default`` whose valid values lie in ``interval`` (see module doc)."""
    return field(default=default, metadata={"range": Range(interval, unit)})


def field_range(f: dataclasses.Field) -> Range | None:
    return f.metadata.get("range")


def _is_numeric_type(tp: Any) -> bool:
    args = typing.get_args(tp)
    if typing.get_origin(tp) is typing.Union:  # Optional[int] / Optional[float]
        return any(_is_numeric_type(a) for a in args if a is not type(None))
    return tp in (int, float)


def _is_optional(tp: Any) -> bool:
    return typing.get_origin(tp) is typing.Union and type(None) in typing.get_args(tp)


def numeric_fields(schema: type) -> Iterator[tuple[str, dataclasses.Field, Any]]:
    """(dotted name, field, type) of every int / float field of ``schema``, nested dataclasses too."""
    hints = typing.get_type_hints(schema)
    for f in dataclasses.fields(schema):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            for sub, sf, st in numeric_fields(tp):
                yield f"{f.name}.{sub}", sf, st
        elif _is_numeric_type(tp) and tp is not bool:
            yield f.name, f, tp


def _get(node: Any, dotted: str) -> tuple[bool, Any]:
    """(present, value) of ``dotted`` in a DictConfig / mapping / dataclass; a missing ``???`` value
    reads as (False, None)."""
    from omegaconf import DictConfig, OmegaConf

    cur = node
    for part in dotted.split("."):
        if isinstance(cur, DictConfig):
            if part not in cur or OmegaConf.is_missing(cur, part):
                return False, None
            cur = cur[part]
        elif isinstance(cur, Mapping):
            if part not in cur:
                return False, None
            cur = cur[part]
        elif dataclasses.is_dataclass(cur):
            cur = getattr(cur, part)
        else:
            return False, None
    return True, cur


def range_errors(node: Any, schema: type, prefix: str = "") -> list[str]:
    """One message per numeric field of ``schema`` whose value in ``node`` is outside its range."""
    errors = []
    for name, f, tp in numeric_fields(schema):
        rng = field_range(f)
        present, value = _get(node, name)
        if not present:
            continue
        full = f"{prefix}{name}"
        if value is None:
            if not _is_optional(tp):
                errors.append(f"{full} = None is not allowed (a number in {rng.describe() if rng else 'range'})")
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            errors.append(f"{full} = {value!r} is not a number")
            continue
        if rng is None:  # a schema field without a declared range is a bug of the schema
            raise TypeError(f"config field {full} has no declared range (glc_torchrl.validation.in_range)")
        if not rng.contains(value):
            errors.append(rng.error(full, value))
    return errors


def _missing_errors(node: Any, prefix: str) -> list[str]:
    from omegaconf import DictConfig, OmegaConf

    out = []
    if isinstance(node, DictConfig):
        for key in node.keys():
            if OmegaConf.is_missing(node, key):
                out.append(f"{prefix}{key} has no value and is required here: give it, e.g. {prefix}{key}=...")
            else:
                out.extend(_missing_errors(node[key], f"{prefix}{key}."))
    return out


def check_config(cfg: Any) -> None:
    """Refuse a composed run config with a value outside its declared range, or a required value
    left unset; one :class:`ConfigValueError` listing every such field (``name = value ...``)."""
    from omegaconf import DictConfig, OmegaConf

    from glc_torchrl.config import CONTROLLER_SCHEMAS, Config
    from glc_torchrl.vehicles import override_errors

    errors: list[str] = []
    hints = typing.get_type_hints(Config)
    for section in (f.name for f in dataclasses.fields(Config)):
        if isinstance(cfg, DictConfig) and section in cfg and OmegaConf.is_missing(cfg, section):
            errors.append(f"{section} has no value and is required here")
            continue
        present, node = _get(cfg, section)
        if not present or node is None:
            continue
        errors.extend(_missing_errors(node, f"{section}."))
        schema = hints[section]
        if section == "controller":
            schema = CONTROLLER_SCHEMAS.get(str(_get(node, "name")[1]))
            if schema is None:  # an unknown controller name is refused by make_policy, with the valid names
                continue
        if dataclasses.is_dataclass(schema):
            errors.extend(range_errors(node, schema, prefix=f"{section}."))
    present, overrides = _get(cfg, "vehicle.overrides")
    if present and overrides:
        errors.extend(override_errors({str(k): v for k, v in overrides.items()}, prefix="vehicle.overrides."))
    if errors:
        raise ConfigValueError("; ".join(errors))
