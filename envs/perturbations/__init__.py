"""Perturbations: kinds with a schema, a timeline and a channel that is their mechanism (``base``).

Every module of this package defines kinds (``@register``); importing the package imports them
all, so a new kind is a new file. Each kind is also a Hydra option of the ``perturb`` group (stored
in the ConfigStore here, its fields at ``perturb.*``)::

    python launch/run.py perturb=friction perturb.scale=0.6 perturb.onset_s=150 perturb.ramp_s=2

Presets are YAML files ``conf/perturb/<name>.yaml`` with the header ``# @package perturb.<name>``
(one kind and its settings; ``none`` is empty), so a list of them composes into one node with an
entry per preset: ``'perturb=[D1,D2]'`` applies both. :func:`from_config` reads a composed
``perturb`` node (a kind's own settings at the top and / or preset entries) into perturbations.
"""
from __future__ import annotations

import importlib
import pkgutil
from pathlib import Path
from typing import Any, Mapping, Sequence

from tensordict import TensorDictBase

from envs.perturbations.base import (
    CHANNELS, KINDS, PERTURB_KEY, Perturbation, PerturbationError, check_applies, get_kind, kinds_in, register,
    weight, write_rows,
)

for _m in pkgutil.iter_modules(__path__):
    if _m.name != "base":
        importlib.import_module(f"{__name__}.{_m.name}")

__all__ = ["Perturbation", "PerturbationError", "KINDS", "CHANNELS", "PERTURB_KEY", "register", "get_kind",
           "weight", "write_rows", "kinds_in", "check_applies", "PRESET_DIR", "preset_names", "resolve_name", "parse_spec",
           "from_config", "label_of", "dirname_of", "rows_from_spec", "apply_perturbations", "option_names"]

#: the presets (``conf/perturb/*.yaml``)
PRESET_DIR = Path(__file__).resolve().parents[2] / "conf" / "perturb"


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def option_names() -> list[str]:
    """Every option of ``perturb=``: the presets and the kinds."""
    return sorted({*preset_names(), *KINDS})


def _load_preset(name: str) -> dict | None:
    """A preset's entry (``{}`` for none), or None if there is no such preset file."""
    from omegaconf import OmegaConf

    path = PRESET_DIR / f"{name}.yaml"
    if not path.is_file():
        return None
    first = path.read_text().splitlines()[:1]
    if first != [f"# @package perturb.{name}"]:
        raise PerturbationError(f"preset {path}: its first line must be '# @package perturb.{name}' (the preset's "
                                f"entry in the perturb node, so that presets combine), got {first[0] if first else ''!r}")
    node = OmegaConf.load(path)
    return dict(OmegaConf.to_container(node, resolve=True) or {})


def _entry(settings: Mapping[str, Any], where: str) -> Perturbation:
    settings = dict(settings)
    kind = settings.pop("kind", None)
    if kind is None:
        raise PerturbationError(f"{where}: a perturbation entry needs a kind; kinds: {', '.join(sorted(KINDS))}")
    try:
        return get_kind(str(kind)).from_settings(settings)
    except PerturbationError as e:
        raise PerturbationError(f"{where}: {e}") from None


def _split_top(text: str, sep: str) -> list[str]:
    """``text`` split at ``sep`` outside parentheses."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        depth += (ch == "(") - (ch == ")")
        if depth < 0:
            raise PerturbationError(f"perturbation {text!r}: unbalanced ')'")
        if ch == sep and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    if depth:
        raise PerturbationError(f"perturbation {text!r}: unbalanced '('")
    return [*parts, cur]


def _parse_one(text: str) -> tuple[str, list[Perturbation]]:
    """(label, perturbations) of one term: a preset, a kind, or ``kind(setting=value,...)``."""
    text = text.strip()
    if "(" not in text:
        return text, resolve_name(text)
    if not text.endswith(")"):
        raise PerturbationError(f"perturbation {text!r}: expected kind(setting=value,...)")
    kind, body = text[:-1].split("(", 1)
    kind = kind.strip()
    if kind not in KINDS:
        raise PerturbationError(f"perturbation {text!r}: unknown kind {kind!r}; kinds: {', '.join(sorted(KINDS))} "
                                "(settings in parentheses take a kind, not a preset)")
    settings = {}
    for item in filter(None, (i.strip() for i in _split_top(body, ","))):
        key, eq, value = item.partition("=")
        if not eq:
            raise PerturbationError(f"perturbation {text!r}: {item!r} is not setting=value")
        value = value.strip()
        settings[key.strip()] = None if value in ("null", "None") else value
    q = get_kind(kind).from_settings(settings)
    return q.label(), [q]


def parse_spec(text: str) -> list[tuple[str, Perturbation]]:
    """(label, perturbation) of a text spec: presets, kinds and ``kind(setting=value,...)`` joined
    by ``+``, e.g. ``D1+friction(scale=0.6,onset_s=200,ramp_s=2)`` (the labels results carry read
    back into the same perturbations); ``none`` or ``""`` is nothing."""
    out = []
    for term in _split_top(text, "+"):
        if not term.strip():
            if text.strip():
                raise PerturbationError(f"perturbation {text!r}: an empty term")
            continue
        label, qs = _parse_one(term)
        out += [(label, q) for q in qs]
    kinds = [q.kind for _, q in out]
    dup = sorted({k for k in kinds if kinds.count(k) > 1})
    if dup:
        raise PerturbationError(f"perturbation {text!r}: the kind(s) {', '.join(dup)} appear more than once; "
                                "a run holds each kind once")
    return out


def resolve_name(name: str) -> list[Perturbation]:
    """The perturbations of a preset or kind name (a kind alone: its defaults), or of a text spec
    (``parse_spec``: ``D1+D2``, ``friction(scale=0.6)``)."""
    if "(" in name or "+" in name:
        return [q for _, q in parse_spec(name)]
    preset = _load_preset(name)
    if preset is not None:
        return [_entry(preset, f"preset {name}")] if preset else []
    if name in KINDS:
        return [KINDS[name]()]
    raise PerturbationError(f"unknown perturbation {name!r}; presets: {', '.join(preset_names())}; "
                            f"kinds: {', '.join(sorted(KINDS))}")


def _labelled(node: Any) -> list[tuple[str, Perturbation]]:
    """(label, perturbation) of a composed ``perturb`` node."""
    from omegaconf import DictConfig, OmegaConf

    if node is None:
        return []
    if isinstance(node, DictConfig):
        node = OmegaConf.to_container(node, resolve=True)
    if isinstance(node, str):
        return parse_spec(node)
    if not isinstance(node, Mapping):
        raise PerturbationError(f"perturb: expected a mapping, got {node!r}")
    flat = {k: v for k, v in node.items() if not isinstance(v, Mapping)}
    out = []
    if flat:
        q = _entry(flat, "perturb")
        out.append((q.label(), q))
    for key, sub in node.items():
        if not isinstance(sub, Mapping):
            continue
        if not sub:  # the empty preset (none)
            continue
        q = _entry(sub, f"perturb.{key}")
        preset = _load_preset(str(key))
        same = preset is not None and preset and _entry(preset, f"preset {key}") == q
        out.append((str(key) if same else f"{key}:{q.label()}", q))
    kinds = [q.kind for _, q in out]
    dup = sorted({k for k in kinds if kinds.count(k) > 1})
    if dup:
        raise PerturbationError(f"perturb: the kind(s) {', '.join(dup)} appear more than once "
                                f"({', '.join(label for label, _ in out)}); a run holds each kind once")
    return out


def from_config(node: Any) -> list[Perturbation]:
    """The perturbations of a composed ``perturb`` node (or a preset / kind name)."""
    return [q for _, q in _labelled(node)]


def label_of(node: Any) -> str:
    """A short name of a ``perturb`` node for results and folder names: ``D1``, ``D1+D2``,
    ``friction(scale=0.6,onset_s=150)``; ``none`` when nothing is applied."""
    labels = [label for label, _ in _labelled(node)]
    return "+".join(labels) if labels else "none"


def dirname_of(node: Any) -> str:
    """``label_of`` as a folder name: ``friction_scale-0.6_onset_s-150``."""
    label = label_of(node)
    for a, b in (("(", "_"), (")", ""), (",", "_"), ("=", "-"), (":", "_"), ("/", "_"), (" ", "")):
        label = label.replace(a, b)
    return label


def rows_from_spec(spec: Any, batch_size: int) -> list[list[Perturbation]]:
    """Per-row perturbations of ``spec``: a name, a ``perturb`` node, a Perturbation or a list of them
    (every row), or a sequence of ``batch_size`` such specs (one per row)."""
    from omegaconf import DictConfig

    def one(s) -> list[Perturbation]:
        if isinstance(s, Perturbation):
            return [s]
        if isinstance(s, (str, Mapping, DictConfig)) or s is None:
            return from_config(s)
        if isinstance(s, Sequence) and all(isinstance(q, Perturbation) for q in s):
            return list(s)
        raise PerturbationError(f"cannot read a perturbation from {s!r}")

    if isinstance(spec, (str, Mapping, DictConfig, Perturbation)) or spec is None:
        return [one(spec)] * batch_size
    spec = list(spec)
    if spec and all(isinstance(q, Perturbation) for q in spec) and len(spec) != batch_size:
        return [list(spec)] * batch_size
    if len(spec) != batch_size:
        raise PerturbationError(f"got perturbations for {len(spec)} rows for a batch of {batch_size} envs")
    return [one(s) for s in spec]


def apply_perturbations(params: TensorDictBase, spec: Any) -> TensorDictBase:
    """Store ``spec``'s perturbations (``rows_from_spec``) in ``params["perturb"]``, in place."""
    return write_rows(params, rows_from_spec(spec, params.batch_size[0]))


def _register_options() -> None:
    """Each kind as an option of the ``perturb`` group, its defaults at ``perturb.*``, and the
    ``perturb_label`` resolver (conf/config.yaml names run folders with it)."""
    import dataclasses

    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    cs = ConfigStore.instance()
    for kind, cls in KINDS.items():
        cs.store(group="perturb", name=kind,
                 node={"kind": kind, **{f.name: f.default for f in dataclasses.fields(cls)}})
    OmegaConf.register_new_resolver("perturb_label", label_of, replace=True)
    OmegaConf.register_new_resolver("perturb_dirname", dirname_of, replace=True)


_register_options()
