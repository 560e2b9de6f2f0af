"""Checks of a composed run config, made before any work: value ranges and inapplicable combinations.

``check_run_config(cfg)`` raises one ``ConfigValueError`` (a ValueError) naming every problem:

- a numeric field outside its declared range (``glc_torchrl.validation``), a vehicle override
  outside ``glc_torchrl.vehicles.PARAM_RANGES``, a required value left unset;
- ``track=file`` without ``track.path``, a ``track.path`` that is a folder or does not exist;
- a perturbation with an unknown name or setting, a value out of its range, or one that the plant
  cannot feel (``perturb=D2`` edits the tire friction, which the ``kinematic`` plant does not model);
- an MPC horizon longer than the reference window the env provides;
- (``group_list_errors``, from the command line) a list given for a one-option group, or two
  perturbation kinds in ``perturb=[...]``.

:class:`RunConfigCheck` is the Hydra callback (``conf/config.yaml``) that runs it right after
composition, before Hydra creates the output folder: a refused run leaves nothing behind.
"""

from __future__ import annotations

import sys
from typing import Any, Sequence

from envs.perturbations import KINDS, PerturbationError, check_applies, from_config, resolve_name
from envs.plants import PLANTS, plant_class
from glc_torchrl.tracks.io import track_file_problem
from glc_torchrl.validation import ConfigValueError, check_config

try:  # Hydra is a dependency of the launchers, not of the library's core
    from hydra.experimental.callback import Callback as _HydraCallback
except ImportError:  # pragma: no cover
    _HydraCallback = object

__all__ = ["check_run_config", "RunConfigCheck"]


def _combination_errors(cfg: Any) -> list[str]:
    errors = []
    track = cfg.get("track")
    if track is not None and str(track.get("name")) == "file" and not track.get("path"):
        errors.append("track=file needs a file: add track.path=/path/to/circuit.geojson (or .csv, .xodr)")
    elif track is not None and track.get("path"):
        problem = track_file_problem(str(track.path))
        if problem:
            errors.append(f"track.path = {str(track.path)!r}: {problem}")
    plant = str(cfg.plant.name) if cfg.get("plant") is not None else None
    rows = (cfg.run.get("rows") or {}) if cfg.get("run") is not None else {}
    names = list(rows.get("perturb") or [])
    controller = cfg.get("controller")
    if controller is not None and str(controller.get("name")) == "glc" and len(set(rows.get("vehicle") or [])) > 1:
        errors.append(f"run.rows.vehicle = {list(rows.vehicle)}: controller=glc takes rows of one vehicle (its "
                      "pre-trained checkpoint is the vehicle's); one job per vehicle")
    seeds = list(rows.get("seed") or [])
    if seeds and controller is not None and str(controller.get("name")) != "glc":
        errors.append(f"run.rows.seed = {seeds}: only controller=glc has seeds (its networks and pre-training); "
                      f"controller={controller.get('name')} is deterministic: drop run.rows.seed")
    elif len(set(seeds)) != len(seeds) or any(int(x) < 0 for x in seeds):
        errors.append(f"run.rows.seed = {seeds}: seeds must be distinct and >= 0")
    try:
        perturbations = [q for n in names for q in resolve_name(str(n))] if names else from_config(cfg.get("perturb"))
    except PerturbationError as e:
        errors.append(str(e))
        perturbations = []
    if plant in PLANTS and perturbations:
        try:
            check_applies(perturbations, plant, plant_class(plant).param_keys)
        except PerturbationError as e:
            errors.append(str(e))
    controller, env = cfg.get("controller"), cfg.get("env")
    if controller is not None and env is not None and str(controller.get("name")) in ("mpc", "mpc_offset_free"):
        if int(controller.horizon) > int(env.horizon):
            errors.append(f"controller.horizon = {controller.horizon} is longer than env.horizon = {env.horizon}, "
                          "the reference waypoints the env provides: lower it or raise env.horizon")
    return errors


#: config groups of which a run takes one option (``perturb`` takes a list of presets, below)
SINGLE_CHOICE_GROUPS = ("controller", "track", "vehicle", "plant", "run", "logger")


def group_list_errors(overrides: Sequence[str]) -> list[str]:
    """A list given for a one-option group (``'vehicle=[a,b]'``): Hydra merges the options into one
    config, so the last one's values win and the run would be labelled with them alone. ``perturb``
    takes a list (its presets are entries of their own), but at most one kind: kinds set their
    settings at ``perturb.*``, so two would overwrite each other."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    errors = []
    for o in OverridesParser.create().parse_overrides(list(overrides)):
        group = o.key_or_group
        if o.is_sweep_override() or not isinstance(o.value(), list):
            continue
        if group in SINGLE_CHOICE_GROUPS:
            errors.append(f"{o.input_line}: the {group} group takes one option (Hydra would merge the list into "
                          f"one config, the last option's values winning); pick one, or sweep them: "
                          f"-m {group}={','.join(str(v) for v in o.value())}")
        elif group == "perturb":
            kinds = [str(v) for v in o.value() if str(v) in KINDS]
            if len(kinds) > 1:
                errors.append(f"{o.input_line}: {' and '.join(kinds)} are perturbation kinds, whose settings all "
                              "live at perturb.* and would overwrite each other; combine one kind with presets, or "
                              "write a preset for the others (conf/perturb/<name>.yaml, first line "
                              "'# @package perturb.<name>', then kind: ... and its settings)")
    return errors


def check_run_config(cfg: Any) -> None:
    """ConfigValueError listing every out-of-range value and inapplicable combination of ``cfg``."""
    errors = []
    try:
        check_config(cfg)
    except ConfigValueError as e:
        errors.append(str(e))
    errors.extend(_combination_errors(cfg))
    if errors:
        raise ConfigValueError("; ".join(errors))


class RunConfigCheck(_HydraCallback):
    """Hydra callback: refuse a single run's bad config right after composition (nothing is written).

    A sweep's jobs are checked one by one in the task (``launch/run.py``): a bad job is refused and
    recorded in its folder, and the jobs beside it run.
    """

    def on_multirun_start(self, config, **kwargs) -> None:
        """The sweep's worker count (``GLC_N_JOBS`` for the parallel launcher) before any job starts."""
        import os

        from omegaconf import OmegaConf

        launcher = config.hydra.get("launcher")
        if launcher is None or "n_jobs" not in launcher:
            return
        env = os.environ.get("GLC_N_JOBS")
        origin = f" (GLC_N_JOBS={env!r})" if env is not None else ""
        try:
            n = OmegaConf.select(launcher, "n_jobs", throw_on_resolution_failure=True)
        except Exception:  # noqa: BLE001  (an interpolation that cannot resolve: a non-integer GLC_N_JOBS)
            n = env
        if isinstance(n, bool) or not isinstance(n, int) or n == 0:
            print(f"error: hydra.launcher.n_jobs = {n!r}{origin} must be a non-zero integer: the number of "
                  "parallel jobs, or -1 for one per core", file=sys.stderr)
            raise SystemExit(2)

    def on_run_start(self, config, **kwargs) -> None:
        try:
            errors = group_list_errors(config.hydra.overrides.task)
            if errors:
                raise ConfigValueError("; ".join(errors))
            check_run_config(config)
        except ConfigValueError as e:
            print(f"error: {e}", file=sys.stderr)
            raise SystemExit(2) from None
