"""Every option of every config group composes against its structured schema; typos are errors."""

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException

import glc_torchrl.config  # noqa: F401
from envs.perturbations import KINDS, option_names, preset_names
from envs.plants import PLANTS
from glc_torchrl.tracks import TRACK_NAMES
from glc_torchrl.vehicles import VEHICLES

CONF = Path(__file__).resolve().parents[1] / "conf"


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def _compose(overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        return compose(config_name="config", overrides=overrides)


def test_groups_match_registries():
    assert set(TRACK_NAMES) <= set(options("track"))
    assert set(options("vehicle")) == set(VEHICLES)
    assert set(options("plant")) == set(PLANTS)
    assert set(options("perturb")) == set(preset_names())
    assert not set(preset_names()) & set(KINDS)  # a kind is an option of its own (ConfigStore)


@pytest.mark.parametrize("group", ["controller", "track", "vehicle", "plant", "perturb", "run", "logger"])
def test_every_option_composes_and_builds(group, tracks_dir):
    from envs import builders

    for opt in (option_names() if group == "perturb" else options(group)):
        overrides = [f"{group}={opt}"] + (["track.path=/nonexistent.geojson"] if opt == "file" else [])
        cfg = _compose(overrides)
        assert cfg[group] is not None
        if group == "track" and opt != "file":
            track = builders.make_track(cfg.track)
            assert track.length_m > 1000
        elif group == "vehicle":
            builders.make_vehicle(cfg.vehicle)
        elif group == "plant":
            builders.make_plant(cfg.plant)
        elif group == "perturb":
            params = builders.make_perturbed_params(builders.make_vehicle(cfg.vehicle), cfg.perturb, 2)
            assert (opt == "none") == ("perturb" not in params.keys())


def test_typo_is_an_error():
    with pytest.raises(ConfigCompositionException):
        _compose(["controller.gain_kk=2.0"])
    with pytest.raises(ConfigCompositionException):
        _compose(["track=monza"])
    with pytest.raises(ConfigCompositionException):
        _compose(["run.seed=abc"])


def test_unknown_vehicle_override_refused():
    from envs import builders

    cfg = _compose(["+vehicle.overrides.mass_kgs=1500"])
    with pytest.raises(ValueError, match="mass_kgs"):
        builders.make_vehicle(cfg.vehicle)
